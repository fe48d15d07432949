"""The logger service over real Zenoh sessions on loopback, reading its MCAP files back.

In-process tests call ``services.logger.service.run`` in a thread; the crash tests run
``python -m services.logger`` as a subprocess in its own process group and signal it by PID.
Synchronisation is by liveliness and by the logger's status counters, never by sleeping.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from rigcore import bus, mcap_io, msgs
from rigcore.config import DEFAULT_CONFIG, REPO_ROOT
from rigcore.keys import Keys
from services.logger import service as logger

SCENARIO_FILE = REPO_ROOT / "scenarios" / "straight_reverse.toml"
TIMEOUT_S = 5.0


@pytest.fixture
def client(endpoint):
    """The test's own client session (publishes the rig's traffic)."""
    s = bus.open_session(bus.BusConfig(rig_id="t", connect=[endpoint]))
    yield s
    s.close()


@dataclass
class LoggerThread:
    """``logger.run`` in a thread."""

    cfg: logger.LoggerConfig
    stop: threading.Event = field(default_factory=threading.Event)
    result: dict = field(default_factory=dict)
    error: list = field(default_factory=list)
    thread: threading.Thread | None = None

    def start(self) -> LoggerThread:
        def target() -> None:
            try:
                self.result.update(logger.run(self.cfg, self.stop))
            except BaseException as exc:
                self.error.append(exc)

        self.thread = threading.Thread(target=target, name="logger-under-test")
        self.thread.start()
        return self

    def join(self) -> dict:
        self.thread.join(TIMEOUT_S)
        assert not self.thread.is_alive(), "logger did not finish"
        if self.error:
            raise self.error[0]
        return self.result


@pytest.fixture
def start_logger(endpoint, client, tmp_path):
    """Start an in-process logger for rig ``t`` and wait for its liveliness token."""
    started: list[LoggerThread] = []

    def start(**info) -> LoggerThread:
        # Quick status and flushes, so tests wait milliseconds for counters.
        fast = logger.LoggerSettings(status_period_s=0.05, flush_period_s=0.05)
        cfg = logger.LoggerConfig(out=str(tmp_path / "run.mcap"), bus=bus.BusConfig(rig_id="t", connect=[endpoint]),
                                  settings=fast, info=logger.RunInfo(**info))
        lt = LoggerThread(cfg).start()
        started.append(lt)
        bus.wait_alive(client, Keys("t"), ["logger"], TIMEOUT_S)
        return lt

    yield start
    for lt in started:
        lt.stop.set()
        lt.thread.join(TIMEOUT_S)


def status_when(session: zenoh.Session, pred) -> bus.Expectation:
    """Expect a logger status satisfying ``pred`` (declare before publishing)."""
    return bus.expect(session, Keys("t").status("logger"), msgs.ServiceStatus, pred)


def all_received(n: int):
    """The logger has dequeued all ``n`` test messages.

    It also records its own status messages; status ``seq`` k follows at most k of them, so
    ``received >= n + seq`` implies every one of the ``n`` others arrived.
    """
    return lambda m: m.state == "recording" and m.counters["received"] >= n + m.seq


# --- messages of several types -------------------------------------------------------------------


def tick(i: int, seq: int | None = None) -> msgs.ClockTick:
    return msgs.ClockTick(stamp_ns=10_000_000 * i, seq=i if seq is None else seq, tick=i)


def frame(i: int) -> msgs.MocapFrame:
    bodies = [msgs.BodyPose(name="trailer", tracked=True, x_m=0.01 * i, y_m=-0.5, theta_rad=0.1),
              msgs.BodyPose(name="truck", tracked=False, x_m=None, y_m=None, theta_rad=None)]
    return msgs.MocapFrame(stamp_ns=10_000_000 * i + 1, seq=i, source="sim", frame_number=i, source_stamp_us=10_000 * i,
                           recv_stamp_ns=10_000_000 * i + 2, bodies=bodies)


def telemetry(i: int) -> msgs.VehicleTelemetry:
    return msgs.VehicleTelemetry(stamp_ns=10_000_000 * i + 3, seq=i, beta3_rad=0.2, beta2_rad=-0.1, alpha_rad=0.05,
                                 v_mps=-0.2, cmd_seq=i - 1)


def truth(i: int) -> msgs.PlantTruth:
    return msgs.PlantTruth(stamp_ns=10_000_000 * i + 4, seq=i, x3_m=-0.002 * i, y3_m=0.05, theta3_rad=0.0,
                           beta3_rad=0.3, beta2_rad=0.1, alpha_rad=0.0, v_mps=-0.2)


def event(i: int) -> msgs.RunEvent:
    return msgs.RunEvent(stamp_ns=10_000_000 * i + 5, seq=i, source="controller", kind="mode", detail=f"e{i}")


def traffic(keys: Keys) -> dict[str, tuple[type[msgs.Msg], object]]:
    return {
        keys.clock_tick: (msgs.ClockTick, tick),
        keys.mocap_frame: (msgs.MocapFrame, frame),
        keys.vehicle_telemetry: (msgs.VehicleTelemetry, telemetry),
        keys.vehicle_truth: (msgs.PlantTruth, truth),
        keys.event("controller"): (msgs.RunEvent, event),
    }


def publishers(session: zenoh.Session, specs: dict) -> dict[str, bus.Publisher]:
    pubs = {key: bus.Publisher(session, key, cls) for key, (cls, _) in specs.items()}
    for p in pubs.values():
        p.wait_matched(TIMEOUT_S)
    return pubs


def by_topic(records) -> dict[str, list[mcap_io.Record]]:
    out = defaultdict(list)
    for r in records:
        out[r.topic].append(r)
    return out


def test_records_every_message_with_channels_metadata_and_attachments(start_logger, client):
    keys = Keys("t")
    lt = start_logger(scenario="straight_reverse", scenario_file=str(SCENARIO_FILE), config_file=str(DEFAULT_CONFIG),
                      config_json='{"version": 1}', overrides=["drive.speed_mps=0.3"], seed=7, clock="lockstep")
    specs = traffic(keys)
    pubs = publishers(client, specs)
    n = 200
    sent = defaultdict(list)
    with status_when(client, all_received(n * len(specs))) as exp:
        for i in range(n):
            for key, (_, make) in specs.items():
                msg = make(i)
                pubs[key].put(msg)
                sent[key].append(msg)
        exp.wait(TIMEOUT_S)
    lt.stop.set()
    counters = lt.join()
    assert counters["recorded"] >= n * len(specs)
    assert counters["drops"] == counters["decode_errors"] == counters["unknown_keys"] == 0

    out = lt.cfg.out
    summary = mcap_io.read_summary(out)
    assert summary is not None, "SIGTERM-style stop must leave a finished file"
    for key, (cls, _) in specs.items():
        assert summary[key].schema_name == msgs.schema_name(cls)
        assert summary[key].message_count == n
    assert summary[keys.status("logger")].schema_name == "rig.ServiceStatus.v1"

    stream = mcap_io.read_messages(out)
    got = by_topic(stream)
    assert stream.end.complete and stream.end.error == ""
    for key in specs:
        recs = got[key]
        assert [r.message for r in recs] == sent[key]
        assert all(r.publish_time_ns == r.message.stamp_ns for r in recs)
        assert all(r.schema_name == msgs.schema_name(type(r.message)) for r in recs)
        log_times = [r.log_time_ns for r in recs]
        assert log_times == sorted(log_times) and log_times[0] > 0

    meta = mcap_io.read_metadata(out)
    run = meta["run"]
    assert (run["scenario"], run["seed"], run["clock"], run["rig_id"]) == ("straight_reverse", "7", "lockstep", "t")
    assert run["config"] == '{"version": 1}' and json.loads(run["overrides"]) == ["drive.speed_mps=0.3"]
    git = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    head = git.stdout.strip()
    assert run["git_commit"] == (head or "unknown")
    versions = json.loads(run["versions"])
    for dist in ("python", "numpy", "eclipse-zenoh", "mcap", "rerun-sdk", "msgspec"):
        assert versions[dist][0].isdigit(), dist
    stats = meta["logger_stats"]
    assert stats["drops"] == "0" and int(stats["recorded"]) == counters["recorded"]
    assert json.loads(stats["per_key"])[keys.clock_tick]["recorded"] == n

    attachments = {a.name: a for a in mcap_io.read_attachments(out)}
    assert attachments["scenario/straight_reverse.toml"].data == SCENARIO_FILE.read_bytes()
    assert attachments["config/default.toml"].data == DEFAULT_CONFIG.read_bytes()
    assert attachments["config/default.toml"].media_type == "application/toml"


def test_a_seq_gap_counts_as_drops_and_a_restart_does_not(start_logger, client):
    keys = Keys("t")
    lt = start_logger()
    pub = bus.Publisher(client, keys.clock_tick, msgs.ClockTick)
    pub.wait_matched(TIMEOUT_S)
    seqs = [3, 4, 5, 8, 9, 12, 0, 1]  # joined late at 3 (not a drop), lost 6-7 and 10-11, restarted at 0
    with status_when(client, all_received(len(seqs))) as exp:
        for i, seq in enumerate(seqs):
            pub.put(tick(i, seq))
        status = exp.wait(TIMEOUT_S)
    assert status.counters["drops"] == 4
    assert status.counters["seq_resets"] == 1
    lt.stop.set()
    lt.join()
    per_key = json.loads(mcap_io.read_metadata(lt.cfg.out)["logger_stats"]["per_key"])[keys.clock_tick]
    assert per_key["first_recv_ns"] <= per_key.pop("last_write_ns") and per_key.pop("first_recv_ns") > 0
    assert per_key == {"schema": "rig.ClockTick.v1", "recorded": len(seqs), "drops": 4, "decode_errors": 0,
                       "seq_resets": 1, "first_seq": 3, "last_seq": 1}


def test_garbage_and_unknown_keys_are_counted_not_fatal(start_logger, client):
    keys = Keys("t")
    lt = start_logger()
    pub = bus.Publisher(client, keys.clock_tick, msgs.ClockTick)
    extra = bus.Publisher(client, "rig/t/newservice/thing", msgs.RunEvent)  # unlisted key, known schema
    pub.wait_matched(TIMEOUT_S)
    with status_when(client, all_received(6)) as exp:
        client.put(keys.mocap_frame, b"\x00\x01 definitely not JSON")
        client.put(keys.vehicle_telemetry, b'{"stamp_ns": 1, "seq": 0}')
        client.put(keys.controller_state, msgs.encode(tick(0)), encoding=bus.encoding_for(msgs.ClockTick))
        client.put("rig/t/mystery/key", b"whatever")
        extra.put(event(0))
        pub.put(tick(0))
        status = exp.wait(TIMEOUT_S)
    assert status.counters["decode_errors"] == 3
    assert status.counters["unknown_keys"] == 1
    lt.stop.set()
    lt.join()
    got = by_topic(mcap_io.read_messages(lt.cfg.out))
    assert [r.message for r in got[keys.clock_tick]] == [tick(0)]
    assert [r.message for r in got["rig/t/newservice/thing"]] == [event(0)]
    assert keys.mocap_frame not in got and "rig/t/mystery/key" not in got
    stats = mcap_io.read_metadata(lt.cfg.out)["logger_stats"]
    assert stats["decode_errors"] == "3"
    assert "rig/t/controller/state" in stats["last_decode_error"] and "rig.ClockTick.v1" in stats["last_decode_error"]


def test_finish_command_completes_the_file_and_reports_finished(start_logger, client):
    keys = Keys("t")
    lt = start_logger()
    ticks = bus.Publisher(client, keys.clock_tick, msgs.ClockTick)
    control = bus.Publisher(client, keys.run_control, msgs.RunControl)
    control.wait_matched(TIMEOUT_S)
    gone = threading.Event()
    watcher = bus.watch_alive(client, keys, lambda service, up: service == "logger" and not up and gone.set())
    with status_when(client, lambda m: m.state == "finished") as exp:
        for i in range(50):
            ticks.put(tick(i))
        control.put(msgs.RunControl(stamp_ns=1, seq=0, command="finish"))
        finished = exp.wait(TIMEOUT_S)
    counters = lt.join()  # returns without the test setting stop
    assert finished.counters["recorded"] == counters["recorded"] >= 51
    assert gone.wait(TIMEOUT_S), "the token goes once the file is complete"
    watcher.undeclare()
    stream = mcap_io.read_messages(lt.cfg.out)
    got = by_topic(stream)
    assert stream.end.complete
    assert len(got[keys.clock_tick]) == 50
    assert [r.message.command for r in got[keys.run_control]] == ["finish"]
    assert "logger_stats" in mcap_io.read_metadata(lt.cfg.out)


# --- the process: CLI, SIGTERM, kill -9 ----------------------------------------------------------


def logger_argv(out: Path, endpoint: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "services.logger", "--out", str(out), "--rig-id", "t", "--connect", endpoint,
            "--scenario", "straight_reverse", "--seed", "3", "--clock", "lockstep",
            "--set", "services.logger.status_period_s=0.05", "--set", "services.logger.flush_period_s=0.05", *extra]


@pytest.fixture
def logger_process(endpoint, client, tmp_path):
    """Start ``python -m services.logger`` (own process group) and wait for its token."""
    procs: list[subprocess.Popen] = []

    def start() -> tuple[subprocess.Popen, Path]:
        out = tmp_path / "proc.mcap"
        log = open(tmp_path / "logger.log", "wb")
        proc = subprocess.Popen(logger_argv(out, endpoint), stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, cwd=REPO_ROOT, start_new_session=True)
        log.close()
        procs.append(proc)
        try:
            bus.wait_alive(client, Keys("t"), ["logger"], 15)
        except TimeoutError:
            raise AssertionError((tmp_path / "logger.log").read_text()) from None
        return proc, out

    yield start
    for proc in procs:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()


def test_sigterm_finishes_the_file(logger_process, client):
    keys = Keys("t")
    proc, out = logger_process()
    pub = bus.Publisher(client, keys.clock_tick, msgs.ClockTick)
    pub.wait_matched(TIMEOUT_S)
    n = 500
    with status_when(client, all_received(n)) as exp:
        for i in range(n):
            pub.put(tick(i))
        exp.wait(TIMEOUT_S)
    os.kill(proc.pid, signal.SIGTERM)
    assert proc.wait(TIMEOUT_S) == 0
    summary = mcap_io.read_summary(out)
    assert summary is not None and summary[keys.clock_tick].message_count == n
    meta = mcap_io.read_metadata(out)
    assert meta["run"]["scenario"] == "straight_reverse" and meta["run"]["seed"] == "3"
    assert meta["logger_stats"]["drops"] == "0"
    assert {a.name for a in mcap_io.read_attachments(out)} == {"scenario/straight_reverse.toml", "config/default.toml"}


def test_kill_9_leaves_a_file_readable_up_to_the_kill(logger_process, client):
    keys = Keys("t")
    proc, out = logger_process()
    pub = bus.Publisher(client, keys.clock_tick, msgs.ClockTick)
    pub.wait_matched(TIMEOUT_S)
    n = 1000
    # flushed counts the logger's own status messages too: as in all_received, ``>= n + seq``
    # means every one of the n ticks is in the file as far as the operating system is concerned.
    with status_when(client, lambda m: m.counters["flushed"] >= n + m.seq) as exp:
        for i in range(n):
            pub.put(tick(i))
        exp.wait(TIMEOUT_S)
    for i in range(n, 2 * n):
        pub.put(tick(i))
    os.kill(proc.pid, signal.SIGKILL)  # mid-stream: the second thousand is still arriving
    proc.wait(TIMEOUT_S)

    assert mcap_io.read_summary(out) is None
    stream = mcap_io.read_messages(out)
    seqs = [r.message.seq for r in stream if r.topic == keys.clock_tick]
    assert seqs == list(range(len(seqs))), "a cut file holds a prefix of what was received, in order"
    assert n <= len(seqs) <= 2 * n
    assert not stream.end.complete and "EndOfFile" in stream.end.error
    assert stream.end.good_bytes <= stream.end.file_bytes
    assert mcap_io.read_metadata(out)["run"]["scenario"] == "straight_reverse"
    assert {a.name for a in mcap_io.read_attachments(out)} == {"scenario/straight_reverse.toml", "config/default.toml"}


def test_bad_config_fails_before_any_io(tmp_path, capsys):
    out = tmp_path / "never.mcap"
    code = logger.main(["--out", str(out), "--set", "services.logger.flush_period_s=-1"])
    assert code == 2
    assert "--set services.logger.flush_period_s=-1: -1 is outside [0.05, 60] s" in capsys.readouterr().err
    assert not out.exists()
    code = logger.main(["--out", str(out), "--set", "services.logger.chunk_size=5"])
    assert code == 2 and not out.exists()
    assert "--set services.logger.chunk_size=5: unknown key; did you mean chunk_size_bytes?" in capsys.readouterr().err


def test_missing_router_is_an_error_naming_the_endpoint(tmp_path, capsys):
    out = tmp_path / "never.mcap"
    ep = bus.loopback_endpoint(bus.free_tcp_port())
    assert logger.main(["--out", str(out), "--connect", ep]) == 2
    assert ep in capsys.readouterr().err
    assert not out.exists()


def test_an_unwritable_output_is_an_error_not_a_hang(endpoint, capsys):
    """/dev/full fails the first flush (ENOSPC): the logger reports it in one line and exits 2."""
    code = logger.main(["--out", "/dev/full", "--connect", endpoint, "--rig-id", "t"])
    assert code == 2
    assert capsys.readouterr().err.strip().splitlines() == ["logger: error: /dev/full: No space left on device"]


# --- a real filesystem that fills up or cannot be written ------------------------------------------


def run_logger_until_exit(endpoint: str, client, out: Path, log_path: Path) -> tuple[int, list[msgs.ServiceStatus]]:
    """``python -m services.logger`` writing ``out`` fed mocap frames until it exits; its code and statuses."""
    keys = Keys("t")
    statuses: list[msgs.ServiceStatus] = []
    sub = client.declare_subscriber(keys.status("logger"),
                                    lambda s: statuses.append(msgs.decode(msgs.ServiceStatus, s.payload.to_bytes())))
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen(logger_argv(out, endpoint), stdout=subprocess.DEVNULL, stderr=log_file,
                                stdin=subprocess.DEVNULL, cwd=REPO_ROOT, start_new_session=True)
    try:
        bus.wait_alive(client, keys, ["logger"], 15)
        pub = bus.Publisher(client, keys.mocap_frame, msgs.MocapFrame)
        i = 0
        # frames until the disk is full and the logger gives up (a bound, should it never)
        while proc.poll() is None and i < 2_000_000:
            pub.put(frame(i))
            i += 1
        code = proc.wait(TIMEOUT_S)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
        sub.undeclare()
    return code, statuses


def test_a_full_disk_ends_the_logger_with_one_line_and_a_readable_file(endpoint, client, tmp_path, tmpfs):
    with tmpfs(tmp_path / "fs", 192) as fs:
        out = fs / "run.mcap"
        code, statuses = run_logger_until_exit(endpoint, client, out, tmp_path / "logger.log")
        err = (tmp_path / "logger.log").read_text()
        assert code == 2, err
        assert err.strip().splitlines()[-1] == f"logger: error: {out}: No space left on device"
        assert "Traceback" not in err
        assert statuses[-1].state == "failed"
        # the file reads as one cut at its last flush: every frame flushed before the disk was full is in it
        stream = mcap_io.read_messages(out)
        seqs = [r.message.seq for r in stream if r.topic == Keys("t").mocap_frame]
        assert not stream.end.complete and "EndOfFile" in stream.end.error
        assert seqs == list(range(len(seqs)))
        flushed = max(s.counters["flushed"] for s in statuses if s.state == "recording")
        own = sum(1 for r in mcap_io.read_messages(out) if r.topic != Keys("t").mocap_frame)
        assert len(seqs) + own >= flushed > 1000
        # cut back to a record boundary: no half record at its end (the report's reader frames every record)
        from rigcore.report.reader import read_recording

        assert read_recording(out, {}).end.good_bytes == out.stat().st_size


def test_a_read_only_directory_is_one_line_before_anything_is_recorded(endpoint, tmp_path, capsys, tmpfs):
    with tmpfs(tmp_path / "ro", 64, read_only=True) as ro:
        out = ro / "run.mcap"
        code = logger.main(["--out", str(out), "--connect", endpoint, "--rig-id", "t"])
        assert code == 2
        assert capsys.readouterr().err.strip().splitlines() == [f"logger: error: {out}: Read-only file system"]
        assert not out.exists()


def _write_chunked(out, writer_cls, chunks: int) -> None:
    """``chunks`` flushes of three messages each, on two channels, with RunWriter's options."""
    w = writer_cls(out)
    for i in range(chunks):
        for k in range(3):
            msg = msgs.ServiceStatus(stamp_ns=(3 * i + k) * 1_000_000, seq=3 * i + k, service="logger",
                                     state="running")
            w.write_message(f"rig/t/{'a' if k else 'b'}/status", msg, log_time_ns=(3 * i + k) * 1_000)
        w.flush()
    w.finish()


