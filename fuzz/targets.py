"""The table of fuzz targets: name -> a function building its :class:`~fuzz.core.Target`.

An explicit table (no discovery, no import by string): add a target by adding its builder here. The
builders import their parsers only when called, so listing the targets costs nothing.
"""

from __future__ import annotations

from typing import Callable

from .core import Target


def _scenario_toml() -> Target:
    from .config_fuzz import scenario_toml

    return scenario_toml()


def _rig_config_set() -> Target:
    from .config_fuzz import rig_config_set

    return rig_config_set()


def _topology_offer() -> Target:
    from .config_fuzz import topology_offer

    return topology_offer()


def _mcap_report() -> Target:
    from .mcap_fuzz import target

    return target()


def _designer_http() -> Target:
    from .designer_fuzz import designer_target

    return designer_target()


def _qtm_packets() -> Target:
    from .qtm_fuzz import target

    return target()


def _nxt_telegrams() -> Target:
    from .nxt_fuzz import target

    return target()


TARGETS: dict[str, Callable[[], Target]] = {
    "scenario_toml": _scenario_toml,
    "rig_config_set": _rig_config_set,
    "topology_offer": _topology_offer,
    "mcap_report": _mcap_report,
    "designer_http": _designer_http,
    "qtm_packets": _qtm_packets,
    "nxt_telegrams": _nxt_telegrams,
}
