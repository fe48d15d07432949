"""Body outlines (footprints) of trailer, dolly and truck, and rectangle collision checks.

Each body is a rectangle in its own frame (x forward along its heading): the trailer from
``-trailer_rear`` to ``+trailer_front`` around its axle, the dolly centred on its axle, the truck from
``-rear_overhang`` behind its rear axle to ``L1 + front_overhang``. Corners are returned
counter-clockwise, world frame [m].
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .config import VehicleParams
from .model import body_poses_batch, veh_array



def _rects(cx, cy, th, back, front, half_w) -> np.ndarray:
    """Corners (N, 4, 2) of rectangles spanning [-back, front] x [-half_w, half_w] in each body frame."""
    c, s = np.cos(th), np.sin(th)
    local = np.array([[-back, -half_w], [front, -half_w], [front, half_w], [-back, half_w]])
    x = cx[:, None] + c[:, None] * local[None, :, 0] - s[:, None] * local[None, :, 1]
    y = cy[:, None] + s[:, None] * local[None, :, 0] + c[:, None] * local[None, :, 1]
    return np.stack([x, y], axis=-1)


def footprints(p: np.ndarray, vehicle: VehicleParams) -> dict[str, np.ndarray]:
    """Footprints for states ``p`` (N, 5): ``{"trailer"|"dolly"|"truck": (N, 4, 2)}``."""
    p = np.atleast_2d(np.asarray(p, dtype=np.float64))
    bp = body_poses_batch(np.ascontiguousarray(p), veh_array(vehicle))
    v = vehicle
    return {
        "trailer": _rects(p[:, 0], p[:, 1], p[:, 2], v.trailer_rear_m, v.trailer_front_m, v.trailer_width_m / 2),
        "dolly": _rects(bp[:, 0], bp[:, 1], bp[:, 2], v.dolly_length_m / 2, v.dolly_length_m / 2, v.dolly_width_m / 2),
        "truck": _rects(bp[:, 5], bp[:, 6], bp[:, 7], v.truck_rear_overhang_m, v.L1_m + v.truck_front_overhang_m,
                        v.truck_width_m / 2),
    }


def obstacle_rect(x_m: float, y_m: float, length_m: float, width_m: float, heading_rad: float) -> np.ndarray:
    """Corners (4, 2) of an obstacle rectangle centred at (x, y)."""
    return _rects(np.array([x_m]), np.array([y_m]), np.array([heading_rad]), length_m / 2, length_m / 2, width_m / 2)[0]


@njit(cache=True)
def _sat_gap(a, b):
    """Largest gap between rectangles ``a[n]`` and ``b`` over the four edge normals [m]; <= 0 on overlap."""
    n = a.shape[0]
    out = np.empty(n)
    for i in range(n):
        best = -np.inf
        for r in range(2):
            for e in (1, 3):
                if r == 0:
                    ax = a[i, e, 0] - a[i, 0, 0]
                    ay = a[i, e, 1] - a[i, 0, 1]
                else:
                    ax = b[e, 0] - b[0, 0]
                    ay = b[e, 1] - b[0, 1]
                norm = np.hypot(ax, ay)
                ax /= norm
                ay /= norm
                amin = np.inf
                amax = -np.inf
                bmin = np.inf
                bmax = -np.inf
                for k in range(4):
                    pa = a[i, k, 0] * ax + a[i, k, 1] * ay
                    pb = b[k, 0] * ax + b[k, 1] * ay
                    amin = min(amin, pa)
                    amax = max(amax, pa)
                    bmin = min(bmin, pb)
                    bmax = max(bmax, pb)
                best = max(best, bmin - amax, amin - bmax)
        out[i] = best
    return out


def rects_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of rectangles ``a`` (N, 4, 2) against one rectangle ``b`` (4, 2): (N,) bool.

    Touching counts as overlap.
    """
    return _sat_gap(np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64)) <= 0.0


def clearance_lower_bound(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Largest separating-axis gap between rectangles ``a`` (N, 4, 2) and ``b`` (4, 2) [m]; <= 0 on overlap.

    For rectangles the largest gap over the four edge normals is the exact distance when the closest
    features are an edge and a vertex, and a lower bound otherwise (corner to corner).
    """
    return _sat_gap(np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64))
