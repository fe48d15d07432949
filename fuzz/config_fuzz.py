"""Fuzz targets of the rig's declarative inputs: scenario files, rig config files and ``--set`` items.

Inputs start from the shipped files and are mutated the way a hostile or careless user would: values
of the wrong type, NaN, infinities, huge and tiny numbers, names that are paths, unknown and missing
keys, huge lists, and byte-level damage to the TOML text. The real loaders decide
(:func:`rigcore.scenario.load_scenario`, :func:`rigcore.config.load_rig_config`); a refusal is clear
when it is a :class:`~rigcore.config.ConfigError` naming the file or the ``--set`` item. An accepted
scenario must also be one whose run is bounded (its timeout at most the longest run).
"""

from __future__ import annotations

import contextlib
import copy
import random
import tempfile
import tomllib
from pathlib import Path
from typing import Any, Iterator

from .core import Target, Unclear

NASTY_NUMBERS = (float("nan"), float("inf"), float("-inf"), 1e308, -1e308, 5e-324, -5e-324, 0.0, -0.0, -1.0, 1e7,
                 1e35, 3e35, 2**63, -2**63, 2**64, 10_000_000, 0, 1, -1, 99999, 9999.0, -9999.0)
NASTY_STRINGS = ("", "../../../x", "/etc/passwd", "~/x", "a\0b", "..", ".", "x" * 5000, "é ü", "$(rm -rf /)",
                 "name with spaces", "CON", "a/b", "\\\\server\\share", "rig/*/x", "nan")


def _leaves(d: Any, path: tuple = ()) -> Iterator[tuple[tuple, Any]]:
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from _leaves(v, path + (i,))
    else:
        yield path, d


def _set(d: Any, path: tuple, value: Any) -> None:
    for p in path[:-1]:
        d = d[p]
    d[path[-1]] = value


def _nasty(rng: random.Random, old: Any) -> Any:
    r = rng.random()
    if r < 0.45:
        return rng.choice(NASTY_NUMBERS)
    if r < 0.6:
        return rng.choice(NASTY_STRINGS)
    if r < 0.7:
        return rng.choice([True, False, [], {}, [1, 2], {"a": 1}, [[0.0, 0.0]] * rng.randint(0, 3)])
    if isinstance(old, (int, float)) and not isinstance(old, bool):
        return old * rng.choice((-1, 0.5, 2, 10, 1e3, 1e6, 1e-6)) + rng.choice((0, 1e-9, 1))
    return rng.uniform(-1e4, 1e4)


def mutate(rng: random.Random, raw: dict) -> dict:
    """A copy of ``raw`` with one to four hostile edits."""
    d = copy.deepcopy(raw)
    for _ in range(rng.randint(1, 4)):
        leaves = list(_leaves(d))
        kind = rng.random()
        if kind < 0.55 and leaves:
            path, old = rng.choice(leaves)
            _set(d, path, _nasty(rng, old))
        elif kind < 0.65 and leaves:
            path, _ = rng.choice(leaves)
            node = d
            for p in path[:-1]:
                node = node[p]
            if isinstance(node, dict):
                node.pop(path[-1], None)
        elif kind < 0.75:
            section = rng.choice([k for k, v in d.items() if isinstance(v, dict)] or [None])
            target = d if section is None else d[section]
            target[rng.choice(["bogus", "L1", "lookahead", "laps", "timeout", "speed", "x3"])] = rng.choice(
                NASTY_NUMBERS)
        elif kind < 0.85 and "path" in d and isinstance(d["path"], dict):
            n = rng.choice((0, 1, 2, 999, 1000, 1001, 5000))
            d["path"]["waypoints_m"] = [[rng.uniform(-2000, 2000), rng.uniform(-2000, 2000)] for _ in range(n)]
        else:
            d[rng.choice(["name", "version", "seed", "description"])] = _nasty(rng, 0)
    return d


def _toml_text(rng: random.Random, d: dict) -> str:
    from rigcore.scenario import _dump_toml

    try:
        text = _dump_toml(d)
    except (TypeError, ValueError):
        text = "version = 1\n"
    if rng.random() < 0.15:
        # byte-level damage: the TOML parser's refusals must be named too
        b = bytearray(text.encode())
        for _ in range(rng.randint(1, 5)):
            if b:
                b[rng.randrange(len(b))] = rng.randrange(256)
        text = b.decode(errors="replace")
    return text


