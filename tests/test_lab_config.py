"""rig_config/paper_lab.toml is the default configuration plus the lab's non-idealities, nothing else."""

from __future__ import annotations

import tomllib

from drivers.nxt.emulator import build_config, fault_presets
from rigcore.config import CONFIG_DIR, load_rig_config


def test_paper_lab_is_default_plus_emulator_faults():
    default = tomllib.loads((CONFIG_DIR / "default.toml").read_text())
    lab = tomllib.loads((CONFIG_DIR / "paper_lab.toml").read_text())
    lab_services = lab.pop("services")
    assert lab == default
    assert set(lab_services) == {"nxt_emulator", "qtm_emulator"}
    load_rig_config(CONFIG_DIR / "paper_lab.toml")


def test_paper_lab_is_the_paper_preset_plus_late_positions():
    cfg = load_rig_config(CONFIG_DIR / "paper_lab.toml")
    emu = build_config(dict(cfg.services["nxt_emulator"]))
    assert emu.faults == fault_presets()["paper"]
    assert cfg.services["qtm_emulator"]["faults"] == {"latency_ms": 600.0}
