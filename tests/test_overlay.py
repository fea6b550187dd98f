"""overlay_config: a YAML config (or the defaults) with the given options over it, validated once."""

from __future__ import annotations

import pytest

from fusion_data.errors import ConfigError
from fusion_data.overlay import overlay_config, set_dotted
from fusion_data.synth.config import SynthConfig


def test_options_over_the_defaults_and_none_leaves_a_value():
    cfg = overlay_config(SynthConfig, None, {"seed": 9, "scenario": None, "world.layout": "street"})
    assert cfg == SynthConfig(seed=9, world={"layout": "street"})


def test_options_over_a_file_change_only_their_keys(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("scenario: CD\nseed: 3\nrates: {imu_hz: 400}\n", encoding="utf-8")
    cfg = overlay_config(SynthConfig, path, {"seed": 5, "duration_s": None})
    assert (cfg.scenario, cfg.seed, cfg.rates.imu_hz, cfg.duration_s) == ("CD", 5, 400, SynthConfig().duration_s)


def test_a_bad_option_value_names_its_key():
    with pytest.raises(ConfigError, match=r"command-line options: scenario"):
        overlay_config(SynthConfig, None, {"scenario": "XX"})


def test_a_bad_file_names_the_file(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("scenarioo: LL\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"bad\.yaml: scenarioo: unknown key"):
        overlay_config(SynthConfig, path, {})


def test_set_dotted_refuses_a_key_below_a_value():
    data = {"seed": 1, "world": {"layout": "auto"}}
    set_dotted(data, "world.layout", "forest")
    assert data == {"seed": 1, "world": {"layout": "forest"}}
    with pytest.raises(ConfigError, match=r"seed: not a section, cannot set seed\.x"):
        set_dotted(data, "seed.x", 2)