@contextlib.contextmanager
def _workdir() -> Iterator[dict]:
    from rigcore.config import DEFAULT_CONFIG
    from rigcore.scenario import SCENARIO_DIR, list_scenarios

    with tempfile.TemporaryDirectory(prefix="fuzz_cfg_") as tmp:
        scen = {n: tomllib.loads((SCENARIO_DIR / f"{n}.toml").read_text()) for n in list_scenarios()}
        yield {"dir": Path(tmp), "scenarios": scen, "config": tomllib.loads(DEFAULT_CONFIG.read_text())}


# --- scenario files ---------------------------------------------------------------------------------


def _scenario_case(rng: random.Random) -> tuple[str, int]:
    # the raw dicts are read in setup(); a case is (name of the base scenario, seed of its mutation)
    return rng.choice(("eight", "park_between_trailers", "straight_reverse")), rng.randrange(2**31)


def _check_scenario(ctx: dict, case: tuple[str, int]) -> None:
    from rigcore.config import ConfigError
    from rigcore.scenario import MAX_DURATION_S, load_scenario

    base, seed = case
    rng = random.Random(seed)
    f = ctx["dir"] / "case.toml"
    f.write_text(_toml_text(rng, mutate(rng, ctx["scenarios"][base])), errors="replace")
    try:
        sc = load_scenario(str(f))
    except ConfigError as exc:
        if not str(exc).startswith(str(f)):
            raise Unclear(f"the error does not name the file: {exc}") from None
        raise
    if not sc.timeout_s() <= MAX_DURATION_S:
        raise AssertionError(f"accepted a run of {sc.timeout_s()} s")


def scenario_toml() -> Target:
    from rigcore.config import ConfigError

    return Target("scenario_toml", "shipped scenarios mutated (types, NaN/inf/huge, path names, sizes, TOML bytes) "
                  "-> load_scenario", _scenario_case, _check_scenario, (ConfigError,), setup=_workdir, timeout_s=5.0)


# --- rig config files and --set ---------------------------------------------------------------------


KEYS = ("vehicle.L1_m", "vehicle.L3_m", "vehicle.M1_m", "vehicle.alpha_limit_deg", "lq.Q", "lq.R", "lq.grid_points",
        "sim.lq_rate_hz", "sim.plant_substeps", "sim.pursuit_every", "bus.rig_id", "bus.connect", "version",
        "services.vehicle.deadman_ms", "services.controller.stale_mocap_ms", "services.controller.hold_to_stop_ms",
        "services.mocap.qtm.port", "services.mocap.plausibility.max_speed_mps", "services.logger.chunk_size_bytes",
        "services.viz.queue_capacity", "services.nxt_emulator.faults.loss_prob", "services.qtm_emulator.capture_hz",
        "services.vehicle.nxt.brick_watchdog_ms", "services.bogus.x", "vehicle.L1", "controller.lookahead_m",
        "path.laps", "limits.timeout_s", "drive.speed_mps", "start.x3_m", "name", "nosuch.key",
        "bus.lease_ms", "bus.router", "bus.security.tls", "bus.security.mtls", "bus.security.usrpwd",
        "bus.security.certs_dir", "bus.security.ca_file", "bus.security.cert_file", "bus.security.user",
        "bus.security.password_file", "bus.security.password_env", "bus.security.access_control",
        "bus.security.nosuch", "services.viz.grpc_host", "services.viz.grpc_memory_mib")
VALUES = ("nan", "inf", "-inf", "-1", "0", "1e308", "5e-324", "1e7", "abc", "[[1.0, 0.0], [0.0]]", "[1, 2]", "true",
          "\"../../x\"", "{a = 1}", "[[0.0, 0.0]]", "1e-3", "3", "0.5", "100000", "\"tcp/0.0.0.0:7447\"", "",
          "\"{role}\"", "\"/etc/shadow\"", "\"0.0.0.0\"", "\"attach\"", "false", "\"{role}/../../x\"")


def _set_case(rng: random.Random) -> tuple[list[str], int]:
    items = []
    for _ in range(rng.randint(1, 4)):
        r = rng.random()
        if r < 0.8:
            items.append(f"{rng.choice(KEYS)}={rng.choice(VALUES)}")
        elif r < 0.9:
            items.append(rng.choice(("=1", "a..b=1", "novalue", ".x=1", "vehicle.=2", "a.b")))
        else:
            items.append("".join(chr(rng.randrange(32, 0x2FF)) for _ in range(rng.randint(1, 30))))
    return items, rng.randrange(2**31)


