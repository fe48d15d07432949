"""Where the QTM emulator's bodies are: a fixed pose, a scenario playback, or the simulated plant's truth.

A feed answers :meth:`PoseFeed.poses` with each role's planar pose (world frame, metres and radians)
at a time since the emulator started, or None when it has nothing (every body is then untracked).
"""

from __future__ import annotations

import math
import threading
from typing import Protocol

from rigcore import msgs
from rigcore.model import poses_of_bodies

Poses = dict[str, tuple[float, float, float]]
"""Role -> (x [m], y [m], heading [rad]) in the world frame."""


class PoseFeed(Protocol):
    def poses(self, t_s: float) -> Poses | None:
        """Body poses at ``t_s`` [s since the emulator started]; None: no data (every body untracked)."""


class StaticFeed:
    """Fixed poses, replaceable at any time (tests)."""

    def __init__(self, poses: Poses | None = None):
        self._poses = dict(poses) if poses is not None else None
        self._lock = threading.Lock()

    def set(self, poses: Poses | None) -> None:
        with self._lock:
            self._poses = dict(poses) if poses is not None else None

    def poses(self, t_s: float) -> Poses | None:
        with self._lock:
            return self._poses


class ScenarioFeed:
    """Kinematic playback of a scenario: the start pose carried along the reference path at its speed.

    At ``t`` the trailer axle is at arc length ``s = v t`` (held at the end) of the reference polyline,
    plus the start's offset from the path's first waypoint; the trailer heading turns with the
    polyline's segment direction from the start heading; beta3 and beta2 stay at their start values.
    """

    def __init__(self, scenario, veh):
        path = scenario.ref_path()
        self.xy = path.xy
        self.cum_s = path.cum_s
        self.speed_mps = scenario.drive.speed_mps
        self.start = scenario.start_state()
        self.veh = veh
        self.offset = (self.start[0] - self.xy[0, 0], self.start[1] - self.xy[0, 1])
        self.phi0 = self._segment_heading(0)

    def _segment_heading(self, i: int) -> float:
        d = self.xy[i + 1] - self.xy[i]
        return math.atan2(d[1], d[0])

    def poses(self, t_s: float) -> Poses:
        from rigcore.path import point_at

        s = min(self.speed_mps * max(t_s, 0.0), float(self.cum_s[-1]))
        px, py, i = point_at(self.xy, self.cum_s, s)
        th3 = self.start[2] + self._segment_heading(int(i)) - self.phi0
        return poses_of_bodies(px + self.offset[0], py + self.offset[1], th3, self.start[3], self.start[4], self.veh)


class TruthFeed:
    """The simulated plant's latest ``vehicle/truth`` over Zenoh; None until the first one arrives."""

    def __init__(self, session, keys, veh):
        from rigcore.bus import subscribe

        self.veh = veh
        self.received = 0
        self._latest: msgs.PlantTruth | None = None
        self._lock = threading.Lock()
        self._sub = subscribe(session, keys.vehicle_truth, msgs.PlantTruth, self._on_truth)

    def _on_truth(self, truth: msgs.PlantTruth) -> None:
        with self._lock:
            self._latest = truth
            self.received += 1

    def poses(self, t_s: float) -> Poses | None:
        with self._lock:
            tr = self._latest
        if tr is None:
            return None
        return poses_of_bodies(tr.x3_m, tr.y3_m, tr.theta3_rad, tr.beta3_rad, tr.beta2_rad, self.veh)

    def close(self) -> None:
        self._sub.close()
