"""Logger: records everything the rig publishes into one MCAP file.

Subscribes ``rig/<rig_id>/**`` (every key of the rig, its own status included) and records each sample
as it arrives, whatever the rate: one channel per key, the message type taken from the key
(:func:`rigcore.keys.type_for_key`, else from the schema in the sample's encoding), log time = the
receive time [ns; wall clock], publish time = the message's ``stamp_ns``. At the start it writes the
metadata record ``run`` (scenario, resolved config, git commit, seed, clock mode, package versions) and
attaches the scenario and config files.

Publishes ``rig/<rig_id>/logger/status`` (:class:`~rigcore.msgs.ServiceStatus`) every
``status_period_s`` (1 s): state ``recording`` with its counters; once the file is complete, one last
status with state ``finished`` (or ``failed``), which the orchestrator waits for. Declares
``rig/<rig_id>/alive/logger`` once it is subscribed and the file is open.

Threads: Zenoh's callback only copies the key, the payload and the receive time onto a queue; a
writer thread decodes, checks and writes (no disk I/O on Zenoh's thread); the main thread publishes
the status on absolute deadlines.

On failure. A payload that does not decode is counted (``decode_errors``, logged with key, schema and
first bytes) and skipped, never a crash; a ``seq`` gap on a key counts as drops. Both are in the status
and in the final metadata record ``logger_stats`` (per key). Crash safety: small chunks (64 KiB at most) and a
flush every ``flush_period_s`` (0.25 s), so a killed logger leaves a file readable up to its last
flush (:func:`rigcore.mcap_io.read_messages`). SIGTERM/SIGINT and ``RunControl(command="finish")``
end the recording with a complete file (summary and indexes). If writing fails (a full disk, a
filesystem gone read-only), the logger stops recording, cuts the file back to the end of its last
flush (so it reads as a file cut there: nothing flushed before the failure is lost), publishes state
``failed`` and exits with code 2 and one line naming the file and the cause
(``logger: error: runs/.../run.mcap: No space left on device``); a file it cannot create (a read-only
runs directory) is the same line before anything is recorded.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import socket
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass
from importlib import metadata as im
from pathlib import Path

import msgspec
import zenoh

from rigcore import msgs
from rigcore.bus import (
    BusConfig, DecodeErrors, StatusPublisher, bus_from, declare_alive, decode_payload, message_type,
    open_session,
)
from rigcore.config import (
    DEFAULT_CONFIG,
    REPO_ROOT,
    SECTIONS_OF_RIG_CONFIG,
    ConfigError,
    load_rig_config,
    parse_set,
    service_section,
)
from rigcore.keys import Keys
from rigcore.service import StopFlag, bound_bus, check_run_id, exit_orphaned
from rigcore.mcap_io import Compression, RunWriter
from rigcore.scenario import resolve

from .settings import LoggerSettings

log = logging.getLogger("services.logger")

SERVICE = "logger"
VERSIONED_PACKAGES = ("numpy", "eclipse-zenoh", "mcap", "rerun-sdk", "msgspec")
"""Distributions whose versions go into the ``run`` metadata."""


class RunInfo(msgspec.Struct, frozen=True, kw_only=True):
    """Provenance of the run, written as the ``run`` metadata record."""

    scenario: str = ""
    """Scenario name."""
    scenario_file: str = ""
    """Scenario file to attach (``""``: none)."""
    config_file: str = ""
    """Rig config file to attach (``""``: none)."""
    config_json: str = ""
    """The resolved rig config (overrides applied), as JSON."""
    overrides: list[str] = []
    """The ``--set KEY=VALUE`` items of the run."""
    seed: int | None = None
    run_id: str | None = None
    """The run recorded (``--run-id``): only its ``finish`` ends the file, and the logger lives only as
    long as its orchestrator (the file is finished when it goes)."""
    forced: bool = False
    """The run was started with ``--force`` over errors of its feasibility analysis."""
    clock: str = ""
    """Clock mode of the run (``lockstep`` or ``realtime``)."""
    emulated_faults: str = ""
    """The emulators' faults of the run, as JSON (:func:`drivers.lab.active_faults`); ``""``: none ran."""


