"""The numbers of a report: the run's summary (as ``summary.json``), angles, health, events, provenance.

Definitions the report adds to those of :mod:`rigcore.metrics` (docs/reports.md repeats them):

* **status**: the orchestrator's verdict as recorded: ``aborted`` if an ``abort`` RunControl is in the
  file, else the reason of the last ``stop`` RunControl (``goal``, ``timeout``, ...); without either
  (a cut file) the controller's last mode: DONE -> ``goal``, STOPPED -> ``jackknife`` or ``stopped``,
  anything else -> ``incomplete`` (the recording ended while the run went on).
* **steering limit**: a ControllerState sample whose commanded |alpha| is within 1e-6 rad of the
  vehicle's limit; the time at the limit is the number of such samples times the median sample period.
* **jackknife margin**: the smallest distance of |beta3| and |beta2| from the scenario's jackknife
  limits over the run [deg].
* **mocap -> command latency**: for each controller command, its receive time by the logger minus
  that of the newest mocap frame received before it (``log_time`` basis, the logger's wall clock);
  and its stamp minus the newest frame's ``recv_stamp_ns`` at or before it (``stamp`` basis, the rig
  clock: zero in lockstep, where both are simulated time).
* **frame gaps**: steps of the mocap ``frame_number`` larger than one; missing frames are their sum.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timezone

import msgspec
import numpy as np

from .. import msgs
from ..coverage import Coverage
from ..feasibility import analyse as feasibility_findings
from ..metrics import DEVIATION_WINDOW_M, at_steering_limit, body_paths, summarise, trailer_coverage, trailer_error_m
from ..path import deviation_along
from .data import RunData, metadata_json, recorded_overrides

REPORT_VERSION = 1
"""Version of the report.json layout (docs/reports.md)."""


@dataclass(frozen=True)
class Nominal:
    """The nominal simulation of a scenario (ideal plant, no noise): the reference of Fig. 12."""

    status: str
    t_s: np.ndarray
    states: np.ndarray
    """(N, 5) [x3, y3, theta3, beta3, beta2]."""
    error: str = ""
    """Why there is none (the simulation failed), else empty."""


def simulate_nominal(sc, cfg) -> Nominal:
    """Run :func:`rigcore.runner.run_scenario` (the same code as ``rig sim``) for the scenario."""
    from ..runner import run_scenario

    res = run_scenario(sc, cfg)
    return Nominal(res.status, np.ascontiguousarray(res.rec[:, 0]), np.ascontiguousarray(res.rec[:, 1:6]))


def percentiles(x: np.ndarray) -> dict | None:
    """``{n, p50, p95, p99, max, mean}`` of a sample (NaN dropped); None when empty."""
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return None
    p50, p95, p99 = np.percentile(x, [50, 95, 99])
    return {"n": int(x.size), "p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(np.max(x)),
            "mean": float(np.mean(x))}


def run_status(run: RunData) -> tuple[str, str]:
    """``(status, detail)`` of the run (see the module docstring)."""
    controls = [m for _, _, m in run.events if isinstance(m, msgs.RunControl)]
    aborts = [c for c in controls if c.command == "abort"]
    if aborts:
        return "aborted", aborts[0].reason
    stops = [c for c in controls if c.command == "stop" and c.reason]
    if stops:
        return stops[-1].reason, ""
    st = run.state
    if st is not None and len(st):
        mode = st.cols["mode"][-1]
        if mode == "DONE":
            return "goal", "from the controller's last mode (no stop recorded)"
        if mode == "STOPPED":
            guard = st.cols["guard"][-1]
            return ("jackknife" if guard == "jackknife" else "stopped"), f"from the controller's last mode (guard {guard or '-'})"
    return "incomplete", "the recording ends while the run goes on"


# --- summary ----------------------------------------------------------------------------------------

def summary_numbers(run: RunData, nominal: Nominal | None, status: str) -> dict:
    """The numbers of ``summary.json`` (:func:`rigcore.metrics.summarise`), or what is left without states."""
    sc = run.scenario
    name = sc.name if sc is not None else run.run_meta.get("scenario", "")
    if len(run.states) == 0 or sc is None:
        fin = run.states[-1] if len(run.states) else None
        return {
            "scenario": name, "status": status, "trailer": None, "dolly": None, "truck": None,
            "final": None if fin is None else dict(zip(("x3_m", "y3_m", "theta3_rad", "beta3_rad", "beta2_rad"),
                                                       map(float, fin))),
            "trailer_nearest": None, "coverage": None, "forward": None,
            "goal_error_m": None, "goal_heading_error_deg": None, "collision": None, "self_contact": None,
            "sim_time_s": float(run.t_s[-1]) if len(run.t_s) else 0.0, "distance_m": None,
            "criteria": [], "passed": False,
        }
    nom = nominal.states if nominal is not None and not nominal.error and len(nominal.states) else None
    s = summarise(sc, run.config.vehicle, status, run.t_s, run.states, nominal_states=nom, cov=in_order(run))
    if nom is None:
        # summarise reports zero without a reference; the report says "unknown" instead
        s["dolly"] = s["truck"] = None
    if status == "aborted":
        s["passed"] = False
    return s


def in_order(run: RunData) -> Coverage | None:
    """Each trailer-axle sample's in-order match on the reference and its distance to it (the tracking
    error of the summary, :func:`rigcore.coverage.coverage` with the tolerance of
    :func:`rigcore.metrics.summarise`), computed once per run for the laps and the figures; None
    without a scenario or states."""
    sc = run.scenario
    if sc is None or not len(run.states):
        return None
    if "in_order" not in run.derived:
        run.derived["in_order"] = trailer_coverage(sc, run.config.vehicle, run.states[:, 0:2])
    return run.derived["in_order"]


def feasibility(run: RunData) -> dict:
    """The feasibility analysis of the recorded scenario for the recorded vehicle
    (:func:`rigcore.feasibility.analyse`): ``feasibility`` (the findings, as in summary.json),
    ``feasibility_errors``, ``feasibility_warnings`` and ``forced`` (the recording's ``run`` metadata
    says it was started with ``--force``; a recording from before that says nothing, and then errors
    mean it could only have been made with it); all None without a scenario or when the analysis fails
    (noted)."""
    none = {"feasibility": None, "feasibility_errors": None, "feasibility_warnings": None, "forced": None}
    if run.scenario is None:
        return none
    try:
        found = feasibility_findings(run.scenario, run.config.vehicle)
    except Exception as exc:  # noqa: BLE001 - a report without the analysis beats no report
        run.notes.append(f"the feasibility analysis failed ({type(exc).__name__}: {exc})")
        return none
    errors = sum(f.level == "error" for f in found)
    recorded = run.run_meta.get("forced")
    forced = recorded == "true" if recorded in ("true", "false") else errors > 0
    return {"feasibility": [f.as_dict() for f in found], "feasibility_errors": errors,
            "feasibility_warnings": len(found) - errors, "forced": forced}


# --- series for the figures -------------------------------------------------------------------------

@dataclass
class Curves:
    """Per-sample series for the figures: the in-order error at every sample (the figure keeps each
    bucket's extremes), the others at most ``max_points`` samples each (a stride)."""

    t_s: np.ndarray
    """Times of the strided series [s]."""
    trailer_err_m: np.ndarray | None
    """The in-order tracking error at every state sample (``run.t_s``) [m]: the summary's ``trailer``."""
    trailer_nearest_m: np.ndarray | None
    """The distance to the nearest point of the whole reference at the strided samples [m]:
    ``trailer_nearest``."""
    inorder_at_stride_m: np.ndarray | None
    """``trailer_err_m`` at the strided samples, beside ``trailer_nearest_m`` [m]."""
    dolly_dev_m: np.ndarray | None
    truck_dev_m: np.ndarray | None
    stride: int
    paths: dict[str, np.ndarray]
    """Run axle paths (full resolution) of trailer, dolly, truck."""
    nominal_paths: dict[str, np.ndarray] | None
    match_s_m: np.ndarray | None = None
    """Each state sample's in-order match on the reference [m]."""


def curves(run: RunData, nominal: Nominal | None, max_points: int) -> Curves:
    """Tracking errors and deviations over time (the same functions as the summary; the in-order error
    at every sample, the rest on a stride of samples)."""
    n = len(run.states)
    stride = max(1, math.ceil(n / max_points)) if n else 1
    paths = body_paths(run.states, run.config.vehicle) if n else {}
    nom_paths = None
    if nominal is not None and not nominal.error and len(nominal.states):
        nom_paths = body_paths(nominal.states, run.config.vehicle)
    idx = np.arange(0, n, stride)
    err = nearest = err_idx = match = dolly = truck = None
    cov = in_order(run)
    if cov is not None:
        err, match = cov.error_m, cov.s_m
        err_idx = err[idx]
        nearest = trailer_error_m(paths["trailer"][idx], run.scenario.ref_path().xy)
        if nom_paths is not None:
            # the monotone match is made on the strided samples: fine for a plot, the table uses all
            dolly = deviation_along(np.ascontiguousarray(paths["dolly"][idx]), nom_paths["dolly"], DEVIATION_WINDOW_M)
            truck = deviation_along(np.ascontiguousarray(paths["truck"][idx]), nom_paths["truck"], DEVIATION_WINDOW_M)
    return Curves(run.t_s[idx] if n else np.zeros(0), err, nearest, err_idx, dolly, truck, stride, paths, nom_paths,
                  match)


# --- angles -----------------------------------------------------------------------------------------

def _durations(t: np.ndarray) -> np.ndarray:
    """Time each sample stands for: the step to the next one, the median step for the last [s]."""
    if len(t) < 2:
        return np.zeros(len(t))
    d = np.diff(t)
    return np.append(d, np.median(d))


def angles(run: RunData) -> dict:
    """Steering limit, jackknife margin, extreme joint angles, beta3 reference tracking."""
    out: dict = {}
    veh = run.config.vehicle
    lim = veh.alpha_limit_rad
    st = run.state
    out["alpha_limit_deg"] = veh.alpha_limit_deg
    if st is not None and len(st):
        alpha = st.cols["alpha_rad"]
        at = at_steering_limit(alpha, lim)
        dur = _durations(st.t_s)
        total = float(np.sum(dur))
        out["steering_limit_s"] = float(np.sum(dur[at]))
        out["steering_limit_fraction"] = float(np.sum(dur[at]) / total) if total > 0 else 0.0
        out["alpha_max_abs_deg"] = float(np.degrees(np.max(np.abs(alpha))))
        running = st.cols["mode"] == "RUNNING"
        if running.any():
            e = np.degrees(st.cols["beta3_rad"][running] - st.cols["beta3e_rad"][running])
            out["beta3_minus_beta3e_deg"] = {"rms": float(np.sqrt(np.mean(e**2))), "max_abs": float(np.max(np.abs(e)))}
        else:
            out["beta3_minus_beta3e_deg"] = None
    else:
        out.update({"steering_limit_s": None, "steering_limit_fraction": None, "alpha_max_abs_deg": None,
                    "beta3_minus_beta3e_deg": None})
    if len(run.states):
        b3 = np.abs(run.states[:, 3])
        b2 = np.abs(run.states[:, 4])
        sc = run.scenario
        lim3 = math.radians(sc.limits.beta3_max_deg) if sc is not None else math.pi / 2
        lim2 = math.radians(sc.limits.beta2_max_deg) if sc is not None else math.pi / 2
        m3 = lim3 - b3
        m2 = lim2 - b2
        i3, i2 = int(np.argmin(m3)), int(np.argmin(m2))
        out["jackknife_margin_deg"] = {
            "beta3": math.degrees(float(m3[i3])), "beta2": math.degrees(float(m2[i2])),
            "min": math.degrees(float(min(m3[i3], m2[i2]))),
            "t_s": float(run.t_s[i3] if m3[i3] <= m2[i2] else run.t_s[i2]),
            "beta3_limit_deg": math.degrees(lim3), "beta2_limit_deg": math.degrees(lim2),
        }
        out["beta3_max_abs_deg"] = math.degrees(float(np.max(b3)))
        out["beta2_max_abs_deg"] = math.degrees(float(np.max(b2)))
    else:
        out.update({"jackknife_margin_deg": None, "beta3_max_abs_deg": None, "beta2_max_abs_deg": None})
    return out


# --- health -----------------------------------------------------------------------------------------

def latest_before(times: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Index of the newest ``times`` at or before each query (-1 if none); ``times`` sorted."""
    return np.searchsorted(times, queries, side="right") - 1


def latencies(run: RunData) -> dict[str, np.ndarray]:
    """Samples of the latencies of the health section [ms] (see the module docstring)."""
    out: dict[str, np.ndarray] = {}
    mc = run.mocap
    cmd = next((s for k, s in run.commands.items() if k.endswith("controller/command")), None)
    if mc is not None and cmd is not None and len(mc) and len(cmd):
        order = np.argsort(mc.log_ns, kind="stable")
        mlog = mc.log_ns[order]
        k = latest_before(mlog, cmd.log_ns)
        ok = k >= 0
        out["mocap_to_command_log_ms"] = (cmd.log_ns[ok] - mlog[k[ok]]) / 1e6
        recv = np.sort(mc.cols["recv_stamp_ns"])
        k = latest_before(recv, cmd.stamp_ns)
        ok = k >= 0
        out["mocap_to_command_stamp_ms"] = (cmd.stamp_ns[ok] - recv[k[ok]]) / 1e6
    tel = run.telemetry
    if tel is not None and len(tel):
        rtt = tel.cols["rtt_ms"]
        if np.isfinite(rtt).any():
            out["link_rtt_ms"] = rtt[np.isfinite(rtt)]
    st = run.state
    if st is not None and len(st):
        out["loop_lateness_ms"] = st.cols["loop_lateness_ms"]
        out["mocap_age_ms"] = st.cols["mocap_age_ms"]
    return out


def health(run: RunData, lat: dict[str, np.ndarray]) -> dict:
    """Mocap rate and gaps, latencies, loop timing, drops."""
    out: dict = {}
    mc = run.mocap
    if mc is not None and len(mc):
        fn = mc.cols["frame_number"]
        steps = np.diff(fn)
        gaps = steps[steps > 1]
        span = float(mc.t_s[-1] - mc.t_s[0]) if len(mc) > 1 else 0.0
        dt_ms = np.diff(mc.stamp_ns) / 1e6
        out["mocap"] = {
            "frames": int(len(mc)),
            "rate_hz": (len(mc) - 1) / span if span > 0 else None,
            "interval_ms": percentiles(dt_ms),
            "gaps": int(gaps.size),
            "missing_frames": int(np.sum(gaps - 1)),
            "max_gap_frames": int(np.max(gaps) - 1) if gaps.size else 0,
            "lost_frames": int(np.sum(mc.cols["lost"])),
        }
    else:
        out["mocap"] = None
    for name in ("mocap_to_command_log_ms", "mocap_to_command_stamp_ms", "link_rtt_ms", "loop_lateness_ms",
                 "mocap_age_ms"):
        out[name] = percentiles(lat[name]) if name in lat else None
    st = run.state
    out["overruns"] = int(st.cols["overruns"][-1]) if st is not None and len(st) else None
    stats = run.metadata.get("logger_stats")
    if stats:
        per_key = metadata_json(stats.get("per_key", "{}"))
        # a topic's counts, as the logger writes them: {"drops": n, ...}; anything else is passed over
        per_key = {k: v for k, v in per_key.items() if isinstance(v, dict) and isinstance(
            v.get("drops", v.get("dropped", 0)), int)} if isinstance(per_key, dict) else {}
        out["logger"] = {
            "received": _int(stats.get("received")), "recorded": _int(stats.get("recorded")),
            # older recordings named the total "dropped"
            "drops": _int(stats.get("drops", stats.get("dropped"))),
            "decode_errors": _int(stats.get("decode_errors")),
            "drops_by_topic": {k: int(v.get("drops", v.get("dropped", 0))) for k, v in per_key.items()
                               if v.get("drops", v.get("dropped", 0))},
            "failure": stats.get("failure", ""),
        }
    else:
        out["logger"] = None
    out["seq_gaps_by_topic"] = {k: v for k, v in run.seq_gaps.items() if v}
    return out


def _int(x) -> int | None:
    try:
        return int(x)
    except (TypeError, ValueError):
        return None


# --- events -----------------------------------------------------------------------------------------

def transitions(values: np.ndarray) -> np.ndarray:
    """Indices where a value differs from the previous one (0 included)."""
    if len(values) == 0:
        return np.zeros(0, np.int64)
    change = np.ones(len(values), dtype=bool)
    change[1:] = values[1:] != values[:-1]
    return np.flatnonzero(change)


def _switches(flags: np.ndarray) -> np.ndarray:
    """Indices where a boolean series switches, and its start if it starts on."""
    t = transitions(flags)
    return t[(t > 0) | flags[t]]


def events(run: RunData) -> list[dict]:
    """The timeline: RunEvents, run control, guard trips, stop commands, vehicle stops, mocap loss.

    A stamp on another clock than the data (more than a day off) is placed by its log time instead.
    """
    rows: list[dict] = []
    data_lo, data_hi = run.t0_ns, run.last_stamp_ns if run.last_stamp_ns is not None else run.t0_ns
    st = run.state
    day_ns = 86_400 * 10**9

    def when(stamp_ns: int, log_ns: int) -> float:
        if data_lo - day_ns <= stamp_ns <= data_hi + day_ns or st is None or not len(st):
            return run.rel_s(stamp_ns)
        return float(np.interp(log_ns, st.log_ns, st.t_s))

    def add(t: float, source: str, kind: str, detail: str) -> None:
        rows.append({"t_s": float(t), "source": source, "kind": kind, "detail": detail})

    def producer(topic: str) -> str:
        parts = topic.split("/")
        return parts[-2] if len(parts) >= 2 else topic

    has_mode_events = False
    for topic, log_ns, m in run.events:
        if isinstance(m, msgs.RunEvent):
            has_mode_events |= m.kind == "mode"
            add(when(m.stamp_ns, log_ns), m.source or producer(topic), m.kind, m.detail)
        else:
            add(when(m.stamp_ns, log_ns), producer(topic), f"control {m.command}", m.reason)
    if st is not None and len(st):
        guard = st.cols["guard"]
        for i in transitions(guard):
            if guard[i]:
                add(st.t_s[i], "controller", "guard", f"{guard[i]} (mode {st.cols['mode'][i]})")
        if not has_mode_events:
            mode = st.cols["mode"]
            for i in transitions(mode):
                add(st.t_s[i], "controller", "mode", f"{mode[i - 1] if i else '-'} -> {mode[i]}")
    for topic, cmd in run.commands.items():
        stop = cmd.cols["mode"] == "stop"
        for i in transitions(stop):
            if stop[i]:
                add(cmd.t_s[i], producer(topic), "stop command", cmd.cols["reason"][i] or "no reason")
            elif i:
                add(cmd.t_s[i], producer(topic), "drive command", "")
    tel = run.telemetry
    if tel is not None and len(tel):
        stopped = tel.cols["stopped"]
        for i in _switches(stopped):
            add(tel.t_s[i], "vehicle", "stopped" if stopped[i] else "moving",
                tel.cols["stop_reason"][i] if stopped[i] else "")
    mc = run.mocap
    if mc is not None and len(mc):
        lost = mc.cols["lost"]
        for i in _switches(lost):
            add(mc.t_s[i], "mocap", "stream lost" if lost[i] else "stream back", "")
    rows.sort(key=lambda r: r["t_s"])
    return rows


# --- provenance -------------------------------------------------------------------------------------

def provenance(run: RunData) -> dict:
    """Scenario, config, git commit, seed, clock mode and versions from the ``run`` metadata."""
    meta = run.run_meta
    versions: dict = {}
    if meta.get("versions"):
        versions = metadata_json(meta["versions"])
        if not isinstance(versions, dict):
            versions = {"raw": meta["versions"]}
    # older recordings stored one key per package
    versions.update({k.removeprefix("version."): v for k, v in meta.items() if k.startswith("version.")})
    overrides = recorded_overrides(meta)
    if overrides is None:
        overrides = [meta.get("overrides", "")]
    started = _int(meta.get("started_ns"))
    try:
        started_utc = (datetime.fromtimestamp(started / 1e9, timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
                       if started else None)
    except (OverflowError, ValueError, OSError):
        # a start time no clock gives (year 10000 and on): left out, the raw value stays in the metadata
        started_utc = None
    seed = _int(meta.get("seed"))
    faults = metadata_json(meta["emulated_faults"]) if meta.get("emulated_faults") else {}
    return {
        "scenario": meta.get("scenario") or (run.scenario.name if run.scenario is not None else ""),
        "scenario_file": meta.get("scenario_file", ""),
        "attachments": [name for name, _, _ in run.attachments],
        "config": msgspec.to_builtins(run.config),
        "overrides": overrides,
        "git_commit": meta.get("git_commit", ""),
        "seed": seed,
        "clock": meta.get("clock", ""),
        "emulated_faults": faults if isinstance(faults, dict) else {"raw": meta["emulated_faults"]},
        "started_utc": started_utc,
        "host": meta.get("host", ""),
        "rig_id": meta.get("rig_id", ""),
        "versions": versions,
        "notes": list(run.notes),
    }


# --- one run ----------------------------------------------------------------------------------------

def recording_info(run: RunData) -> dict:
    """How the file ended; where a cut one stops."""
    end = run.end
    truncated_at = None
    if not end.complete and run.last_stamp_ns is not None:
        truncated_at = run.rel_s(run.last_stamp_ns)
    return {
        "complete": end.complete,
        "truncated_at_s": truncated_at,
        "messages": end.messages,
        "good_bytes": end.good_bytes,
        "file_bytes": end.file_bytes,
        "end": str(end),
    }


def laps(run: RunData) -> list[dict] | None:
    """Trailer tracking error per lap of a scenario driven several laps (``path.laps``), else None.

    A state sample belongs to lap i when the controller's progress at or before it lies in the i-th
    of ``laps`` equal parts of the path; a growing maximum from lap to lap is an oscillation building up.
    The error is the in-order one (the summary's ``trailer``).
    """
    sc = run.scenario
    st = run.state
    if sc is None or sc.path.laps <= 1 or len(run.states) == 0 or st is None or len(st) == 0:
        return None
    ref = sc.ref_path()
    lap_m = ref.length_m / sc.path.laps
    k = latest_before(st.t_s, run.t_s)
    s_m = np.where(k >= 0, st.cols["s_m"][np.maximum(k, 0)], 0.0)
    lap = np.minimum((s_m / lap_m).astype(np.int64), sc.path.laps - 1)
    err = in_order(run).error_m
    out = []
    for i in range(sc.path.laps):
        sel = lap == i
        if not sel.any():
            break
        e = err[sel] * 100.0
        t = run.t_s[sel]
        out.append({"lap": i + 1, "mean_cm": float(e.mean()), "max_cm": float(e.max()),
                    "t_start_s": float(t[0]), "t_end_s": float(t[-1])})
    return out


def analyse(run: RunData, nominal: Nominal | None) -> dict:
    """The report of one run, as in report.json (docs/reports.md)."""
    status, detail = run_status(run)
    s = summary_numbers(run, nominal, status)
    lat = latencies(run)
    out = {"label": run.label, "file": str(run.path), "recording": recording_info(run), "source": run.source}
    out.update(s)
    out.update(feasibility(run))
    out["detail"] = detail
    out["duration_s"] = float(run.t_s[-1] - run.t_s[0]) if len(run.t_s) > 1 else 0.0
    out["samples"] = int(len(run.states))
    out["nominal"] = (None if nominal is None else
                      {"status": nominal.status, "duration_s": float(nominal.t_s[-1]) if len(nominal.t_s) else 0.0,
                       "error": nominal.error})
    out["laps"] = laps(run)
    out["angles"] = angles(run)
    out["health"] = health(run, lat)
    out["events"] = events(run)
    out["topics"] = dict(sorted(run.topic_counts.items()))
    out["provenance"] = provenance(run)
    return out


COMPARED: tuple[tuple[str, tuple[str, ...], str], ...] = (
    ("status", ("status",), ""),
    ("passed", ("passed",), ""),
    ("trailer mean", ("trailer", "mean_cm"), "cm"),
    ("trailer max", ("trailer", "max_cm"), "cm"),
    ("trailer RMS", ("trailer", "rms_cm"), "cm"),
    ("trailer nearest mean", ("trailer_nearest", "mean_cm"), "cm"),
    ("trailer nearest max", ("trailer_nearest", "max_cm"), "cm"),
    ("path coverage", ("coverage", "fraction"), ""),
    ("not driven", ("coverage", "text"), ""),
    ("forward legs max", ("forward", "max_cm"), "cm"),
    ("self-contact", ("self_contact", "any"), ""),
    ("truck to trailer clearance", ("self_contact", "pairs", "truck/trailer", "min_clearance_m"), "m"),
    ("truck to dolly clearance", ("self_contact", "pairs", "truck/dolly", "min_clearance_m"), "m"),
    ("feasibility errors", ("feasibility_errors",), ""),
    ("feasibility warnings", ("feasibility_warnings",), ""),
    ("forced", ("forced",), ""),
    ("dolly mean", ("dolly", "mean_cm"), "cm"),
    ("dolly max", ("dolly", "max_cm"), "cm"),
    ("truck mean", ("truck", "mean_cm"), "cm"),
    ("truck max", ("truck", "max_cm"), "cm"),
    ("goal error", ("goal_error_m",), "m"),
    ("goal heading error", ("goal_heading_error_deg",), "deg"),
    ("duration", ("duration_s",), "s"),
    ("distance", ("distance_m",), "m"),
    ("steering at limit", ("angles", "steering_limit_s"), "s"),
    ("jackknife margin", ("angles", "jackknife_margin_deg", "min"), "deg"),
)
"""The rows of a comparison: label, path into a run's report, unit."""


def _get(d: dict, path: tuple[str, ...]):
    for k in path:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def compare(runs: list[dict]) -> dict | None:
    """Differences of several runs against the first: ``{"baseline", "rows": [{name, unit, values, deltas}]}``."""
    if len(runs) < 2:
        return None
    rows = []
    for name, path, unit in COMPARED:
        values = [_get(r, path) for r in runs]
        base = values[0]
        deltas = []
        for v in values:
            if isinstance(v, bool) or isinstance(base, bool) or not isinstance(v, (int, float)) \
                    or not isinstance(base, (int, float)):
                deltas.append(None)
            else:
                deltas.append(float(v) - float(base))
        rows.append({"name": name, "key": ".".join(path), "unit": unit, "values": values, "deltas": deltas})
    scenarios = sorted({r.get("scenario") or "" for r in runs})
    return {"baseline": runs[0]["label"], "labels": [r["label"] for r in runs], "same_scenario": len(scenarios) == 1,
            "rows": rows}


def report_document(runs: list[dict]) -> dict:
    """The whole report.json."""
    return {"report_version": REPORT_VERSION, "runs": runs, "comparison": compare(runs)}