def test_packed_chunk_indexes_write_the_same_file_and_stay_small(tmp_path):
    """The packed index list is byte for byte what mcap's own list writes, and a long run's index
    costs tens of bytes a chunk, not the ~500 of mcap's objects (7 MB an hour at four flushes a second)."""
    import tracemalloc

    class UnpackedWriter(mcap_io.RunWriter):
        def __init__(self, out):
            super().__init__(out)
            self._writer._Writer__chunk_indices = []

    _write_chunked(tmp_path / "packed.mcap", mcap_io.RunWriter, 200)
    _write_chunked(tmp_path / "unpacked.mcap", UnpackedWriter, 200)
    assert (tmp_path / "packed.mcap").read_bytes() == (tmp_path / "unpacked.mcap").read_bytes()
    stream = mcap_io.read_messages(tmp_path / "packed.mcap")
    assert sum(1 for _ in stream) == 600 and stream.end.complete

    def index_growth(writer_cls, chunks):
        w = writer_cls(tmp_path / f"{writer_cls.__name__}.mcap")
        msg = msgs.ServiceStatus(stamp_ns=1, seq=1, service="logger", state="running")
        w.write_message("rig/t/a/status", msg, 1)
        w.flush()
        tracemalloc.start()
        before = tracemalloc.get_traced_memory()[0]
        for i in range(chunks):
            w.write_message("rig/t/a/status", msg, i + 2)
            w.flush()
        grown = tracemalloc.get_traced_memory()[0] - before
        tracemalloc.stop()
        w.finish()
        return grown / chunks

    packed, unpacked = index_growth(mcap_io.RunWriter, 2000), index_growth(UnpackedWriter, 2000)
    assert packed < 120, packed
    assert unpacked > 3 * packed, (packed, unpacked)