class LoggerConfig(msgspec.Struct, frozen=True, kw_only=True):
    """Everything :func:`run` needs."""

    out: str
    """MCAP file to write (its directory is created)."""
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    settings: LoggerSettings = msgspec.field(default_factory=LoggerSettings)
    info: RunInfo = msgspec.field(default_factory=RunInfo)


def git_commit(repo: Path = REPO_ROOT) -> str:
    """``git rev-parse HEAD`` of the checkout, or ``unknown``."""
    try:
        out = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5, check=True)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def package_versions() -> dict[str, str]:
    """Versions of Python and of :data:`VERSIONED_PACKAGES` (``missing`` if not installed)."""
    out = {"python": sys.version.split()[0]}
    for dist in VERSIONED_PACKAGES:
        try:
            out[dist] = im.version(dist)
        except im.PackageNotFoundError:
            out[dist] = "missing"
    return out


def run_metadata(cfg: LoggerConfig, started_ns: int) -> dict[str, str]:
    """The ``run`` metadata record."""
    info = cfg.info
    meta = {
        "rig_id": cfg.bus.rig_id,
        "scenario": info.scenario,
        "scenario_file": info.scenario_file,
        "config_file": info.config_file,
        "config": info.config_json,
        "overrides": msgspec.json.encode(info.overrides).decode(),
        "git_commit": git_commit(),
        "seed": "" if info.seed is None else str(info.seed),
        "run_id": info.run_id or "",
        "forced": "true" if info.forced else "false",
        "clock": info.clock,
        "emulated_faults": info.emulated_faults,
        "started_ns": str(started_ns),
        "host": socket.gethostname(),
        "bus": msgspec.json.encode(cfg.bus).decode(),
        "versions": msgspec.json.encode(package_versions()).decode(),
    }
    return meta


@dataclass
class KeyStats:
    """Counters of one key."""

    schema: str = ""
    recorded: int = 0
    drops: int = 0
    """Messages missing from ``seq`` gaps."""
    decode_errors: int = 0
    seq_resets: int = 0
    """``seq`` went backwards (a publisher restarted); not counted as drops."""
    first_seq: int = -1
    """``seq`` of the first message seen (> 0: the logger joined late, not a drop)."""
    last_seq: int = -1
    first_recv_ns: int = 0
    """Receive time of the first message recorded [ns; wall clock]."""
    last_write_ns: int = 0
    """When the last message was handed to the MCAP writer [ns; wall clock] (throughput = recorded / span)."""


_STOP = object()
"""Queue sentinel: everything before it is written, then the writer thread ends."""


