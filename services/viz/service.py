"""Live Rerun bridge: everything the rig publishes, drawn in Rerun and saved to an ``.rrd``.

Subscribes ``rig/<rig_id>/**`` (every message of the rig; its own ``viz/status`` excepted) and maps
each message with :class:`rigcore.rerun_map.RerunMapper`, the same mapping the report uses for its
MCAP -> ``.rrd`` conversion. Publishes ``rig/<rig_id>/viz/status`` (ServiceStatus: received, decoded,
dropped, decode errors, scene frames, scalar rows) every ``status_period_ms`` of wall time and once on
the way out, and the liveliness token ``rig/<rig_id>/alive/viz`` once the subscriber, the sinks and
the static scene are in place. It is no lockstep participant: it never slows the rig down.

Rate: the scene at most ``scene_rate_hz`` (20 Hz) and each scalar at most ``scalar_rate_hz`` (50 Hz)
of sim time per stream; scalars go out in ``send_columns`` batches, at the latest every
``flush_period_ms`` (100 ms) of wall time.

Sinks (``[services.viz] live``): the ``.rrd`` file always; plus either a gRPC server on
``grpc_host:grpc_port`` (default 127.0.0.1:9876, ``rerun --connect rerun+http://127.0.0.1:9876/proxy``
to watch; a machine's own address to be watched from another, never a wildcard) or, when a viewer or
another server already listens there, a stream to it; or a native viewer that it spawns (bound to
127.0.0.1, left running when the bridge exits, ``--viewer``); or nothing (``--no-serve``). Rerun's web
viewer is not offered: the pinned rerun-sdk binds it on every interface, with no address to give.
Rerun's analytics are switched off before any Rerun process starts.

Memory stays flat however long the run (``python -m bench.viz_bench``): the ``.rrd`` is written without
Rerun's footer, a manifest of every chunk that the file sink would keep in memory until the end (about
20 MB a minute at the rig's rates); the file is a valid recording that viewers and ``RrdReader.stream()``
read front to back (``rerun rrd optimize`` adds the footer). The gRPC server keeps at most
``grpc_memory_mib`` of the stream (8 MiB, about the last half minute) for viewers that connect late,
the static scene always.

Failure behaviour: Zenoh's callback thread only queues the raw sample (it never blocks, so the viz
never back-pressures a publisher); decoding and all Rerun work happen on the service's own thread. A
full queue drops the newest sample (counted); an undecodable message is counted and logged (the first
ten, then every power of ten), a key that carries no known message is counted and logged once. At
startup a router that does not answer within ``connect_timeout_ms``, a gRPC port already taken, a
viewer that does not start or an ``.rrd`` that cannot be created (a read-only runs directory) is an
error before the liveliness token. The ``.rrd`` is written through :class:`rigcore.rerun_map.RrdFile`:
a write that fails during the run (a full disk) stops the viz at once, with the file holding
everything written before it (a cut .rrd). Every error ends the process with code 2 and one line
naming the file or endpoint and the cause (``viz: error: runs/.../run.rrd: No space left on device``).
SIGTERM/SIGINT: the token goes first, the queue is drained, the scalars are flushed and the ``.rrd``
is closed with its footer (exit 0).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import logging
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import msgspec
import rerun as rr
import zenoh

from rigcore.bus import (
    BusConfig, DecodeErrors, StatusPublisher, bus_from, declare_alive, decode_payload, message_type,
    schema_of,
)
from rigcore.config import ConfigError, VehicleParams, load_rig_config, parse_set, service_section, split_overrides
from rigcore.rerun_map import (
    APPLICATION_ID, MapperStats, RerunMapper, RrdFile, blueprint, disable_rerun_analytics, rerun_cli_path,
)
from rigcore.scenario import SCENARIO_SECTIONS, Scenario, load_scenario
from rigcore.service import StopFlag, bound_bus, check_run_id, exit_orphaned

from .settings import VizSettings

SERVICE = "viz"

log = logging.getLogger("services.viz")

Output = Literal["serve", "viewer", "none"]


@dataclass(frozen=True)
class VizConfig:
    """Everything :func:`run` needs, decoded and checked before any I/O."""

    bus: BusConfig
    """Rig id and the router endpoints (client mode)."""
    rrd_path: Path
    """The recording file, always written (parent directories are created)."""
    vehicle: VehicleParams
    scenario: Scenario | None
    """Reference, obstacles and start pose to draw; None draws only the live data."""
    output: Output = "serve"
    """``serve``: gRPC server on ``grpc_host`` (or a stream to what listens there); ``viewer``: spawn a
    native viewer; ``none``: file only."""
    settings: VizSettings = field(default_factory=VizSettings)
    recording_id: str | None = None
    """Rerun recording id; default ``<rig_id>-<UTC time>``."""
    run_id: str | None = None
    """The run drawn (``--run-id``): the viz lives only as long as its orchestrator."""

    @property
    def rig_id(self) -> str:
        return self.bus.rig_id


@dataclass
class VizStats:
    """Counters of one run, published in the status and returned by :func:`run`."""

    received: int = 0
    """Samples taken off the queue (own status excluded)."""
    decoded: int = 0
    dropped: int = 0
    """Samples dropped because the queue was full."""
    decode_errors: int = 0
    unknown_keys: int = 0
    """Samples on a key that carries no known message."""
    mapper: MapperStats = field(default_factory=MapperStats)

    def counters(self) -> dict[str, float]:
        out = {k: float(v) for k, v in asdict(self).items() if k != "mapper"}
        out.update({f"mapper_{k}": float(v) for k, v in asdict(self.mapper).items()})
        return out


class VizStartupError(RuntimeError):
    """A sink could not be set up (port taken, viewer did not start): raised before the token."""


class VizFailed(RuntimeError):
    """The ``.rrd`` could not be created or written; the message names the file and the cause."""


def _port_free(host: str, port: int) -> bool:
    """Whether ``host:port`` can be listened on now (Rerun's server would only log an error)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        # as a server would: a port in TIME_WAIT is free, a listening one is not
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return False
            raise VizStartupError(f"gRPC address {host}:{port}: {exc.strerror}") from None
    return True


def _listens(host: str, port: int, timeout_s: float = 1.0) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def _grpc_url(host: str, port: int) -> str:
    return f"rerun+http://{f'[{host}]' if ':' in host else host}:{port}/proxy"


def _spawn_viewer(port: int, timeout_s: float = 10.0) -> subprocess.Popen:
    """Start a native viewer whose gRPC server listens on 127.0.0.1:``port`` only; wait until it does.

    The viewer gets its own session and is left running when the bridge exits (the user closes it).
    """
    if not _port_free("127.0.0.1", port):
        raise VizStartupError(f"gRPC port 127.0.0.1:{port} is not free for the viewer")
    # RERUN_APP_ONLY: what rr.spawn() passes too, so the viewer skips its analytics opt-in banner
    env = dict(os.environ, RERUN_APP_ONLY="true")
    proc = subprocess.Popen(
        [str(rerun_cli_path()), "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen",
         "--expect-data-soon"],
        env=env, stdin=subprocess.DEVNULL, start_new_session=True,
    )
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return proc
        except OSError:
            pass
        try:
            rc = proc.wait(timeout=0.05)
        except subprocess.TimeoutExpired:
            continue
        raise VizStartupError(f"the Rerun viewer exited with code {rc} before listening (no display?)")
    os.killpg(proc.pid, signal.SIGTERM)
    raise VizStartupError(f"the Rerun viewer did not listen on 127.0.0.1:{port} within {timeout_s} s")


def _open_rrd(path: Path) -> RrdFile:
    """The ``.rrd`` created (its directory too); :class:`VizFailed` naming it if it cannot be."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return RrdFile(path)
    except OSError as exc:
        raise VizFailed(f"{exc.filename or path}: {exc.strerror or exc}") from None


def _sinks(cfg: VizConfig, rrd: RrdFile) -> list:
    # no footer: the sink would keep a manifest of every chunk in memory until the end
    sinks: list = [rrd.sink(write_footer=False)]
    port, host = cfg.settings.grpc_port, cfg.settings.grpc_host
    if cfg.output == "serve":
        if _port_free(host, port):
            # rr.serve_grpc() would bind 0.0.0.0; the sink takes the address
            sinks.append(rr.GrpcServerSink(bind_ip=host, port=port, server_memory_limit=f"{cfg.settings.grpc_memory_mib}MiB"))
            log.info("viz: serving the live view; watch with: rerun --connect %s", _grpc_url(host, port))
        elif _listens(host, port):
            # a viewer (or another run's viz) already serves there: the live view goes to it
            sinks.append(rr.GrpcSink(_grpc_url(host, port)))
            log.info("viz: %s:%d is taken by a listener; streaming the live view to it (%s)", host, port,
                     _grpc_url(host, port))
        else:
            raise VizStartupError(f"gRPC port {host}:{port} is taken and nothing answers there")
    elif cfg.output == "viewer":
        _spawn_viewer(port)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
    return sinks


class _Bridge:
    """The worker side: decodes queued samples and feeds the mapper (one thread only)."""

    def __init__(self, cfg: VizConfig, rec: rr.RecordingStream, status_key: str):
        self.mapper = RerunMapper(
            rec, cfg.vehicle, cfg.scenario, scene_rate_hz=cfg.settings.scene_rate_hz,
            scalar_rate_hz=cfg.settings.scalar_rate_hz, batch_rows=cfg.settings.batch_rows,
        )
        self.stats = VizStats(mapper=self.mapper.stats)
        self.status_key = status_key
        self.errors = DecodeErrors()
        self._unknown_reported: set[str] = set()

    def handle(self, key: str, schema: str, data: bytes) -> None:
        """Decode one sample (by its key, else by the schema in its encoding) and map it."""
        if key == self.status_key:
            return
        self.stats.received += 1
        cls = message_type(key, schema)
        if cls is None:
            self.stats.unknown_keys += 1
            if key not in self._unknown_reported:
                self._unknown_reported.add(key)
                log.warning("viz: no message type for %s (schema %r); ignoring it", key, schema)
            return
        msg = decode_payload(key, schema, data, cls, self.errors)
        if msg is None:
            self.stats.decode_errors = self.errors.count
            return
        self.stats.decoded += 1
        self.mapper.on_message(key, msg)


def run(cfg: VizConfig, stop_event: threading.Event) -> VizStats:
    """Bridge the rig's bus to Rerun until ``stop_event`` is set; returns the counters.

    Everything Rerun happens on the calling thread; Zenoh's callback thread only queues samples.
    Raises :class:`VizStartupError` when the gRPC port is taken or the viewer does not start,
    ``ConnectionError`` when the router does not answer, :class:`VizFailed` when the ``.rrd`` cannot be
    created (all before the liveliness token) or a write to it fails (at once; the file then holds what
    was written before). Otherwise the ``.rrd`` is complete (footer written) when this returns or raises.
    """
    keys = cfg.bus.keys
    status_key = keys.status(SERVICE)
    s = cfg.settings
    disable_rerun_analytics()
    rrd = _open_rrd(cfg.rrd_path)
    try:
        rec = rr.RecordingStream(
            APPLICATION_ID,
            recording_id=cfg.recording_id or f"{cfg.rig_id}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}",
        )
        rec.set_sinks(*_sinks(cfg, rrd), default_blueprint=blueprint())
    except BaseException:
        rrd.close()
        raise
    samples: queue.Queue = queue.Queue(maxsize=s.queue_capacity)
    dropped = [0]

    def on_sample(sample: zenoh.Sample) -> None:
        # Zenoh's thread: copy and queue only; a full queue drops rather than stalls the session
        try:
            samples.put_nowait((str(sample.key_expr), schema_of(sample), sample.payload.to_bytes()))
        except queue.Full:
            dropped[0] += 1

    bridge = _Bridge(cfg, rec, status_key)
    stack = contextlib.ExitStack()
    try:
        bridge.mapper.log_static_scene()
        session = stack.enter_context(bound_bus(cfg.bus, cfg.run_id, stop_event))
        status = StatusPublisher(session, keys, SERVICE)

        def publish_status(state: str) -> None:
            bridge.stats.dropped = dropped[0]
            status.put(state, bridge.stats.counters())

        sub = session.declare_subscriber(keys.all, on_sample)
        token = declare_alive(session, keys, SERVICE)
        log.info("viz: wired; recording to %s (%s)", cfg.rrd_path, cfg.output)
        flush_s = s.flush_period_ms / 1e3
        status_s = s.status_period_ms / 1e3
        next_flush = time.monotonic() + flush_s
        next_status = time.monotonic()
        while not stop_event.is_set() and not rrd.failed.is_set():
            now = time.monotonic()
            if now >= next_status:
                publish_status("running")
                next_status = now + status_s
            if now >= next_flush:
                bridge.mapper.flush()
                next_flush = now + flush_s
            try:
                item = samples.get(timeout=max(0.0, min(next_flush, next_status) - time.monotonic()))
            except queue.Empty:
                continue
            bridge.handle(*item)
        # leave the rig's view first, then take in what has already arrived
        token.undeclare()
        sub.undeclare()
        while True:
            try:
                item = samples.get_nowait()
            except queue.Empty:
                break
            bridge.handle(*item)
        bridge.mapper.close()  # idempotent: the finally below closes it when the loop raised
        publish_status("failed" if rrd.failed.is_set() else "stopped")
    finally:
        bridge.mapper.close()
        rec.flush()
        # dropping the sinks writes the .rrd footer and closes the file (and stops the gRPC server)
        rec.disconnect()
        rrd.close()
        stack.close()
    bridge.stats.dropped = dropped[0]
    if rrd.error is not None:
        raise VizFailed(f"{rrd.path}: {rrd.error.strerror or rrd.error}")
    return bridge.stats


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The viz's command line (the same common flags as the other services, minus the ticking ones)."""
    ap = argparse.ArgumentParser(prog="python -m services.viz", description=__doc__.strip().splitlines()[0])
    ap.add_argument("--config", help="rig config TOML (default rig_config/default.toml)")
    ap.add_argument("--scenario", help="scenario name or TOML file to draw (reference, obstacles, start)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key, e.g. services.viz.scene_rate_hz=10")
    ap.add_argument("--rig-id", help="key namespace (default: the rig config's [bus] rig_id)")
    ap.add_argument("--run-id", help="the run drawn: the viz stops when the run's orchestrator is gone "
                                     "(set by scenario run)")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh router endpoint (default tcp/127.0.0.1:7447)")
    ap.add_argument("--rrd", type=Path, help="recording file, always written (default runs/<UTC time>_viz.rrd)")
    out = ap.add_mutually_exclusive_group()
    out.add_argument("--viewer", action="store_true", help="spawn a native Rerun viewer (bound to 127.0.0.1)")
    out.add_argument("--no-serve", action="store_true", help="write the .rrd only: no gRPC server, no viewer")
    ap.add_argument("--port", type=int, help="gRPC port on 127.0.0.1 (default [services.viz] grpc_port, 9876)")
    return ap.parse_args(argv)


def config_from_args(args: argparse.Namespace) -> VizConfig:
    """Decode config and scenario; raises :class:`~rigcore.config.ConfigError` naming the field."""
    rig_over, scen_over = split_overrides(parse_set(args.set), SCENARIO_SECTIONS)
    rig = load_rig_config(args.config, rig_over)
    if scen_over and not args.scenario:
        raise ConfigError(f"--set {next(iter(scen_over))}: no --scenario given")
    sc = load_scenario(args.scenario, scen_over) if args.scenario else None
    settings = service_section(rig, SERVICE, VizSettings, {} if args.port is None else {"grpc_port": args.port})
    rrd = args.rrd or Path("runs") / f"{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}_viz.rrd"
    output: Output = "viewer" if args.viewer else "none" if args.no_serve else settings.live
    try:
        bus = bus_from(rig.bus, args.connect, args.rig_id, role=SERVICE)
    except ValueError as exc:
        raise ConfigError(f"--rig-id/--connect: {exc}") from None
    return VizConfig(bus=bus, rrd_path=rrd, vehicle=rig.vehicle, scenario=sc, output=output, settings=settings,
                     run_id=check_run_id(args.run_id))


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry: parse, decode config (errors exit 2 before any I/O), run until SIGTERM/SIGINT."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    args = parse_args(argv)
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        print(f"viz: error: {exc}", file=sys.stderr)
        return 2
    stop = StopFlag()  # SIGTERM, SIGINT, SIGHUP; the orchestrator's loss
    try:
        stats = run(cfg, stop)
    except (VizStartupError, VizFailed, ConnectionError) as exc:
        print(f"viz: error: {exc}", file=sys.stderr)
        return 2
    log.info("viz: stopped; %s", stats.counters())
    if stop.orphaned:
        exit_orphaned(f"viz: error: {stop.reason}: {cfg.rrd_path} closed")
    return 0
