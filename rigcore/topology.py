"""Where the rig's processes run, declared once (``rig_config/topology*.toml``).

A topology names the host of each of the five processes (logger, viz, vehicle, mocap, controller), the
backend of the vehicle and the mocap, and settings given to one process only (a device's address on
its machine). ``scenario run --topology FILE`` starts the processes on its own host (the topology's
``orchestrator``) as subprocesses; every other host runs ``rig agent --host NAME``, which starts that
host's processes for each run the orchestrator offers (:mod:`rigcore.agent`). ``rig compose`` writes
docker-compose.yml from ``rig_config/topology_compose.toml`` and ``tests/test_compose.py`` checks the
committed file is what it writes.

The logger and the viz write the run's files (``run.mcap``, ``run.rrd``) into its run directory, so
they run on the orchestrator's host; the vehicle, the mocap and the controller may run anywhere.
"""

from __future__ import annotations

import re
from pathlib import Path

import msgspec

from .config import REPO_ROOT, ConfigError, convert, load_toml

PROCESSES = ("logger", "viz", "vehicle", "mocap", "controller")
"""Every process of a run, in the order they start (the logger first: it records the others' start)."""
ON_ORCHESTRATOR = ("logger", "viz")
"""They write into the run directory, which is on the orchestrator's host."""
BACKENDS = {"vehicle": ("sim", "nxt"), "mocap": ("sim", "qtm", "replay")}
"""The backend kinds of a process that has several (``replay:FILE.mcap`` for the mocap)."""
HOST = re.compile(r"[a-z][a-z0-9_-]{0,31}")
"""A host's name: a label of the topology (and a compose service's suffix), not an address."""
DEFAULT_TOPOLOGY = REPO_ROOT / "rig_config" / "topology.toml"
MAX_SETS = 64