class Recorder:
    """The writer thread's side: decode and check each sample, count, write it to the MCAP file."""

    def __init__(self, writer: RunWriter, keys: Keys, flush_period_s: float, stop_event: threading.Event,
                 run_id: str | None = None):
        self.writer = writer
        self.keys = keys
        self.run_id = run_id
        """Only this run's ``finish`` ends the recording (None: any run's)."""
        self.flush_period_s = flush_period_s
        self.stop_event = stop_event
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.per_key: dict[str, KeyStats] = {}
        self.errors = DecodeErrors()
        self.received = 0
        self.unknown_keys = 0
        self.finish_requested = False
        self.failure = ""
        """Why writing failed (``""``: it did not)."""
        self.write_error: OSError | None = None
        """The error of a failed write (the file is then abandoned, not finished)."""
        self._types: dict[str, type[msgs.Msg] | None] = {}
        self._unknown_logged: set[str] = set()

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh's callback: copy and queue, nothing else (no decoding, no disk I/O)."""
        self.queue.put((str(sample.key_expr), sample.payload.to_bytes(), sample.encoding, time.time_ns()))

    def _type_of(self, key: str, schema: str) -> type[msgs.Msg] | None:
        if key not in self._types:
            # A key the rig does not list can still be recorded when its encoding names a known schema.
            self._types[key] = message_type(key, schema)
        return self._types[key]

    def record(self, key: str, data: bytes, encoding: zenoh.Encoding, recv_ns: int) -> msgs.Msg | None:
        """Decode, count and write one sample; returns the message or ``None`` if it was not recorded."""
        self.received += 1
        schema = str(encoding).partition(";")[2]
        cls = self._type_of(key, schema)
        if cls is None:
            self.unknown_keys += 1
            if key not in self._unknown_logged:
                self._unknown_logged.add(key)
                log.warning("%s: no message type for this key (schema %r); not recorded", key, schema)
            return None
        stats = self.per_key.get(key)
        if stats is None:
            stats = self.per_key[key] = KeyStats(schema=msgs.schema_name(cls))
        msg = decode_payload(key, schema, data, cls, self.errors)
        if msg is None:
            stats.decode_errors += 1
            return None
        seq = msg.seq
        if stats.last_seq < 0:
            stats.first_seq = seq
            stats.first_recv_ns = recv_ns
        elif seq > stats.last_seq + 1:
            stats.drops += seq - stats.last_seq - 1
        elif seq <= stats.last_seq:
            stats.seq_resets += 1
        stats.last_seq = seq
        self.writer.write(key, cls, data, recv_ns, msg.stamp_ns, seq)
        stats.recorded += 1
        stats.last_write_ns = time.time_ns()
        return msg

    def loop(self) -> None:
        """The writer thread: record until the stop sentinel, flushing every ``flush_period_s``."""
        control_key = self.keys.run_control
        period = self.flush_period_s
        next_flush = time.monotonic() + period
        try:
            while True:
                try:
                    item = self.queue.get(timeout=max(next_flush - time.monotonic(), 0.0))
                except queue.Empty:
                    item = None
                if item is _STOP:
                    return
                if item is not None:
                    msg = self.record(*item)
                    if (type(msg) is msgs.RunControl and msg.command == "finish" and item[0] == control_key
                            and self.run_id in (None, msg.run_id)):
                        self.finish_requested = True
                        self.stop_event.set()
                now = time.monotonic()
                if now >= next_flush:
                    self.writer.flush()
                    # Absolute deadlines; after a stall (a slow disk) re-phase instead of flushing in a burst.
                    next_flush = next_flush + period if now < next_flush + period else now + period
        except OSError as exc:
            # a full disk, a filesystem gone read-only: the cause, not a traceback (main prints one line)
            log.error("recording failed: %s", exc)
            self.write_error = exc
            self.failure = exc.strerror or str(exc)
            self.stop_event.set()
        except Exception as exc:
            log.exception("recording failed")
            self.failure = f"{type(exc).__name__}: {exc}"
            self.stop_event.set()

    def totals(self) -> dict[str, float]:
        """Counters for the status message (called from the main thread while the writer thread counts)."""
        # list() of a dict view runs in C under the GIL: a consistent snapshot even while the writer
        # thread adds a key; the counters themselves may be one message apart, which a status tolerates.
        ks = list(self.per_key.values())
        return {
            "received": float(self.received),
            "recorded": float(sum(k.recorded for k in ks)),
            "flushed": float(self.writer.flushed_count),
            "drops": float(sum(k.drops for k in ks)),
            "decode_errors": float(self.errors.count),
            "unknown_keys": float(self.unknown_keys),
            "seq_resets": float(sum(k.seq_resets for k in ks)),
            "keys": float(len(ks)),
            "queue_depth": float(self.queue.qsize()),
        }

    def final_stats(self) -> dict[str, str]:
        """The ``logger_stats`` metadata record: totals, timing and per-key counters (JSON)."""
        out = {k: str(int(v)) for k, v in self.totals().items() if k not in ("queue_depth", "flushed")}
        out["per_key"] = msgspec.json.encode(dict(sorted(self.per_key.items()))).decode()
        out["last_decode_error"] = str(self.errors.last or "")
        out["failure"] = self.failure
        return out


class LoggerFailed(RuntimeError):
    """Writing the recording failed (the file is as complete as could be made); the message names the
    file and the cause."""


