"""The rig across three machines: Linux network namespaces joined by a bridge (bench/netns.py).

``hub`` runs the router and ``scenario run`` with the logger and the viz; ``ctl`` runs the controller and
``veh`` the vehicle and the mocap, each started by its ``rig agent`` (rigcore/agent.py) from the run's
offer. Everything crosses real veth links to 10.231.0.1:7447; nothing listens outside the namespaces.
A lockstep run across them equals ``rig sim`` (which the single-host run equals to 1e-9,
tests/test_rig.py) to 1e-9, also on the secured bus (TLS, mutual, user/password, access control); a
realtime run passes. Skipped, with the reason, where namespaces cannot be made.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from bench import netns
from rigcore import msgs
from rigcore.config import load_rig_config
from rigcore.runner import run_scenario
from rigcore.scenario import load_scenario

REPO = netns.REPO
SHORT = str(REPO / "tests" / "data" / "short_reverse.toml")
LAB_SECURE = REPO / "rig_config" / "lab_secure.toml"
PORT = 7447


@pytest.fixture(scope="module")
def lab():
    try:
        with netns.lab() as made:
            yield made
    except netns.Unavailable as exc:
        pytest.skip(f"network namespaces: {exc}")


def _truth(mcap_path: Path) -> np.ndarray:
    from rigcore.mcap_io import read_messages

    return np.array([(m.stamp_ns, m.x3_m, m.y3_m, m.theta3_rad, m.beta3_rad, m.beta2_rad)
                     for r in read_messages(mcap_path) if isinstance(m := r.message, msgs.PlantTruth)])


def _across(lab, tmp_path: Path, run_args: list[str], bus_args: list[str], scheme: str = "tcp") -> dict:
    """One ``scenario run`` across the three namespaces; its exit code, summary, run dir and the agents'."""
    endpoint = f"{scheme}/{netns.HUB_IP}:{PORT}"
    topo = tmp_path / "topology.toml"
    topo.write_text(netns.TOPOLOGY)
    procs: list[subprocess.Popen] = []
    out: list[str] = []
    try:
        router = lab.popen("hub", [netns.PY, "-m", "rigcore.cli.rig", "router", endpoint, *bus_args], tmp_path,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        procs.append(router)
        netns.wait_line(router, r"listening on", 30, out)
        agents = {}
        for host in ("ctl", "veh"):
            agents[host] = lab.popen(host, [netns.PY, "-m", "rigcore.cli.rig", "agent", "--host", host, "--connect",
                                            endpoint, "--once", "--runs-root", str(tmp_path / host), *bus_args],
                                     tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            procs.append(agents[host])
            netns.wait_line(agents[host], r"waiting for runs", 30, out)
        run = subprocess.run(lab.argv("hub", [netns.PY, "-m", "rigcore.cli.scenario", "run", SHORT, "--connect",
                                              endpoint, "--topology", str(topo), "--quiet", *bus_args, *run_args]),
                             cwd=tmp_path, capture_output=True, text=True, timeout=240,
                             env=dict(__import__("os").environ, PYTHONPATH=str(REPO)))
        codes = {h: a.wait(30) for h, a in agents.items()}
    finally:
        for p in procs:
            netns.stop(p)
    assert run.stdout.strip(), run.stderr
    run_dir = Path(run.stdout.strip().splitlines()[-1])
    return {"code": run.returncode, "summary": json.loads((run_dir / "summary.json").read_text()),
            "run_dir": run_dir, "agents": codes, "stderr": run.stderr,
            "agent_logs": {h: sorted((tmp_path / h).rglob("*.log")) for h in ("ctl", "veh")}}


def _equals_rig_sim(run_dir: Path, config: Path | None = None) -> None:
    direct = run_scenario(load_scenario(SHORT), load_rig_config(config))
    got = _truth(run_dir / "run.mcap")
    assert len(got) > 500 and got.shape == direct.rec[:, :6].shape
    assert np.max(np.abs(got[:, 0] / 1e9 - direct.rec[:, 0])) <= 1e-9
    assert np.max(np.abs(got[:, 1:] - direct.rec[:, 1:6])) <= 1e-9


def test_a_lockstep_run_across_three_hosts_equals_rig_sim(lab, tmp_path):
    r = _across(lab, tmp_path, [], [])
    s = r["summary"]
    assert r["code"] == 0 and s["passed"] and s["status"] == "goal", (s, r["stderr"])
    assert s["hosts"] == {"hub": ["logger", "viz"], "ctl": ["controller"], "veh": ["vehicle", "mocap"]}
    # each agent started its host's processes, which ended with the run (not as orphans)
    assert r["agents"] == {"ctl": 0, "veh": 0}
    assert [p.name for p in r["agent_logs"]["ctl"]] == ["controller.log"]
    assert [p.name for p in r["agent_logs"]["veh"]] == ["mocap.log", "vehicle.log"]
    # the hub ran no controller: its logs are the logger's and the viz's
    assert sorted(p.name for p in (r["run_dir"] / "logs").iterdir()) == ["logger.log", "viz.log"]
    _equals_rig_sim(r["run_dir"])


def test_a_lockstep_run_across_three_hosts_on_the_secured_bus_equals_rig_sim(lab, tmp_path):
    from rigcore.cli.rig import main as rig_main

    certs = tmp_path / "certs"
    assert rig_main(["certs", str(certs), "--host", netns.HUB_IP]) == 0
    bus = ["--config", str(LAB_SECURE), "--set", f"bus.security.certs_dir={json.dumps(str(certs))}"]
    r = _across(lab, tmp_path, [], bus, scheme="tls")
    s = r["summary"]
    assert r["code"] == 0 and s["passed"] and s["status"] == "goal", (s, r["stderr"])
    assert r["agents"] == {"ctl": 0, "veh": 0}
    _equals_rig_sim(r["run_dir"], LAB_SECURE)


def test_a_realtime_run_across_three_hosts_passes(lab, tmp_path):
    r = _across(lab, tmp_path, ["--clock", "realtime"], [])
    s = r["summary"]
    assert r["code"] == 0 and s["passed"] and s["status"] == "goal", (s, r["stderr"])
    assert r["agents"] == {"ctl": 0, "veh": 0}
