"""Kinematic model of the general 2-trailer with off-axle hitching (paper Section II).

State ``p = [x3, y3, theta3, beta3, beta2]`` (world frame, metres and radians):

* ``(x3, y3)`` the trailer's rear-axle centre, ``theta3`` the trailer's *forward* heading (trailer axle
  towards the dolly); reversing, the trailer moves along ``theta3 + pi``;
* ``beta3 = theta2 - theta3`` (dolly minus trailer), ``beta2 = theta1 - theta2`` (truck minus dolly);
* input ``alpha`` > 0 turns the truck left, ``v`` is the truck's rear-axle speed, ``v < 0`` reversing;
* the hitch sits ``M1`` *behind* the truck's rear axle.

The functions here are compiled with numba so that the simulator, the controller service and the
region-of-attraction sweep all run the same code. Vehicle geometry travels as a float array
``veh = [L1, L2, L3, M1, alpha_limit]`` (see :func:`veh_array`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .config import VehicleParams

X3, Y3, TH3, B3, B2 = 0, 1, 2, 3, 4
STATE_NAMES = ("x3_m", "y3_m", "theta3_rad", "beta3_rad", "beta2_rad")

VEH_L1, VEH_L2, VEH_L3, VEH_M1, VEH_ALPHA_LIM = 0, 1, 2, 3, 4

BODIES = ("trailer", "dolly", "truck")
"""The vehicle's bodies, in the order every message, footprint and noise draw lists them."""


def veh_array(v: VehicleParams) -> np.ndarray:
    """Pack the geometry for compiled code: ``[L1, L2, L3, M1, alpha_limit_rad]``."""
    return np.array([v.L1_m, v.L2_m, v.L3_m, v.M1_m, v.alpha_limit_rad], dtype=np.float64)


@njit(cache=True, inline="always")
def rates(th3, b3, b2, tan_a, v, L1, L2, L3, M1):
    """Right-hand side of (1)-(5) for one state; ``tan_a = tan(alpha)``.

    Returns ``(x3_dot, y3_dot, theta3_dot, beta3_dot, beta2_dot)``.
    """
    k = M1 / L1
    cb2 = math.cos(b2)
    sb2 = math.sin(b2)
    sb3 = math.sin(b3)
    cb3 = math.cos(b3)
    # cos(beta2) * (1 + M1/L1 tan(beta2) tan(alpha)), written without tan(beta2) so |beta2| -> pi/2 is finite.
    g = cb2 + k * sb2 * tan_a
    v3 = v * cb3 * g  # trailer axle speed along theta3, (1)-(2)
    x_dot = v3 * math.cos(th3)
    y_dot = v3 * math.sin(th3)
    th3_dot = v * sb3 * g / L3  # (3)
    b3_dot = v * ((sb2 - k * tan_a * cb2) / L2 - sb3 * g / L3)  # (4)
    b2_dot = v * (tan_a / L1 - sb2 / L2 + k * cb2 * tan_a / L2)  # (5)
    return x_dot, y_dot, th3_dot, b3_dot, b2_dot


@njit(cache=True)
def rates_batch(p, alpha, v, veh):
    """(1)-(5) over a batch: ``p`` (N, 5), ``alpha`` (N,), ``v`` (N,) -> (N, 5)."""
    n = p.shape[0]
    out = np.empty((n, 5))
    for i in range(n):
        r = rates(p[i, 2], p[i, 3], p[i, 4], math.tan(alpha[i]), v[i], veh[0], veh[1], veh[2], veh[3])
        for j in range(5):
            out[i, j] = r[j]
    return out


