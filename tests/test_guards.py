"""Safety guards, each tripped on purpose: the vehicle's deadman, the controller's stale-mocap guard,
commands of another run, the latched stop, and a service's life bound to its orchestrator.

Real services (their ``run()`` in a thread, realtime clock) on a real Zenoh router on loopback; the
test plays the missing peer (the controller, the orchestrator) and then falls silent or goes.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time


from rigcore import msgs
from rigcore.bus import BusConfig, Publisher, wait_alive
from rigcore.config import load_rig_config
from rigcore.keys import Keys, type_for_key
from rigcore.scenario import load_scenario
from rigcore.service import Context, StopFlag

SCENARIO = "straight_reverse"


def _ctx(name: str, endpoint: str, rig_id: str, run_id: str | None = None) -> Context:
    return Context(name, load_rig_config(), load_scenario(SCENARIO),
                   BusConfig(rig_id=rig_id, connect=[endpoint]), "realtime", 0, run_id=run_id)


class _Tap:
    """Collect decoded messages of some keys in arrival order, with the local receive time."""

    def __init__(self, session, keys: list[str]):
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.subs = [session.declare_subscriber(k, self._on) for k in keys]

    def _on(self, sample) -> None:
        key = str(sample.key_expr)
        self.q.put((time.monotonic(), key, msgs.decode(type_for_key(key), sample.payload.to_bytes())))

    def until(self, pred, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                item = self.q.get(timeout=0.05)
            except queue.Empty:
                continue
            if pred(item[2]):
                return item
        raise AssertionError("condition not seen in time")


@contextlib.contextmanager
def _service_in_thread(run, router, endpoint: str, name: str, rig_id: str, run_id: str | None = None,
                       stop: StopFlag | None = None):
    """A service's ``run()`` in a thread, alive on the router; stopped (SIGTERM's path) on exit."""
    ctx = _ctx(name, endpoint, rig_id, run_id)
    stop = stop or StopFlag(install=False)
    th = threading.Thread(target=run, args=(ctx, stop), daemon=True)
    th.start()
    try:
        wait_alive(router, ctx.keys, [name], 60.0)
        yield ctx
    finally:
        stop.set()
        th.join(10)


def _drive(pub, run_id: str, n: int = 5, seq0: int = 0) -> None:
    for i in range(n):
        pub.put(msgs.VehicleCommand(stamp_ns=time.time_ns(), seq=seq0 + i, mode="drive", alpha_rad=0.0, v_mps=-0.2,
                                    tick=seq0 + i, run_id=run_id))


def test_deadman_stops_the_vehicle_when_commands_stop(zenoh_router):
    from services.vehicle.service import run

    router, endpoint = zenoh_router
    with _service_in_thread(run, router, endpoint, "vehicle", "deadman") as ctx:
        keys = ctx.keys
        tap = _Tap(router, [keys.vehicle_telemetry])
        pub = Publisher(router, keys.command, msgs.VehicleCommand)
        ctl = Publisher(router, keys.run_control, msgs.RunControl)
        # readiness of the route: the idle vehicle publishes telemetry at 100 Hz; once one reaches us,
        # the vehicle knows our subscription
        tap.until(lambda m: m.stopped, 30.0)
        # started alone, the vehicle drives only once a run has armed it
        ctl.put(msgs.RunControl(stamp_ns=time.time_ns(), seq=0, command="arm", run_id="r1"))
        tap.until(lambda m: m.stopped, 5.0)  # the arm has arrived: it came before this telemetry's tick
        _drive(pub, "r1")
        t_moving, _, _ = tap.until(lambda m: not m.stopped and m.v_mps == -0.2, 10.0)
        t_last_cmd = time.monotonic()
        t_stop, _, tel = tap.until(lambda m: m.stopped, 10.0)
        assert tel.stop_reason == "deadman" and tel.v_mps == 0.0
        # the deadman is 200 ms; it must not trip early, and on a busy 2-core machine allow slack late
        assert 0.15 <= t_stop - t_last_cmd <= 1.5


def test_stale_mocap_holds_then_stops(zenoh_router):
    from services.controller.service import run

    router, endpoint = zenoh_router
    with _service_in_thread(run, router, endpoint, "controller", "stale") as ctx:
        keys = ctx.keys
        tap = _Tap(router, [keys.controller_state, keys.command])
        ctl = Publisher(router, keys.run_control, msgs.RunControl)
        mocap = Publisher(router, keys.mocap_frame, msgs.MocapFrame)
        tel = Publisher(router, keys.vehicle_telemetry, msgs.VehicleTelemetry)
        p0 = ctx.scenario.start_state()
        tap.until(lambda m: isinstance(m, msgs.ControllerState) and m.mode == "IDLE", 30.0)
        ctl.put(msgs.RunControl(stamp_ns=time.time_ns(), seq=0, command="arm", run_id="r1"))
        ctl.put(msgs.RunControl(stamp_ns=time.time_ns(), seq=1, command="start", run_id="r1"))
        tap.until(lambda m: isinstance(m, msgs.ControllerState) and m.mode in ("RUNNING", "HOLD"), 10.0)
        # feed fresh data for a while: the controller drives
        t_end = time.monotonic() + 0.5
        i = 0
        while time.monotonic() < t_end:
            now = time.time_ns()
            mocap.put(msgs.MocapFrame(stamp_ns=now, seq=i, source="sim", frame_number=i, source_stamp_us=now // 1000,
                                      recv_stamp_ns=now, bodies=[msgs.BodyPose(name="trailer", tracked=True,
                                      x_m=float(p0[0]), y_m=float(p0[1]), theta_rad=float(p0[2]))]))
            tel.put(msgs.VehicleTelemetry(stamp_ns=now, seq=i, beta3_rad=float(p0[3]), beta2_rad=float(p0[4]),
                                          alpha_rad=0.0, v_mps=-0.2, cmd_seq=-1))
            i += 1
            time.sleep(0.01)  # the test plays a 100 Hz mocap: pacing, not synchronisation
        t_silent = time.monotonic()
        _, _, drive = tap.until(lambda m: isinstance(m, msgs.VehicleCommand) and m.mode == "drive", 5.0)
        assert drive.v_mps < 0
        # From here on no frame comes: RUNNING -> HOLD (stale) -> STOPPED. (A busy machine may already
        # have produced a HOLD during the feed; only the final sequence is asserted.)
        seen = []
        t_stopped, _, st = tap.until(
            lambda m: isinstance(m, msgs.ControllerState) and (seen.append(m.mode) or m.mode == "STOPPED"), 5.0)
        assert st.guard == "stale_mocap" and st.v_mps == 0.0
        assert "HOLD" in seen
        # not before the 100 ms stale limit plus the 500 ms hold (a little slack for the last frame)
        assert t_stopped - t_silent >= 0.55
        _, _, cmd = tap.until(lambda m: isinstance(m, msgs.VehicleCommand), 2.0)
        assert cmd.mode == "stop" and cmd.v_mps == 0.0


def test_a_stop_leaves_no_gap_in_the_controllers_states(zenoh_router):
    """A stop publishes one command more than the ticks do; the states keep their own count, so the
    logger, which counts a gap in a key's seq as a lost message, finds none (the hour-long soak had
    counted one at its end)."""
    from services.controller.service import run

    router, endpoint = zenoh_router
    with _service_in_thread(run, router, endpoint, "controller", "gapless") as ctx:
        tap = _Tap(router, [ctx.keys.controller_state])
        ctl = Publisher(router, ctx.keys.run_control, msgs.RunControl)
        seqs = []
        tap.until(lambda m: seqs.append(m.seq) or len(seqs) > 5, 30.0)
        ctl.put(msgs.RunControl(stamp_ns=time.time_ns(), seq=0, command="arm", run_id="r1"))
        ctl.put(msgs.RunControl(stamp_ns=time.time_ns(), seq=1, command="stop", run_id="r1", reason="test"))
        stopped = []
        tap.until(lambda m: seqs.append(m.seq) or (m.mode == "STOPPED" and stopped.append(m.seq) is None
                                                   and len(stopped) > 5), 10.0)
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def test_the_vehicle_obeys_only_its_runs_commands_and_a_stop_latches(zenoh_router):
    """Bound to run r1: an intruder's drive commands (another run id, or none) are ignored and counted;
    r1's drive; after r1's stop the vehicle stays at rest whatever r1 commands, until a new run arms it
    (and a bound vehicle belongs to r1 alone: no new run)."""
    from services.vehicle.service import run

    router, endpoint = zenoh_router
    with _service_in_thread(run, router, endpoint, "vehicle", "foreign", run_id="r1") as ctx:
        keys = ctx.keys
        tap = _Tap(router, [keys.vehicle_telemetry, keys.status("vehicle")])
        pub = Publisher(router, keys.command, msgs.VehicleCommand)
        ctl = Publisher(router, keys.run_control, msgs.RunControl)
        tap.until(lambda m: isinstance(m, msgs.VehicleTelemetry), 30.0)
        for k in range(30):
            _drive(pub, "intruder" if k % 2 else "", 1, k)
        status = tap.until(lambda m: isinstance(m, msgs.ServiceStatus) and m.counters["foreign_commands"] >= 30, 10.0)[2]
        assert status.state == "armed"
        tel = tap.until(lambda m: isinstance(m, msgs.VehicleTelemetry), 2.0)[2]
        assert tel.stopped and tel.v_mps == 0.0 and tel.cmd_seq == -1  # none of them was taken
        _drive(pub, "r1", 5, 100)
        tap.until(lambda m: isinstance(m, msgs.VehicleTelemetry) and not m.stopped and m.v_mps == -0.2, 10.0)
        ctl.put(msgs.RunControl(stamp_ns=time.time_ns(), seq=0, command="stop", reason="goal", run_id="r1"))
        tap.until(lambda m: isinstance(m, msgs.VehicleTelemetry) and m.stopped and m.stop_reason == "stop: goal", 5.0)
        ctl.put(msgs.RunControl(stamp_ns=time.time_ns(), seq=1, command="arm", run_id="r2"))
        _drive(pub, "r1", 20, 200)
        _drive(pub, "r2", 20, 300)
        tel = tap.until(lambda m: isinstance(m, msgs.VehicleTelemetry) and m.cmd_seq >= 219, 5.0)[2]
        assert tel.stopped and tel.v_mps == 0.0 and tel.stop_reason == "not armed"
        status = tap.until(lambda m: isinstance(m, msgs.ServiceStatus) and m.counters["unarmed_commands"] >= 20, 5.0)[2]
        assert status.state == "disarmed" and status.counters["foreign_commands"] >= 50


def test_a_bound_service_stops_when_its_orchestrator_goes(zenoh_router):
    """The run's orchestrator token withdrawn: the vehicle commands speed 0 and its run() returns,
    orphaned, at once (the process would then exit with code 2); another run's orchestrator on the same
    rig and router, still there, is not taken for its own."""
    from rigcore.bus import open_session
    from services.vehicle.service import run

    router, endpoint = zenoh_router
    orch = open_session(BusConfig(rig_id="bound", connect=[endpoint]))
    token = orch.liveliness().declare_token(Keys("bound").orchestrator_alive("r1"))
    other = orch.liveliness().declare_token(Keys("bound").orchestrator_alive("r2"))
    stop = StopFlag(install=False)
    ctx = _ctx("vehicle", endpoint, "bound", "r1")
    th = threading.Thread(target=run, args=(ctx, stop), daemon=True)
    th.start()
    try:
        wait_alive(router, ctx.keys, ["vehicle"], 60.0)
        tap = _Tap(router, [ctx.keys.vehicle_telemetry])
        pub = Publisher(router, ctx.keys.command, msgs.VehicleCommand)
        tap.until(lambda m: m.stopped, 30.0)
        # keep commanding a drive, as a controller that outlives its orchestrator would
        feeding = threading.Event()

        def feed():
            k = 0
            while not feeding.is_set():
                _drive(pub, "r1", 1, k)
                k += 1
                feeding.wait(0.01)
        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        tap.until(lambda m: not m.stopped, 10.0)
        t_gone = time.monotonic()
        token.undeclare()
        th.join(5.0)
        t_end = time.monotonic()
        feeding.set()
        assert not th.is_alive(), "the vehicle outlived its orchestrator"
        assert stop.orphaned and "orchestrator is gone" in stop.reason
        assert t_end - t_gone < 2.0
        # its last word on the bus, maybe still on its way through the router when run() returned: at rest
        # (one publisher's samples arrive in order, and the service published nothing after it)
        last = tap.until(lambda m: "orchestrator is gone" in m.stop_reason, 5.0)[2]
        assert last.stopped and last.v_mps == 0.0
        assert tap.q.empty()
    finally:
        stop.set()
        th.join(5)
        other.undeclare()
        orch.close()


def test_a_bound_service_whose_orchestrator_never_shows_stops(zenoh_router):
    from rigcore.bus import open_session
    from rigcore.service import RunBinding

    router, endpoint = zenoh_router
    session = open_session(BusConfig(rig_id="never", connect=[endpoint]))
    stop = StopFlag(install=False)
    binding = RunBinding(session, Keys("never"), "r1", stop, appear_s=0.3)
    try:
        assert stop.wait(5.0) and stop.orphaned and "within 0.3 s" in stop.reason
    finally:
        binding.close()
        session.close()


def _frame(i: int, x_m: float, y_m: float, theta_rad: float) -> msgs.MocapFrame:
    now = time.time_ns()
    return msgs.MocapFrame(stamp_ns=now, seq=i, source="sim", frame_number=i, source_stamp_us=now // 1000,
                           recv_stamp_ns=now, bodies=[msgs.BodyPose(name="trailer", tracked=True, x_m=x_m, y_m=y_m,
                                                                    theta_rad=theta_rad)])


def _started_controller(router, ctx, tap):
    ctl = Publisher(router, ctx.keys.run_control, msgs.RunControl)
    tap.until(lambda m: isinstance(m, msgs.ControllerState) and m.mode == "IDLE", 30.0)
    ctl.put(msgs.RunControl(stamp_ns=time.time_ns(), seq=0, command="arm", run_id="r1"))
    ctl.put(msgs.RunControl(stamp_ns=time.time_ns(), seq=1, command="start", run_id="r1"))
    tap.until(lambda m: isinstance(m, msgs.ControllerState) and m.mode in ("RUNNING", "HOLD"), 10.0)


def test_the_controller_does_not_steer_on_an_implausible_pose_from_the_bus(zenoh_router):
    """Frames that did not come through the mocap service's check (a trailer at 3e35 m, then 100 m
    jumps), fresh every 10 ms: the controller judges them itself, finds no pose it may use, holds and
    stops on the stale guard, and commands no drive after the first of them."""
    from services.controller.service import run

    router, endpoint = zenoh_router
    with _service_in_thread(run, router, endpoint, "controller", "implausible") as ctx:
        tap = _Tap(router, [ctx.keys.controller_state, ctx.keys.command])
        mocap = Publisher(router, ctx.keys.mocap_frame, msgs.MocapFrame)
        tel = Publisher(router, ctx.keys.vehicle_telemetry, msgs.VehicleTelemetry)
        x, y, th, b3, b2 = (float(v) for v in ctx.scenario.start_state())
        _started_controller(router, ctx, tap)
        i = 0

        def feed(pose_of, seconds: float) -> None:
            nonlocal i
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                mocap.put(_frame(i, *pose_of(i)))
                tel.put(msgs.VehicleTelemetry(stamp_ns=time.time_ns(), seq=i, beta3_rad=b3, beta2_rad=b2,
                                              alpha_rad=0.0, v_mps=-0.2, cmd_seq=-1))
                i += 1
                time.sleep(0.01)  # the test plays a 100 Hz mocap: pacing, not synchronisation

        feed(lambda _: (x, y, th), 0.4)
        tap.until(lambda m: isinstance(m, msgs.VehicleCommand) and m.mode == "drive", 5.0)
        first_bad, t_bad_ns = i, time.time_ns()
        feed(lambda k: (3e35, y, th) if k % 2 else (x + 100.0 * (k - first_bad), y, th), 1.2)
        # stamped by the controller's own clock: past the stale limit (100 ms) after the last good pose,
        # nothing may drive; the last good pose was sent before t_bad_ns
        late_ns = t_bad_ns + 150_000_000
        modes, drives_late = [], []

        def watch(m) -> bool:
            if isinstance(m, msgs.ControllerState):
                modes.append(m.mode)
            elif m.mode == "drive" and m.stamp_ns > late_ns:
                drives_late.append(m)
            return isinstance(m, msgs.ControllerState) and m.mode == "STOPPED"

        st = tap.until(watch, 5.0)[2]
        assert st.guard == "stale_mocap" and st.v_mps == 0.0 and "HOLD" in modes
        assert not drives_late, "drive commands after the controller held on implausible poses"


def test_a_vehicle_estop_stops_the_controller(zenoh_router):
    """The vehicle latched an estop (its telemetry says so): the controller stops, naming it, rather
    than drive into the latched vehicle until the run times out."""
    from services.controller.service import run

    router, endpoint = zenoh_router
    with _service_in_thread(run, router, endpoint, "controller", "vestop") as ctx:
        tap = _Tap(router, [ctx.keys.controller_state])
        mocap = Publisher(router, ctx.keys.mocap_frame, msgs.MocapFrame)
        tel = Publisher(router, ctx.keys.vehicle_telemetry, msgs.VehicleTelemetry)
        x, y, th, b3, b2 = (float(v) for v in ctx.scenario.start_state())
        _started_controller(router, ctx, tap)
        for i in range(100):
            mocap.put(_frame(i, x, y, th))
            tel.put(msgs.VehicleTelemetry(stamp_ns=time.time_ns(), seq=i, beta3_rad=b3, beta2_rad=b2, alpha_rad=0.0,
                                          v_mps=0.0, cmd_seq=-1, stopped=i >= 20,
                                          stop_reason="estop: operator" if i >= 20 else ""))
            time.sleep(0.01)  # pacing
        st = tap.until(lambda m: m.mode == "STOPPED", 5.0)[2]
        assert st.guard == "vehicle estop: operator"


def test_the_mocap_age_counts_on_the_monotonic_clock_too(zenoh_router):
    """A wall clock stepped back (NTP, a hand) must not keep an old pose young: in realtime the
    controller ages the pose by the monotonic clock as well and takes the older of the two."""
    from services.controller.service import ControllerService, service_config

    router, endpoint = zenoh_router
    ctx = _ctx("controller", endpoint, "mono", None)
    svc = ControllerService(ctx, service_config(ctx), router)
    mono = [1_000_000_000]
    svc.now_mono_ns = lambda: mono[0]
    svc.on_message(ctx.keys.mocap_frame, _frame(0, *map(float, ctx.scenario.start_state()[:3])))
    assert svc.pose is not None and svc.mocap_age_ms(svc.pose_stamp_ns) == 0.0
    mono[0] += 700_000_000  # 0.7 s passed; the wall clock says none did
    assert svc.mocap_age_ms(svc.pose_stamp_ns) == 700.0
    assert svc.mocap_age_ms(svc.pose_stamp_ns + 2_000_000_000) == 2000.0  # the wall clock's own age counts too
