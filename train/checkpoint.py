"""Checkpoints: one dict per file, saved with ``torch.save`` and read back with ``torch.load(weights_only=True)``.

Contents: ``format``, ``format_version``; the identity block
(:class:`CheckpointMeta`: the model config with its architecture, modality,
channels, class names, input normalisation, anchors, input size, and for
runs the training config and the dataset's identity); ``state_dict`` (and
``ema`` when kept); and for resuming the run state the trainer writes
(optimizer and schedule state, epoch and iteration, RNG states, best metric).
Only tensors and plain Python values are stored, so ``weights_only`` loading
(no arbitrary code from a downloaded file) works.

Every reader goes through :func:`read_checkpoint`, which validates the
identity block in one place: a checkpoint that is damaged, of another
format, or inconsistent (a bad normalisation block or input size, weights
that do not fit the declared model) is a one-line :class:`InputError` that
names the file.

Files are written under a temporary name, flushed to the disk and renamed: a
kill or a full disk at any moment leaves either the old checkpoint or the new
one, never half of one.
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast, get_args

import torch
from fusion_train.config import MODALITY_CHANNELS, Modality, ModelConfig, TrainConfig
from fusion_train.data import Normalization
from fusion_train.detectors import get_detector
from fusion_train.detectors.base import Detector
from pydantic import ValidationError
from torch import nn

from fusion_data.errors import FusionError, InputError
from fusion_data.files import atomic_write, fs_error

CHECKPOINT_FORMAT = "fusion-checkpoint"
CHECKPOINT_VERSION = 1
#: Keys every checkpoint holds besides the format fields.
REQUIRED_KEYS = ("model", "modality", "classes", "normalization", "state_dict")
#: The input size of checkpoints that do not record one.
DEFAULT_IMGSZ = (512, 512)


@dataclass(frozen=True)
class CheckpointMeta:
    """The identity block: what the weights are, how inputs are fed, and (for runs) what they were trained on."""

    model: ModelConfig
    modality: Modality
    classes: tuple[str, ...]
    normalization: Normalization
    imgsz: tuple[int, int] = DEFAULT_IMGSZ
    train: TrainConfig | None = None
    dataset: dict[str, Any] | None = field(default=None, compare=False)

    @property
    def architecture(self) -> str:
        return self.model.architecture

    @property
    def detector(self) -> Detector:
        return get_detector(self.model.architecture)

    @property
    def channels(self) -> tuple[str, ...]:
        return MODALITY_CHANNELS[self.modality]

    @property
    def anchors(self) -> list[list[float]]:
        return [[float(w), float(h)] for w, h in self.model.anchors]

    def to_dict(self) -> dict[str, Any]:
        """The block as the checkpoint stores it (plain values)."""
        d: dict[str, Any] = {"model": self.model.model_dump(mode="json"), "modality": self.modality,
                             "channels": list(self.channels), "classes": list(self.classes),
                             "normalization": self.normalization.to_dict(), "anchors": self.anchors,
                             "imgsz": list(self.imgsz)}
        if self.train is not None:
            d["train_config"] = self.train.model_dump(mode="json")
        if self.dataset is not None:
            d["dataset"] = self.dataset
        return d

    @classmethod
    def from_checkpoint(cls, ckpt: dict[str, Any], path: Path) -> CheckpointMeta:
        """The block of a checkpoint dict, validated.

        Raises:
            InputError: naming ``path`` and the first field that is missing or wrong.
        """
        missing = [k for k in REQUIRED_KEYS if k not in ckpt]
        if missing:
            raise InputError(f"{path}: checkpoint lacks {', '.join(missing)}")
        model = _config(ModelConfig, ckpt["model"], path, "model config")
        _check_anchors(ckpt, model, path)
        modality = _modality(ckpt, path)
        train = _config(TrainConfig, ckpt["train_config"], path, "training config") if "train_config" in ckpt else None
        dataset = ckpt.get("dataset")
        if dataset is not None and not isinstance(dataset, dict):
            raise InputError(f"{path}: checkpoint dataset identity is a {type(dataset).__name__}, not a mapping")
        return cls(model, modality, _classes(ckpt, path), _normalization(ckpt["normalization"], path),
                   _imgsz(ckpt.get("imgsz", DEFAULT_IMGSZ), path), train, dataset)


def _config(kind: type[ModelConfig] | type[TrainConfig], value: object, path: Path, what: str) -> Any:
    if not isinstance(value, dict):
        raise InputError(f"{path}: checkpoint {what} is a {type(value).__name__}, not a mapping")
    try:
        return kind.model_validate(value)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "(top level)"
        raise InputError(f"{path}: bad {what}: {where}: {first['msg']}") from err


def _check_anchors(ckpt: dict[str, Any], model: ModelConfig, path: Path) -> None:
    """The stored anchors (export metadata comes from them) must be the model config's (the network's)."""
    if "anchors" not in ckpt:
        return
    try:
        stored = [[float(w), float(h)] for w, h in ckpt["anchors"]]
    except (TypeError, ValueError) as err:
        raise InputError(f"{path}: checkpoint anchors are not (w, h) pairs") from err
    if stored != [[float(w), float(h)] for w, h in model.anchors]:
        raise InputError(f"{path}: checkpoint anchors differ from its model config's anchors")


def _modality(ckpt: dict[str, Any], path: Path) -> Modality:
    modality = ckpt["modality"]
    if modality not in get_args(Modality):
        raise InputError(f"{path}: checkpoint modality {modality!r}: expected fused, rgb or xyz")
    channels = ckpt.get("channels")
    if channels and list(channels) != list(MODALITY_CHANNELS[modality]):
        raise InputError(f"{path}: checkpoint channels {channels} do not match its modality {modality} "
                         f"({','.join(MODALITY_CHANNELS[modality])})")
    return cast(Modality, modality)


def _classes(ckpt: dict[str, Any], path: Path) -> tuple[str, ...]:
    classes = ckpt["classes"]
    if not isinstance(classes, (list, tuple)) or not classes or not all(isinstance(c, str) for c in classes):
        raise InputError(f"{path}: checkpoint classes {classes!r}: expected a non-empty list of names")
    return tuple(classes)


def _normalization(value: object, path: Path) -> Normalization:
    try:
        return Normalization.from_dict(value)
    except ValueError as err:
        raise InputError(f"{path}: bad normalization block: {err}") from err


def _imgsz(value: object, path: Path) -> tuple[int, int]:
    if not (isinstance(value, (list, tuple)) and len(value) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= 32 and v % 32 == 0 for v in value)):
        raise InputError(f"{path}: checkpoint imgsz {value!r}: expected [width, height], positive multiples of 32")
    return int(value[0]), int(value[1])


@dataclass
class Checkpoint:
    """A read and validated checkpoint: its identity block and the whole dict."""

    path: Path
    meta: CheckpointMeta
    payload: dict[str, Any]

    @property
    def scored_weights(self) -> dict[str, torch.Tensor]:
        """The weights that were validated: the EMA when the run kept one, else ``state_dict``."""
        ema = self.payload.get("ema")
        return ema if ema is not None else self.payload["state_dict"]

    def model(self) -> nn.Module:
        """The eval-mode network with the scored weights, on the CPU."""
        return restore_model(self.meta, self.scored_weights, self.path).eval()


def restore_model(meta: CheckpointMeta, state: object, path: Path) -> nn.Module:
    """The network ``meta`` declares, with ``state`` loaded.

    Raises:
        InputError: the weights do not fit the declared network (names ``path``).
    """
    model = meta.detector.build(meta.model, len(meta.channels), len(meta.classes))
    fit_weights(model, state, path, f"{meta.architecture} {meta.model.name} ({meta.modality}, "
                f"{len(meta.classes)} class{'es' if len(meta.classes) != 1 else ''})")
    return model


def fit_weights(model: nn.Module, state: object, path: Path, declared: str) -> None:
    """Load a state dict into ``model``, or say in one line how it does not fit ``declared``."""
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise InputError(f"{path}: checkpoint weights are not a mapping of tensors")
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    extra = [k for k in state if k not in own]
    shaped = [k for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    problems = [f"{len(missing)} missing (e.g. {missing[0]})" if missing else "",
                f"{len(extra)} unexpected (e.g. {extra[0]})" if extra else "",
                (f"{len(shaped)} of another shape (e.g. {shaped[0]} {tuple(state[shaped[0]].shape)}, the model has "
                 f"{tuple(own[shaped[0]].shape)})") if shaped else ""]
    if any(problems):
        raise InputError(f"{path}: the weights do not fit the declared model {declared}: tensors "
                         + ", ".join(p for p in problems if p))
    try:
        model.load_state_dict(state)
    except RuntimeError as err:
        raise InputError(f"{path}: the weights do not fit the declared model {declared}") from err


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` (format fields added) to ``path`` atomically and durably.

    Raises:
        InputError: the file could not be written (a full disk, no permission); ``path`` keeps its old content.
    """
    path = Path(path)
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, **payload}, buf)
    try:
        atomic_write(path, buf.getbuffer(), durable=True)  # the buffer itself: no copy of a large checkpoint
    except OSError as err:
        raise fs_error(path, err, "cannot write the checkpoint") from err


