"""The orchestrator itself as a hostile environment treats it: a terminal that stops reading or goes,
an interrupt before the run got going, scenario and config files changed under it, a run without plant
truth, runs of several rigs on one router. (The run's --set reaching the emulated brick:
tests/test_emulated_lab.py.)"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from rigcore import msgs
from rigcore.config import ConfigError, load_rig_config
from rigcore.orchestrator import Progress, _check_copies
from rigcore.scenario import SCENARIO_DIR, load_scenario

REPO = Path(__file__).resolve().parent.parent


def _state(t_s: float) -> msgs.ControllerState:
    return msgs.ControllerState(stamp_ns=int(t_s * 1e9), seq=0, mode="RUNNING", tick=0, alpha_rad=0.0, v_mps=-0.2,
                                beta3_rad=0.0, beta2_rad=0.0, beta3d_rad=0.0, beta3e_rad=0.0, alpha_e_rad=0.0,
                                beta2e_rad=0.0, theta_e_rad=0.0, look_x_m=0.0, look_y_m=0.0, s_m=0.1,
                                path_length_m=1.0, tracking_error_m=0.01, leg=0, mocap_age_ms=1.0,
                                loop_lateness_ms=0.0, overruns=0, guard="")


def test_a_terminal_that_stops_reading_does_not_block_the_run():
    """A pipe nobody drains (64 KiB, then every write blocks): each update returns at once, what does
    not fit is dropped and counted, and close gives up after its timeout."""
    r, w = os.pipe()
    stream = os.fdopen(w, "w")
    try:
        p = Progress(True, stream)
        for i in range(20_000):  # about 2 MB of status lines against a 64 KiB pipe
            p.say(f"line {i} " + "x" * 90)
            p.update(_state(i * 0.01), force=True)
        assert p.dropped > 0 and p.failed is None
        p.close(timeout_s=0.05)
    finally:
        os.close(r)


class _Gone:
    """A stream whose reader went: every write is a BrokenPipeError."""

    def __init__(self):
        self.writes = 0

    def isatty(self) -> bool:
        return False

    def write(self, text: str) -> int:
        self.writes += 1
        raise BrokenPipeError(32, "Broken pipe")

    def flush(self) -> None:
        raise BrokenPipeError(32, "Broken pipe")


def test_a_closed_terminal_ends_the_output_not_the_run():
    stream = _Gone()
    p = Progress(True, stream)
    p.say("starting")
    for i in range(10):
        p.update(_state(i), force=True)
    p.close()
    assert p.failed is not None and "BrokenPipeError" in p.failed
    assert stream.writes == 1  # tried once; the output ended there


def test_copies_changed_under_the_run_are_refused_and_the_run_directory_goes(tmp_path):
    sc = load_scenario("straight_reverse")
    cfg = load_rig_config()
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    sc_copy, cfg_copy = run_dir / "scenario.toml", run_dir / "rig_config.toml"
    sc_copy.write_text((SCENARIO_DIR / "straight_reverse.toml").read_text())
    cfg_copy.write_text((REPO / "rig_config" / "default.toml").read_text())
    _check_copies(sc_copy, cfg_copy, sc, cfg, {}, {}, run_dir)  # the same: nothing said
    assert run_dir.is_dir()
    # an editor saved the scenario between the orchestrator's check and its copy
    sc_copy.write_text(sc_copy.read_text().replace("speed_mps = 0.2", "speed_mps = 0.6"))
    with pytest.raises(ConfigError, match="the scenario changed while the run was being set up"):
        _check_copies(sc_copy, cfg_copy, sc, cfg, {}, {}, run_dir)
    assert not run_dir.exists()


def _scenario(args: list[str], cwd: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-m", "rigcore.cli.scenario", "run", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _summary(cwd: Path) -> dict:
    (run_dir,) = (cwd / "runs").iterdir()
    return json.loads((run_dir / "summary.json").read_text())


def test_an_interrupt_before_the_run_started_leaves_an_aborted_summary(tmp_path):
    """Ctrl-C while the services start: they are stopped, exit 2, and the summary says aborted and
    why (it said 'incomplete', as if the orchestrator had been killed)."""
    proc = _scenario(["straight_reverse"], tmp_path)
    try:
        for line in proc.stderr:
            if ": starting " in line:
                break
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 2, err
    s = _summary(tmp_path)
    assert s["status"] == "aborted" and not s["passed"]
    assert "interrupted (SIGINT) before the run started" in s["detail"]


def test_runs_attached_to_one_router_keep_to_their_rigs(tmp_path):
    """The lab's router, hosted elsewhere (here: by the test): two runs attach with `--connect`, rigs
    benchA and benchB, at once. Each records its own rig's keys only, the same in every run, and
    reaches the goal: neither took the other's commands. A third run on benchA while the first drives
    is refused before it starts anything (two vehicles would share one rig's commands)."""
    from mcap.reader import make_reader

    from rigcore.bus import free_tcp_port, host_router, loopback_endpoint

    endpoint = loopback_endpoint(free_tcp_port())
    router = host_router(endpoint)
    short = str(REPO / "tests/data/short_reverse.toml")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "c").mkdir()
    try:
        # (the live views off: on one machine they would meet on one port; B drives a 1 m line, A a 3 m one
        # for 15 s: longer than C takes to start on a loaded machine, so C finds A's services there)
        quiet = ["--set", "services.viz.live=none", "--set", "path.waypoints_m=[[0, 0], [-1, 0]]"]
        a = _scenario([short, "--connect", endpoint, "--set", "bus.rig_id=benchA", "--clock", "realtime", *quiet,
                       "--set", "path.waypoints_m=[[0, 0], [-3, 0]]"],
                      tmp_path / "a")
        a_head = []
        for line in a.stderr:
            a_head.append(line)
            if "all services ready" in line:
                break
        b = _scenario([short, "--connect", endpoint, "--set", "bus.rig_id=benchB", *quiet], tmp_path / "b")
        c = _scenario([short, "--connect", endpoint, "--set", "bus.rig_id=benchA", *quiet], tmp_path / "c")
        _, c_err = c.communicate(timeout=120)
        a_out, a_err = a.communicate(timeout=240)
        a_err = "".join(a_head) + a_err
        b_out, b_err = b.communicate(timeout=240)
    finally:
        for p in (a, b, c):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
        router.close()
    assert c.returncode == 2 and f"rig 'benchA' on {endpoint} is in use (" in c_err, c_err
    assert "orchestrator/" in c_err and "vehicle" in c_err  # the holders named
    refused = _summary(tmp_path / "c")
    assert refused["status"] == "error" and "is in use" in refused["detail"] and not refused["passed"]
    for p, out, err, rig in ((a, a_out, a_err, "benchA"), (b, b_out, b_err, "benchB")):
        assert p.returncode == 0, err
        (run_dir,) = (tmp_path / rig[-1].lower() / "runs").iterdir()
        with open(run_dir / "run.mcap", "rb") as f:
            topics = {ch.topic for ch in make_reader(f).get_summary().channels.values()}
        assert topics and all(t.startswith(f"rig/{rig}/") for t in topics), topics
        assert f"rig {rig} on the router at {endpoint}" in err
