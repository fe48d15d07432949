"""The cascaded controller: pure pursuit (14)-(15) at 10 Hz over the gain-scheduled LQ law (11) at 100 Hz.

One implementation, compiled with numba, called by the closed-loop simulator (inside its compiled
loop) and by the controller service (through :class:`Cascade`). All state lives in a float array
``mem`` (indices ``M_*``) so both callers hold exactly the same controller memory.

Reverse legs (``v < 0``), Section IV and Fig. 5: the look-ahead circle of radius ``Lr`` is anchored at
the trailer axle ``P* = (x3, y3)``; ``theta_e`` is the angle from the direction of travel
``theta3 + pi`` to the look-ahead point, counter-clockwise positive, and

    beta3d = -atan(2 L3 sin(theta_e) / Lr)                                   (14)
    beta3e = beta3d + Kp (beta3d - beta3),  limited to |beta3e| <= beta3e_max  (15)
    alpha_e = precompensation(beta3e)                                         (13)
    alpha = alpha_e - L(alpha_e) (beta - beta_e(alpha_e)),  |alpha| <= alpha_limit   (11)

Forward legs (``v > 0``): pure pursuit steers directly, anchored at the truck's rear axle,
``alpha = atan(2 L1 sin(theta_e) / Lr)`` with ``theta_e`` measured from the truck heading theta1.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .gains import GainSchedule, gain_at
from .model import body_poses, equilibrium, precompensation
from .path import Path, lookahead_point, point_at, project_monotone

# controller memory layout
(M_LEG, M_S, M_B3E, M_AE, M_B2E, M_LB3, M_LB2, M_B3D, M_THE, M_GX, M_GY, M_DIR, M_DONE, M_AFF, M_DPATH, M_SEG,
 M_DWELL) = range(17)
M_SIZE = 17

# parameter layout
C_LR, C_KP, C_B3E_LIM, C_SPEED, C_WINDOW, C_DWELL_TICKS, C_PREDICT, C_LEAD_S = range(8)
C_SIZE = 8

# pose-prediction history layout: what one tick measured and commanded
H_B3, H_B2, H_ALPHA, H_V = range(4)
H_SIZE = 4


def ctrl_array(lookahead_m: float, kp: float, beta3e_limit_rad: float, speed_mps: float, window_m: float,
               cusp_dwell_ticks: int = 0, predict_pose: bool = False, prediction_lead_s: float = 0.0) -> np.ndarray:
    """Pack controller parameters for compiled code (layout ``C_*``)."""
    return np.array([lookahead_m, kp, beta3e_limit_rad, abs(speed_mps), window_m, float(cusp_dwell_ticks),
                     1.0 if predict_pose else 0.0, prediction_lead_s], dtype=np.float64)


@njit(cache=True)
def wrap_pi(a):
    """Angle wrapped to [-pi, pi)."""
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))


@njit(cache=True)
def cascade_reset(mem, cum_s, seg_dir, leg_first, grid, Ltab, veh):
    """Initial controller memory: first leg, zero progress, straight-line equilibrium."""
    for i in range(mem.shape[0]):
        mem[i] = 0.0
    mem[M_LEG] = 0.0
    mem[M_S] = cum_s[leg_first[0]]
    mem[M_DIR] = float(seg_dir[leg_first[0]])
    mem[M_SEG] = float(leg_first[0])
    lb3, lb2 = gain_at(0.0, grid, Ltab)
    mem[M_LB3] = lb3
    mem[M_LB2] = lb2


@njit(cache=True, inline="always")
def _anchor(direction, x3, y3, th3, b3, b2, veh):
    """Anchor point and the heading theta_e is measured from: trailer axle reversing, truck axle forward."""
    if direction < 0:
        return x3, y3, th3 + math.pi
    _, _, _, _, _, x1, y1, th1 = body_poses(x3, y3, th3, b3, b2, veh[1], veh[2], veh[3])
    return x1, y1, th1


@njit(cache=True)
def leg_end_check(mem, xy, cum_s, seg_dir, leg_first, leg_last, ctrl, x3, y3):
    """At every LQ tick: has the trailer passed the end of its leg? Then start the next leg or finish.

    Waypoints are trailer-axle positions, so the leg's end is judged at the trailer axle in both
    directions (forward, pure pursuit steers the truck, which then runs on along the extended last
    segment). Progress must already be on the leg's last segment, so a self-crossing path cannot end
    early. A new leg (a cusp) starts with the vehicle held at rest for the dwell time. Returns True
    when the path is done.
    """
    if mem[M_DONE] != 0.0:
        return True
    leg = int(mem[M_LEG])
    last = leg_last[leg]
    if mem[M_S] < cum_s[last]:
        return False
    dx = xy[last + 1, 0] - xy[last, 0]
    dy = xy[last + 1, 1] - xy[last, 1]
    t = ((x3 - xy[last, 0]) * dx + (y3 - xy[last, 1]) * dy) / (dx * dx + dy * dy)
    if t < 1.0:
        return False
    if leg + 1 >= leg_first.shape[0]:
        mem[M_DONE] = 1.0
        mem[M_S] = cum_s[last + 1]
        return True
    nxt = leg_first[leg + 1]
    mem[M_LEG] = float(leg + 1)
    mem[M_S] = cum_s[nxt]
    mem[M_SEG] = float(nxt)
    mem[M_DIR] = float(seg_dir[nxt])
    mem[M_DWELL] = ctrl[C_DWELL_TICKS]
    return False


@njit(cache=True)
def pursuit_update(mem, xy, cum_s, seg_dir, leg_first, leg_last, grid, Ltab, veh, ctrl, x3, y3, th3, b3, b2):
    """The 10 Hz outer loop: progress, look-ahead point, (14), (15), (13) and the scheduled gain."""
    if mem[M_DONE] != 0.0:
        return
    leg = int(mem[M_LEG])
    first = leg_first[leg]
    last = leg_last[leg]
    direction = mem[M_DIR]
    lr = ctrl[C_LR]
    ax, ay, heading = _anchor(direction, x3, y3, th3, b3, b2, veh)
    s, d, seg = project_monotone(xy, cum_s, first, last, mem[M_S], ctrl[C_WINDOW], ax, ay)
    mem[M_S] = s
    mem[M_DPATH] = d
    mem[M_SEG] = float(seg)
    # bound: the window plus the circle; anything further along is another branch of the path
    gx, gy, _ = lookahead_point(xy, cum_s, seg, last, s, s + ctrl[C_WINDOW] + lr, ax, ay, lr)
    mem[M_GX] = gx
    mem[M_GY] = gy
    theta_e = wrap_pi(math.atan2(gy - ay, gx - ax) - heading)
    mem[M_THE] = theta_e
    if direction < 0:
        b3d = -math.atan(2.0 * veh[2] * math.sin(theta_e) / lr)  # (14)
        b3e = b3d + ctrl[C_KP] * (b3d - b3)  # (15)
        lim = ctrl[C_B3E_LIM]
        if b3e > lim:
            b3e = lim
        elif b3e < -lim:
            b3e = -lim
        ae = precompensation(b3e, veh)  # (13)
        b3e_chk, b2e = equilibrium(ae, veh)  # (6)-(7): b3e_chk equals b3e
        lb3, lb2 = gain_at(ae, grid, Ltab)
        mem[M_B3D] = b3d
        mem[M_B3E] = b3e_chk
        mem[M_AE] = ae
        mem[M_B2E] = b2e
        mem[M_LB3] = lb3
        mem[M_LB2] = lb2
    else:
        a = math.atan(2.0 * veh[0] * math.sin(theta_e) / lr)
        lim = veh[4]
        mem[M_AFF] = min(max(a, -lim), lim)


@njit(cache=True)
def lq_update(mem, veh, b3, b2):
    """The 100 Hz inner loop (11) with saturation at the steering limit; direct steering on forward legs."""
    if mem[M_DIR] > 0:
        return mem[M_AFF]
    a = mem[M_AE] - (mem[M_LB3] * (b3 - mem[M_B3E]) + mem[M_LB2] * (b2 - mem[M_B2E]))
    lim = veh[4]
    if a > lim:
        return lim
    if a < -lim:
        return -lim
    return a


@njit(cache=True)
def speed_command(mem, ctrl):
    """Signed truck speed for the current leg; zero once the path is done and while dwelling at a cusp [m/s]."""
    if mem[M_DONE] != 0.0:
        return 0.0
    if mem[M_DWELL] > 0.0:
        mem[M_DWELL] -= 1.0
        return 0.0
    return mem[M_DIR] * ctrl[C_SPEED]


class Cascade:
    """The controller for callers outside compiled code (the controller service, tests).

    Holds the path, the gain table and the memory array; each method is one call into the same
    compiled functions the simulator's loop uses.
    """

    def __init__(self, path: Path, schedule: GainSchedule, veh: np.ndarray, ctrl: np.ndarray):
        self.path = path
        self.grid = np.ascontiguousarray(schedule.alpha_e_rad)
        self.Ltab = np.ascontiguousarray(schedule.L)
        self.veh = veh
        self.ctrl = ctrl
        self.mem = np.zeros(M_SIZE)
        self.reset()

    def reset(self) -> None:
        p = self.path
        cascade_reset(self.mem, p.cum_s, p.seg_dir, p.leg_first, self.grid, self.Ltab, self.veh)

    def pursuit(self, x3: float, y3: float, th3: float, b3: float, b2: float) -> None:
        """Outer loop (10 Hz): update references from the measured state."""
        p = self.path
        pursuit_update(
            self.mem, p.xy, p.cum_s, p.seg_dir, p.leg_first, p.leg_last, self.grid, self.Ltab,
            self.veh, self.ctrl, x3, y3, th3, b3, b2,
        )

    def leg_end(self, x3: float, y3: float, th3: float, b3: float, b2: float) -> bool:
        """Inner-loop check (100 Hz) of the leg's end; True once the whole path is done."""
        p = self.path
        return leg_end_check(self.mem, p.xy, p.cum_s, p.seg_dir, p.leg_first, p.leg_last, self.ctrl, x3, y3)

    def tick(self, tick: int, pursuit_every: int, x3: float, y3: float, th3: float, b3: float, b2: float):
        """One 100 Hz tick (:func:`controller_tick`): ``(alpha_rad, v_mps, done)``."""
        p = self.path
        return controller_tick(
            self.mem, tick, pursuit_every, p.xy, p.cum_s, p.seg_dir, p.leg_first, p.leg_last, self.grid,
            self.Ltab, self.veh, self.ctrl, x3, y3, th3, b3, b2,
        )

    def steer(self, b3: float, b2: float) -> float:
        """Inner loop (100 Hz): steering angle (11) [rad]."""
        return lq_update(self.mem, self.veh, b3, b2)

    def speed(self) -> float:
        return speed_command(self.mem, self.ctrl)

    @property
    def done(self) -> bool:
        return self.mem[M_DONE] != 0.0

    def progress_point(self):
        x, y, _ = point_at(self.path.xy, self.path.cum_s, self.mem[M_S])
        return x, y


