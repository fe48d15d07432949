"""``python -m bench.soak`` (``make soak``): one hour of the rig in real time, memory and drops per service.

Runs ``scenario run eight --clock realtime`` with as many laps as fill ``--minutes`` (the eight's five
laps take 359.6 s), samples every service's resident memory (``VmRSS``) every ``--every-s`` seconds,
and prints, per service, the RSS after the warm-up (``--warmup-s``, when start-up allocations are done)
and at the end, the growth, and the slope of a least-squares line through the samples. Drops: the
logger's ``drops`` (gaps in the publishers' ``seq``) and decode errors from the MCAP, and the viz's
dropped samples from its last status. Goals: growth under 10 MB per service, no drop.

Exit code 1 when a goal is missed. ``--json`` prints the samples too.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from .kill_matrix import REPO, run_processes

LAP_S = 359.6 / 5
"""One lap of the eight at 0.2 m/s, as `rig sim eight` prints it [s]."""
GROWTH_GOAL_MB = 10.0


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _slope_mb_per_h(ts: list[float], ys: list[float]) -> float:
    n = len(ts)
    if n < 2:
        return math.nan
    mt, my = sum(ts) / n, sum(ys) / n
    var = sum((t - mt) ** 2 for t in ts)
    return math.nan if var == 0 else sum((t - mt) * (y - my) for t, y in zip(ts, ys)) / var * 3600.0


def soak(minutes: float, every_s: float, warmup_s: float, cwd: Path) -> dict:
    laps = max(1, math.ceil(minutes * 60.0 / LAP_S))
    from rigcore.bus import free_tcp_port

    # the live view on a port of its own: another run's viz on this machine would otherwise stream into
    # this one's server (a viz streams to a listener it finds on its port), and its memory would be theirs
    argv = [sys.executable, "-m", "rigcore.cli.scenario", "run", "eight", "--clock", "realtime",
            "--set", f"path.laps={laps}", "--set", f"services.viz.grpc_port={free_tcp_port()}"]
    proc = subprocess.Popen(argv, cwd=cwd, env=dict(os.environ, PYTHONPATH=str(REPO)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    err: list[str] = []
    found = threading.Event()

    def read_stderr() -> None:
        for line in proc.stderr:
            err.append(line)
            del err[:-50]
            m = re.search(r"recording to (\S+)", line)
            if m:
                where.append(Path(m.group(1)))
                found.set()

    where: list[Path] = []
    threading.Thread(target=read_stderr, daemon=True).start()
    samples: dict[str, list[tuple[float, float]]] = {}
    run_dir = None
    t0 = time.monotonic()
    try:
        while proc.poll() is None:
            if run_dir is None and found.is_set():
                run_dir = where[0]
            if run_dir is not None:
                for pid, name in run_processes(run_dir.name).items():
                    mb = rss_mb(pid)
                    if mb is not None and name != "?":
                        samples.setdefault(name, []).append((time.monotonic() - t0, mb))
            if time.monotonic() - t0 > minutes * 60.0 + 600.0:
                os.killpg(proc.pid, signal.SIGINT)
            time.sleep(every_s)  # the sampling period of a measurement, not a synchronisation
        out, _ = proc.communicate()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    run_dir = Path(out.strip().splitlines()[-1]) if out.strip() else run_dir
    return {"laps": laps, "exit_code": proc.returncode, "run_dir": str(run_dir), "wall_s": time.monotonic() - t0,
            "services": _memory(samples, warmup_s), "drops": _drops(run_dir), "stderr_tail": err[-5:],
            "samples": samples}


def _memory(samples: dict[str, list[tuple[float, float]]], warmup_s: float) -> dict:
    out = {}
    for name, pts in sorted(samples.items()):
        warm = [(t, y) for t, y in pts if t >= warmup_s] or pts
        start, end = warm[0][1], warm[-1][1]
        out[name] = {"rss_start_mb": start, "rss_end_mb": end, "growth_mb": end - start,
                     "slope_mb_per_h": _slope_mb_per_h([t for t, _ in warm], [y for _, y in warm]),
                     "span_s": warm[-1][0] - warm[0][0]}
    return out


def _drops(run_dir: Path | None) -> dict:
    from rigcore import msgs
    from rigcore.mcap_io import read_messages, read_metadata

    if run_dir is None or not (run_dir / "run.mcap").exists():
        return {"error": "no recording"}
    stats = read_metadata(run_dir / "run.mcap").get("logger_stats", {})
    viz = [r.message for r in read_messages(run_dir / "run.mcap", topics=None)
           if isinstance(r.message, msgs.ServiceStatus) and r.message.service == "viz"]
    return {"logger_drops": float(stats.get("drops", "nan")), "logger_decode_errors": float(stats.get("decode_errors", "nan")),
            "recorded": float(stats.get("recorded", "nan")),
            "viz_dropped": viz[-1].counters.get("dropped", math.nan) if viz else math.nan}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.soak", description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--every-s", type=float, default=10.0, help="sampling period of the RSS [s]")
    ap.add_argument("--warmup-s", type=float, default=60.0, help="the RSS at this time is the start [s]")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if not (0.5 <= args.minutes <= 600 and 0.5 <= args.every_s <= 600 and 0 <= args.warmup_s < args.minutes * 60):
        ap.error("--minutes in [0.5, 600], --every-s in [0.5, 600], --warmup-s shorter than the soak")
    r = soak(args.minutes, args.every_s, args.warmup_s, REPO)
    print(f"soak: eight x {r['laps']} laps in real time, {r['wall_s'] / 60:.1f} min, exit {r['exit_code']}, {r['run_dir']}")
    print(f"  {'service':12s} {'RSS start':>10s} {'RSS end':>9s} {'growth':>8s} {'slope':>10s}")
    bad = []
    for name, m in r["services"].items():
        print(f"  {name:12s} {m['rss_start_mb']:8.1f} MB {m['rss_end_mb']:6.1f} MB {m['growth_mb']:+6.1f} MB "
              f"{m['slope_mb_per_h']:+7.1f} MB/h")
        if m["growth_mb"] >= GROWTH_GOAL_MB:
            bad.append(name)
    d = r["drops"]
    print(f"  drops: logger {d.get('logger_drops')}, decode errors {d.get('logger_decode_errors')}, "
          f"viz dropped {d.get('viz_dropped')}, recorded {d.get('recorded')}")
    if args.json:
        print(json.dumps(r, indent=2))
    return 1 if bad or d.get("logger_drops") or d.get("viz_dropped") else 0


if __name__ == "__main__":
    sys.exit(main())