@njit(cache=True, inline="always")
def rk4_step(x, y, th, b3, b2, tan_a, v, h, L1, L2, L3, M1):
    """One classical Runge-Kutta step of length ``h`` [s] with ``alpha`` held (zero-order hold)."""
    k1 = rates(th, b3, b2, tan_a, v, L1, L2, L3, M1)
    k2 = rates(th + 0.5 * h * k1[2], b3 + 0.5 * h * k1[3], b2 + 0.5 * h * k1[4], tan_a, v, L1, L2, L3, M1)
    k3 = rates(th + 0.5 * h * k2[2], b3 + 0.5 * h * k2[3], b2 + 0.5 * h * k2[4], tan_a, v, L1, L2, L3, M1)
    k4 = rates(th + h * k3[2], b3 + h * k3[3], b2 + h * k3[4], tan_a, v, L1, L2, L3, M1)
    c = h / 6.0
    return (
        x + c * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
        y + c * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
        th + c * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]),
        b3 + c * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3]),
        b2 + c * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4]),
    )


@njit(cache=True)
def propagate(p, alpha, v, dt, substeps, veh):
    """Integrate the plant over ``dt`` [s] with ``alpha`` held, in ``substeps`` RK4 steps.

    ``p`` is a length-5 state array and is updated in place. This is the plant of the simulator and of
    the simulated vehicle link: one implementation.
    """
    h = dt / substeps
    ta = math.tan(alpha)
    x, y, th, b3, b2 = p[0], p[1], p[2], p[3], p[4]
    for _ in range(substeps):
        x, y, th, b3, b2 = rk4_step(x, y, th, b3, b2, ta, v, h, veh[0], veh[1], veh[2], veh[3])
    p[0] = x
    p[1] = y
    p[2] = th
    p[3] = b3
    p[4] = b2


@njit(cache=True, inline="always")
def body_poses(x3, y3, th3, b3, b2, L2, L3, M1):
    """Poses derived from the state: dolly axle, hitch, truck rear axle (world frame).

    Returns ``(x2, y2, theta2, xh, yh, x1, y1, theta1)``; theta2 = theta3 + beta3, theta1 = theta2 + beta2.
    """
    th2 = th3 + b3
    x2 = x3 + L3 * math.cos(th3)
    y2 = y3 + L3 * math.sin(th3)
    xh = x2 + L2 * math.cos(th2)
    yh = y2 + L2 * math.sin(th2)
    th1 = th2 + b2
    x1 = xh + M1 * math.cos(th1)
    y1 = yh + M1 * math.sin(th1)
    return x2, y2, th2, xh, yh, x1, y1, th1


def poses_of_bodies(x3: float, y3: float, th3: float, b3: float, b2: float, veh: np.ndarray) -> dict:
    """``{body: (x, y, theta)}`` of the trailer axle, dolly axle and truck rear axle from a state."""
    x2, y2, th2, _, _, x1, y1, th1 = body_poses(x3, y3, th3, b3, b2, veh[1], veh[2], veh[3])
    return {"trailer": (x3, y3, th3), "dolly": (x2, y2, th2), "truck": (x1, y1, th1)}


@njit(cache=True)
def body_poses_batch(p, veh):
    """:func:`body_poses` over a batch ``p`` (N, 5) -> (N, 8)."""
    n = p.shape[0]
    out = np.empty((n, 8))
    for i in range(n):
        r = body_poses(p[i, 0], p[i, 1], p[i, 2], p[i, 3], p[i, 4], veh[1], veh[2], veh[3])
        for j in range(8):
            out[i, j] = r[j]
    return out


@njit(cache=True, inline="always")
def state_from_truck(x1, y1, th1, b3, b2, L2, L3, M1):
    """Inverse of :func:`body_poses`: trailer-axle state from the truck's rear-axle pose and joint angles."""
    th2 = th1 - b2
    th3 = th2 - b3
    xh = x1 - M1 * math.cos(th1)
    yh = y1 - M1 * math.sin(th1)
    x2 = xh - L2 * math.cos(th2)
    y2 = yh - L2 * math.sin(th2)
    return x2 - L3 * math.cos(th3), y2 - L3 * math.sin(th3), th3


# --- Equilibria, alpha_max, pre-compensation (6), (7), (10), (13) -------------------------------


