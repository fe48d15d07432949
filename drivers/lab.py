"""The emulated lab as compiled-simulator effects: one rig config drives both.

``scenario run NAME --mocap qtm --vehicle nxt`` puts the faults of ``[services.nxt_emulator]`` and
``[services.qtm_emulator]`` around the rig in real time; ``rig sim NAME --lab-faults`` and ``rig sweep
... --lab-faults`` apply the same settings inside the compiled loop (:mod:`rigcore.lab`), so a study of
hundreds of runs takes seconds and its conclusion can be checked by a few emulated runs.

The mapping (what the emulated loop meets -> :class:`rigcore.lab.LabEffects`):

* brick: ``steer_lag_ms``, ``steer_rate_dps``, ``steer_backlash_deg``, ``sensor_quant_deg``,
  ``sensor_noise_deg`` as they are (the emulator steers with the same :func:`rigcore.lab.steer_step`);
* positions: QTM's ``latency_ms`` plus the mean one-way Bluetooth time ``(rtt_min + rtt_max) / 4``
  (pure pursuit's references reach the brick that much after the pose they came from), refreshed at
  the rate the ingest asks for (``[services.mocap.qtm] rate`` of ``capture_hz``), with QTM's noise.

The simulated mocap's ``[services.mocap.sim]`` noise is not added with ``--lab-faults`` (the lab's positions
are QTM's). Left out: the Bluetooth delay of the telemetry angles that (15) uses on the host (the compiled
loop's (15) sees the brick's sensors at once), and the events (drops, occlusion, loss, resets).
"""

from __future__ import annotations


from rigcore.config import RigConfig, service_section
from rigcore.lab import LabEffects

from .nxt.emulator import build_config
from .qtm.emulator import QtmEmulatorConfig
from .qtm.source import QtmConfig, stream_rate_hz


def lab_effects(cfg: RigConfig) -> LabEffects:
    """The compiled-simulator effects of the emulated lab configured in ``cfg``; errors name the key."""
    nxt = build_config(cfg.services.get("nxt_emulator", {})).faults
    qtm = service_section(cfg, "qtm_emulator", QtmEmulatorConfig)
    qf = qtm.faults
    ingest = service_section(cfg, "mocap.qtm", QtmConfig)
    return LabEffects(
        steer_lag_ms=nxt.steer_lag_ms,
        steer_rate_dps=nxt.steer_rate_dps,
        steer_backlash_deg=nxt.steer_backlash_deg,
        sensor_quant_deg=nxt.sensor_quant_deg,
        sensor_noise_deg=nxt.sensor_noise_deg,
        pose_latency_ms=qf.latency_ms + (nxt.rtt_min_ms + nxt.rtt_max_ms) / 4.0,
        pose_rate_hz=stream_rate_hz(ingest.stream_rate, qtm.capture_hz),
        pose_noise_m=qf.noise_pos_mm / 1000.0,
        heading_noise_deg=qf.noise_heading_deg,
    )


def _differences(value, default) -> dict:
    """The fields of a fault struct that differ from its defaults (a fault at its default is off)."""
    import msgspec

    now, base = msgspec.structs.asdict(value), msgspec.structs.asdict(default)
    return {k: v for k, v in now.items() if v != base[k] and k != "seed"}


def active_faults(cfg: RigConfig, vehicle: str, mocap: str) -> dict:
    """The emulators' faults a run with ``--vehicle``/``--mocap`` meets, as the console and summary.json
    state them: per emulator the preset (the brick's) and every fault setting away from its default
    (``{}``: none). Only the emulators the run starts (``nxt``, ``qtm`` without ``--lab``)."""
    from .nxt.emulator import FaultConfig
    from .qtm.emulator import EmulatorFaults

    out: dict = {}
    if vehicle == "nxt":
        section = cfg.services.get("nxt_emulator", {})
        preset = section.get("preset", "paper") if isinstance(section, dict) else "paper"
        out["nxt_emulator"] = {"preset": preset,
                               "faults": _differences(build_config(section).faults, FaultConfig())}
    if mocap == "qtm":
        qtm = service_section(cfg, "qtm_emulator", QtmEmulatorConfig)
        out["qtm_emulator"] = {"faults": _differences(qtm.faults, EmulatorFaults())}
    return out


def describe_faults(active: dict) -> str:
    """One line of :func:`active_faults`: ``nxt emulator (preset paper): steer_backlash_deg=3.0, ...``."""
    parts = []
    for name, what in active.items():
        head = name.replace("_", " ") + (f" (preset {what['preset']})" if "preset" in what else "")
        body = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in what["faults"].items())
        parts.append(f"{head}: {body or 'no faults'}")
    return "; ".join(parts)
