"""A training run as it is asked for: configs from presets with options over them, its folder, and resuming.

``fusion train`` and any caller from Python resolve a run the same way: the
model and training configs from a preset name or YAML file with the given
options laid over the training config; the run folder ``runs/<modality>``
unless one is given; and a resumed run keeps the settings it was started
with, so a setting given with ``--resume`` is an error rather than silently
ignored.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from fusion_train.checkpoint import load_checkpoint
from fusion_train.config import ModelConfig, TrainConfig

from fusion_data.config import load_model, resolve_preset
from fusion_data.errors import ConfigError
from fusion_data.overlay import overlay_config

#: Where runs go by default: ``runs/<modality>``.
RUNS = Path("runs")


def train_configs(model: str | Path, config: str | Path,
                  options: Mapping[str, Any]) -> tuple[ModelConfig, TrainConfig]:
    """The model config (preset or YAML) and the training config (preset or YAML) with ``options`` over it.

    Raises:
        ConfigError: an unknown preset, an invalid file, or an invalid option value.
    """
    model_cfg = load_model(ModelConfig, resolve_preset("model", model))
    return model_cfg, overlay_config(TrainConfig, resolve_preset("train", config), options)


def run_folder(modality: str, out: Path | None = None, resume: Path | None = None) -> Path:
    """The run's folder: the resumed run's, else ``out``, else ``runs/<modality>``."""
    if resume is not None:
        return resume
    return out if out is not None else RUNS / modality


def check_resume(run: Path, out: Path | None, given: Sequence[str]) -> None:
    """A resumed run keeps its own settings and folder.

    Args:
        run: the run folder to resume.
        out: an output folder given beside it (must be ``run`` itself).
        given: the settings given beside it, as the caller names them (``--batch``).

    Raises:
        ConfigError: a setting was given, or another output folder.
    """
    if given:
        raise ConfigError(f"--resume continues a run with its own settings; drop {', '.join(given)}")
    if out is not None and out.resolve() != run.resolve():
        raise ConfigError("--resume RUN writes into RUN; drop --out or give the same folder")


def resumed_configs(run: Path) -> dict[str, Any]:
    """The model and training configs resuming ``run`` continues with (from its ``last.pt``).

    Raises:
        InputError: no readable checkpoint in ``run``.
    """
    ckpt = load_checkpoint(run / "last.pt")
    return {"model": ckpt["model"], "train": ckpt.get("train_config")}
