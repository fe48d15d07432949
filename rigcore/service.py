"""What every rig service shares: the common CLI, stop handling, its life bound to the run, an ordered
inbox, and the tick driver.

A service's ``main()`` parses the CLI with :func:`common_parser`, loads configuration with
:func:`load_common` (bad config fails here, before any I/O) and calls its ``run(ctx, stop)``.

**Bound to the run.** A service started by ``scenario run`` gets the run's id (``--run-id``). It opens
its session with :func:`bound_session`, which watches the orchestrator's liveliness token
(:class:`RunBinding`): when the orchestrator is gone (killed, hung past the transport lease, or its
router lost) the service stops as on SIGTERM (the vehicle at speed 0, the controller's stop command,
the recording finished) and the process exits with code 2 within :data:`ORPHAN_EXIT_S`, even if
closing its Zenoh session would block. SIGHUP (a closed terminal) is SIGTERM.

**Clocks.** ``realtime``: the service ticks on absolute wall-clock deadlines (``next += period``),
counting lateness and overruns. ``lockstep``: the orchestrator publishes :class:`~rigcore.msgs.ClockTick`
``k``; a participant processes tick ``k`` once its inputs for ``k`` are in (its ``ready(k)``), then
publishes :class:`~rigcore.msgs.TickDone`; the orchestrator publishes ``k + 1`` only when every
participant is done. Simulated time is ``k * period``: deterministic, as fast as the machine allows.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Literal

import zenoh

from . import msgs
from .bus import BusConfig, DecodeErrors, Publisher, bus_from, declare_alive, decode_sample, open_session
from .config import REPO_ROOT, ConfigError, RigConfig, load_rig_config, parse_set, split_overrides
from .keys import Keys, type_for_key
from .scenario import SCENARIO_SECTIONS, Scenario, load_scenario

log = logging.getLogger(__name__)

ClockMode = Literal["lockstep", "realtime"]
CLOCK_MODES = ("lockstep", "realtime")

ORCHESTRATOR = "orchestrator"
"""The liveliness token of the process that owns a run (``rig/<rig_id>/alive/orchestrator``)."""
ORPHAN_EXIT_S = 1.5
"""A service whose orchestrator is gone exits within this long after it noticed [s], cleanly if it can."""
ORCHESTRATOR_APPEAR_S = 10.0
"""A bound service whose orchestrator's token is not there this long after it connected stops [s]."""
EXIT_ORPHANED = 2
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
"""Signals that stop a service (SIGHUP: its terminal was closed, its ssh session dropped)."""


@dataclass
class Context:
    """What a service's ``run()`` gets: configuration, scenario, bus and clock settings."""

    name: str
    cfg: RigConfig
    scenario: Scenario
    bus: BusConfig
    clock: ClockMode
    seed: int
    extra: dict[str, Any] = field(default_factory=dict)
    """Service-specific CLI values."""
    run_id: str | None = None
    """The run this service belongs to (``--run-id``): it obeys only this run's commands and lives only
    as long as the run's orchestrator; None when started on its own."""

    @property
    def keys(self) -> Keys:
        return Keys(self.bus.rig_id)

    @property
    def period_ns(self) -> int:
        return self.cfg.sim.period_ns


