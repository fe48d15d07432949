"""Benchmarks of the core (rigcore): closed-loop simulations, the region-of-attraction sweep, ``rig sim``.

Each figure is the median of at least five repeats after one warm-up call (the warm-up also loads or
compiles the numba code). Targets are those of the project brief; the ratio is median / target
(below 1 is within target). Nothing asserts on time.
"""

from __future__ import annotations

import contextlib
import io
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _measure(fn, repeats: int, target_s: float | None, what: str) -> dict:
    fn()  # warm-up: numba cache load / compile, gain schedule, first-touch allocations
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {
        "what": what,
        "median_s": med,
        "min_s": min(times),
        "max_s": max(times),
        "repeats": repeats,
        "target_s": target_s,
        "ratio": (med / target_s) if target_s else None,
    }


def run() -> dict:
    """Run the core benchmarks; returns ``{name: {median_s, target_s, ratio, repeats, min_s, max_s, what}}``."""
    from rigcore.cli.rig import main as rig_main
    from rigcore.config import load_rig_config
    from rigcore.roa import RoaSpec, region_of_attraction
    from rigcore.runner import prepare, run_prepared
    from rigcore.scenario import load_scenario

    cfg = load_rig_config()
    eight = prepare(load_scenario("eight"), cfg)
    park = prepare(load_scenario("park_between_trailers"), cfg)

    def rig_sim_eight():
        with contextlib.redirect_stdout(io.StringIO()):
            rc = rig_main(["sim", "eight", "--json"])
        if rc != 0:
            raise RuntimeError(f"rig sim eight exited {rc}")

    rig = Path(sys.executable).with_name("rig")
    cmd = [str(rig)] if rig.exists() else [sys.executable, "-m", "rigcore.cli.rig"]

    def rig_sim_eight_process():
        subprocess.run(cmd + ["sim", "eight", "--json"], check=True, capture_output=True, cwd=REPO,
                       env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))

    out = {}
    out["eight_5_laps_run_prepared"] = _measure(
        lambda: run_prepared(eight), 7, 0.1, "5-lap eight, closed loop, run_prepared on a prepared scenario (recorded)")
    from drivers.lab import lab_effects

    lab = lab_effects(load_rig_config(REPO / "rig_config" / "paper_lab.toml"))
    out["eight_5_laps_lab_effects"] = _measure(
        lambda: run_prepared(eight, effects=lab, seed=1), 7, 0.1,
        "5-lap eight with rig_config/paper_lab.toml's lab effects (63-tick pose delay, steering, sensors)")

    def sweep_lab_finding():
        with contextlib.redirect_stdout(io.StringIO()):
            rc = rig_main(["sweep", "eight", "--config", str(REPO / "rig_config" / "paper_lab.toml"), "--lab-faults",
                           "--seeds", "4", "--vary", "controller.lookahead_m=0.4,0.5", "--json"])
        if rc != 0:
            raise RuntimeError(f"rig sweep exited {rc}")

    out["rig_sweep_lab_finding"] = _measure(
        sweep_lab_finding, 5, None, "rig sweep eight --lab-faults, 2 look-aheads x 4 seeds (make lab-finding's second sweep)")
    out["roa_grid_31"] = _measure(
        lambda: region_of_attraction(cfg, RoaSpec(grid=31)), 5, 2.0, "region_of_attraction, 31 x 31 initial (beta3, beta2)")
    out["park_between_trailers_run_prepared"] = _measure(
        lambda: run_prepared(park), 21, 0.03, "park_between_trailers, one closed-loop simulation")
    out["rig_sim_eight_in_process"] = _measure(
        rig_sim_eight, 5, None, "rig sim eight --json via main(argv): config, scenario, schedule, simulation, metrics")
    out["rig_sim_eight_subprocess"] = _measure(
        rig_sim_eight_process, 5, None, "rig sim eight --json as a fresh process (interpreter, imports, numba cache load)")
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
