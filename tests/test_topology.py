"""Topology files (rigcore/topology.py) and the agent's checks of an offer (rigcore/agent.py): what a wrong
file or a hostile offer gets is one error naming the part. The runs themselves: tests/test_multihost.py."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from rigcore import msgs
from rigcore.agent import OfferRefused, check_offer, config_from_args, parser as agent_parser, prepare
from rigcore.config import ConfigError, REPO_ROOT
from rigcore.orchestrator import RunOptions, run
from rigcore.topology import PROCESSES, load_topology

GOOD = """version = 1
orchestrator = "hub"
[processes]
logger = { host = "hub" }
viz = { host = "hub" }
controller = { host = "ctl" }
vehicle = { host = "veh", backend = "sim" }
mocap = { host = "veh" }
"""


def _write(tmp_path, text):
    p = tmp_path / "topology.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("name", ["topology.toml", "topology_lab.toml", "topology_compose.toml"])
def test_the_shipped_topologies_load(name):
    path, topo = load_topology(REPO_ROOT / "rig_config" / name)
    assert set(topo.processes) == set(PROCESSES) and topo.hosts()[0] == topo.orchestrator
    assert set(topo.on(topo.orchestrator)) >= {"logger", "viz"}


def test_a_topology_names_its_hosts_and_remote_processes(tmp_path):
    _, topo = load_topology(_write(tmp_path, GOOD))
    assert topo.hosts() == ["hub", "veh", "ctl"]
    assert topo.remote() == ["vehicle", "mocap", "controller"] and topo.on("veh") == ["vehicle", "mocap"]


@pytest.mark.parametrize("change, says", [
    (('logger = { host = "hub" }', 'logger = { host = "ctl" }'), "processes.logger.host: 'ctl': the logger writes"),
    (('viz = { host = "hub" }\n', ''), "missing viz"),
    (('[processes]', '[processes]\nplanner = { host = "hub" }'), "unknown planner"),
    (('controller = { host = "ctl" }', 'controller = { host = "Ctl Box" }'), "processes.controller.host"),
    (('backend = "sim"', 'backend = "tcp"'), "processes.vehicle.backend: 'tcp'"),
    (('mocap = { host = "veh" }', 'mocap = { host = "veh", backend = "replay" }'), "replay:FILE.mcap"),
    (('controller = { host = "ctl" }', 'controller = { host = "ctl", backend = "sim" }'), "has no backends"),
    (('mocap = { host = "veh" }', 'mocap = { host = "veh", set = ["services.vehicle.deadman_ms=5"] }'),
     "services.mocap.KEY=VALUE"),
    (('orchestrator = "hub"', 'orchestrator = "../x"'), "orchestrator: '../x'"),
    (('version = 1', 'version = 2'), "version: 2"),
    (('[processes]', 'hosts = 3\n[processes]'), "hosts"),
])
def test_a_wrong_topology_is_one_error_naming_the_field(tmp_path, change, says):
    p = _write(tmp_path, GOOD.replace(*change))
    with pytest.raises(ConfigError, match=None) as err:
        load_topology(p)
    assert str(p) in str(err.value) and says in str(err.value), str(err.value)


def test_a_process_setting_that_the_config_refuses_stops_the_run_before_anything_starts(tmp_path):
    p = _write(tmp_path, GOOD.replace('controller = { host = "ctl" }',
                                      'controller = { host = "ctl", set = ["services.controller.stale_mocap_ms=nan"] }'))
    with pytest.raises(ConfigError, match="processes.controller.set: .*stale_mocap_ms"):
        run(RunOptions(scenario="straight_reverse", topology=str(p), runs_root=tmp_path / "runs", progress=False))
    assert not (tmp_path / "runs").exists()


def test_an_emulated_device_on_another_host_is_refused(tmp_path):
    p = _write(tmp_path, GOOD)
    with pytest.raises(ConfigError, match="the vehicle runs on host 'veh'.*--lab"):
        run(RunOptions(scenario="straight_reverse", topology=str(p), vehicle="nxt", runs_root=tmp_path / "runs",
                       progress=False))


def test_a_host_without_an_agent_is_named_at_once(tmp_path, endpoint):
    """No agent of ``ctl`` or ``veh`` on the router: the run stops before its services start, naming the
    hosts and the command to start there (not after the 120 s readiness timeout)."""
    import json
    import time

    p = _write(tmp_path, GOOD)
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match=r"no agent of host ctl, veh on the router .*rig agent --host ctl"):
        run(RunOptions(scenario="straight_reverse", topology=str(p), connect=endpoint, runs_root=tmp_path / "runs",
                       progress=False))
    assert time.monotonic() - t0 < 60
    (run_dir,) = (tmp_path / "runs").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "error" and "no agent of host" in summary["detail"]


# -- the agent's checks ---------------------------------------------------------------------------------

def _offer(**kw) -> msgs.RunOffer:
    base = dict(stamp_ns=0, seq=0, run_id="r1", scenario_toml=(REPO_ROOT / "scenarios" / "straight_reverse.toml").read_text(),
                config_toml=(REPO_ROOT / "rig_config" / "default.toml").read_text(),
                processes=[msgs.OfferedProcess(name="controller", host="ctl", argv=["--clock", "lockstep"])])
    base.update(kw)
    return msgs.RunOffer(**base)


def _proc(name="controller", host="ctl", argv=("--clock", "lockstep")):
    return [msgs.OfferedProcess(name=name, host=host, argv=list(argv))]


@pytest.mark.parametrize("offer, says", [
    (_offer(run_id="r2"), "of run 'r2', not of 'r1'"),
    (_offer(processes=_proc(name="logger")), "process 'logger': an agent starts only"),
    (_offer(processes=_proc(argv=("--out", "/etc/passwd"))), "argument '--out'"),
    (_offer(processes=_proc(argv=("--scenario", "/tmp/x.toml"))), "argument '--scenario'"),
    (_offer(processes=_proc(argv=("--set",))), "option/value pairs"),
    (_offer(processes=_proc(argv=("--set", "a=b\x00"))), "not a plain argument"),
    (_offer(processes=_proc() + _proc()), "offered twice"),
    (_offer(scenario_toml="x" * (16 * 2**20 + 1)), "over 16777216 bytes"),
])
def test_a_hostile_offer_is_refused_naming_the_part(offer, says):
    with pytest.raises(OfferRefused, match=None) as err:
        check_offer(offer, "r1", "ctl")
    assert says in str(err.value), str(err.value)


def test_an_offer_for_other_hosts_starts_nothing_here():
    assert check_offer(_offer(), "r1", "veh") == []
    assert [p.name for p in check_offer(_offer(), "r1", "ctl")] == ["controller"]


def test_an_offer_whose_files_or_settings_do_not_decode_is_refused_before_anything_starts(tmp_path):
    cfg = config_from_args(agent_parser().parse_args(["--host", "ctl", "--runs-root", str(tmp_path)]))
    bad = _offer(config_toml="[vehicle\n")
    with pytest.raises(ConfigError, match="the offer's rig_config.toml: not valid TOML"):
        prepare(bad, check_offer(bad, "r1", "ctl"), cfg)
    nan = _offer(processes=_proc(argv=("--set", "services.controller.stale_mocap_ms=nan")))
    with pytest.raises(OfferRefused, match="process controller: .*stale_mocap_ms"):
        prepare(nan, check_offer(nan, "r1", "ctl"), cfg)
    run_dir = prepare(_offer(), check_offer(_offer(), "r1", "ctl"), cfg)
    assert run_dir == tmp_path / "agent-ctl" / "r1" and (run_dir / "scenario.toml").is_file()


@pytest.mark.parametrize("argv, says", [
    (["--host", "Bad Host"], "--host 'Bad Host'"),
    (["--host", "ctl", "--set", "vehicle.L1_m=2"], "an agent's setting is of one of its processes"),
    (["--host", "ctl", "--set", "services.logger.flush_period_s=1"], "an agent's setting"),
    (["--host", "ctl", "--set", "bus.security.tls=maybe"], "tls"),
    (["--host", "ctl", "--connect", "tcp/127.0.0.1:99999"], "port out of range"),
])
def test_agent_arguments_are_checked_before_anything_runs(argv, says):
    with pytest.raises(ConfigError, match=None) as err:
        config_from_args(agent_parser().parse_args(argv))
    assert says in str(err.value), str(err.value)


# -- agents on a router -----------------------------------------------------------------------------------

class AgentThread:
    """``rigcore.agent.run`` in a thread (its processes are real subprocesses), ready when its token is."""

    def __init__(self, endpoint: str, host: str, runs_root, *extra: str):
        import threading

        from rigcore import agent

        self.cfg = config_from_args(agent_parser().parse_args(
            ["--host", host, "--connect", endpoint, "--runs-root", str(runs_root), *extra]))
        self.stop, self.ready = threading.Event(), threading.Event()
        self.result, self.error = None, None

        def target():
            try:
                self.result = agent.run(self.cfg, self.stop, self.ready)
            except BaseException as exc:
                self.error = exc
                self.ready.set()

        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()
        assert self.ready.wait(30)

    def close(self):
        self.stop.set()
        self.thread.join(30)


def test_a_second_agent_of_a_host_is_refused(endpoint, tmp_path):
    first = AgentThread(endpoint, "ctl", tmp_path)
    try:
        assert first.error is None
        second = AgentThread(endpoint, "ctl", tmp_path)
        second.thread.join(10)
        assert isinstance(second.error, ConfigError) and "another agent of host 'ctl'" in str(second.error)
        other = AgentThread(endpoint, "veh", tmp_path)
        assert other.error is None
        other.close()
    finally:
        first.close()


def test_a_host_with_two_agents_is_refused_by_the_run(endpoint, tmp_path):
    """Two tokens of host ``ctl`` (agents started at the same moment): the run names them, starts nothing."""
    from rigcore import bus
    from rigcore.keys import Keys

    s = bus.open_session(bus.BusConfig(connect=[endpoint]))
    tokens = [s.liveliness().declare_token(Keys("rig0").agent_alive("ctl", i)) for i in ("a1", "b2")]
    veh = s.liveliness().declare_token(Keys("rig0").agent_alive("veh", "c3"))
    try:
        with pytest.raises(ConfigError, match="2 agents of host ctl on the router"):
            run(RunOptions(scenario="straight_reverse", topology=str(_write(tmp_path, GOOD)), connect=endpoint,
                           runs_root=tmp_path / "runs", progress=False))
    finally:
        for t in (*tokens, veh):
            t.undeclare()
        s.close()


def test_a_remote_process_that_exits_ends_the_run_at_once_with_its_line(endpoint, tmp_path):
    """The mocap of host ``veh`` replays a file that is not on that machine: it exits with 2, its agent
    says so, and the run stops with that line at once, not after the 120 s readiness timeout."""
    import time

    topo = _write(tmp_path, GOOD.replace('mocap = { host = "veh" }',
                                         f'mocap = {{ host = "veh", backend = "replay:{tmp_path / "gone.mcap"}" }}'))
    agents = [AgentThread(endpoint, h, tmp_path / "agents") for h in ("ctl", "veh")]
    try:
        t0 = time.monotonic()
        with pytest.raises(ConfigError, match=r"agent veh: mocap exited with 2: .*no such recording"):
            run(RunOptions(scenario="straight_reverse", topology=str(topo), connect=endpoint,
                           runs_root=tmp_path / "runs", progress=False))
        assert time.monotonic() - t0 < 60
    finally:
        for a in agents:
            a.close()
    assert all(a.error is None for a in agents)


def test_a_second_answer_to_the_offer_is_refused(endpoint, tmp_path):
    """On a plain bus something else answers the offer's query with its own offer: the agent refuses the
    run rather than take either, and the run stops with that line."""
    from rigcore import bus
    from rigcore.keys import Keys

    keys = Keys("rig0")
    forged = msgs.encode(_offer(run_id="x"))
    s = bus.open_session(bus.BusConfig(connect=[endpoint]))
    q = s.declare_queryable(keys.run_offer, lambda query: query.reply(keys.run_offer, forged))
    agents = [AgentThread(endpoint, h, tmp_path / "agents") for h in ("ctl", "veh")]
    try:
        # (an agent that asks before the orchestrator's queryable is there gets the forged answer alone,
        # and refuses it as another run's)
        with pytest.raises(ConfigError, match="refused: (2 answers to the offer's query|the offer is of run 'x')"):
            run(RunOptions(scenario="straight_reverse", topology=str(_write(tmp_path, GOOD)), connect=endpoint,
                           runs_root=tmp_path / "runs", progress=False))
    finally:
        for a in agents:
            a.close()
        q.undeclare()
        s.close()
    assert all(a.result.refused for a in agents) and not any(a.result.runs for a in agents)


def test_an_unwritable_runs_root_is_refused_when_the_agent_starts(endpoint, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    a = AgentThread(endpoint, "ctl", blocker / "runs")
    a.thread.join(10)
    assert isinstance(a.error, ConfigError) and "--runs-root" in str(a.error)


def test_an_agent_killed_mid_run_is_reported_and_its_process_ends_with_the_run(endpoint, tmp_path):
    """kill -9 of the agent of ``ctl`` while its controller drives: the controller, bound to the run,
    drives on and ends with the run; the summary names the lost agent, and nothing is left running."""
    import json
    import os
    import signal
    import subprocess
    import sys

    from bench import netns

    topo = _write(tmp_path, GOOD.replace('vehicle = { host = "veh", backend = "sim" }', 'vehicle = { host = "hub" }')
                  .replace('mocap = { host = "veh" }', 'mocap = { host = "hub" }'))
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    agent = subprocess.Popen([sys.executable, "-m", "rigcore.cli.rig", "agent", "--host", "ctl", "--connect", endpoint,
                              "--runs-root", str(tmp_path / "agents")], env=env, cwd=tmp_path,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    out: list[str] = []
    try:
        netns.wait_line(agent, "waiting for runs", 60, out)
        run_proc = subprocess.Popen([sys.executable, "-m", "rigcore.cli.scenario", "run", "straight_reverse",
                                     "--connect", endpoint, "--topology", str(topo), "--clock", "realtime",
                                     "--set", "services.viz.live=none", "--set", "path.waypoints_m=[[0, 0], [-1.5, 0]]"],
                                    env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                    start_new_session=True)
        run_out: list[str] = []
        netns.wait_line(run_proc, "armed, running", 120, run_out)
        os.killpg(agent.pid, signal.SIGKILL)
        agent.wait(10)
        # the agent's controller, now nobody's child, drives on
        orphans = [int(p) for p in subprocess.run(["pgrep", "-f", "services.controller .*agent-ctl"],
                                                  capture_output=True, text=True).stdout.split()]
        assert orphans
        run_proc.wait(120)
    finally:
        netns.stop(agent)
    text = "".join(run_out)
    run_dir = Path(text.strip().splitlines()[-1])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "goal" and summary["agents_lost"] == ["ctl"], summary
    assert "the agent of host ctl went during the run" in text
    # and ends with the run: its orchestrator's token went (bounded wait: a process that is not ours)
    import time

    def running(pid: int) -> bool:
        # a zombie has exited (its parent, now init, may not have reaped it yet)
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except (OSError, IndexError):
            return False

    deadline = time.monotonic() + 10.0
    while any(running(p) for p in orphans) and time.monotonic() < deadline:
        time.sleep(0.05)  # polling another process's exit, with a deadline
    assert not [p for p in orphans if running(p)]