def common_parser(name: str, doc: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=f"python -m services.{name}", description=doc.strip().splitlines()[0])
    ap.add_argument("--config", help="rig config TOML (default rig_config/default.toml)")
    ap.add_argument("--scenario", required=True, help="scenario name or TOML file")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--rig-id", help="key namespace (default: the rig config's [bus] rig_id)")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--clock", choices=CLOCK_MODES, default="lockstep")
    ap.add_argument("--seed", type=int, default=None, help="seed of random draws (default: the scenario's)")
    ap.add_argument("--run-id", help="the run this service belongs to: it obeys only the run's commands and "
                                     "stops when the run's orchestrator is gone (set by scenario run)")
    return ap


def service_main(name: str, ap: argparse.ArgumentParser, argv: list[str] | None,
                 extra: Callable[[argparse.Namespace], dict[str, Any]],
                 check: Callable[[Context], object], run: Callable[[Context, StopFlag], object]) -> int:
    """A service's whole ``main``: parse, decode config (``check`` validates the service's own section),
    then ``run`` until stopped. Bad config or an unreachable router, and what ``run`` finds only once it
    runs -- a :class:`~rigcore.config.ConfigError` (a replay file that is missing or holds no frames), a
    ``ConnectionError`` (a port taken, a device that never answers) or an ``OSError`` naming a file --:
    one line ``NAME: error: ...`` on stderr, exit code 2, no traceback. Any other exception is a bug and
    keeps its traceback."""
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {name} %(levelname)s %(message)s")
    try:
        ctx = load_common(name, args, extra(args))
        check(ctx)
    except ConfigError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    stop = StopFlag()
    try:
        run(ctx, stop)
    except (ConfigError, ConnectionError) as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        if exc.filename is None:
            raise
        print(f"{name}: error: {os_error_line(exc)}", file=sys.stderr)
        return 2
    if stop.orphaned:
        exit_orphaned(f"{name}: error: {stop.reason}: stopped")
    return 0


def os_error_line(exc: OSError) -> str:
    """``FILE: reason`` (``FILE -> FILE2: reason`` for a rename or link) of an OSError naming a file."""
    where = exc.filename if exc.filename2 is None else f"{exc.filename} -> {exc.filename2}"
    return f"{where}: {exc.strerror}" if exc.strerror else f"{where}: {exc}"


def load_common(name: str, args: argparse.Namespace, extra: dict[str, Any] | None = None) -> Context:
    """Decode config and scenario; raises :class:`~rigcore.config.ConfigError` naming the field."""
    rig_over, scen_over = split_overrides(parse_set(args.set), SCENARIO_SECTIONS)
    cfg = load_rig_config(args.config, rig_over)
    sc = load_scenario(args.scenario, scen_over)
    try:
        bus = bus_from(cfg.bus, args.connect, args.rig_id, role=name)
    except ValueError as exc:
        raise ConfigError(f"--rig-id/--connect/[bus]: {exc}") from None
    seed = sc.seed if args.seed is None else args.seed
    return Context(name, cfg, sc, bus, args.clock, seed, extra or {}, check_run_id(args.run_id))


RUN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.:-]{0,79}$")


def check_run_id(run_id: str | None) -> str | None:
    """A run id as given on the command line, or ConfigError (it goes into every command and the MCAP)."""
    if run_id is not None and not RUN_ID.fullmatch(run_id):
        raise ConfigError(f"--run-id {run_id!r}: 1-80 letters, digits or '_.:-', starting with a letter or digit")
    return run_id


