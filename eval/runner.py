"""A detector file of any kind behind one call: checkpoints, exported ONNX and TorchScript models.

``load_runner(path)`` reads the file's metadata (architecture, modality,
channels, class names, normalisation, anchors, input size) and returns a
:class:`Runner` whose ``decoded(images)`` gives the (B, N, 9 + C) rows of the
one decoded layout (:mod:`fusion_train.detectors.base`), decoded by the
file's architecture, so ``fusion eval`` treats an exported model exactly as
the checkpoint it came from.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np
import torch
from fusion_train.checkpoint import read_checkpoint
from fusion_train.config import MODALITY_CHANNELS, Modality
from fusion_train.data import Normalization
from fusion_train.detectors import DEFAULT_ARCHITECTURE, get_detector
from fusion_train.export import load_torchscript, read_onnx_metadata, read_torchscript_metadata

from fusion_data.errors import InputError
from fusion_data.files import sha256_file

ONNX_SUFFIXES = (".onnx",)
TORCHSCRIPT_SUFFIXES = (".torchscript", ".ts", ".jit")


@dataclass
class Runner:
    """A loaded detector: its identity and metadata, and the decoded-rows function."""

    path: Path
    kind: str
    modality: Modality
    channels: list[str]
    classes: list[str]
    normalization: Normalization
    anchors: list[list[float]]
    imgsz: tuple[int, int]
    sha256: str
    decoded: Callable[[torch.Tensor], torch.Tensor]
    device: torch.device
    architecture: str = DEFAULT_ARCHITECTURE
    dataset: dict | None = None  # the training dataset's identity, where the file records it (checkpoints)

    def identity(self) -> dict:
        """What results files record about the model."""
        return {"path": str(self.path.resolve()), "name": self.path.name, "kind": self.kind, "sha256": self.sha256,
                "modality": self.modality, "channels": self.channels, "classes": self.classes,
                "imgsz": list(self.imgsz), "normalization": self.normalization.to_dict()}


def _kind(path: Path) -> str:
    """onnx, torchscript or checkpoint, by suffix, and by content for a TorchScript archive named ``.pt``."""
    import zipfile

    suffix = path.suffix.lower()
    if suffix in ONNX_SUFFIXES:
        return "onnx"
    if suffix in TORCHSCRIPT_SUFFIXES:
        return "torchscript"
    try:
        with zipfile.ZipFile(path) as z:
            if any(n.endswith("/constants.pkl") for n in z.namelist()):
                return "torchscript"
    except (zipfile.BadZipFile, OSError):
        pass
    return "checkpoint"


def load_runner(path: str | Path, device: str = "cpu") -> Runner:
    """The detector in ``path`` (a checkpoint, ``.onnx``, TorchScript by suffix or content).

    Raises:
        InputError: missing, unreadable, damaged or inconsistent file, or a file without fusion metadata.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such model file")
    dev = torch.device(device)
    kind = _kind(path)
    if kind == "onnx":
        meta = read_onnx_metadata(path)
        decoded = _onnx_decoded(path, meta)
    elif kind == "torchscript":
        meta, decoded = _torchscript(path, dev)
    else:
        meta, decoded = _checkpoint(path, dev)
    try:
        norm = Normalization.from_dict(meta["normalization"])
    except ValueError as err:
        raise InputError(f"{path}: bad normalization block in its metadata: {err}") from err
    return Runner(path, kind, cast(Modality, meta["modality"]),
                  list(meta.get("channels") or MODALITY_CHANNELS[meta["modality"]]),
                  [str(c) for c in meta["classes"]], norm, [list(a) for a in meta["anchors"]],
                  (int(meta["imgsz"][0]), int(meta["imgsz"][1])), sha256_file(path)[0], decoded, dev,
                  meta.get("architecture", meta.get("model", {}).get("architecture", DEFAULT_ARCHITECTURE)),
                  meta.get("dataset") if isinstance(meta.get("dataset"), dict) else None)


def _checkpoint(path: Path, dev: torch.device) -> tuple[dict, Callable[[torch.Tensor], torch.Tensor]]:
    """A checkpoint's metadata (validated) and its eval-mode network's decoded rows."""
    ckpt = read_checkpoint(path)
    model = ckpt.model().to(dev)
    detector, num_classes = ckpt.meta.detector, len(ckpt.meta.classes)
    meta = ckpt.meta.to_dict()

    @torch.no_grad()
    def decoded(images: torch.Tensor) -> torch.Tensor:
        return detector.decode(model(images.to(dev)), model.anchors, num_classes)

    return meta, decoded


def _torchscript(path: Path, dev: torch.device) -> tuple[dict, Callable[[torch.Tensor], torch.Tensor]]:
    extra = {"fusion.json": ""}
    try:
        module = load_torchscript(path, dev, extra)
    except Exception as err:
        raise InputError(f"{path}: not a readable TorchScript file (truncated or damaged?): "
                         f"{str(err).strip().splitlines()[0][:200] if str(err).strip() else err!r}") from err
    meta = read_torchscript_metadata(extra["fusion.json"], path)
    return meta, _torchscript_decoded(module, meta, dev)


def _onnx_decoded(path: Path, meta: dict) -> Callable[[torch.Tensor], torch.Tensor]:
    import onnxruntime as ort

    try:
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as err:
        raise InputError(f"{path}: onnxruntime cannot load it: {str(err).splitlines()[0][:200]}") from err
    names = [o.name for o in session.get_outputs()]
    dtype = np.float16 if meta.get("dtype") == "float16" else np.float32
    anchors = torch.tensor(meta["anchors"], dtype=torch.float32).reshape(-1, 2)
    n_classes = len(meta["classes"])
    detector = get_detector(meta["architecture"])

    def decoded(images: torch.Tensor) -> torch.Tensor:
        outs = session.run(None, {"images": images.cpu().numpy().astype(dtype)})
        if "detections" in names:
            return torch.from_numpy(outs[names.index("detections")].astype(np.float32))
        return detector.decode(tuple(torch.from_numpy(o.astype(np.float32)) for o in outs), anchors, n_classes)

    return decoded


def _torchscript_decoded(module: torch.jit.ScriptModule, meta: dict,
                         dev: torch.device) -> Callable[[torch.Tensor], torch.Tensor]:
    dtype = torch.float16 if meta.get("dtype") == "float16" else torch.float32
    anchors = torch.tensor(meta["anchors"], dtype=torch.float32).reshape(-1, 2)
    n_classes = len(meta["classes"])
    has_detections = "detections" in meta.get("outputs", [])
    detector = get_detector(meta["architecture"])

    @torch.no_grad()
    def decoded(images: torch.Tensor) -> torch.Tensor:
        outs = module(images.to(dev, dtype))
        if has_detections:
            return outs[0].float()
        return detector.decode(tuple(o.float() for o in outs), anchors, n_classes)

    return decoded
