"""QTM's frame timestamps mapped onto the host clock, so that a late frame looks late.

QTM stamps each frame with its capture time in microseconds on its own clock; the RT protocol offers
no clock synchronisation. Stamping frames with their receive time instead makes every frame look
fresh, so frames that QTM or the network held back (a stall, then a burst) would steer the vehicle
as if they were new. :class:`SourceClock` estimates the offset between the two clocks from the
frames themselves: ``recv_ns - capture_ns`` is the offset plus that frame's latency, so its minimum
over a window is the offset plus the smallest latency seen. A frame's host-clock capture time is then

    stamp_ns = source_us * 1000 + min_window(recv_ns - source_us * 1000) - latency_floor_ns

Its age at the controller is its latency *beyond the smallest one in the window* plus
``latency_floor_ms`` (the system's measured minimum, which frames cannot reveal). A steady latency
is thus invisible (as it must be without a shared clock); a stall, a burst of held-back frames or a
latency that grows within the window is seen. The window (by receive time) lets the estimate follow
the drift between the clocks (tens of ppm: about a millisecond per half minute). A timestamp that
goes backwards (a new measurement, a restart) starts the estimate afresh. Within a measurement the
stamps never go backwards: when the estimate drops (a faster frame than any before), the next stamps
are held at the last one until capture time catches up, so frames keep their order by stamp.
"""

from __future__ import annotations

import collections


class SourceClock:
    """Sliding-window minimum of ``recv_ns - source_ns``: the host-clock capture time of each frame."""

    def __init__(self, window_s: float, latency_floor_ms: float = 0.0):
        if not window_s > 0:
            raise ValueError(f"window_s: must be > 0, got {window_s}")
        if not latency_floor_ms >= 0:
            raise ValueError(f"latency_floor_ms: must be >= 0, got {latency_floor_ms}")
        self.window_ns = int(window_s * 1e9)
        self.floor_ns = int(latency_floor_ms * 1e6)
        self._mins: collections.deque[tuple[int, int]] = collections.deque()
        """(recv_ns, offset_ns), offsets increasing: the front is the window's minimum."""
        self._last_source_ns: int | None = None
        self._last_stamp_ns: int | None = None
        self.resets = 0
        """Times the estimate started afresh (not counting the first frame)."""

    def reset(self) -> None:
        if self._last_source_ns is not None:
            self.resets += 1
        self._mins.clear()
        self._last_source_ns = None
        self._last_stamp_ns = None

    @property
    def offset_ns(self) -> int | None:
        """Current estimate of host clock minus QTM clock, including the smallest latency [ns]."""
        return self._mins[0][1] if self._mins else None

    def stamp(self, source_us: int, recv_ns: int) -> int:
        """Host-clock capture time of a frame stamped ``source_us`` by QTM and received at ``recv_ns``."""
        source_ns = int(source_us) * 1000
        if self._last_source_ns is not None and source_ns < self._last_source_ns:
            self.reset()
        self._last_source_ns = source_ns
        offset = recv_ns - source_ns
        mins = self._mins
        while mins and mins[-1][1] >= offset:
            mins.pop()
        mins.append((recv_ns, offset))
        while mins[0][0] < recv_ns - self.window_ns:
            mins.popleft()
        stamp = source_ns + mins[0][1] - self.floor_ns
        if self._last_stamp_ns is not None and stamp < self._last_stamp_ns:
            stamp = self._last_stamp_ns
        self._last_stamp_ns = stamp
        return stamp