class PosePredictor:
    """What the controller measured and commanded at each tick, and trailer poses predicted over it.

    A ring of records for :func:`predict_pose`, filled by :meth:`record` once per tick; the simulator
    keeps the same ring inside its compiled loop. Prediction allocates nothing (100 Hz).
    """

    def __init__(self, veh: np.ndarray, capacity: int = 512):
        self.veh = veh
        self.t_ns = np.zeros(capacity, dtype=np.int64)
        self.rows = np.zeros((capacity, H_SIZE))
        self.n = 0
        self.head = 0

    def record(self, t_ns: int, b3: float, b2: float, alpha: float, v: float) -> None:
        self.head, self.n = record_tick(self.t_ns, self.rows, self.head, self.n, t_ns, b3, b2, alpha, v)

    def predict(self, x3: float, y3: float, th3: float, stamp_ns: int, now_ns: int, lead_s: float,
                b3: float, b2: float) -> tuple[float, float, float]:
        return predict_pose(x3, y3, th3, self.t_ns, self.rows, self.head, self.n, stamp_ns, now_ns, lead_s,
                            b3, b2, self.veh)


@njit(cache=True)
def controller_tick(mem, tick, pursuit_every, xy, cum_s, seg_dir, leg_first, leg_last, grid, Ltab, veh, ctrl, x3, y3, th3, b3, b2):
    """One 100 Hz tick of the whole cascade from a measured state: ``(alpha, v, done)``.

    Order within a tick: the leg's end is checked; the outer loop runs on every ``pursuit_every``-th
    tick (phase-locked to the inner loop) and at once when a new leg starts, so a cusp never drives
    on the previous leg's references; then (11). The simulator and the controller service both call
    exactly this.
    """
    leg_before = mem[M_LEG]
    if leg_end_check(mem, xy, cum_s, seg_dir, leg_first, leg_last, ctrl, x3, y3):
        return lq_update(mem, veh, b3, b2), 0.0, True
    if tick % pursuit_every == 0 or mem[M_LEG] != leg_before:
        pursuit_update(mem, xy, cum_s, seg_dir, leg_first, leg_last, grid, Ltab, veh, ctrl, x3, y3, th3, b3, b2)
    return lq_update(mem, veh, b3, b2), speed_command(mem, ctrl), False


