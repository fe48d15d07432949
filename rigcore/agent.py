"""``rig agent --host NAME``: start this host's processes of every run the rig's orchestrator offers.

A topology (:mod:`rigcore.topology`) may put the vehicle, the mocap or the controller on another machine
than ``scenario run``. That machine runs one agent, a client of the rig's router that declares
``alive/agent/<host>`` and waits. When a run's orchestrator token appears
(``alive/orchestrator/<run_id>``), the agent queries ``orchestrator/offer``: a
:class:`~rigcore.msgs.RunOffer` with the run's scenario and rig config (the files the orchestrator
checked) and, per process, its host and arguments. The agent writes the files into
``<runs_root>/agent-<host>/<run_id>/`` and starts its host's processes there as
``python -m services.<name>`` with the run's id: from then on they are bound to the run's
orchestrator exactly like its own subprocesses (:class:`rigcore.service.RunBinding`: they stop when its
token goes, whatever happens to the agent). On the run's ``finish`` the agent SIGTERMs them; it waits
for them to exit and then for the next run.

What an offer may ask is bounded: only ``vehicle``, ``mocap`` and ``controller`` (the logger and the viz
write the run directory, on the orchestrator's host), only the arguments ``--clock``, ``--seed``,
``--vehicle``, ``--mocap`` and ``--set``, files of at most :data:`rigcore.config.MAX_FILE_BYTES`, each
decoded and checked before anything starts. An offer that breaks one of these is refused with one
line naming it, and the agent waits for the next run. The agent's own ``--set`` come last: under a
process's own ``services.<name>.`` (a device's port on this machine) or ``bus.security.`` (where this
machine keeps its certificates, for the agent's session and its processes).

The agent's session presents the role ``agent`` on a secured bus; the processes present their own
(their certificates and passwords must be in this machine's ``certs_dir``). SIGTERM/SIGINT/SIGHUP:
the processes are stopped, the token goes, exit 0.
"""

from __future__ import annotations

import argparse
import logging
import os
import queue
import secrets
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import zenoh

from . import msgs
from .bus import BusConfig, DecodeErrors, Publisher, bus_from, decode_sample, is_loopback_endpoint, open_session
from .config import MAX_FILE_BYTES, REPO_ROOT, ConfigError, load_rig_config, parse_set, split_overrides, toml_bytes
from .keys import Keys
from .scenario import SCENARIO_SECTIONS, load_scenario
from .service import RUN_ID, STOP_SIGNALS, reap_groups, service_env, terminate_groups
from .topology import HOST, check_set

log = logging.getLogger("rigcore.agent")

REMOTE_PROCESSES = ("vehicle", "mocap", "controller")
OFFERED_OPTIONS = ("--clock", "--seed", "--vehicle", "--mocap", "--set")
"""The arguments an offer may give a process (each followed by its value)."""
OFFER_TIMEOUT_S = 5.0
"""How long the agent waits for the orchestrator's answer to its query of the offer [s]."""
OFFER_WAIT_S = 120.0
"""How long a starting run may take to put its offer (its emulators start first) [s]."""
STOP_TIMEOUT_S = 10.0
"""After SIGTERM, how long a process has to exit before SIGKILL [s]."""


@dataclass(frozen=True)
class AgentConfig:
    """Everything :func:`run` needs, checked before any I/O."""

    host: str
    bus: BusConfig
    runs_root: Path
    sets: tuple[str, ...] = ()
    """This machine's settings of its processes (``services.<name>.KEY=VALUE``) and of its bus's
    security (``bus.security.certs_dir=...``: where this machine keeps its certificates), after the run's."""
    once: bool = False
    """Return after one run (tests, a one-shot container)."""


@dataclass
class AgentResult:
    runs: list[str] = field(default_factory=list)
    """The runs this agent started processes for."""
    exit_codes: dict[str, dict[str, int]] = field(default_factory=dict)
    """Per run, each process's exit code."""
    refused: list[str] = field(default_factory=list)
    """Why offers were refused (one line each)."""


class OfferRefused(ValueError):
    """An offer the agent does not act on: the message names the part."""