def _check_set(ctx: dict, case: tuple[list[str], int]) -> None:
    from rigcore.config import ConfigError, load_rig_config, parse_set, split_overrides
    from rigcore.scenario import SCENARIO_SECTIONS, load_scenario

    items, seed = case
    rng = random.Random(seed)
    cfg_file = None
    if rng.random() < 0.5:
        cfg_file = ctx["dir"] / "rig.toml"
        cfg_file.write_text(_toml_text(rng, mutate(rng, ctx["config"])), errors="replace")
    try:
        rig_over, scen_over = split_overrides(parse_set(items), SCENARIO_SECTIONS)
        load_rig_config(cfg_file, rig_over)
        load_scenario("straight_reverse", scen_over)
    except ConfigError as exc:
        text = str(exc)
        if not (text.startswith("--set ") or (cfg_file is not None and text.startswith(str(cfg_file)))
                or "/scenarios/straight_reverse.toml" in text or "rig_config/default.toml" in text):
            raise Unclear(f"the error names neither the file nor the --set item: {text}") from None
        raise


def rig_config_set() -> Target:
    from rigcore.config import ConfigError

    return Target("rig_config_set", "--set items (known, unknown, malformed keys; hostile values) over mutated rig "
                  "config files -> load_rig_config, load_scenario", _set_case, _check_set, (ConfigError,),
                  setup=_workdir, timeout_s=5.0)


# --- topology files and the agent's offers -----------------------------------------------------------


def _topology_case(rng: random.Random) -> tuple[str, int]:
    return rng.choice(("topology.toml", "topology_lab.toml", "topology_compose.toml", "offer")), rng.randrange(2**31)


def _offer_bytes(rng: random.Random) -> bytes:
    import json

    from rigcore.config import DEFAULT_CONFIG
    from rigcore.scenario import SCENARIO_DIR

    offer = {"stamp_ns": 0, "seq": 0, "run_id": "r1", "scenario_toml": (SCENARIO_DIR / "straight_reverse.toml").read_text(),
             "config_toml": DEFAULT_CONFIG.read_text(),
             "processes": [{"name": "controller", "host": "ctl", "argv": ["--clock", "lockstep", "--seed", "0"]}]}
    offer = mutate(rng, offer)
    for p in offer.get("processes") or []:
        if isinstance(p, dict) and rng.random() < 0.5:
            p["argv"] = [rng.choice(("--set", "--out", "--clock", "--scenario", "x")), rng.choice(NASTY_STRINGS)]
    if rng.random() < 0.3:
        offer["config_toml"] = _toml_text(rng, mutate(rng, tomllib.loads(DEFAULT_CONFIG.read_text())))
    data = json.dumps(offer, default=str).encode()
    if rng.random() < 0.2:
        b = bytearray(data)
        for _ in range(rng.randint(1, 5)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        data = bytes(b)
    return data


def _check_topology(ctx: dict, case: tuple[str, int]) -> None:
    from rigcore.agent import AgentConfig, check_offer, decode_offer, prepare
    from rigcore.bus import BusConfig
    from rigcore.config import REPO_ROOT
    from rigcore.topology import load_topology

    base, seed = case
    rng = random.Random(seed)
    if base == "offer":
        offer = decode_offer(_offer_bytes(rng))
        procs = check_offer(offer, "r1", "ctl")
        if procs:
            prepare(offer, procs, AgentConfig(host="ctl", bus=BusConfig(), runs_root=ctx["dir"]))
        return
    f = ctx["dir"] / "topology.toml"
    f.write_text(_toml_text(rng, mutate(rng, tomllib.loads((REPO_ROOT / "rig_config" / base).read_text()))),
                 errors="replace")
    from rigcore.config import ConfigError

    try:
        load_topology(f)
    except ConfigError as exc:
        if not str(exc).startswith(str(f)):
            raise Unclear(f"the error does not name the file: {exc}") from None
        raise


def topology_offer() -> Target:
    from rigcore.agent import OfferRefused
    from rigcore.config import ConfigError

    return Target("topology_offer", "shipped topologies mutated -> load_topology; hostile run offers (types, "
                  "arguments, files, bytes) -> the agent's decode, check and prepare", _topology_case,
                  _check_topology, (ConfigError, OfferRefused), setup=_workdir, timeout_s=5.0)