class StopFlag:
    """SIGINT/SIGTERM/SIGHUP set an event; the service then reaches its safe state and returns.

    Installed (the default, in a service's process) it owns the process: when the run's orchestrator is
    gone (:meth:`orphan`), a timer ends the process with :data:`EXIT_ORPHANED` after
    :data:`ORPHAN_EXIT_S` should the clean way out block. Tests that run a service in a thread pass
    ``install=False``: no handlers, no timer.
    """

    def __init__(self, install: bool = True, owns_process: bool | None = None):
        self.event = threading.Event()
        self.reason = ""
        """Why the service was stopped by :meth:`orphan` (empty otherwise)."""
        self.abandoned: list[zenoh.Session] = []
        """An orphan's sessions, kept from being closed until the process exits (:func:`bound_bus`)."""
        self._listeners: list[Callable[[], None]] = []
        main = threading.current_thread() is threading.main_thread()
        self.owns_process = (install if owns_process is None else owns_process) and main
        """An orphan's process is ended by a timer should its way out block (not a test's thread)."""
        if install and main:
            for sig in STOP_SIGNALS:
                signal.signal(sig, self._on_signal)

    def _on_signal(self, signum, frame) -> None:
        self.set()

    def __bool__(self) -> bool:
        return self.event.is_set()

    def set(self) -> None:
        self.event.set()
        for fn in self._listeners:
            fn()

    def on_set(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` (from whichever thread sets the flag) when it is set; at once if it is (an event
        loop's stop: ``loop.call_soon_threadsafe(event.set)``)."""
        self._listeners.append(fn)
        if self.event.is_set():
            fn()

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Like :meth:`threading.Event.wait` (the logger and viz loops wait on it)."""
        return self.event.wait(timeout_s)

    @property
    def orphaned(self) -> bool:
        return bool(self.reason)

    def orphan(self, reason: str) -> None:
        """The run's orchestrator is gone: stop now, and exit within :data:`ORPHAN_EXIT_S` whatever blocks."""
        if self.event.is_set():
            return  # already on the way out (a SIGTERM of the orchestrator's clean stop comes first)
        self.reason = reason
        log.error("%s: stopping", reason)
        self.set()
        if self.owns_process:
            timer = threading.Timer(ORPHAN_EXIT_S, _force_exit, (reason,))
            timer.daemon = True
            timer.start()


def exit_orphaned(line: str) -> None:
    """End an orphaned service's process now, its safe state reached: one line on stderr, exit code
    :data:`EXIT_ORPHANED`. Not through the interpreter's shutdown, where a Zenoh session whose router
    is gone can block."""
    try:
        print(line, file=sys.stderr)
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):
        pass  # its output was a pipe to the dead orchestrator
    finally:
        os._exit(EXIT_ORPHANED)


def _force_exit(reason: str) -> None:
    # the safe state is reached (speed 0 sent, file finished) or could not be: a Zenoh session whose
    # router is hung can block its close for the whole reconnect timeout, and an orphan must not linger
    try:
        print(f"error: {reason}: exiting before the clean way out finished", file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass
    finally:
        os._exit(EXIT_ORPHANED)


class RunBinding:
    """A service's life bound to its run's orchestrator, through the orchestrator's liveliness token.

    The orchestrator declares ``rig/<rig_id>/alive/orchestrator/<run_id>`` before it starts any service and
    holds it for the whole run. This watches it (with history, so a token already there is seen): once
    seen, its loss — the orchestrator killed (at once: its router's connection closes), hung (after the
    transport lease) or this service cut off from the router — calls ``stop.orphan(reason)``; so does
    a token that does not appear within ``appear_s``.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, run_id: str, stop: StopFlag,
                 appear_s: float = ORCHESTRATOR_APPEAR_S):
        self.stop = stop
        self.seen = threading.Event()
        self._sub = session.liveliness().declare_subscriber(keys.orchestrator_alive(run_id), self._on_sample,
                                                            history=True)
        self._timer = threading.Timer(appear_s, self._check_appeared, (appear_s,))
        self._timer.daemon = True
        self._timer.start()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.seen.set()
        else:
            self.stop.orphan("the run's orchestrator is gone")

    def _check_appeared(self, appear_s: float) -> None:
        if not self.seen.is_set():
            self.stop.orphan(f"no orchestrator of this run within {appear_s:g} s")

    def close(self) -> None:
        self._timer.cancel()
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()


@contextlib.contextmanager
def bound_session(ctx: Context, stop: StopFlag) -> Iterator[zenoh.Session]:
    """The service's Zenoh session, its life bound to the run's orchestrator when it has a run id."""
    with bound_bus(ctx.bus, ctx.run_id, stop) as session:
        yield session


@contextlib.contextmanager
def bound_bus(bus: BusConfig, run_id: str | None, stop: StopFlag) -> Iterator[zenoh.Session]:
    """A Zenoh session on ``bus``, bound to the run's orchestrator (:class:`RunBinding`) when ``run_id``
    is given (the logger and viz, which do not tick, use this directly)."""
    session = open_session(bus)
    binding = RunBinding(session, bus.keys, run_id, stop) if run_id is not None else None
    try:
        yield session
    finally:
        if binding is not None:
            binding.close()
        if getattr(stop, "orphaned", False):
            # an orphan's session is neither closed nor dropped (a drop closes it) before the process
            # ends: closing blocks for the whole reconnect timeout when the router is hung
            stop.abandoned.append(session)
        else:
            session.close()


class Inbox:
    """Several subscriptions merged into one queue, in arrival order, decoded by key.

    One queue matters for lockstep: a producer publishes its data before its TickDone on the same
    session, Zenoh delivers them in that order, and so one queue sees them in that order too.
    Decode errors are counted in :attr:`errors` (key, schema, first bytes), never raised into Zenoh's
    thread.
    """

    def __init__(self, session: zenoh.Session, key_exprs: list[str]):
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.errors = DecodeErrors()
        self.last_recv_ns = 0
        self._subs = [session.declare_subscriber(k, self._on_sample) for k in key_exprs]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        cls = type_for_key(key)
        if cls is None:
            return
        msg = decode_sample(sample, cls, self.errors)
        if msg is not None:
            self._q.put((key, msg, time.monotonic_ns()))

    def get(self, timeout_s: float | None) -> tuple[str, msgs.Msg] | None:
        """Next ``(key, message)``; :attr:`last_recv_ns` is when Zenoh delivered it [ns; monotonic]."""
        try:
            key, msg, self.last_recv_ns = (self._q.get(timeout=timeout_s) if timeout_s is None or timeout_s > 0
                                           else self._q.get_nowait())
        except queue.Empty:
            return None
        return key, msg

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


@dataclass
class LoopStats:
    """Timing of a realtime loop (lateness of each tick against its absolute deadline)."""

    ticks: int = 0
    overruns: int = 0
    last_lateness_ms: float = 0.0
    max_lateness_ms: float = 0.0
    coalesced: int = 0
    """Triggers taken into the tick of an earlier one because they were already waiting (a burst)."""


class TickDriver:
    """Runs a service's ticks under either clock.

    ``on_message(key, msg)`` is called for every input; ``ready(k)`` says whether tick ``k``'s inputs
    are in (lockstep only). In realtime, a ``trigger_key`` makes the arrival of that input start the
    tick at once (measurement-to-command latency of one processing step, not up to a period), with
    the timer as a backstop 1.5 periods after the last trigger; inputs already waiting when a trigger
    arrives (a burst) join its tick, which runs once on the newest; ``on_tick(k, t_ns)`` does the tick's work, publishes its outputs and returns
    the ``seq`` of its last data message (announced in TickDone so consumers can wait for it).
    """

    def __init__(self, ctx: Context, session: zenoh.Session, inbox: Inbox, stop: StopFlag,
                 on_message: Callable[[str, msgs.Msg], None], on_tick: Callable[[int, int], int],
                 ready: Callable[[int], bool], participant: bool = True, trigger_key: str | None = None):
        self.ctx = ctx
        self.inbox = inbox
        self.stop = stop
        self.on_message = on_message
        self.on_tick = on_tick
        self.ready = ready
        self.stats = LoopStats()
        self.trigger_key = trigger_key
        self._done_pub = Publisher(session, ctx.keys.tick_done(ctx.name), msgs.TickDone) if participant else None
        self._done_seq = 0
        self._tick_key = ctx.keys.clock_tick

    def _publish_done(self, k: int, t_ns: int, last_seq: int) -> None:
        if self._done_pub is not None:
            self._done_pub.put(msgs.TickDone(stamp_ns=t_ns, seq=self._done_seq, service=self.ctx.name, tick=k,
                                             last_seq=last_seq))
            self._done_seq += 1

    def run(self) -> None:
        if self.ctx.clock == "lockstep":
            self._run_lockstep()
        else:
            self._run_realtime()

    def _run_lockstep(self) -> None:
        pending: tuple[int, int] | None = None
        while not self.stop:
            item = self.inbox.get(0.05)
            if item is None:
                continue
            key, msg = item
            if key == self._tick_key:
                pending = (msg.tick, msg.stamp_ns)
            else:
                self.on_message(key, msg)
            if pending is not None and self.ready(pending[0]):
                k, t_ns = pending
                pending = None
                last_seq = self.on_tick(k, t_ns)
                self.stats.ticks += 1
                self._publish_done(k, t_ns, last_seq)

    def _take_inputs(self, deadline_ns: int) -> int | None:
        """Hand inputs to ``on_message`` until the deadline or the first trigger, then what is already
        waiting behind that trigger (a burst: frames held back, then released) so that the tick runs
        once on the newest input; returns the first trigger's receive time, None for the deadline."""
        triggered_ns = None
        while True:
            wait = 0.0 if triggered_ns is not None else (deadline_ns - time.monotonic_ns()) / 1e9
            item = self.inbox.get(wait if wait > 0 else 0)
            if item is None:
                return triggered_ns
            key, msg = item
            if key != self._tick_key:
                self.on_message(key, msg)
            if key == self.trigger_key:
                if triggered_ns is None:
                    triggered_ns = self.inbox.last_recv_ns
                else:
                    self.stats.coalesced += 1

    def _run_realtime(self) -> None:
        period = self.ctx.period_ns
        t0 = time.monotonic_ns()
        nxt = t0
        k = 0
        while not self.stop:
            triggered_ns = self._take_inputs(nxt)
            now = time.monotonic_ns()
            due = triggered_ns if triggered_ns is not None else nxt
            late_ms = (now - due) / 1e6
            self.stats.last_lateness_ms = late_ms
            self.stats.max_lateness_ms = max(self.stats.max_lateness_ms, late_ms)
            if late_ms > period / 1e6:
                self.stats.overruns += 1
            self.on_tick(k, time.time_ns())
            self.stats.ticks += 1
            k += 1
            nxt = triggered_ns + period + period // 2 if triggered_ns is not None else nxt + period
            if now - nxt > 5 * period:
                nxt = now  # after a long stall, re-phase rather than burst through missed ticks


def open_service(ctx: Context) -> zenoh.Session:
    """The service's Zenoh session (client of the rig's router)."""
    return open_session(ctx.bus)


def announce(session: zenoh.Session, ctx: Context):
    """Declare the liveliness token: the service is fully wired."""
    return declare_alive(session, ctx.keys, ctx.name)


def terminate_groups(procs) -> None:
    """SIGTERM each running process's group, and SIGCONT (a SIGSTOPped one then handles it: a stopped
    logger finishes its file)."""
    for p in procs:
        if p.poll() is None:
            for sig in (signal.SIGTERM, signal.SIGCONT):
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, sig)


def reap_groups(procs, timeout_s: float) -> None:
    """Wait for each process, all within ``timeout_s``; SIGKILL the group of one still there then."""
    deadline = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def service_env() -> dict[str, str]:
    """The environment of a service's process: the checkout importable, one BLAS thread, unbuffered."""
    env = dict(os.environ)
    env["OPENBLAS_NUM_THREADS"] = "1"
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def now_run_dir(name: str, root: Path | None = None) -> Path:
    """A new directory ``<root>/<UTC stamp>_<name>[_i]`` (root: ``./runs``), never outside ``root``:
    ``name`` must be a scenario name (:func:`rigcore.scenario.check_name`)."""
    from .scenario import check_name

    check_name(name, "run directory", "scenario name")
    root = (root or Path(os.getcwd()) / "runs").resolve()
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    base = root / f"{stamp}_{name}"
    p = base
    i = 1
    while p.exists():
        p = Path(f"{base}_{i}")
        i += 1
    if p.resolve().parent != root:
        raise ConfigError(f"run directory {p}: not inside {root}")
    return p
