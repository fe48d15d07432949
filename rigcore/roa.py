"""Region of attraction over initial joint angles (paper Section IV-A, Fig. 6).

Default criteria (the paper leaves "converged" open): straight reverse reference along the x axis,
``Lr = 0.5 m``, ``Kp = 0.3``, ``|v| = 0.1 m/s``, simulated from rest at ``y3 = 0, theta3 = 0`` for
10 m of truck travel; jackknife when ``|beta3|`` or ``|beta2|`` reaches 90 deg; converged when at the
end ``|y3| < 1 cm`` and ``|theta3|, |beta3|, |beta2| < 1 deg``. A run stops early, as converged, once
it is inside a box ten times tighter than that (``|y3| < 1 mm``, angles ``< 0.1 deg``): there the linear
closed loop holds it, and the sweep becomes several times faster.

Each initial condition runs the same compiled simulator as ``rig sim``; the grid is spread over the
cores with numba's ``prange``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from .cascade import ctrl_array, wrap_pi
from .config import RigConfig
from .gains import load_schedule
from .lab import NO_EFFECTS, LabEffects
from .model import veh_array
from .path import REVERSE, make_path
from .sim import N_REC, ST_SETTLED, ST_TIMEOUT, simulate


@dataclass(frozen=True)
class RoaSpec:
    grid: int = 31
    max_deg: float = 90.0
    """Initial beta3 and beta2 span [-max_deg, max_deg] [deg]."""
    lookahead_m: float = 0.5
    kp: float = 0.3
    speed_mps: float = 0.1
    truck_travel_m: float = 10.0
    jackknife_deg: float = 90.0
    y_tol_m: float = 0.01
    angle_tol_deg: float = 1.0
    settle_factor: float = 0.1
    beta3e_limit_deg: float = 75.0


@dataclass
class RoaResult:
    spec: RoaSpec
    beta3_deg: np.ndarray
    beta2_deg: np.ndarray
    converged: np.ndarray
    """(grid, grid) bool, indexed [i_beta3, i_beta2]."""
    status: np.ndarray
    wall_s: float

    def to_json(self) -> dict:
        n = int(self.converged.sum())
        return {
            "grid": self.spec.grid,
            "fraction_converged": n / self.converged.size,
            "converged": n,
            "jackknifed": int((self.status == 1).sum()),
            "beta3_deg": self.beta3_deg.tolist(),
            "beta2_deg": self.beta2_deg.tolist(),
            "map": self.converged.astype(int).tolist(),
            "criteria": {
                "reference": "straight line, reversing along -x from the origin",
                "lookahead_m": self.spec.lookahead_m,
                "kp": self.spec.kp,
                "speed_mps": self.spec.speed_mps,
                "truck_travel_m": self.spec.truck_travel_m,
                "jackknife_deg": self.spec.jackknife_deg,
                "converged": f"|y3| < {self.spec.y_tol_m} m and |theta3|, |beta3|, |beta2| < {self.spec.angle_tol_deg} deg at the end",
            },
            "wall_s": self.wall_s,
        }


@njit(cache=True, parallel=True)
def _sweep(p0s, veh, xy, cum_s, seg_dir, leg_first, leg_last, grid, Ltab, ctrl, dt, substeps, every,
           max_ticks, jk, settle, tol, effects):
    n = p0s.shape[0]
    status = np.empty(n, dtype=np.int64)
    ok = np.zeros(n, dtype=np.bool_)
    noise = np.zeros((0, 5))
    for i in prange(n):
        rec = np.empty((0, N_REC))
        st, _, fin = simulate(p0s[i], veh, xy, cum_s, seg_dir, leg_first, leg_last, grid, Ltab, ctrl, dt,
                              substeps, every, max_ticks, jk, jk, settle, noise, rec, effects, 0)
        status[i] = st
        if st == ST_SETTLED:
            ok[i] = True
        elif st == ST_TIMEOUT:
            th = wrap_pi(fin[2])
            ok[i] = abs(fin[1]) < tol[0] and abs(th) < tol[1] and abs(fin[3]) < tol[1] and abs(fin[4]) < tol[1]
    return status, ok


def region_of_attraction(cfg: RigConfig, spec: RoaSpec = RoaSpec(), effects: LabEffects | None = None) -> RoaResult:
    """Fig. 6: which initial (beta3, beta2) converge to the straight line; ``effects`` adds the lab's faults."""
    sched = load_schedule(cfg.vehicle, cfg.lq)
    dt = 1.0 / cfg.sim.lq_rate_hz
    b = np.linspace(-spec.max_deg, spec.max_deg, spec.grid)
    B3, B2 = np.meshgrid(b, b, indexing="ij")
    p0s = np.zeros((B3.size, 5))
    p0s[:, 3] = np.radians(B3.ravel())
    p0s[:, 4] = np.radians(B2.ravel())
    # a straight reference much longer than the trailer can travel in the sweep
    path = make_path([[0.0, 0.0], [-10.0 * spec.truck_travel_m, 0.0]], [REVERSE])
    ctrl = ctrl_array(spec.lookahead_m, spec.kp, math.radians(spec.beta3e_limit_deg), spec.speed_mps, 1.0)
    max_ticks = int(round(spec.truck_travel_m / spec.speed_mps / dt))
    tol = np.array([spec.y_tol_m, math.radians(spec.angle_tol_deg)])
    f = spec.settle_factor
    settle = np.array([f * spec.y_tol_m, f * tol[1], f * tol[1], f * tol[1]])
    t0 = time.perf_counter()
    status, ok = _sweep(
        p0s, veh_array(cfg.vehicle), path.xy, path.cum_s, path.seg_dir, path.leg_first, path.leg_last,
        sched.alpha_e_rad, sched.L, ctrl, dt, cfg.sim.plant_substeps, cfg.sim.pursuit_every, max_ticks,
        math.radians(spec.jackknife_deg), settle, tol,
        NO_EFFECTS if effects is None else effects.array(cfg.sim.lq_rate_hz),
    )
    wall = time.perf_counter() - t0
    return RoaResult(spec, b, b, ok.reshape(B3.shape), status.reshape(B3.shape), wall)


def plot_roa(res: RoaResult, path) -> None:
    """Fig. 6 style map: dark where the start converges."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4.5), dpi=120)
    ext = [res.beta3_deg[0], res.beta3_deg[-1], res.beta2_deg[0], res.beta2_deg[-1]]
    ax.imshow(res.converged.T.astype(float), origin="lower", extent=ext, cmap="Greys", vmin=-0.5, vmax=1.2, aspect="auto")
    ax.set_xlabel("initial beta3 [deg]")
    ax.set_ylabel("initial beta2 [deg]")
    frac = res.converged.mean()
    ax.set_title(f"region of attraction ({100 * frac:.1f} % converged)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