def decode_offer(data: bytes) -> msgs.RunOffer:
    """The offer's bytes decoded, or :class:`OfferRefused` (too large, not JSON, a field of the wrong type)."""
    if len(data) > 3 * MAX_FILE_BYTES:
        raise OfferRefused(f"the offer is {len(data)} bytes; two files of at most {MAX_FILE_BYTES} and arguments")
    try:
        return msgs.decode(msgs.RunOffer, data)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise OfferRefused(f"the offer does not decode: {exc}") from None


def check_offer(offer: msgs.RunOffer, run_id: str, host: str) -> list[msgs.OfferedProcess]:
    """This host's processes of ``offer`` (possibly none), or :class:`OfferRefused` naming what is wrong."""
    if offer.run_id != run_id:
        raise OfferRefused(f"the offer is of run {offer.run_id!r}, not of {run_id!r}")
    for what, text in (("scenario", offer.scenario_toml), ("rig config", offer.config_toml)):
        if len(text.encode("utf-8", "surrogatepass")) > MAX_FILE_BYTES:
            raise OfferRefused(f"the {what} is over {MAX_FILE_BYTES} bytes")
    mine = [p for p in offer.processes if p.host == host]
    names = [p.name for p in mine]
    for p in mine:
        if p.name not in REMOTE_PROCESSES:
            raise OfferRefused(f"process {p.name!r}: an agent starts only {', '.join(REMOTE_PROCESSES)}")
        if len(p.argv) % 2 or len(p.argv) > 512:
            raise OfferRefused(f"process {p.name}: its arguments are not option/value pairs (at most 256)")
        for opt, value in zip(p.argv[::2], p.argv[1::2]):
            if opt not in OFFERED_OPTIONS:
                raise OfferRefused(f"process {p.name}: argument {opt!r}: an offer gives only "
                                   f"{', '.join(OFFERED_OPTIONS)}")
            if "\x00" in value or len(value) > 4096:
                raise OfferRefused(f"process {p.name}: the value of {opt} is not a plain argument")
    if len(set(names)) != len(names):
        raise OfferRefused(f"a process is offered twice: {', '.join(names)}")
    return mine


def _overrides(argv: list[str]) -> list[str]:
    return [v for o, v in zip(argv[::2], argv[1::2]) if o == "--set"]


def prepare(offer: msgs.RunOffer, procs: list[msgs.OfferedProcess], cfg: AgentConfig) -> Path:
    """The run's files written into this agent's directory of the run, each process's arguments checked
    against them (a scenario or config that does not decode is refused here, not by a process that
    exits); returns the directory."""
    run_dir = cfg.runs_root / f"agent-{cfg.host}" / offer.run_id
    for name, text in (("scenario.toml", offer.scenario_toml), ("rig_config.toml", offer.config_toml)):
        toml_bytes(text.encode("utf-8", "surrogatepass"), f"the offer's {name}")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        for name, text in (("scenario.toml", offer.scenario_toml), ("rig_config.toml", offer.config_toml)):
            tmp = run_dir / f".{name}.tmp"
            tmp.write_text(text, encoding="utf-8")
            tmp.replace(run_dir / name)
    except OSError as exc:
        raise OfferRefused(f"{exc.filename or run_dir}: cannot write the run's files: {exc.strerror or exc}") from None
    for p in procs:
        own = [s for s in cfg.sets if s.startswith((f"services.{p.name}.", "bus.security."))]
        rig_over, scen_over = split_overrides(parse_set(_overrides(p.argv) + own), SCENARIO_SECTIONS)
        try:
            load_rig_config(run_dir / "rig_config.toml", rig_over)
            load_scenario(str(run_dir / "scenario.toml"), scen_over)
        except ConfigError as exc:
            raise OfferRefused(f"process {p.name}: {exc}") from None
    return run_dir


