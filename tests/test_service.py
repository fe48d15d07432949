"""rigcore.service.TickDriver in realtime: a trigger starts the tick, a burst becomes one tick."""

from __future__ import annotations

import time
from types import SimpleNamespace

from rigcore.keys import Keys
from rigcore.service import StopFlag, TickDriver


class BurstInbox:
    """Yields the queued items at once (a burst), then nothing."""

    def __init__(self, items):
        self.items = list(items)
        self.last_recv_ns = 0

    def get(self, timeout_s):
        if self.items:
            self.last_recv_ns = time.monotonic_ns()
            return self.items.pop(0)
        if timeout_s:
            time.sleep(min(timeout_s, 0.001))
        return None


def _driver(inbox, on_message, on_tick, stop):
    keys = Keys("rigT")
    ctx = SimpleNamespace(period_ns=10_000_000, clock="realtime", keys=keys, name="controller")
    return TickDriver(ctx, None, inbox, stop, on_message, on_tick, lambda k: True, participant=False,
                      trigger_key=keys.mocap_frame)


def test_a_burst_of_triggers_is_one_tick_on_the_newest():
    keys = Keys("rigT")
    burst = [(keys.mocap_frame, f"frame {i}") for i in range(5)] + [(keys.vehicle_telemetry, "telemetry")]
    seen, ticks = [], []
    stop = StopFlag(install=False)

    def on_tick(k, t_ns):
        ticks.append(list(seen))
        stop.set()
        return 0

    d = _driver(BurstInbox(burst), lambda key, msg: seen.append(msg), on_tick, stop)
    d.run()
    assert ticks == [[f"frame {i}" for i in range(5)] + ["telemetry"]]
    assert d.stats.coalesced == 4 and d.stats.ticks == 1


def test_without_a_trigger_the_timer_ticks():
    stop = StopFlag(install=False)
    ticks = []

    def on_tick(k, t_ns):
        ticks.append(k)
        if len(ticks) == 3:
            stop.set()
        return 0

    d = _driver(BurstInbox([]), lambda key, msg: None, on_tick, stop)
    d.run()
    assert ticks == [0, 1, 2] and d.stats.coalesced == 0