def open_writer(cfg: LoggerConfig, started_ns: int) -> RunWriter:
    """Create the MCAP file with its ``run`` metadata and attachments, flushed to the OS."""
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = RunWriter(out, chunk_size_bytes=cfg.settings.chunk_size_bytes, compression=cfg.settings.compression)
    try:
        writer.add_metadata("run", run_metadata(cfg, started_ns))
        for role, name in (("scenario", cfg.info.scenario_file), ("config", cfg.info.config_file)):
            if name:
                path = Path(name)
                writer.add_attachment(f"{role}/{path.name}", path.read_bytes(), "application/toml",
                                      log_time_ns=started_ns, create_time_ns=path.stat().st_mtime_ns)
        writer.flush()
    except BaseException:
        # close the file as far as it got; the error that got us here is the one to report
        writer.abandon()
        raise
    return writer


def run(cfg: LoggerConfig, stop_event: threading.Event) -> dict[str, float]:
    """Record until ``stop_event`` is set or a ``finish`` command arrives (which sets it).

    Returns the final counters (those of the ``finished`` status). Raises ``ConnectionError`` when
    the router cannot be reached, :class:`LoggerFailed` when writing failed.
    """
    keys = Keys(cfg.bus.rig_id)
    with bound_bus(cfg.bus, cfg.info.run_id, stop_event) as session:
        return _record(cfg, stop_event, keys, session)


def _record(cfg: LoggerConfig, stop_event, keys: Keys, session) -> dict[str, float]:
    token = None
    try:
        writer = open_writer(cfg, time.time_ns())
        rec = Recorder(writer, keys, cfg.settings.flush_period_s, stop_event, cfg.info.run_id)
        status = StatusPublisher(session, keys, SERVICE)
        thread = threading.Thread(target=rec.loop, name="logger-writer", daemon=True)
        thread.start()
        try:
            sub = session.declare_subscriber(keys.all, rec.on_sample)
            token = declare_alive(session, keys, SERVICE)
            log.info("recording rig/%s/** into %s", cfg.bus.rig_id, cfg.out)
            try:
                _status_loop(status, rec, cfg.settings.status_period_s, stop_event)
            finally:
                sub.undeclare()
        finally:
            rec.queue.put(_STOP)
            thread.join()
            _close(writer, rec, stop_event)
        counters = rec.totals()
        if rec.failure:
            status.put("failed", counters)
            raise LoggerFailed(f"{cfg.out}: {rec.failure}")
        status.put("finished", counters)
        log.info("finished %s: %d messages, %d dropped, %d decode errors%s", cfg.out, counters["recorded"],
                 counters["drops"], counters["decode_errors"], " (finish command)" if rec.finish_requested else "")
        return counters
    finally:
        # The token goes last: the logger is gone only once its file is complete.
        if token is not None:
            token.undeclare()


def _close(writer: RunWriter, rec: Recorder, stop_event) -> None:
    """Finish the file, or, after a failed write, abandon it where its last flush ended."""
    if rec.write_error is None:
        try:
            # a file finished because the run's orchestrator is gone says so (no stop, no finish in it)
            orphaned = {"orphaned": stop_event.reason} if getattr(stop_event, "reason", "") else {}
            writer.add_metadata("logger_stats", rec.final_stats() | orphaned)
            writer.finish()
            return
        except OSError as exc:
            rec.write_error = exc
            rec.failure = rec.failure or exc.strerror or str(exc)
    # the summary cannot be written: what the last flush made whole is what stays
    writer.abandon()
    log.warning("%s: abandoned at byte %d after %d messages (%s)", writer.path, writer.flushed_bytes,
                writer.flushed_count, rec.failure)


def _status_loop(status: StatusPublisher, rec: Recorder, period_s: float, stop_event: threading.Event) -> None:
    """Publish ``recording`` every ``period_s`` on absolute deadlines until ``stop_event``."""
    next_t = time.monotonic()
    late = 0
    while True:
        status.put("recording", rec.totals() | {"status_late": float(late)})
        next_t += period_s
        delay = next_t - time.monotonic()
        if delay < 0:
            late += 1
            next_t = time.monotonic()
        if stop_event.wait(max(delay, 0.0)):
            return


def _scenario_name(path: Path) -> str:
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the scenario: {exc}") from None
    name = raw.get("name", path.stem)
    return name if isinstance(name, str) else path.stem


