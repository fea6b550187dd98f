"""``fusion export``: a checkpoint as ONNX or TorchScript, with its metadata and a parity check.

Outputs of the exported graph, in order:

- ``detections`` (B, N, 9 + C), unless ``raw_only``: every anchor and cell
  decoded as :func:`fusion_train.decode.decode` does (``cx, cy, w, h`` in
  input pixels, the four sigmas, objectness, class probabilities). The
  Gaussian score and NMS stay outside the graph (as ``postprocess`` does
  them): per-class greedy NMS and darknet's one-detection-per-class rule have
  no faithful ONNX operator, and keeping them outside leaves the threshold a
  choice of the consumer (0.005 for mAP, higher for a drone's tracker).
- ``head32``, ``head16``, ``head8``: the raw head outputs (B, 3 (9 + C), H/s, W/s).

Input ``images`` (B, C, H, W) float32 (float16 with ``half``), normalised as
the checkpoint's ``normalization`` says; batch is dynamic, and height and
width too with ``dynamic``.

Metadata (ONNX ``metadata_props``, TorchScript ``_extra_files["fusion.json"]``):
format and version, class names, modality, channels, input size,
normalisation, anchors, strides, output layout, opset.

ONNX uses PyTorch's TorchScript-based exporter, which writes the opset asked
for; the dynamo exporter may silently write another (it stays at 18). The
file's declared opset is checked after export, ``onnx.checker`` runs, and
onnxruntime is compared with PyTorch on a random input: an export that
misses the tolerance is an error and nothing is written. The raw heads must
agree to 1e-4 (TorchScript 1e-5); the decoded output, whose sizes in pixels
are exp() of the heads, to 1e-4 plus 1e-6 of the value; ``half`` models to
5e-2 plus 1 % (against float16 PyTorch; the difference to the float32
checkpoint is reported too).
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from fusion_train.checkpoint import load_checkpoint
from fusion_train.config import MODALITY_CHANNELS, ModelConfig
from fusion_train.decode import DETECTION_COLUMNS, decode
from fusion_train.model import STRIDES, GaussianYOLOv3, build_model
from torch import nn

from fusion_data.errors import ConfigError, InputError, StateError

EXPORT_FORMAT = "fusion-export"
EXPORT_VERSION = 1
TOLERANCE = {"onnx": 1e-4, "torchscript": 1e-5}
HALF_TOLERANCE = 5e-2
HALF_RTOL = 1e-2
DECODED_RTOL = 1e-6
#: Opsets the TorchScript-based exporter writes (11: CumSum, used by the decoding's cell grid).
MIN_OPSET, MAX_OPSET = 11, 23
DECODED_COLUMNS = ("cx", "cy", "w", "h", "sigma_x", "sigma_y", "sigma_w", "sigma_h", "objectness")


class ExportedDetector(nn.Module):
    """The detector with its decoding in the graph; returns (detections, head32, head16, head8) or the heads."""

    def __init__(self, model: GaussianYOLOv3, raw_only: bool = False) -> None:
        super().__init__()
        self.model, self.raw_only = model, raw_only

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        heads = self.model(images)
        if self.raw_only:
            return heads
        return (decode(heads, self.model.anchors, self.model.num_classes).to(images.dtype), *heads)


@dataclass
class ExportSummary:
    """What an export wrote and how close it is to PyTorch."""

    path: Path
    format: str
    max_abs_diff: float
    tolerance: float
    rtol: float
    fp32_diff: float  # to the float32 checkpoint (equals max_abs_diff unless half)
    metadata: dict


def model_from_checkpoint(ckpt: dict) -> GaussianYOLOv3:
    """The eval-mode model of a checkpoint (its EMA weights when it kept them)."""
    model = build_model(ModelConfig.model_validate(ckpt["model"]), ckpt["modality"], len(ckpt["classes"]))
    model.load_state_dict(ckpt["ema"] if ckpt.get("ema") is not None else ckpt["state_dict"])
    return model.eval()


def metadata(ckpt: dict, imgsz: tuple[int, int], fmt: str, opset: int | None, dynamic: bool, raw_only: bool,
             half: bool, source: Path) -> dict:
    """Everything a consumer needs to run the exported model."""
    classes = list(ckpt["classes"])
    return {"format": EXPORT_FORMAT, "format_version": EXPORT_VERSION, "export": fmt, "opset": opset,
            "classes": classes, "modality": ckpt["modality"], "channels": list(MODALITY_CHANNELS[ckpt["modality"]]),
            "imgsz": list(imgsz), "dynamic_hw": dynamic, "normalization": ckpt["normalization"],
            "anchors": [list(a) for a in ckpt["anchors"]], "strides": list(STRIDES), "dtype": "float16" if half
            else "float32", "outputs": (["head32", "head16", "head8"] if raw_only
                                        else ["detections", "head32", "head16", "head8"]),
            "detection_columns": [*DECODED_COLUMNS, *classes], "postprocess_columns": list(DETECTION_COLUMNS),
            "model": ckpt["model"], "source": source.name,
            "source_sha256": hashlib.sha256(source.read_bytes()).hexdigest()}


def export(checkpoint: str | Path, fmt: str, out: str | Path | None = None, imgsz: tuple[int, int] | None = None,
           dynamic: bool = False, opset: int = 17, half: bool = False, raw_only: bool = False,
           device: str = "cpu") -> ExportSummary:
    """Export a checkpoint; see the module docstring.

    Raises:
        InputError: the checkpoint is unreadable.
        ConfigError: an unknown format or opset, an input size not a multiple of 32, an output
            path that is the checkpoint.
        StateError: the exported model does not reproduce PyTorch within the tolerance, or the
            exporter wrote another opset than asked.
    """
    checkpoint = Path(checkpoint)
    if fmt not in TOLERANCE:
        raise ConfigError(f"--format {fmt!r}: expected onnx or torchscript")
    ckpt = load_checkpoint(checkpoint)
    size = tuple(imgsz) if imgsz is not None else tuple(ckpt.get("imgsz", (512, 512)))
    if any(s < 32 or s % 32 for s in size):
        raise ConfigError(f"--imgsz {size[0]}x{size[1]}: both sides must be positive multiples of 32")
    suffix = {"onnx": ".onnx", "torchscript": ".torchscript"}[fmt]
    path = Path(out) if out is not None else checkpoint.with_suffix(suffix)
    if path.resolve() == checkpoint.resolve():
        raise ConfigError(f"--out {path}: that is the checkpoint itself; choose another file")
    if fmt == "onnx" and not MIN_OPSET <= opset <= MAX_OPSET:
        raise ConfigError(f"--opset {opset}: this exporter writes opsets {MIN_OPSET} to {MAX_OPSET}")
    dev = torch.device(device)
    dtype = torch.float16 if half else torch.float32
    model = model_from_checkpoint(ckpt).to(dev, dtype)
    wrapper = ExportedDetector(model, raw_only).eval()
    w, h = size
    channels = len(MODALITY_CHANNELS[ckpt["modality"]])
    gen = torch.Generator().manual_seed(0)
    example = torch.rand(2, channels, h, w, generator=gen).to(dev, dtype)
    meta = metadata(ckpt, size, fmt, opset if fmt == "onnx" else None, dynamic or fmt == "torchscript", raw_only,
                    half, checkpoint)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with torch.no_grad():
            reference = [t.float().cpu().numpy() for t in wrapper(example)]
            fp32 = reference
            if half:  # how far float16 moves the outputs from the float32 checkpoint (reported, not bounded)
                full = ExportedDetector(model_from_checkpoint(ckpt).to(dev), raw_only).eval()
                fp32 = [t.cpu().numpy() for t in full(example.float())]
        if fmt == "onnx":
            _export_onnx(wrapper, example, tmp, opset, dynamic, meta)
            outputs = _run_onnx(tmp, example.cpu().numpy())
        else:
            _export_torchscript(wrapper, example, tmp, meta)
            outputs = _run_torchscript(tmp, example, dev)
        diff = max(float(np.abs(a - b).max()) for a, b in zip(reference, outputs))
        tol = HALF_TOLERANCE if half else TOLERANCE[fmt]
        # The raw heads are held to the absolute tolerance. Decoded widths and heights are exp() of them
        # times the anchor, in pixels, so their float32 rounding grows with their size: the decoded output
        # may also differ by 1e-6 of its value (float16: 1 %, its 11 bits round a 100-pixel size to 1/16).
        rtol = HALF_RTOL if half else DECODED_RTOL
        for name, a, b in zip(meta["outputs"], reference, outputs):
            allowed = tol + (rtol * np.abs(a) if name == "detections" or half else 0.0)
            if not (np.abs(a - b) <= allowed).all():
                raise StateError(f"{path}: the exported model's {name} differs from PyTorch by up to "
                                 f"{float(np.abs(a - b).max()):.3g} (tolerance {tol:g}"
                                 f"{f' + {rtol:g} x |value|' if name == 'detections' or half else ''}); "
                                 "nothing written")
        fp32_diff = max(float(np.abs(a - b).max()) for a, b in zip(fp32, outputs))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return ExportSummary(path, fmt, diff, tol, rtol, fp32_diff, meta)


def _export_onnx(wrapper: nn.Module, example: torch.Tensor, path: Path, opset: int, dynamic: bool,
                 meta: dict) -> None:
    import onnx

    names = meta["outputs"]
    axes = {"images": {0: "batch", 2: "height", 3: "width"} if dynamic else {0: "batch"}}
    for n in names:
        axes[n] = {0: "batch", 1: "anchors"} if n == "detections" else (
            {0: "batch", 2: f"{n}_h", 3: f"{n}_w"} if dynamic else {0: "batch"})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript-based exporter announces its deprecation
        try:
            torch.onnx.export(wrapper, (example,), str(path), opset_version=opset, input_names=["images"],
                              output_names=names, dynamic_axes=axes, dynamo=False, do_constant_folding=True)
        except RuntimeError as err:
            if "opset" in str(err).lower():
                raise ConfigError(f"--opset {opset}: {str(err).strip().splitlines()[-1][:200]}") from None
            raise
    proto = onnx.load(str(path))
    declared = next((o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")), None)
    if declared != opset:
        raise StateError(f"the exporter wrote opset {declared}, not the {opset} asked for; nothing written")
    onnx.checker.check_model(proto)
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value if isinstance(value, str) else json.dumps(value)
    onnx.save(proto, str(path))


def _run_onnx(path: Path, x: np.ndarray) -> list[np.ndarray]:
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return [o.astype(np.float32) for o in session.run(None, {"images": x})]


def _export_torchscript(wrapper: nn.Module, example: torch.Tensor, path: Path, meta: dict) -> None:
    # TorchScript is deprecated in favour of torch.export, but it is what C++ and mobile runtimes load today
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        traced = torch.jit.trace(wrapper, (example,), check_trace=False)
        torch.jit.save(traced, str(path), _extra_files={"fusion.json": json.dumps(meta)})


def load_torchscript(path: Path, device: torch.device, extra: dict | None = None) -> torch.jit.ScriptModule:
    """``torch.jit.load`` without its deprecation warning (see :func:`_export_torchscript`)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.load(str(path), map_location=device, _extra_files=extra if extra is not None else {})