@njit(cache=True)
def alpha_max(veh):
    """Largest steering angle with a circular equilibrium, (10) [rad]."""
    L1, L2, L3, M1 = veh[0], veh[1], veh[2], veh[3]
    return math.atan(math.sqrt(L1 * L1 / (L3 * L3 + L2 * L2 - M1 * M1)))


@njit(cache=True)
def equilibrium(alpha_e, veh):
    """Stationary joint angles ``(beta3e, beta2e)`` for a constant steering ``alpha_e``, (6)-(7).

    Written through ``tan(alpha_e)`` so ``alpha_e = 0`` gives ``(0, 0)`` without a division by zero:
    with ``R1 = L1/|tan a|``, ``atan(L3/R3) = atan2(L3 |tan a|, R3 |tan a|)`` and so on.
    Valid for ``|alpha_e| <= alpha_max``; beyond it there is none and both are NaN.
    """
    L1, L2, L3, M1 = veh[0], veh[1], veh[2], veh[3]
    t = abs(math.tan(alpha_e))
    s = 1.0 if alpha_e >= 0.0 else -1.0
    # R_i * t, all finite at t = 0: R1 t = L1, R2 t = sqrt(L1^2 + (M1^2 - L2^2) t^2), ...
    r1t = L1
    r2t_sq = L1 * L1 + (M1 * M1 - L2 * L2) * t * t
    r3t_sq = r2t_sq - L3 * L3 * t * t
    if r3t_sq < -1e-12 * L1 * L1:
        return math.nan, math.nan  # |alpha_e| > alpha_max: no circular equilibrium
    r2t = math.sqrt(max(r2t_sq, 0.0))
    r3t = math.sqrt(max(r3t_sq, 0.0))
    beta3e = s * math.atan2(L3 * t, r3t)
    beta2e = s * (math.atan2(M1 * t, r1t) + math.atan2(L2 * t, r2t))
    return beta3e, beta2e


@njit(cache=True)
def precompensation(beta3e, veh):
    """Steering ``alpha_e`` whose equilibrium has trailer angle ``beta3e``, (13) without its singularity.

    (13) multiplied through by ``|sin beta3e|``:
    ``alpha_e = atan(L1 sin(beta3e) / sqrt(L3^2 + (L2^2 - M1^2) sin^2(beta3e)))``, identical to (13) for
    ``0 < |beta3e| < pi/2`` and continuous through 0. It inverts (6) only for ``|beta3e| < pi/2``: the
    caller limits ``beta3e`` first.
    """
    L1, L2, L3, M1 = veh[0], veh[1], veh[2], veh[3]
    s = math.sin(beta3e)
    return math.atan(L1 * s / math.sqrt(L3 * L3 + (L2 * L2 - M1 * M1) * s * s))


@njit(cache=True)
def linearise(beta3e, beta2e, alpha_e, v, veh):
    """Analytic Jacobians (8)-(9) of ``f = [beta3_dot, beta2_dot]`` at ``(beta_e, alpha_e)``.

    Returns ``(A, B)`` with ``A`` 2x2 over ``[beta3, beta2]`` and ``B`` 2x1.
    """
    L1, L2, L3, M1 = veh[0], veh[1], veh[2], veh[3]
    k = M1 / L1
    t = math.tan(alpha_e)
    sec2 = 1.0 + t * t
    cb2, sb2 = math.cos(beta2e), math.sin(beta2e)
    cb3, sb3 = math.cos(beta3e), math.sin(beta3e)
    g = cb2 + k * t * sb2
    dg_db2 = -sb2 + k * t * cb2
    A = np.empty((2, 2))
    B = np.empty((2, 1))
    A[0, 0] = -v * cb3 * g / L3
    A[0, 1] = v * ((cb2 + k * t * sb2) / L2 - sb3 * dg_db2 / L3)
    A[1, 0] = 0.0
    A[1, 1] = -v * (cb2 + k * t * sb2) / L2
    B[0, 0] = v * sec2 * (-k * cb2 / L2 - sb3 * k * sb2 / L3)
    B[1, 0] = v * sec2 * (1.0 / L1 + k * cb2 / L2)
    return A, B