class Agent:
    """One agent's session, token and children; :func:`run` drives it."""

    def __init__(self, cfg: AgentConfig, stop: threading.Event):
        self.cfg = cfg
        self.stop = stop
        self.keys = Keys(cfg.bus.rig_id)
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.children: dict[str, subprocess.Popen] = {}
        self.result = AgentResult()
        self.errors = DecodeErrors()
        self.agent_id = secrets.token_hex(4)
        self.pub_event: Publisher | None = None
        self.event_seq = 0

    def on_orchestrator(self, sample: zenoh.Sample) -> None:
        run_id = str(sample.key_expr).rsplit("/", 1)[-1]
        self.events.put(("appeared" if sample.kind == zenoh.SampleKind.PUT else "gone", run_id))

    def on_control(self, sample: zenoh.Sample) -> None:
        msg = decode_sample(sample, msgs.RunControl, self.errors)
        if msg is not None and msg.command == "finish":
            self.events.put(("finish", msg.run_id))

    def say(self, kind: str, run_id: str, line: str) -> None:
        """Log ``line`` and put it as a RunEvent on ``agent/event``: the run's orchestrator ends a run
        that waits for this host's processes with it, at once (not after its readiness timeout)."""
        log.error("%s", line)
        if self.pub_event is not None:
            self.pub_event.put(msgs.RunEvent(stamp_ns=time.time_ns(), seq=self.event_seq, source=f"agent/{self.cfg.host}",
                                             kind=kind, detail=f"run {run_id}: {line}"))
            self.event_seq += 1

    def on_offer(self, sample: zenoh.Sample) -> None:
        self.events.put(("offer", sample.payload.to_bytes()))

    def fetch_offer(self, session: zenoh.Session, run_id: str) -> msgs.RunOffer | None:
        """The run's offer: the answer to a query, or, while the run is still starting, the offer put a
        moment later; None when the run offers nothing (it is gone, or has started without us)."""
        data = None
        answers = 0
        for reply in session.get(self.keys.run_offer, timeout=OFFER_TIMEOUT_S):
            answers += 1
            if reply.ok is not None and data is None:
                data = reply.ok.payload.to_bytes()
        if answers > 1:
            # the orchestrator answers once: another answer is something else on the bus speaking for it
            raise OfferRefused(f"{answers} answers to the offer's query: something else on the bus answers for the "
                               "run's orchestrator; secure the bus (rig_config/lab_secure.toml)")
        if data is None:
            # told to wait, or asked before the orchestrator declared its queryable: its offer is put
            # once its processes' arguments are known (every run puts one, with none for us or some)
            data = self._wait_put(run_id)
        return None if data is None else decode_offer(data)

    def _wait_put(self, run_id: str) -> bytes | None:
        """The offer put by the run's orchestrator, until its token goes or the readiness timeout."""
        deadline = time.monotonic() + OFFER_WAIT_S
        while not self.stop.is_set() and time.monotonic() < deadline:
            try:
                kind, value = self.events.get(timeout=0.1)
            except queue.Empty:
                continue
            if kind == "offer":
                return value
            if kind == "gone" and value == run_id:
                return None
        return None

    def start(self, run_dir: Path, run_id: str, procs: list[msgs.OfferedProcess]) -> None:
        env = service_env()
        connect = [x for ep in self.cfg.bus.connect for x in ("--connect", ep)]
        (run_dir / "logs").mkdir(exist_ok=True)
        for p in procs:
            own = [x for s in self.cfg.sets if s.startswith((f"services.{p.name}.", "bus.security."))
                   for x in ("--set", s)]
            argv = [sys.executable, "-m", f"services.{p.name}", "--scenario", str(run_dir / "scenario.toml"),
                    "--config", str(run_dir / "rig_config.toml"), "--rig-id", self.cfg.bus.rig_id, *connect,
                    "--run-id", run_id, *p.argv, *own]
            with open(run_dir / "logs" / f"{p.name}.log", "wb") as out:
                self.children[p.name] = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT,
                                                         stdin=subprocess.DEVNULL, env=env, cwd=REPO_ROOT,
                                                         start_new_session=True)
            log.info("agent %s: run %s: started %s (pid %d)", self.cfg.host, run_id, p.name, self.children[p.name].pid)

    def terminate(self) -> None:
        terminate_groups(self.children.values())

    def reap(self, run_id: str) -> None:
        reap_groups(self.children.values(), STOP_TIMEOUT_S)
        codes = {n: p.returncode for n, p in self.children.items()}
        self.result.exit_codes[run_id] = codes
        log.info("agent %s: run %s ended: %s", self.cfg.host, run_id,
                 ", ".join(f"{n} exit {c}" for n, c in codes.items()))
        self.children = {}

    def serve_run(self, session: zenoh.Session, run_id: str) -> bool:
        """Start this host's processes of ``run_id`` and wait for them; False when it had none for us."""
        try:
            offer = self.fetch_offer(session, run_id)
            if offer is None:
                log.info("agent %s: run %s: no offer (the run is gone, or it started without this host)",
                         self.cfg.host, run_id)
                return False
            procs = check_offer(offer, run_id, self.cfg.host)
            if not procs:
                log.info("agent %s: run %s runs nothing on this host", self.cfg.host, run_id)
                return False
            run_dir = prepare(offer, procs, self.cfg)
        except (OfferRefused, ConfigError) as exc:
            line = f"agent {self.cfg.host}: refused: {exc}"
            self.result.refused.append(line)
            self.say("refused", run_id, line)
            return False
        self.result.runs.append(run_id)
        self.start(run_dir, run_id, procs)
        finishing = False
        reported: set[str] = set()
        # until every child has exited: the run's finish (or this agent's stop) terminates them; the
        # orchestrator's loss ends them by their own binding to its token
        while any(p.poll() is None for p in self.children.values()):
            for name, p in self.children.items():
                if p.poll() is not None and name not in reported and not finishing:
                    # a process that ended by itself: the orchestrator hears why (its last log line)
                    reported.add(name)
                    self.say("exited", run_id, f"agent {self.cfg.host}: {name} exited with {p.returncode}: "
                                               f"{_last_line(run_dir / 'logs' / f'{name}.log')}")
            if self.stop.is_set():
                self.terminate()
                break
            try:
                kind, rid = self.events.get(timeout=0.1)
            except queue.Empty:
                continue
            if kind == "finish" and rid == run_id:
                finishing = True
                self.terminate()
            elif kind == "appeared" and rid != run_id:
                log.warning("agent %s: run %s started while this host serves run %s: ignored", self.cfg.host,
                            rid, run_id)
        for name, p in self.children.items():
            if p.returncode not in (0, -signal.SIGTERM) and name not in reported and not finishing:
                self.say("exited", run_id, f"agent {self.cfg.host}: {name} exited with {p.returncode}: "
                                           f"{_last_line(run_dir / 'logs' / f'{name}.log')}")
        self.reap(run_id)
        return True