def _run_torchscript(path: Path, x: torch.Tensor, device: torch.device) -> list[np.ndarray]:
    module = load_torchscript(path, device)
    with torch.no_grad():
        return [t.float().cpu().numpy() for t in module(x)]


def read_onnx_metadata(path: str | Path) -> dict:
    """The fusion metadata of an exported ONNX file.

    Raises:
        InputError: not a readable ONNX file, or not one exported by fusion (or of another version).
    """
    import onnx

    path = Path(path)
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as err:  # noqa: BLE001 - protobuf raises DecodeError and others for damaged files
        raise InputError(f"{path}: not a readable ONNX file (truncated or damaged?): {str(err)[:200]}") from None
    return _check_meta(path, {p.key: p.value for p in proto.metadata_props})


def read_torchscript_metadata(extra: str, path: Path) -> dict:
    """The fusion metadata stored beside a TorchScript module."""
    if not extra:
        raise InputError(f"{path}: a TorchScript file without fusion metadata (not exported by fusion export)")
    try:
        raw = json.loads(extra)
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: damaged fusion metadata ({err})") from None
    if not isinstance(raw, dict):
        raise InputError(f"{path}: damaged fusion metadata (not a mapping)")
    return _check_meta(path, raw)


#: Metadata keys a consumer needs, and their types.
REQUIRED_META = {"classes": list, "modality": str, "imgsz": list, "normalization": dict, "anchors": list,
                 "outputs": list}


def _check_meta(path: Path, raw: dict) -> dict:
    meta = {}
    for k, v in raw.items():
        try:
            meta[k] = json.loads(v) if isinstance(v, str) and v[:1] in "[{0123456789tfn-" else v
        except json.JSONDecodeError:
            meta[k] = v
    if meta.get("format") != EXPORT_FORMAT:
        raise InputError(f"{path}: no fusion metadata (not exported by fusion export)")
    if meta.get("format_version") != EXPORT_VERSION:
        raise InputError(f"{path}: export format version {meta.get('format_version')}, this fusion reads "
                         f"version {EXPORT_VERSION}")
    bad = [k for k, t in REQUIRED_META.items() if not isinstance(meta.get(k), t)]
    if bad:
        raise InputError(f"{path}: fusion metadata without a valid {', '.join(bad)}")
    if meta["modality"] not in MODALITY_CHANNELS or len(meta["anchors"]) != 9:
        raise InputError(f"{path}: fusion metadata with modality {meta['modality']!r} and {len(meta['anchors'])} "
                         "anchors (expected fused, rgb or xyz, and nine)")
    return meta
