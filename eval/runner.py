"""A detector file of any kind behind one call: checkpoints, exported ONNX and TorchScript models.

``load_runner(path)`` reads the file's metadata (modality, channels, class
names, normalisation, anchors, input size) and returns a :class:`Runner`
whose ``decoded(images)`` gives the (B, N, 9 + C) rows of
:func:`fusion_train.decode.decode`, so ``fusion eval`` treats an exported
model exactly as the checkpoint it came from.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from fusion_train.checkpoint import load_checkpoint
from fusion_train.config import MODALITY_CHANNELS
from fusion_train.data import Normalization
from fusion_train.decode import decode
from fusion_train.export import (
    load_torchscript,
    model_from_checkpoint,
    read_onnx_metadata,
    read_torchscript_metadata,
)

from fusion_data.errors import InputError

ONNX_SUFFIXES = (".onnx",)
TORCHSCRIPT_SUFFIXES = (".torchscript", ".ts", ".jit")


@dataclass
class Runner:
    """A loaded detector: its identity and metadata, and the decoded-rows function."""

    path: Path
    kind: str
    modality: str
    channels: list[str]
    classes: list[str]
    normalization: Normalization
    anchors: list[list[float]]
    imgsz: tuple[int, int]
    sha256: str
    decoded: Callable[[torch.Tensor], torch.Tensor]
    device: torch.device

    def identity(self) -> dict:
        """What results files record about the model."""
        return {"path": str(self.path.resolve()), "name": self.path.name, "kind": self.kind, "sha256": self.sha256,
                "modality": self.modality, "channels": self.channels, "classes": self.classes,
                "imgsz": list(self.imgsz), "normalization": self.normalization.to_dict()}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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
        InputError: missing, unreadable or damaged file, or a file without fusion metadata.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such model file")
    dev = torch.device(device)
    kind = _kind(path)
    if kind == "onnx":
        meta = read_onnx_metadata(path)
        decoded = _onnx_decoded(path, meta, dev)
    elif kind == "torchscript":
        extra = {"fusion.json": ""}
        try:
            module = load_torchscript(path, dev, extra)
        except Exception as err:  # noqa: BLE001 - torch raises RuntimeError and others for damaged archives
            raise InputError(f"{path}: not a readable TorchScript file (truncated or damaged?): "
                             f"{str(err).strip().splitlines()[0][:200] if str(err).strip() else err!r}") from None
        meta = read_torchscript_metadata(extra["fusion.json"], path)
        decoded = _torchscript_decoded(module, meta, dev)
    else:
        ckpt = load_checkpoint(path)
        model = model_from_checkpoint(ckpt).to(dev)
        meta = {"modality": ckpt["modality"], "channels": ckpt.get("channels"), "classes": ckpt["classes"],
                "normalization": ckpt["normalization"], "anchors": ckpt["anchors"],
                "imgsz": ckpt.get("imgsz", [512, 512])}

        @torch.no_grad()
        def decoded(images: torch.Tensor) -> torch.Tensor:
            return decode(model(images.to(dev)), model.anchors, model.num_classes)

    return Runner(path, kind, meta["modality"], list(meta.get("channels") or MODALITY_CHANNELS[meta["modality"]]),
                  [str(c) for c in meta["classes"]], Normalization.from_dict(meta["normalization"]),
                  [list(a) for a in meta["anchors"]], tuple(int(v) for v in meta["imgsz"]), _sha256(path),
                  decoded, dev)


def _onnx_decoded(path: Path, meta: dict, dev: torch.device) -> Callable[[torch.Tensor], torch.Tensor]:
    import onnxruntime as ort

    try:
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as err:  # noqa: BLE001 - onnxruntime raises its own exception types
        raise InputError(f"{path}: onnxruntime cannot load it: {str(err).splitlines()[0][:200]}") from None
    names = [o.name for o in session.get_outputs()]
    dtype = np.float16 if meta.get("dtype") == "float16" else np.float32
    anchors = torch.tensor(meta["anchors"], dtype=torch.float32)
    n_classes = len(meta["classes"])

    def decoded(images: torch.Tensor) -> torch.Tensor:
        outs = session.run(None, {"images": images.cpu().numpy().astype(dtype)})
        if "detections" in names:
            return torch.from_numpy(outs[names.index("detections")].astype(np.float32))
        return decode(tuple(torch.from_numpy(o.astype(np.float32)) for o in outs), anchors, n_classes)

    return decoded


def _torchscript_decoded(module: torch.jit.ScriptModule, meta: dict,
                         dev: torch.device) -> Callable[[torch.Tensor], torch.Tensor]:
    dtype = torch.float16 if meta.get("dtype") == "float16" else torch.float32
    anchors = torch.tensor(meta["anchors"], dtype=torch.float32)
    n_classes = len(meta["classes"])
    has_detections = "detections" in meta.get("outputs", [])

    @torch.no_grad()
    def decoded(images: torch.Tensor) -> torch.Tensor:
        outs = module(images.to(dev, dtype))
        if has_detections:
            return outs[0].float()
        return decode(tuple(o.float() for o in outs), anchors, n_classes)

    return decoded