# --- pose prediction -------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def advance_pose(x3, y3, th3, dt, b3, b2, alpha, v, veh):
    """The trailer pose after ``dt`` [s] by (1)-(3) with beta3, beta2, alpha, v held (midpoint rule)."""
    g = math.cos(b2) + veh[3] / veh[0] * math.sin(b2) * math.tan(alpha)
    v3 = v * math.cos(b3) * g
    w = v * math.sin(b3) * g / veh[2]
    thm = th3 + 0.5 * w * dt
    return x3 + v3 * math.cos(thm) * dt, y3 + v3 * math.sin(thm) * dt, th3 + w * dt


@njit(cache=True)
def record_tick(t_ns, rows, head, n, t, b3, b2, alpha, v):
    """Append one tick's record (its time [ns], the angles measured, the command sent) to the ring
    ``t_ns`` (R,), ``rows`` (R, H_SIZE); returns the new ``(head, n)``."""
    r = rows[head]
    t_ns[head] = t
    r[H_B3], r[H_B2], r[H_ALPHA], r[H_V] = b3, b2, alpha, v
    return (head + 1) % t_ns.shape[0], min(n + 1, t_ns.shape[0])


@njit(cache=True)
def predict_pose(x3, y3, th3, t_ns, rows, head, n, stamp_ns, now_ns, lead_s, b3, b2, veh):
    """The trailer pose captured at ``stamp_ns``, predicted to ``now_ns`` and ``lead_s`` beyond.

    Pure pursuit on late positions steers for where the trailer was; this brings the pose forward with
    the kinematics (1)-(3) over the ring of the last ``n`` tick records before ``head``
    (:func:`record_tick`): each record's angles and command act from its time until the next record's
    (the newest until ``now_ns``); the lead uses the angles ``b3``, ``b2`` of now and the newest command.
    Time before the oldest record (the start of a run, or a pose older than the ring) is not predicted
    over. The controller service (:class:`PosePredictor`) and the simulator both call this.
    """
    cap = t_ns.shape[0]
    for j in range(n):
        i = (head - n + j) % cap
        start = max(t_ns[i], stamp_ns)
        end = now_ns if j == n - 1 else min(t_ns[(i + 1) % cap], now_ns)
        if end > start:
            r = rows[i]
            x3, y3, th3 = advance_pose(x3, y3, th3, (end - start) / 1e9, r[H_B3], r[H_B2], r[H_ALPHA], r[H_V], veh)
    if lead_s > 0.0 and n > 0:
        r = rows[(head - 1) % cap]
        x3, y3, th3 = advance_pose(x3, y3, th3, lead_s, b3, b2, r[H_ALPHA], r[H_V], veh)
    return x3, y3, th3