def _faults_json(text: str | None) -> str:
    """``--emulated-faults``: a JSON object of at most 64 KiB, or ConfigError."""
    if not text:
        return ""
    try:
        value = json.loads(text) if len(text) <= 65536 else None
    except ValueError:
        value = None
    if not isinstance(value, dict):
        raise ConfigError("--emulated-faults: a JSON object of at most 64 KiB (what scenario run passes)")
    return json.dumps(value, sort_keys=True)


def config_from_args(args: argparse.Namespace) -> LoggerConfig:
    """Decode the CLI and the files it names; raises :class:`~rigcore.config.ConfigError` naming the field."""
    overrides = parse_set(args.set)
    # The logger only records scenario overrides, so only the rig config's sections are applied here.
    rig_over = {k: v for k, v in overrides.items() if k.split(".", 1)[0] in SECTIONS_OF_RIG_CONFIG}
    config_path = Path(args.config) if args.config else DEFAULT_CONFIG
    rig = load_rig_config(config_path, rig_over)
    settings = service_section(rig, SERVICE, LoggerSettings)
    scenario_arg = args.scenario_file or args.scenario
    scenario_file = resolve(scenario_arg) if scenario_arg else None
    attach_config = Path(args.config_file) if args.config_file else config_path
    if not attach_config.is_file():
        raise ConfigError(f"{attach_config}: no such config file")
    try:
        bus = bus_from(rig.bus, args.connect, args.rig_id, role=SERVICE)
    except ValueError as exc:
        raise ConfigError(f"bus: {exc}") from None
    info = RunInfo(
        scenario=_scenario_name(scenario_file) if scenario_file else "",
        scenario_file=str(scenario_file or ""),
        config_file=str(attach_config),
        config_json=msgspec.json.encode(rig).decode(),
        overrides=list(args.set),
        seed=args.seed,
        run_id=check_run_id(args.run_id),
        forced=args.forced,
        clock=args.clock or "",
        emulated_faults=_faults_json(args.emulated_faults),
    )
    return LoggerConfig(out=args.out, bus=bus, settings=settings, info=info)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m services.logger", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, metavar="FILE.mcap", help="MCAP file to write")
    ap.add_argument("--config", metavar="FILE", help="rig config TOML (default rig_config/default.toml)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config value (e.g. services.logger.status_period_s=0.1)")
    ap.add_argument("--rig-id", help="key namespace (default: the rig config's [bus] rig_id)")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh router endpoint (default tcp/127.0.0.1:7447)")
    ap.add_argument("--scenario", metavar="NAME|FILE", help="the run's scenario (recorded and attached)")
    ap.add_argument("--scenario-file", metavar="FILE", help="scenario file to attach (default: --scenario)")
    ap.add_argument("--config-file", metavar="FILE", help="config file to attach (default: --config)")
    ap.add_argument("--seed", type=int, help="seed of the run (recorded)")
    ap.add_argument("--clock", help="clock mode of the run, lockstep or realtime (recorded)")
    ap.add_argument("--run-id", help="the run recorded: only its finish ends the file, and the file is finished "
                                     "when the run's orchestrator is gone (set by scenario run)")
    ap.add_argument("--emulated-faults", metavar="JSON", help="the emulators' faults of the run (recorded)")
    ap.add_argument("--forced", action="store_true",
                    help="the run was started with --force over feasibility errors (recorded)")
    return ap


def main(argv: list[str] | None = None) -> int:
    """CLI entry point: parse, load config (errors before any I/O), record until SIGTERM/SIGINT or finish."""
    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s logger %(levelname)s %(message)s")
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        print(f"logger: error: {exc}", file=sys.stderr)
        return 2
    stop = StopFlag()  # SIGTERM, SIGINT, SIGHUP; the orchestrator's loss
    try:
        run(cfg, stop)
    except (ConnectionError, LoggerFailed) as exc:
        print(f"logger: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        # the file could not be created or its head written (a read-only or full runs directory)
        print(f"logger: error: {exc.filename or cfg.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    if stop.orphaned:
        exit_orphaned(f"logger: error: {stop.reason}: {cfg.out} finished")
    return 0