def _last_line(path: Path) -> str:
    try:
        lines = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return "(no log)"
    return lines[-1][:300] if lines else "(empty log)"


def check_runs_root(root: Path) -> None:
    """The runs root exists or can be made, and takes a file: ConfigError naming it, before any run."""
    try:
        root.mkdir(parents=True, exist_ok=True)
        probe = root / f".agent-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"--runs-root {root}: cannot write there: {exc.strerror or exc}") from None


AGENT_CLAIM_TIMEOUT_S = 2.0
"""How long the agent waits for the router's answer of its host's agents [s]."""


def _plain_beyond_loopback(bus: BusConfig) -> bool:
    return not bus.security.enabled and not all(is_loopback_endpoint(ep) for ep in bus.connect)


def run(cfg: AgentConfig, stop: threading.Event, ready: threading.Event | None = None) -> AgentResult:
    """Serve runs until ``stop`` is set (or after one run with ``cfg.once``). ConfigError when another
    agent of the host is on the router, or the runs root cannot be written."""
    check_runs_root(cfg.runs_root)
    if _plain_beyond_loopback(cfg.bus):
        log.warning("agent %s: %s is plain TCP beyond loopback: whoever reaches the router can offer this agent a "
                    "run and drive its processes; secure the bus (rig_config/lab_secure.toml)", cfg.host,
                    ", ".join(cfg.bus.connect))
    agent = Agent(cfg, stop)
    session = open_session(cfg.bus)
    try:
        own = agent.keys.agent_alive(cfg.host, agent.agent_id)
        token = session.liveliness().declare_token(own)
        # declared first, looked for after: of two agents of one host starting at once, both refuse
        others = sorted({str(r.ok.key_expr) for r in session.liveliness().get(agent.keys.agent_alive(cfg.host),
                                                                              timeout=AGENT_CLAIM_TIMEOUT_S)
                         if r.ok is not None} - {own})
        if others:
            token.undeclare()
            raise ConfigError(f"another agent of host {cfg.host!r} is on the router ({', '.join(others)}): one agent "
                              "per host, else both would start its processes")
        agent.pub_event = Publisher(session, agent.keys.event("agent"), msgs.RunEvent)
        control = session.declare_subscriber(agent.keys.run_control, agent.on_control)
        offers = session.declare_subscriber(agent.keys.run_offer, agent.on_offer)
        watch = session.liveliness().declare_subscriber(agent.keys.orchestrator_alive("*"), agent.on_orchestrator,
                                                        history=True)
        log.info("agent %s: waiting for runs of rig %s", cfg.host, cfg.bus.rig_id)
        if ready is not None:
            ready.set()
        try:
            while not stop.is_set():
                try:
                    kind, run_id = agent.events.get(timeout=0.1)
                except queue.Empty:
                    continue
                if kind == "appeared" and RUN_ID.fullmatch(run_id):
                    if agent.serve_run(session, run_id) and cfg.once:
                        break
        finally:
            agent.terminate()
            if agent.children:
                agent.reap("(stopped)")
            token.undeclare()
            watch.undeclare()
            offers.undeclare()
            control.undeclare()
    finally:
        session.close()
    return agent.result


