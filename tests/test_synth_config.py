"""fusion_data.synth.config: every option of ``fusion synth`` survives a YAML round trip; typos are named."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from fusion_data.config import dump_yaml, load_model
from fusion_data.errors import ConfigError
from fusion_data.subsets import SUBSETS
from fusion_data.synth.config import Rates, SynthConfig, WorldOptions


def _write(path: Path, data: object) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def test_synth_config_round_trip(tmp_path):
    cfg = SynthConfig(
        scenario="GL-D", flight="circle", duration_s=2.5, seed=2**32 - 1, format="mcap-ros1",
        lidar_msg="pointcloud2", lidar="velodyne-vlp32c", image="jpeg", jpeg_quality=75, compression="lz4",
        rig="some/where/rig.yaml",
        start_time_ns=1_600_000_000_123_456_789,
        world=WorldOptions(layout="forest", look_away_fraction=0.3),
        rates=Rates(pose_hz=50.0, imu_hz=400.0, mocap_hz=120.0),
    )
    default = SynthConfig()
    for field in SynthConfig.model_fields:  # every value differs from the default, so the test can fail
        assert getattr(cfg, field) != getattr(default, field), field
    for field in WorldOptions.model_fields:
        assert getattr(cfg.world, field) != getattr(default.world, field), field
    for field in Rates.model_fields:
        assert getattr(cfg.rates, field) != getattr(default.rates, field), field
    path = tmp_path / "synth.yaml"
    path.write_text(dump_yaml(cfg), encoding="utf-8")
    again = load_model(SynthConfig, path)
    assert again == cfg
    assert again.start_time_ns == 1_600_000_000_123_456_789


def test_synth_config_typo_is_named(tmp_path):
    path = _write(tmp_path / "synth.yaml", {"scenario": "LL", "world": {"layot": "forest"}})
    with pytest.raises(ConfigError) as info:
        load_model(SynthConfig, path)
    assert f"{path}: world.layot: unknown key; did you mean 'layout'?" in str(info.value)


@pytest.mark.parametrize("scenario", SUBSETS)
def test_every_subset_is_a_scenario(scenario: str) -> None:
    assert SynthConfig(scenario=scenario).scenario == scenario


def test_an_unknown_scenario_is_named(tmp_path: Path) -> None:
    path = _write(tmp_path / "synth.yaml", {"scenario": "night"})
    with pytest.raises(ConfigError) as info:
        load_model(SynthConfig, path)
    assert f"{path}: scenario:" in str(info.value) and "'night'" in str(info.value)
