"""The size of a demo run: a YAML preset of configs/demo (``quick``, ``default``, ``full``) or any file like them.

A preset says how long the recordings of each split are, how the dataset is
built (k, up-sampling) and how every model is trained (size, input,
epochs, optimizer). Unknown keys and wrong values are a ConfigError naming the
file and the key, as for every other config of the project.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

from pydantic import ConfigDict, Field, ValidationError, field_validator
from pydantic_core import PydanticCustomError

from fusion_data.config import StrictModel, load_model, resolve_preset, validate
from fusion_data.synth.config import Layout
from fusion_data.upsampling import Method

if TYPE_CHECKING:
    from fusion_train.config import ModelConfig, TrainConfig

#: Where the demo presets ship (configs/demo).
KIND = "demo"
#: Recording seeds of one demo seed span less than this (``fusion_pipeline.plan``); demo seeds stay below
#: the synthesiser's 2**32 limit with it.
SEED_STRIDE = 10_000
MAX_SEED = 2**32 // SEED_STRIDE - 1


class DemoPreset(StrictModel):
    """How large a demo run is; frozen, so that one run cannot change it under another."""

    model_config = ConfigDict(frozen=True)

    name: str = Field(description="Stored in the run folder: a folder holds runs of one preset only.")
    seconds: dict[str, float] = Field(description="Recording per subset of each split (train, val, test), "
                                      "shared over layouts and flights.")
    k: int = Field(ge=1, description="LiDAR scans accumulated per frame.")
    model: str = Field(description="Model preset of configs/model (or a path).")
    imgsz: tuple[int, int] = Field(description="Network input (width, height).")
    epochs: int = Field(ge=1)
    batch: int = Field(ge=1)
    lr: float = Field(gt=0)
    optimizer: Literal["sgd", "adam"]
    val_every: int = Field(ge=1, description="Validate every this many epochs (and after the last).")
    method: Method = "discretized"
    gamma: float = Field(0.1, gt=0)
    augment: dict[str, float | str] = Field(default_factory=dict, description="Augmentations that differ from the "
                                      "training config's defaults.")
    loss: dict[str, float | str] = Field(default_factory=dict, description="Loss options that differ from the "
                                         "training config's defaults (the reference's).")
    amp: Literal["auto", "native", "on", "off"] = Field("auto", description="Mixed precision of training "
                                                        "(the training config's amp).")
    channels_last: bool = Field(False, description="Train in the channels-last memory layout.")
    layouts: tuple[str, ...] = Field(get_args(Layout), min_length=1)
    train_flights: int = Field(1, ge=1, le=4, description="Training recordings per layout and flight pattern, "
                               "each with its own seed (scene, lighting, flight draw); they share the training "
                               "seconds. Val and test keep one.")
    track_seconds: float = Field(12.0, gt=0, description="Length of each of Table IV's four flights, which "
                                 "fusion detect runs with the fused model.")
    seed: int = Field(0, ge=0, le=MAX_SEED, description="Draws the world (every recording's seed) and the "
                      "training seed; 0 is the run the README shows.")

    @field_validator("seconds")
    @classmethod
    def _every_split(cls, v: dict[str, float]) -> dict[str, float]:
        from fusion_data.dataset.format import SPLITS

        if sorted(v) != sorted(SPLITS):
            raise _invalid(f"seconds for exactly {', '.join(SPLITS)} expected, got {', '.join(v) or 'none'}")
        if any(s <= 0 for s in v.values()):
            raise _invalid("recording seconds must be positive")
        return v

    @field_validator("augment")
    @classmethod
    def _known_augmentations(cls, v: dict[str, float | str]) -> dict[str, float | str]:
        from fusion_train.config import AugmentConfig

        return _checked_options(AugmentConfig, v, "augmentation")

    @field_validator("loss")
    @classmethod
    def _known_loss_options(cls, v: dict[str, float | str]) -> dict[str, float | str]:
        from fusion_train.config import LossConfig

        return _checked_options(LossConfig, v, "loss option")

    @field_validator("layouts")
    @classmethod
    def _known_layouts(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [layout for layout in v if layout not in get_args(Layout)]
        if unknown:
            raise _invalid(f"unknown layout {unknown[0]!r} (layouts: {', '.join(get_args(Layout))})")
        return v

    def replace(self, **changes: Any) -> DemoPreset:
        """A copy with ``changes``, validated as a loaded preset is."""
        return validate(DemoPreset, {**self.model_dump(), **changes}, f"preset {self.name}")


def _checked_options(model: type[StrictModel], v: dict[str, float | str], what: str) -> dict[str, float | str]:
    """``v`` when it is a valid partial ``model`` (a block of the training config), else one error naming each
    problem and the ``what`` s there are."""
    try:
        model.model_validate(v)
    except ValidationError as err:
        problems = "; ".join(f"{e['loc'][0]}: " + (f"unknown {what}" if e["type"] == "extra_forbidden" else e["msg"])
                             for e in err.errors())
        raise _invalid(f"{problems} ({what}s: {', '.join(model.model_fields)})") from err
    return v


def _invalid(message: str) -> PydanticCustomError:
    """A validation error whose message is shown as is (no "Value error," before it)."""
    return PydanticCustomError("demo_preset", "{message}", {"message": message})


def load_preset(name_or_path: str | Path) -> DemoPreset:
    """A shipped preset by name (``quick``, ``default``, ``full``) or a preset file by path."""
    return load_model(DemoPreset, resolve_preset(KIND, name_or_path))


def train_settings(preset: DemoPreset) -> tuple[ModelConfig, TrainConfig]:
    """The model and training configs every model of a run of ``preset`` trains with.

    SGD gets darknet's long warm-up and step schedule, Adam a short warm-up and a cosine schedule.
    """
    from fusion_train.config import AugmentConfig, LossConfig, ModelConfig, TrainConfig

    sgd = preset.optimizer == "sgd"
    model_cfg = load_model(ModelConfig, resolve_preset("model", preset.model))
    cfg = TrainConfig(epochs=preset.epochs, batch=preset.batch, imgsz=preset.imgsz, optimizer=preset.optimizer,
                      lr=preset.lr, burn_in=1000 if sgd else 50, schedule="step" if sgd else "cosine",
                      val_every=preset.val_every, augment=AugmentConfig(**preset.augment),
                      loss=LossConfig(**preset.loss), amp=preset.amp, channels_last=preset.channels_last,
                      seed=preset.seed)
    return model_cfg, cfg


def trains_mixed(preset: DemoPreset, device: str) -> bool:
    """Whether the preset's models train with mixed precision on ``device`` (``amp: native`` asks the CPU)."""
    import torch
    from fusion_train.devices import mixed_precision

    return mixed_precision(train_settings(preset)[1], torch.device(device))
