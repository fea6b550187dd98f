"""What a training run is asked for: configs from presets with options over them, its folder, resuming."""

from __future__ import annotations

from pathlib import Path

import pytest
from fusion_train.request import check_resume, resumed_configs, run_folder, train_configs

from fusion_data.errors import ConfigError, InputError


def test_configs_from_presets_with_options_over_the_training_one():
    model, cfg = train_configs("nano", "cpu", {"epochs": 3, "batch": None, "imgsz": (96, 64)})
    assert model.name == "nano"
    _, plain = train_configs("nano", "cpu", {})
    assert (cfg.epochs, cfg.imgsz, cfg.batch) == (3, (96, 64), plain.batch)
    with pytest.raises(ConfigError, match="command-line options: batch"):
        train_configs("nano", "cpu", {"batch": 0})


def test_the_run_folder():
    assert run_folder("xyz") == Path("runs") / "xyz"
    assert run_folder("xyz", Path("o")) == Path("o")
    assert run_folder("xyz", Path("o"), resume=Path("r")) == Path("r")


def test_resuming_refuses_new_settings_and_another_folder(tmp_path):
    check_resume(tmp_path, None, [])
    check_resume(tmp_path, tmp_path / ".", [])  # the same folder, spelled otherwise
    with pytest.raises(ConfigError, match="own settings; drop --batch, --seed"):
        check_resume(tmp_path, None, ["--batch", "--seed"])
    with pytest.raises(ConfigError, match="drop --out or give the same folder"):
        check_resume(tmp_path, tmp_path / "other", [])
    with pytest.raises(InputError, match=r"last\.pt: no such checkpoint"):
        resumed_configs(tmp_path)
