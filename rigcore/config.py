"""Rig configuration: typed structs decoded from TOML, ``--set`` overrides, semantic checks.

Every error names the file and the field path (``rig_config/default.toml: vehicle.L3_m: ...``) so a
user can fix the file without reading code. Decoding happens before any I/O of a service.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import msgspec

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO_ROOT / "rig_config"
DEFAULT_CONFIG = CONFIG_DIR / "default.toml"


class ConfigError(ValueError):
    """A configuration or scenario file is wrong; the message names the file and the field."""


class _Strict(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, frozen=True):
    pass


class VehicleParams(_Strict, kw_only=True):
    """Geometry of the general 2-trailer with off-axle hitch (paper Fig. 2, Section VI-A)."""

    L1_m: float = 0.19
    """Truck wheelbase: front to rear axle [m]."""
    L2_m: float = 0.14
    """Dolly axle to the truck's off-axle hitch [m]."""
    L3_m: float = 0.345
    """Trailer axle to dolly axle [m]."""
    M1_m: float = 0.036
    """Off-axle hitch length, hitch behind the truck's rear axle [m]."""
    alpha_limit_deg: float = 44.0
    """Steering angle limit, symmetric [deg]."""
    truck_width_m: float = 0.16
    """Truck body width, for footprints [m]."""
    truck_front_overhang_m: float = 0.05
    """Truck body ahead of the front axle [m]."""
    truck_rear_overhang_m: float = 0.06
    """Truck body behind the rear axle [m]."""
    dolly_width_m: float = 0.16
    """Dolly body width [m]."""
    dolly_length_m: float = 0.12
    """Dolly body length, centred on the dolly axle [m]."""
    trailer_width_m: float = 0.18
    """Trailer body width [m]."""
    trailer_front_m: float = 0.40
    """Trailer body ahead of the trailer axle (towards the dolly) [m]."""
    trailer_rear_m: float = 0.08
    """Trailer body behind the trailer axle [m]."""

    @property
    def alpha_limit_rad(self) -> float:
        return math.radians(self.alpha_limit_deg)


class LqConfig(_Strict, kw_only=True):
    """Weights of the LQ design (12) and the schedule grid."""

    Q: list[list[float]] = msgspec.field(default_factory=lambda: [[10.0, 0.0], [0.0, 10.0]])
    """State weight on [beta3, beta2] (paper: Q = 10 I)."""
    R: float = 1.0
    """Weight on the steering deviation (paper: 1)."""
    grid_points: int = 61
    """Number of linearisation points alpha_e on [-alpha_max, alpha_max]."""
    edge_margin_rad: float = 1e-4
    """The grid stops this far inside +-alpha_max, where beta3e = pi/2 and (13) is singular [rad]."""


class SimConfig(_Strict, kw_only=True):
    """Rates of the cascade and of the plant integration (Section VI: 100 Hz / 10 Hz)."""

    lq_rate_hz: int = 100
    """Inner loop: LQ stabiliser (11), zero-order hold on alpha."""
    pursuit_every: int = 10
    """Pure pursuit (14)-(15) runs every n-th LQ tick (10 -> 10 Hz)."""
    plant_substeps: int = 10
    """RK4 steps of the plant per LQ tick (10 at 100 Hz -> 1 kHz)."""

    @property
    def period_ns(self) -> int:
        """One inner-loop tick [ns]."""
        return int(round(1e9 / self.lq_rate_hz))


class BusSection(_Strict, kw_only=True):
    """``[bus]``: where the services find the Zenoh router (multi-machine: the router's address)."""

    rig_id: str = "rig0"
    """Namespace of every key: ``rig/<rig_id>/...``."""
    connect: list[str] = msgspec.field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    """Router endpoints; ``--connect`` on the command line wins."""


class RigConfig(_Strict, kw_only=True):
    """The whole rig configuration file."""

    version: int = 1
    bus: BusSection = msgspec.field(default_factory=BusSection)
    vehicle: VehicleParams = msgspec.field(default_factory=VehicleParams)
    lq: LqConfig = msgspec.field(default_factory=LqConfig)
    sim: SimConfig = msgspec.field(default_factory=SimConfig)
    services: dict[str, Any] = msgspec.field(default_factory=dict)
    """Sections owned by the rig's services (validated by them)."""


SUPPORTED_CONFIG_VERSIONS = (1,)


def parse_set(items: list[str] | None) -> dict[str, Any]:
    """Parse ``--set a.b=v`` items into ``{"a.b": value}``; values are TOML literals, else strings."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key or any(not part for part in key.split(".")):
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE with a dotted key, e.g. vehicle.L1_m=4.62")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        out[key] = value
    return out


def apply_overrides(raw: dict[str, Any], overrides: dict[str, Any], source: str) -> dict[str, Any]:
    """Return a copy of ``raw`` with dotted-key overrides applied (sections are created as needed)."""
    import copy

    data = copy.deepcopy(raw)
    for key, value in overrides.items():
        parts = key.split(".")
        node = data
        for part in parts[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"{source}: --set {key}: {part!r} is not a section")
            node = nxt
        node[parts[-1]] = value
    return data


def _load_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def convert(raw: dict[str, Any], cls: type, source: str):
    """Decode a TOML dict into ``cls``; msgspec's error path ``$.a.b`` becomes ``a.b``."""
    try:
        return msgspec.convert(raw, cls, strict=True)
    except msgspec.ValidationError as exc:
        msg = str(exc)
        if " - at `$." in msg:
            what, _, where = msg.rpartition(" - at `$.")
            raise ConfigError(f"{source}: {where.rstrip('`')}: {what}") from None
        raise ConfigError(f"{source}: {msg}") from None