def config_from_args(args: argparse.Namespace) -> AgentConfig:
    """Decode the CLI; ConfigError naming the option."""
    if not HOST.fullmatch(args.host):
        raise ConfigError(f"--host {args.host!r}: 1-32 lowercase letters, digits, '_' or '-', starting with a letter")
    bus_sets = [item for item in args.set if item.startswith("bus.security.")]
    for item in args.set:
        if item in bus_sets:
            continue
        name = item.split(".", 2)[1] if item.count(".") >= 2 else ""
        if name not in REMOTE_PROCESSES:
            raise ConfigError(f"--set {item!r}: an agent's setting is of one of its processes "
                              f"(services.{{{','.join(REMOTE_PROCESSES)}}}.KEY=VALUE) or of this machine's "
                              "bus.security (its certs_dir, ...)")
        check_set(item, name, "--set")
    cfg = load_rig_config(args.config, parse_set(args.set))
    try:
        bus = bus_from(cfg.bus, args.connect, args.rig_id, role="agent")
    except ValueError as exc:
        raise ConfigError(f"--rig-id/--connect/[bus]: {exc}") from None
    root = Path(args.runs_root) if args.runs_root else Path(os.getcwd()) / "runs"
    return AgentConfig(host=args.host, bus=bus, runs_root=root.resolve(), sets=tuple(args.set), once=args.once)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rig agent", description=__doc__.splitlines()[0].split(": ", 1)[1])
    ap.add_argument("--host", required=True, help="this machine's host name in the topology")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="the rig's router (default: the rig config's [bus] connect)")
    ap.add_argument("--config", help="rig config TOML of this machine's bus (default rig_config/default.toml)")
    ap.add_argument("--rig-id", help="the rig (default: the rig config's [bus] rig_id)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a setting of one of this host's processes on this machine (services.vehicle.nxt.port=...), "
                         "or of its bus's security (bus.security.certs_dir=...), for the agent and its processes")
    ap.add_argument("--runs-root", help="where the runs' files and logs go (default ./runs)")
    ap.add_argument("--once", action="store_true", help="exit after one run")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s agent %(levelname)s %(message)s")
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        print(f"agent: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in STOP_SIGNALS:
        signal.signal(sig, lambda *_: stop.set())
    try:
        run(cfg, stop)
    except (ConfigError, ConnectionError) as exc:
        print(f"agent: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
