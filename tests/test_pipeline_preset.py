"""Demo presets: the shipped YAML files hold the demo's sizes, and a wrong preset is a one-line ConfigError."""

from __future__ import annotations

from pathlib import Path

import pytest
from fusion_pipeline.preset import DemoPreset, load_preset, train_settings
from fusion_train.config import LossConfig

from fusion_data.errors import ConfigError

NO_AUGMENT = {"hflip": 0.0, "scale": 0.0, "translate": 0.0, "hue": 0.0, "saturation": 1.0, "exposure": 1.0}
ALL_LAYOUTS = ["field", "street", "forest", "hangar"]
#: The demo's sizes (what a run folder's demo.json holds): full as before the presets became YAML files; quick
#: since it was cut to stay under a minute (1 s test flights, two epochs); default since the training recipe
#: study (k = 40, flips and range zooms, recordings 0.2 s longer) and the larger input in the same time (416x256,
#: bf16 where the CPU has it, channels-last, GIoU).
EARLIER = {
    "quick": {"name": "quick", "seconds": {"train": 4.0, "val": 1.0, "test": 1.0}, "k": 10, "model": "nano",
              "imgsz": [128, 96], "epochs": 2, "batch": 8, "lr": 0.003, "optimizer": "adam", "val_every": 2,
              "method": "discretized", "gamma": 0.1, "augment": NO_AUGMENT, "loss": {}, "amp": "auto",
              "channels_last": False, "layouts": ["field"], "train_flights": 1, "track_seconds": 1.5},
    "default": {"name": "default", "seconds": {"train": 27.2, "val": 6.8, "test": 8.8}, "k": 40, "model": "nano",
                "imgsz": [416, 256], "epochs": 16, "batch": 8, "lr": 0.002, "optimizer": "adam", "val_every": 2,
                "method": "discretized", "gamma": 0.1,
                "augment": {**NO_AUGMENT, "hflip": 0.5, "scale": 0.25, "xyz_zoom": "range"},
                "loss": {"box": "nll+giou"}, "amp": "native", "channels_last": True, "layouts": ALL_LAYOUTS,
                "train_flights": 1, "track_seconds": 12.0},
    "full": {"name": "full", "seconds": {"train": 120.0, "val": 30.0, "test": 40.0}, "k": 40, "model": "full",
             "imgsz": [512, 512], "epochs": 100, "batch": 16, "lr": 0.001, "optimizer": "sgd", "val_every": 1,
             "method": "discretized", "gamma": 0.1, "augment": {}, "loss": {}, "amp": "auto", "channels_last": False,
             "layouts": ALL_LAYOUTS, "train_flights": 1, "track_seconds": 12.0},
}


@pytest.mark.parametrize("name", sorted(EARLIER))
def test_shipped_presets_hold_the_demos_sizes_in_the_same_order(name: str) -> None:
    dumped = load_preset(name).model_dump(mode="json")
    assert dumped.pop("seed") == 0  # the world the README shows
    assert dumped == EARLIER[name]
    assert list(dumped) == list(EARLIER[name])


def test_train_settings_give_adam_a_cosine_schedule_and_sgd_darknets_steps() -> None:
    model_cfg, cfg = train_settings(load_preset("quick"))
    assert model_cfg.name == "nano"
    assert (cfg.epochs, cfg.batch, cfg.imgsz, cfg.optimizer, cfg.lr) == (2, 8, (128, 96), "adam", 0.003)
    assert (cfg.burn_in, cfg.schedule, cfg.val_every) == (50, "cosine", 2)
    assert cfg.augment.hflip == 0.0 and cfg.augment.saturation == 1.0 and cfg.augment.mosaic == 0.0
    model_cfg, cfg = train_settings(load_preset("full"))
    assert model_cfg.name == "full" and (cfg.optimizer, cfg.burn_in, cfg.schedule) == ("sgd", 1000, "step")
    assert cfg.augment.hflip == 0.5  # the training config's default augmentations
    assert cfg.seed == 0 and train_settings(load_preset("quick").replace(seed=3))[1].seed == 3


def test_a_preset_file_by_path_loads_and_an_unknown_key_names_the_file(tmp_path: Path) -> None:
    good = tmp_path / "mine.yaml"
    good.write_text("name: mine\nseconds: {train: 2, val: 1, test: 1}\nk: 5\nmodel: nano\nimgsz: [64, 64]\n"
                    "epochs: 1\nbatch: 2\nlr: 0.01\noptimizer: adam\nval_every: 1\nlayouts: [forest]\n")
    preset = load_preset(good)
    assert preset.name == "mine" and preset.layouts == ("forest",) and preset.method == "discretized"
    bad = tmp_path / "bad.yaml"
    bad.write_text(good.read_text() + "epoch: 3\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: epoch: unknown key; did you mean 'epochs'\?"):
        load_preset(bad)


def test_an_unknown_preset_name_lists_the_shipped_ones() -> None:
    with pytest.raises(ConfigError, match=r"no demo preset of that name \(presets: default, full, quick\)"):
        load_preset("huge")


@pytest.mark.parametrize(("change", "message"), [
    ({"seconds": {"train": 1.0, "val": 1.0}}, "seconds: seconds for exactly train, val, test expected"),
    ({"seconds": {"train": 1.0, "val": 0.0, "test": 1.0}}, "seconds: recording seconds must be positive"),
    ({"augment": {"hflp": 1.0}}, "augment: hflp: unknown augmentation"),
    ({"augment": {"hue": 3.0}}, "augment: hue: Input should be less than or equal to 0.5"),
    ({"loss": {"iou_tresh": 0.2}}, "loss: iou_tresh: unknown loss option"),
    ({"loss": {"iou_thresh": 0.0}}, "loss: iou_thresh: Input should be greater than 0"),
    ({"layouts": ["moon"]}, "layouts: unknown layout 'moon'"),
    ({"layouts": []}, "layouts: "),
    ({"epochs": 0}, "epochs: Input should be greater than or equal to 1"),
    ({"optimizer": "lion"}, "optimizer: Input should be 'sgd' or 'adam'"),
])
def test_replace_validates_as_loading_does(change: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=f"^preset quick: {message}"):
        load_preset("quick").replace(**change)


def test_a_preset_is_frozen_and_replace_makes_a_changed_copy() -> None:
    quick = load_preset("quick")
    longer = quick.replace(epochs=5, name="quick-5")
    assert (longer.epochs, longer.name, quick.epochs) == (5, "quick-5", 2)
    assert isinstance(longer, DemoPreset)
    with pytest.raises(ValueError, match="frozen"):
        quick.epochs = 4


def test_the_loss_block_reaches_the_training_config() -> None:
    _, cfg = train_settings(load_preset("quick").replace(loss={"iou_thresh": 0.3}))
    assert cfg.loss.iou_thresh == 0.3
    assert cfg.loss.ignore_thresh == LossConfig().ignore_thresh  # the rest keeps the defaults