def _require(cond: bool, source: str, field: str, why: str) -> None:
    if not cond:
        raise ConfigError(f"{source}: {field}: {why}")


def validate_vehicle(v: VehicleParams, source: str) -> None:
    """Refuse impossible geometry, naming the key."""
    for name in ("L1_m", "L2_m", "L3_m"):
        val = getattr(v, name)
        _require(math.isfinite(val) and val > 0.0, source, f"vehicle.{name}", f"must be a positive length, got {val}")
    _require(math.isfinite(v.M1_m) and v.M1_m >= 0.0, source, "vehicle.M1_m", f"must be >= 0, got {v.M1_m}")
    _require(
        0.0 < v.alpha_limit_deg < 90.0, source, "vehicle.alpha_limit_deg", f"must be in (0, 90), got {v.alpha_limit_deg}"
    )
    # (10) needs L3^2 + L2^2 > M1^2; then R2 in (6)-(7) is real for every |alpha_e| <= alpha_max.
    _require(
        v.L3_m**2 + v.L2_m**2 > v.M1_m**2,
        source,
        "vehicle.M1_m",
        f"L3^2 + L2^2 = {v.L3_m**2 + v.L2_m**2:.6g} must exceed M1^2 = {v.M1_m**2:.6g} (no circular equilibria)",
    )
    for name in (
        "truck_width_m", "truck_front_overhang_m", "truck_rear_overhang_m", "dolly_width_m",
        "dolly_length_m", "trailer_width_m", "trailer_front_m", "trailer_rear_m",
    ):
        val = getattr(v, name)
        _require(math.isfinite(val) and val >= 0.0, source, f"vehicle.{name}", f"must be >= 0, got {val}")


SERVICE_SECTIONS = ("controller", "vehicle", "mocap", "logger", "viz", "nxt_emulator", "qtm_emulator")
"""The ``[services.NAME]`` sections something reads; each owner checks its keys when it starts."""


def validate_rig_config(cfg: RigConfig, source: str) -> None:
    _require(cfg.version in SUPPORTED_CONFIG_VERSIONS, source, "version", f"unsupported {cfg.version}; known: 1")
    for name, section in cfg.services.items():
        # a misspelt section would otherwise be ignored without a word
        _require(name in SERVICE_SECTIONS, source, f"services.{name}",
                 f"unknown section; known: {', '.join(SERVICE_SECTIONS)}")
        _require(isinstance(section, dict), source, f"services.{name}", "must be a table")
    validate_vehicle(cfg.vehicle, source)
    q = cfg.lq.Q
    _require(len(q) == 2 and all(len(r) == 2 for r in q), source, "lq.Q", "must be a 2x2 matrix [[q33, q32], [q23, q22]]")
    _require(q[0][1] == q[1][0], source, "lq.Q", "must be symmetric")
    _require(q[0][0] > 0 and q[0][0] * q[1][1] - q[0][1] * q[1][0] > 0, source, "lq.Q", "must be positive definite")
    _require(cfg.lq.R > 0, source, "lq.R", f"must be > 0, got {cfg.lq.R}")
    _require(cfg.lq.grid_points >= 3, source, "lq.grid_points", "must be >= 3")
    _require(0 < cfg.lq.edge_margin_rad < 0.1, source, "lq.edge_margin_rad", "must be in (0, 0.1)")
    _require(cfg.sim.lq_rate_hz > 0, source, "sim.lq_rate_hz", "must be > 0")
    _require(cfg.sim.pursuit_every >= 1, source, "sim.pursuit_every", "must be >= 1")
    _require(cfg.sim.plant_substeps >= 1, source, "sim.plant_substeps", "must be >= 1")
    _require(
        cfg.sim.lq_rate_hz * cfg.sim.plant_substeps >= 1000,
        source,
        "sim.plant_substeps",
        "the plant must be integrated at 1 kHz or finer (lq_rate_hz * plant_substeps >= 1000)",
    )


SECTIONS_OF_RIG_CONFIG = frozenset(RigConfig.__struct_fields__)


def split_overrides(overrides: dict[str, Any], scenario_sections: frozenset[str]) -> tuple[dict, dict]:
    """Route ``--set`` keys to the rig config or the scenario by their first component."""
    rig, scen = {}, {}
    for key, value in overrides.items():
        head = key.split(".", 1)[0]
        if head in SECTIONS_OF_RIG_CONFIG:
            rig[key] = value
        elif head in scenario_sections:
            scen[key] = value
        else:
            known = sorted(SECTIONS_OF_RIG_CONFIG | scenario_sections)
            raise ConfigError(f"--set {key}: unknown section {head!r}; known: {', '.join(known)}")
    return rig, scen


def load_rig_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> RigConfig:
    """Load and validate a rig config (default ``rig_config/default.toml``) with overrides applied."""
    p = Path(path) if path else DEFAULT_CONFIG
    raw = _load_toml(p)
    raw = apply_overrides(raw, overrides or {}, str(p))
    cfg = convert(raw, RigConfig, str(p))
    validate_rig_config(cfg, str(p))
    return cfg


def load_rig_config_raw(path: str | Path | None = None) -> tuple[Path, dict[str, Any]]:
    p = Path(path) if path else DEFAULT_CONFIG
    return p, _load_toml(p)