class ProcessSpec(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """One process of the topology."""

    host: str
    """The host it runs on (a name of the topology, e.g. ``control``)."""
    backend: str = ""
    """The vehicle's (``sim``, ``nxt``) or the mocap's (``sim``, ``qtm``, ``replay:FILE.mcap``); empty:
    ``sim``. ``--vehicle`` / ``--mocap`` of ``scenario run`` win."""
    set: list[str] = []
    """``KEY=VALUE`` settings of this process only, each under its own ``services.<name>.`` (a device's
    port on its machine); the run's ``--set`` come first, these after them."""


class Topology(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """A topology file."""

    version: int
    orchestrator: str = "local"
    """The host ``scenario run`` runs on."""
    processes: dict[str, ProcessSpec]

    def hosts(self) -> list[str]:
        """Every host, the orchestrator's first, then in the order of the processes."""
        out = [self.orchestrator]
        for name in PROCESSES:
            if self.processes[name].host not in out:
                out.append(self.processes[name].host)
        return out

    def on(self, host: str) -> list[str]:
        """The processes of ``host``, in start order."""
        return [n for n in PROCESSES if self.processes[n].host == host]

    def remote(self) -> list[str]:
        """The processes an agent starts (not on the orchestrator's host)."""
        return [n for n in PROCESSES if self.processes[n].host != self.orchestrator]

    def backend(self, name: str) -> str:
        return self.processes[name].backend or "sim"


def local_topology() -> Topology:
    """Every process on the orchestrator's host, simulated backends: what a topology-less run uses."""
    return Topology(version=1, processes={n: ProcessSpec(host="local") for n in PROCESSES})


def check_set(item: str, name: str, source: str) -> None:
    """A per-process ``KEY=VALUE``: a well-formed setting under ``services.<name>.``, or ConfigError."""
    key, sep, value = item.partition("=")
    if not sep or not key.startswith(f"services.{name}.") or len(item) > 4096:
        shown = item if len(item) <= 80 else item[:77] + "..."
        raise ConfigError(f"{source}: {shown!r}: a setting of this process only: services.{name}.KEY=VALUE "
                          "(at most 4096 characters)")


def validate(topo: Topology, source: str) -> Topology:
    """Every process named once, hosts well formed, the logger and viz on the orchestrator's host,
    backends known; ConfigError naming the field."""
    if topo.version != 1:
        raise ConfigError(f"{source}: version: {topo.version} is not 1")
    if not HOST.fullmatch(topo.orchestrator):
        raise ConfigError(f"{source}: orchestrator: {topo.orchestrator!r}: 1-32 lowercase letters, digits, "
                          "'_' or '-', starting with a letter")
    missing = [n for n in PROCESSES if n not in topo.processes]
    unknown = [n for n in topo.processes if n not in PROCESSES]
    if missing or unknown:
        raise ConfigError(f"{source}: processes: " + "; ".join(
            ([f"missing {', '.join(missing)}"] if missing else [])
            + ([f"unknown {', '.join(unknown)} (known: {', '.join(PROCESSES)})"] if unknown else [])))
    for name, spec in topo.processes.items():
        where = f"{source}: processes.{name}"
        if not HOST.fullmatch(spec.host):
            raise ConfigError(f"{where}.host: {spec.host!r}: 1-32 lowercase letters, digits, '_' or '-', "
                              "starting with a letter")
        if name in ON_ORCHESTRATOR and spec.host != topo.orchestrator:
            raise ConfigError(f"{where}.host: {spec.host!r}: the {name} writes into the run directory and runs "
                              f"on the orchestrator's host ({topo.orchestrator!r})")
        if spec.backend:
            kinds = BACKENDS.get(name)
            kind = spec.backend.split(":", 1)[0]
            if kinds is None or kind not in kinds or (kind == "replay") != (":" in spec.backend):
                raise ConfigError(f"{where}.backend: {spec.backend!r}: "
                                  + (f"one of {', '.join(kinds)}" + (" (replay:FILE.mcap)" if name == "mocap" else "")
                                     if kinds else f"the {name} has no backends"))
        if len(spec.set) > MAX_SETS:
            raise ConfigError(f"{where}.set: {len(spec.set)} settings; at most {MAX_SETS}")
        for item in spec.set:
            check_set(item, name, f"{where}.set")
    return topo


def load_topology(path: str | Path | None) -> tuple[Path | None, Topology]:
    """``(file, topology)``: the file read (bounded, :func:`rigcore.config.load_toml`) and checked; None
    gives every process on this host (:func:`local_topology`)."""
    if path is None:
        return None, local_topology()
    p = Path(path)
    if not p.is_absolute() and not p.exists() and (REPO_ROOT / p).exists():
        p = REPO_ROOT / p
    raw = load_toml(p)
    return p, validate(convert(raw, Topology, str(p)), str(p))


# -- docker-compose.yml ------------------------------------------------------------------------------

ZENOH_IMAGE = "eclipse/zenoh:1.10.2"
"""The router's image: the version of the pinned eclipse-zenoh (pyproject.toml)."""
COMPOSE_SUBNET = "172.28.0.0/24"
ORCHESTRATOR_IP = "172.28.0.10"
"""The orchestrator's container address on the compose network: the viz serves the live view there,
and the host reaches it through the port published on its loopback."""
ROUTER = "tcp/router:7447"
LAB = {
    "vehicle": {"devices": ['"${RIG_NXT_DEVICE:-/dev/rfcomm0}:/dev/rfcomm0"'],
                "set": ["services.vehicle.nxt.port=/dev/rfcomm0"]},
    "mocap": {"devices": [], "set": ["services.mocap.qtm.host=${RIG_QTM_HOST:-}"]},
}
"""What the lab profile's agents add: the Bluetooth device from the environment, the QTM host's address."""


def _list(items: list[str]) -> str:
    return "[" + ", ".join(i if i.startswith('"') else f'"{i}"' for i in items) + "]"


def compose_yaml(topo: Topology, source: Path | None) -> str:
    """docker-compose.yml for ``topo``: the router, an agent per host that is not the orchestrator's
    (with a liveness healthcheck and a restart policy: an agent starts nothing without a run), and the
    orchestrator as a one-shot ``scenario run`` that waits for every agent to be healthy. Two profiles:
    ``sim`` (the topology's backends) and ``lab`` (the NXT and QTM, their addresses from the environment)."""
    if source is None or not source.resolve().is_relative_to(REPO_ROOT):
        raise ConfigError(f"{source}: a compose file's topology is in the checkout (the image has the checkout, "
                          "not this file): put it under rig_config/")
    src = source.resolve().relative_to(REPO_ROOT)
    hosts = [h for h in topo.hosts() if h != topo.orchestrator]
    out = [
        f"# Written by `rig compose --topology {src}` from that file: edit it, then",
        f"#   rig compose --topology {src} > docker-compose.yml",
        "# (tests/test_compose.py checks this file is what it writes). A run of the rig in containers: the Zenoh",
        "# router, one agent per host of the topology (a run's processes start in them), and the run's",
        "# orchestrator as a one-shot `scenario run` with the logger and the viz (docs/architecture.md, \"Topology\").",
        "#   docker-compose --profile sim up --build --exit-code-from orchestrator    # RIG_SCENARIO=NAME for another",
        "#   RIG_NXT_DEVICE=/dev/rfcomm0 RIG_QTM_HOST=192.168.1.20 docker-compose --profile lab up --exit-code-from lab-orchestrator",
        "# Runs land in ./runs (owned by uid 1000, the image's user). The live view: rerun --connect",
        "# rerun+http://127.0.0.1:9876/proxy. The router listens on every address of its own container (the",
        "# others' are not known in advance) and is published on the host's loopback only; the compose network is",
        "# plain TCP: for a bus beyond one machine, secure it (rig_config/lab_secure.toml).",
        'version: "3.8"',
        "",
        "x-rig: &rig",
        "  image: trailer-rig:latest",
        "  build: .",
        '  user: "1000:1000"',
        "  environment:",
        '    OPENBLAS_NUM_THREADS: "1"',
        "  volumes:",
        "    - ./runs:/rig/runs",
        "",
        "networks:",
        "  rig:",
        "    ipam:",
        "      config:",
        f"        - subnet: {COMPOSE_SUBNET}",
        "",
        "services:",
        "  router:",
        f"    image: {ZENOH_IMAGE}",
        '    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447"]',
        "    ports:",
        '      - "127.0.0.1:7447:7447"',
        "    networks: [rig]",
        "    restart: unless-stopped",
        "    profiles: [sim, lab]",
    ]
    agents: dict[str, list[str]] = {"sim": [], "lab": []}
    for host in hosts:
        procs = topo.on(host)
        lab = [p for p in procs if p in LAB]
        for profile in ("sim", "lab") if lab else ("sim lab",):
            # the lab's variant as lab-agent-<host>: no host name can make it another's sim name
            name = ("lab-" if profile == "lab" else "") + f"agent-{host}"
            argv = ["rig", "agent", "--host", host, "--connect", ROUTER]
            devices: list[str] = []
            if profile == "lab":
                for p in lab:
                    argv += [x for item in LAB[p]["set"] for x in ("--set", item)]
                    devices += LAB[p]["devices"]
            for prof in profile.split():
                agents[prof].append(name)
            out += [
                "",
                f"  {name}:",
                "    <<: *rig",
                f"    command: {_list(argv)}",
                "    depends_on: [router]",
                "    networks: [rig]",
                "    restart: unless-stopped",
                "    healthcheck:",
                f'      test: ["CMD", "rig", "alive", "agent/{host}", "--connect", "{ROUTER}"]',
                "      interval: 5s",
                "      timeout: 5s",
                "      retries: 12",
            ]
            if devices:
                out += ["    devices:"] + [f"      - {d}" for d in devices]
            out.append(f"    profiles: [{', '.join(profile.split())}]")
    for profile in ("sim", "lab"):
        name = ("lab-" if profile == "lab" else "") + "orchestrator"
        argv = ["scenario", "run", "${RIG_SCENARIO:-park_between_trailers}", "--connect", ROUTER, "--topology", str(src),
                "--quiet", "--set", f"services.viz.grpc_host={ORCHESTRATOR_IP}"]
        devices = []
        if profile == "lab":
            argv += ["--lab", "--vehicle", "nxt", "--mocap", "qtm"]
            # the lab's devices of the processes on the orchestrator's own host
            for p in topo.on(topo.orchestrator):
                if p in LAB:
                    argv += [x for item in LAB[p]["set"] for x in ("--set", item)]
                    devices += LAB[p]["devices"]
        else:
            # the simulated vehicle and mocap, whatever backends the topology names for the lab
            argv += ["--vehicle", "sim", "--mocap", "sim"]
        out += [
            "",
            f"  {name}:",
            "    <<: *rig",
            f"    command: {_list(argv)}",
            "    depends_on:",
            "      router:",
            "        condition: service_started",
        ]
        for agent in agents[profile]:
            out += [f"      {agent}:", "        condition: service_healthy"]
        out += [
            "    networks:",
            "      rig:",
            f"        ipv4_address: {ORCHESTRATOR_IP}",
            "    ports:",
            '      - "127.0.0.1:9876:9876"',
            '    restart: "no"',
        ]
        if devices:
            out += ["    devices:"] + [f"      - {d}" for d in devices]
        out.append(f"    profiles: [{profile}]")
    return "\n".join(out) + "\n"