def read_checkpoint(path: str | Path) -> Checkpoint:
    """A checkpoint, on the CPU, with its identity block validated.

    Raises:
        InputError: the file is missing, truncated or damaged, holds objects other than tensors and plain
            values, is not a fusion checkpoint or of another format version, or its identity block is wrong.
    """
    path = Path(path)
    ckpt = _load(path)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: not a fusion checkpoint (no '{CHECKPOINT_FORMAT}' format field)")
    if ckpt.get("format_version") != CHECKPOINT_VERSION:
        raise InputError(f"{path}: checkpoint format version {ckpt.get('format_version')}, this fusion reads "
                         f"version {CHECKPOINT_VERSION}")
    try:
        meta = CheckpointMeta.from_checkpoint(ckpt, path)
    except FusionError:
        raise
    except Exception as err:
        raise InputError(f"{path}: damaged checkpoint identity block ({type(err).__name__}: {err})") from err
    return Checkpoint(path, meta, ckpt)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint's dict, on the CPU, validated as :func:`read_checkpoint` does."""
    return read_checkpoint(path).payload


_UNSUPPORTED = re.compile(r"Unsupported global: GLOBAL (\S+)")


def _load(path: Path) -> object:
    if not path.is_file():
        raise InputError(f"{path}: no such checkpoint")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except OSError as err:
        raise fs_error(path, err, "cannot read the checkpoint") from err
    except Exception as err:
        text = str(err)
        if "Weights only load failed" in text:
            found = _UNSUPPORTED.search(text)
            what = f" (such as {found.group(1)})" if found else ""
            raise InputError(f"{path}: refused: the file holds objects that are not plain tensors and values{what}, "
                             "and checkpoints are read without running code from the file") from err
        first = text.strip().splitlines()[0] if text.strip() else type(err).__name__
        raise InputError(f"{path}: not a readable checkpoint (truncated or damaged?): {first[:200]}") from err
