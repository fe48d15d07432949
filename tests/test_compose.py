"""docker-compose.yml is written from rig_config/topology_compose.toml and is valid (offline check with
Debian's docker-compose where it is installed); what it runs is the topology's (tests/test_multihost.py
runs such a topology across network namespaces)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from rigcore.cli.rig import main as rig_main
from rigcore.topology import compose_yaml, load_topology

REPO = Path(__file__).resolve().parent.parent
COMPOSE = REPO / "docker-compose.yml"


@pytest.mark.skipif(shutil.which("docker-compose") is None,
                    reason="docker-compose not installed (.ci/run installs Debian's package; no Docker engine needed)")
@pytest.mark.parametrize("profile", ["sim", "lab"])
def test_compose_file_validates(profile):
    out = subprocess.run(["docker-compose", "-f", str(COMPOSE), "--profile", profile, "config", "-q"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr


def test_the_committed_compose_file_is_what_the_topology_gives(capsys):
    path, topo = load_topology(REPO / "rig_config" / "topology_compose.toml")
    assert COMPOSE.read_text() == compose_yaml(topo, path)
    assert rig_main(["compose", "--check", str(COMPOSE)]) == 0


def test_a_compose_file_that_drifted_from_the_topology_is_found(tmp_path, capsys):
    drifted = tmp_path / "docker-compose.yml"
    drifted.write_text(COMPOSE.read_text().replace("agent-controller", "agent-ctl"))
    assert rig_main(["compose", "--check", str(drifted)]) == 1
    assert "rig compose --topology" in capsys.readouterr().err


def _services(text: str) -> dict[str, str]:
    """Each service's block of the compose file (two-space indented names under ``services:``)."""
    body = text.split("\nservices:\n", 1)[1]
    parts = re.split(r"^  ([a-z][a-z0-9-]*):\n", body, flags=re.M)
    return dict(zip(parts[1::2], parts[2::2]))


def test_every_host_of_the_topology_has_a_healthy_agent_before_the_orchestrator_starts():
    text = COMPOSE.read_text()
    services = _services(text)
    _, topo = load_topology(REPO / "rig_config" / "topology_compose.toml")
    others = [h for h in topo.hosts() if h != topo.orchestrator]
    for profile, orch in (("sim", "orchestrator"), ("lab", "lab-orchestrator")):
        in_profile = {n: b for n, b in services.items() if re.search(rf"profiles: \[.*\b{profile}\b", b)}
        assert orch in in_profile and "router" in in_profile
        for host in others:
            agents = [n for n, b in in_profile.items() if f'"--host", "{host}"' in b]
            assert len(agents) == 1, (profile, host, agents)
            block = in_profile[agents[0]]
            assert f'"rig", "alive", "agent/{host}"' in block and "restart: unless-stopped" in block
            assert re.search(rf"{agents[0]}:\n\s+condition: service_healthy", in_profile[orch])
        assert 'restart: "no"' in in_profile[orch]
        assert "--topology\", \"rig_config/topology_compose.toml\"" in in_profile[orch]
    # the lab's agents take the device and the QTM host from the environment
    assert "${RIG_NXT_DEVICE:-/dev/rfcomm0}:/dev/rfcomm0" in services["lab-agent-vehicle"]
    assert "${RIG_QTM_HOST:-}" in services["lab-agent-mocap"]
    # the sim profile simulates whatever the topology names for the lab; the lab profile drives the devices
    assert '"--vehicle", "sim", "--mocap", "sim"' in services["orchestrator"]
    assert '"--lab", "--vehicle", "nxt", "--mocap", "qtm"' in services["lab-orchestrator"]


def test_compose_names_never_clash_and_the_orchestrators_host_gets_its_devices():
    """Hosts ``veh`` and ``veh-lab``: each has its own agent in each profile (a lab variant named
    ``agent-veh-lab`` would have replaced the second host's agent). A vehicle on the orchestrator's host:
    the lab orchestrator gets the device."""
    from rigcore.config import REPO_ROOT
    from rigcore.topology import ProcessSpec, Topology

    topo = Topology(version=1, orchestrator="hub", processes={
        "logger": ProcessSpec(host="hub"), "viz": ProcessSpec(host="hub"), "vehicle": ProcessSpec(host="hub"),
        "mocap": ProcessSpec(host="veh"), "controller": ProcessSpec(host="veh-lab")})
    text = compose_yaml(topo, REPO_ROOT / "rig_config" / "t.toml")
    names = re.findall(r"^  ([a-z][a-z0-9-]*):$", text.split("\nservices:\n", 1)[1], flags=re.M)
    assert len(names) == len(set(names)), names
    assert {"agent-veh", "lab-agent-veh", "agent-veh-lab"} <= set(names)
    services = _services(text)
    assert "/dev/rfcomm0" in services["lab-orchestrator"] and "/dev/rfcomm0" not in services["orchestrator"]


def test_a_topology_outside_the_checkout_is_refused(tmp_path, capsys):
    (tmp_path / "t.toml").write_text((REPO / "rig_config" / "topology_compose.toml").read_text())
    assert rig_main(["compose", "--topology", str(tmp_path / "t.toml")]) == 2
    assert "put it under rig_config/" in capsys.readouterr().err


def test_containers_run_as_a_user_and_publish_on_loopback_only():
    text = COMPOSE.read_text()
    assert 'user: "1000:1000"' in text and "USER rig" in (REPO / "Dockerfile").read_text()
    published = [line.strip() for line in text.splitlines() if re.match(r'\s+- "[\d.]+:\d+:\d+"', line)]
    assert published and all(p.startswith('- "127.0.0.1:') for p in published), published
