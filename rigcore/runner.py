"""Set up and run one closed-loop simulation of a scenario (what ``rig sim`` does)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .cascade import ctrl_array
from .config import RigConfig
from .gains import GainSchedule, load_schedule
from .lab import NO_EFFECTS, LabEffects
from .model import veh_array
from .path import Path
from .scenario import Scenario
from .sim import N_REC, STATUS_NAMES, SimResult, simulate

NO_SETTLE = np.array([-1.0, -1.0, -1.0, -1.0])
NO_NOISE = np.zeros((0, 5))


@dataclass(frozen=True)
class Prepared:
    """Everything the compiled loop takes, built once per scenario and configuration."""

    p0: np.ndarray
    veh: np.ndarray
    path: Path
    schedule: GainSchedule
    ctrl: np.ndarray
    dt_s: float
    substeps: int
    pursuit_every: int
    max_ticks: int
    beta3_lim_rad: float
    beta2_lim_rad: float


def controller_params(sc: Scenario, lq_rate_hz: int) -> np.ndarray:
    """The cascade's parameter array for a scenario (used by ``rig sim`` and the controller service)."""
    c = sc.controller
    return ctrl_array(c.lookahead_m, c.kp, math.radians(c.beta3e_limit_deg), sc.drive.speed_mps, c.search_window_m,
                      int(round(c.cusp_dwell_s * lq_rate_hz)), c.predict_pose, c.prediction_lead_ms / 1000.0)


def prepare(sc: Scenario, cfg: RigConfig, schedule: GainSchedule | None = None) -> Prepared:
    sched = schedule or load_schedule(cfg.vehicle, cfg.lq)
    dt = 1.0 / cfg.sim.lq_rate_hz
    return Prepared(
        p0=sc.start_state(),
        veh=veh_array(cfg.vehicle),
        path=sc.ref_path(),
        schedule=sched,
        ctrl=controller_params(sc, cfg.sim.lq_rate_hz),
        dt_s=dt,
        substeps=cfg.sim.plant_substeps,
        pursuit_every=cfg.sim.pursuit_every,
        max_ticks=int(math.ceil(sc.timeout_s() / dt)),
        beta3_lim_rad=math.radians(sc.limits.beta3_max_deg),
        beta2_lim_rad=math.radians(sc.limits.beta2_max_deg),
    )


def run_prepared(pr: Prepared, *, noise: np.ndarray | None = None, record: bool = True,
                 settle: np.ndarray | None = None, p0: np.ndarray | None = None,
                 effects: LabEffects | None = None, seed: int = 0) -> SimResult:
    """One closed-loop run; ``effects`` adds the lab's non-idealities, their draws seeded by ``seed``."""
    rec = np.empty((pr.max_ticks + 1 if record else 0, N_REC))
    t0 = time.perf_counter()
    status, rows, final = simulate(
        pr.p0 if p0 is None else p0, pr.veh, pr.path.xy, pr.path.cum_s, pr.path.seg_dir, pr.path.leg_first,
        pr.path.leg_last, pr.schedule.alpha_e_rad, pr.schedule.L, pr.ctrl, pr.dt_s, pr.substeps,
        pr.pursuit_every, pr.max_ticks, pr.beta3_lim_rad, pr.beta2_lim_rad,
        NO_SETTLE if settle is None else settle, NO_NOISE if noise is None else noise, rec,
        NO_EFFECTS if effects is None else effects.array(1.0 / pr.dt_s), seed,
    )
    wall = time.perf_counter() - t0
    return SimResult(STATUS_NAMES[status], rec[:rows], np.asarray(final), wall)


def run_scenario(sc: Scenario, cfg: RigConfig, *, noise: np.ndarray | None = None) -> SimResult:
    return run_prepared(prepare(sc, cfg), noise=noise)
