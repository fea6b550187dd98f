"""``fusion export``: a checkpoint as ONNX or TorchScript, with its metadata and a parity check.

Outputs of the exported graph, in order:

- ``detections`` (B, N, 9 + C), unless ``raw_only``: every prediction
  decoded by the checkpoint's architecture into the one decoded layout
  (:mod:`fusion_train.detectors.base`: ``cx, cy, w, h`` in input pixels,
  the four sigmas, objectness, class probabilities). The Gaussian score and
  NMS stay outside the graph (as ``postprocess`` does them): per-class greedy
  NMS and darknet's one-detection-per-class rule have no faithful ONNX
  operator, and keeping them outside leaves the threshold a choice of the
  consumer (0.005 for mAP, higher for a drone's tracker). Its last dimension
  is declared as the fixed 9 + C.
- the raw outputs of the architecture (Gaussian YOLOv3: ``head32``,
  ``head16``, ``head8``, each (B, 3 (9 + C), H/s, W/s)).

Input ``images`` (B, C, H, W) float32 (float16 with ``half``), normalised as
the checkpoint's ``normalization`` says; batch is dynamic, and height and
width too with ``dynamic``.

Metadata (ONNX ``metadata_props``, TorchScript ``_extra_files["fusion.json"]``):
format and version, architecture, class names, modality, channels, input
size, normalisation, anchors, strides, output names and shapes, opset, and
the training dataset's identity as the checkpoint records it (its image
size and build settings, not its folder).

``int8`` (``fusion export --int8 DATASET``) quantizes the checked float32 ONNX
graph with ONNX Runtime, calibrated on the dataset (:mod:`fusion_train.quantize`),
and reports how the int8 file's detections agree with float32's.

ONNX uses PyTorch's TorchScript-based exporter, which writes the opset asked
for; the dynamo exporter may silently write another (it stays at 18). The
file's declared opset is checked after export, ``onnx.checker`` runs, and
onnxruntime is compared with PyTorch on a random input: an export that
misses the tolerance is an error and nothing is written (see
:func:`parity_tolerance` for the tolerances and their derivation).
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from fusion_train.checkpoint import Checkpoint, read_checkpoint
from fusion_train.data import Normalization
from fusion_train.decode import DETECTION_COLUMNS
from fusion_train.detectors import DEFAULT_ARCHITECTURE, architectures, detector_of, get_detector
from fusion_train.detectors.base import DECODED_COLUMNS, Detector
from fusion_train.quantize import CALIBRATION_SAMPLES, DEFAULT_METHOD, QUANTIZED_OPS, Agreement, Calibration
from torch import nn

from fusion_data.dataset.reader import Dataset
from fusion_data.errors import ConfigError, InputError, StateError
from fusion_data.files import check_out_file, fs_error, sha256_file, temp_path

EXPORT_FORMAT = "fusion-export"
EXPORT_VERSION = 1
#: Parity tolerance of the raw outputs, relative to their scale (see :func:`parity_tolerance`).
TOLERANCE = {"onnx": 1e-4, "torchscript": 1e-5}
HALF_TOLERANCE = 5e-2
HALF_RTOL = 1e-2
#: Opsets the TorchScript-based exporter writes (11: CumSum, used by the decoding's cell grid).
MIN_OPSET, MAX_OPSET = 11, 23
SUFFIXES = {"onnx": ".onnx", "torchscript": ".torchscript"}


class ExportedDetector(nn.Module):
    """The detector with its decoding in the graph; returns (detections, *raw outputs) or the raw outputs."""

    def __init__(self, model: nn.Module, raw_only: bool = False) -> None:
        super().__init__()
        self.model, self.raw_only = model, raw_only
        self.detector = detector_of(model)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        outputs = self.model(images)
        if self.raw_only:
            return tuple(outputs)
        decoded = self.detector.decode(outputs, self.model.anchors, self.model.num_classes)
        return (decoded.to(images.dtype), *outputs)


@dataclass
class ExportSummary:
    """What an export wrote and how close it is to PyTorch."""

    path: Path
    format: str
    max_abs_diff: float
    tolerance: float  # the absolute tolerance of the raw outputs (and of every decoded value)
    rtol: float  # the relative part: decoded sizes (every value with half)
    fp32_diff: float  # to the float32 checkpoint (equals max_abs_diff unless half)
    metadata: dict
    int8: Agreement | None = None  # with --int8: the int8 file against the float32 graph on validation samples


@dataclass(frozen=True)
class Int8Request:
    """``fusion export --int8``: the dataset whose training split calibrates (and whose validation split is
    compared), the samples and the method; or, for benchmarks, the network inputs that do both."""

    dataset: Path | None
    samples: int = CALIBRATION_SAMPLES
    method: str = DEFAULT_METHOD
    inputs: tuple[np.ndarray, ...] = ()  # (1, C, H, W) float32 inputs, used where ``dataset`` is None
    ops: tuple[str, ...] = QUANTIZED_OPS  # operator types quantized in the network's body

    def calibration(self, modality: str, norm: Normalization, imgsz: tuple[int, int]
                    ) -> tuple[list[np.ndarray], list[np.ndarray], Calibration]:
        """(calibration inputs, held-out inputs, their record): the training split calibrates, the validation
        split (else the test split, else the training split) is compared."""
        from fusion_train.quantize import CHECK_SAMPLES, sample_inputs

        if self.dataset is None:
            return list(self.inputs), list(self.inputs), Calibration(self.method, len(self.inputs), "given inputs",
                                                                     "given inputs", None)
        ds = Dataset(self.dataset)
        held_split = next(s for s in ("val", "test", "train") if s == "train" or ds.select(split=s))
        calib = sample_inputs(ds, "train", self.samples, modality, norm, imgsz)
        held = sample_inputs(ds, held_split, CHECK_SAMPLES, modality, norm, imgsz)
        return calib, held, Calibration(self.method, len(calib), "train", held_split, ds.meta.get("fingerprint"))


def model_from_checkpoint(ckpt: dict | Checkpoint, path: str | Path = "checkpoint") -> nn.Module:
    """The eval-mode model of a checkpoint (its EMA weights when it kept them), on the CPU.

    Raises:
        InputError: the checkpoint's identity block is wrong or its weights do not fit it.
    """
    if isinstance(ckpt, dict):
        from fusion_train.checkpoint import CheckpointMeta

        ckpt = Checkpoint(Path(path), CheckpointMeta.from_checkpoint(ckpt, Path(path)), ckpt)
    return ckpt.model()


def metadata(ckpt: Checkpoint, imgsz: tuple[int, int], fmt: str, opset: int | None, dynamic: bool,
             raw_only: bool, half: bool) -> dict:
    """Everything a consumer needs to run the exported model (output shapes are added once traced)."""
    meta, detector = ckpt.meta, ckpt.meta.detector
    classes = list(meta.classes)
    return {"format": EXPORT_FORMAT, "format_version": EXPORT_VERSION, "export": fmt, "opset": opset,
            "architecture": meta.architecture, "classes": classes, "modality": meta.modality,
            "channels": list(meta.channels), "imgsz": list(imgsz), "dynamic_hw": dynamic,
            "normalization": meta.normalization.to_dict(), "anchors": meta.anchors, "strides": list(detector.strides),
            "dtype": "float16" if half else "float32",
            "outputs": [*([] if raw_only else ["detections"]), *detector.raw_outputs],
            "detection_columns": [*DECODED_COLUMNS, *classes], "postprocess_columns": list(DETECTION_COLUMNS),
            "model": meta.model.model_dump(mode="json"), "source": ckpt.path.name,
            "source_sha256": sha256_file(ckpt.path)[0], "dataset": _dataset_identity(meta.dataset)}


def _dataset_identity(dataset: dict | None) -> dict | None:
    """What the checkpoint records of its training dataset (image size, build settings such as k and the
    up-sampling, classes, fingerprint), without the folder it was on: ``fusion detect`` prepares a recording's
    frames with those settings from an exported model as from its checkpoint."""
    return None if dataset is None else {k: v for k, v in dataset.items() if k != "path"}


@dataclass(frozen=True)
class _Request:
    """A checked export request."""

    ckpt: Checkpoint
    fmt: str
    path: Path
    imgsz: tuple[int, int]
    dynamic: bool
    opset: int
    half: bool
    raw_only: bool
    device: torch.device
    int8: Int8Request | None = None


def export(checkpoint: str | Path, fmt: str, out: str | Path | None = None, imgsz: tuple[int, int] | None = None,
           dynamic: bool = False, opset: int = 17, half: bool = False, raw_only: bool = False,
           device: str = "cpu", int8: Int8Request | None = None) -> ExportSummary:
    """Export a checkpoint; see the module docstring. With ``int8``, the ONNX file is quantized
    (:mod:`fusion_train.quantize`) after the float32 graph has passed its parity check.

    Raises:
        InputError: the checkpoint is unreadable or inconsistent, or the file cannot be written (a full disk;
            an existing file at ``out`` stays as it was).
        ConfigError: an unknown format or opset, an input size not a multiple of 32, an output path that is
            the checkpoint.
        StateError: the output path is an existing folder; the exported model does not reproduce PyTorch
            within the tolerance, or the exporter wrote another opset than asked.
    """
    req = _request(Path(checkpoint), fmt, out, imgsz, dynamic, opset, half, raw_only, device, int8)
    dtype = torch.float16 if half else torch.float32
    wrapper = ExportedDetector(req.ckpt.model().to(req.device, dtype), raw_only).eval()
    w, h = req.imgsz
    example = torch.rand(2, len(req.ckpt.meta.channels), h, w, generator=torch.Generator().manual_seed(0))
    example = example.to(req.device, dtype)
    meta = metadata(req.ckpt, req.imgsz, fmt, opset if fmt == "onnx" else None, dynamic or fmt == "torchscript",
                    raw_only, half)
    with torch.no_grad():
        reference = [t.float().cpu().numpy() for t in wrapper(example)]
        fp32 = reference
        if half:  # how far float16 moves the outputs from the float32 checkpoint (reported, not bounded)
            full = ExportedDetector(req.ckpt.model().to(req.device), raw_only).eval()
            fp32 = [t.cpu().numpy() for t in full(example.float())]
    meta["output_shapes"] = {n: ["batch", *r.shape[1:]] for n, r in zip(meta["outputs"], reference, strict=True)}
    tmp = temp_path(req.path)
    try:
        req.path.parent.mkdir(parents=True, exist_ok=True)
        outputs = _write(req, wrapper, example, tmp, meta)
        diff, tol, rtol = check_parity(req.path, meta["outputs"], reference, outputs, wrapper.detector, fmt, half)
        quantized = None if req.int8 is None else _quantize(req, tmp, meta)
        os.replace(tmp, req.path)
    except OSError as err:
        raise fs_error(req.path, err, "cannot write the export") from err
    finally:
        tmp.unlink(missing_ok=True)
    fp32_diff = max(float(np.abs(a - b).max()) for a, b in zip(fp32, outputs, strict=True))
    return ExportSummary(req.path, fmt, diff, tol, rtol, fp32_diff, meta, quantized)


def _quantize(req: _Request, path: Path, meta: dict) -> Agreement:
    """Replace the checked float32 file ``path`` by its int8 model, calibrated on the training split of
    ``req.int8.dataset``; returns how its detections agree with float32's on validation samples."""
    from fusion_train import quantize as q

    assert req.int8 is not None
    calib, held, record = req.int8.calibration(req.ckpt.meta.modality, req.ckpt.meta.normalization, req.imgsz)
    qpath = path.with_name(path.name + ".int8")
    try:
        raw = [n for n in meta["outputs"] if n != "detections"]
        excluded = q.quantize(path, qpath, calib, raw, req.int8.method, req.int8.ops)
        meta.update(dtype="int8", quantization=record.to_dict(excluded))
        _set_metadata(qpath, meta)
        fp32, int8 = _onnx_session(path), _onnx_session(qpath)
        found = q.agreement([_decoded_rows(fp32, x, req, meta) for x in held],
                            [_decoded_rows(int8, x, req, meta) for x in held])
        os.replace(qpath, path)
    finally:
        qpath.unlink(missing_ok=True)
    return found


def _request(checkpoint: Path, fmt: str, out: str | Path | None, imgsz: tuple[int, int] | None, dynamic: bool,
             opset: int, half: bool, raw_only: bool, device: str, int8: Int8Request | None = None) -> _Request:
    """Check the options and the output path before the checkpoint is read; then read it."""
    if fmt not in TOLERANCE:
        raise ConfigError(f"--format {fmt!r}: expected onnx or torchscript")
    if int8 is not None:
        _check_int8(fmt, half, int8)
    if fmt == "onnx" and not MIN_OPSET <= opset <= MAX_OPSET:
        raise ConfigError(f"--opset {opset}: this exporter writes opsets {MIN_OPSET} to {MAX_OPSET}")
    if imgsz is not None and any(s < 32 or s % 32 for s in imgsz):
        raise ConfigError(f"--imgsz {imgsz[0]}x{imgsz[1]}: both sides must be positive multiples of 32")
    path = Path(out) if out is not None else checkpoint.with_suffix((".int8" if int8 else "") + SUFFIXES[fmt])
    if path.resolve() == checkpoint.resolve():
        raise ConfigError(f"--out {path}: that is the checkpoint itself; choose another file")
    check_out_file(path, "export file")
    ckpt = read_checkpoint(checkpoint)
    size = (int(imgsz[0]), int(imgsz[1])) if imgsz is not None else ckpt.meta.imgsz
    return _Request(ckpt, fmt, path, size, dynamic, opset, half, raw_only, torch.device(device), int8)


def _check_int8(fmt: str, half: bool, int8: Int8Request) -> None:
    """``--int8`` quantizes ONNX float32 graphs, on a readable dataset, with a known method."""
    from fusion_train.quantize import check_method

    if fmt != "onnx" or half:
        raise ConfigError("--int8: quantization writes ONNX from the float32 graph (use --format onnx, no --half)")
    if int8.samples < 1:
        raise ConfigError(f"--calibration-samples {int8.samples}: at least 1")
    check_method(int8.method)
    if int8.dataset is None and not int8.inputs:
        raise ConfigError("--int8: no dataset to calibrate on")
    if int8.dataset is not None:
        Dataset(int8.dataset)  # a missing or damaged dataset fails here, before the export's work


def _write(req: _Request, wrapper: ExportedDetector, example: torch.Tensor, tmp: Path, meta: dict) -> list[np.ndarray]:
    """Export to ``tmp`` and run the file in its runtime on ``example``."""
    if req.fmt == "onnx":
        _export_onnx(wrapper, example, tmp, req.opset, req.dynamic, meta)
        return _run_onnx(tmp, example.cpu().numpy())
    _export_torchscript(wrapper, example, tmp, meta)
    return _run_torchscript(tmp, example, req.device)


def parity_tolerance(reference: list[np.ndarray], names: list[str], fmt: str, half: bool,
                     detector: Detector) -> tuple[float, float, list[np.ndarray]]:
    """The difference allowed to each value of each output: (absolute tolerance, relative part, per output).

    Raw outputs. float32 rounding in a deep network grows with its activations, so the raw outputs are held
    to ``TOLERANCE[fmt]`` of their scale: ``tol = TOLERANCE * max(1, largest |raw value|)`` (for the full
    model at 512x512 with trained-scale activations, heads reach ~10 and PyTorch's own float32 differs from
    float64 by ~1.5e-4, ~1.5e-5 of that scale).

    Decoded output. Each value is a function of one raw value ``t``, so a raw difference of at most ``tol``
    bounds it to first order (:meth:`Detector.decoded_tolerance`); for Gaussian YOLOv3: ``cx, cy =
    (cell + sigmoid(t)) * stride`` move by at most ``stride / 4 * tol``; ``w, h = exp(t) * anchor`` by
    ``|w| * tol`` (their relative error is the raw output's absolute error); sigmoid outputs by ``tol / 4``.

    Half precision: 5e-2 plus 1 % of every value (float16's 11 bits round a 100-pixel size to 1/16).
    """
    raw = [r for n, r in zip(names, reference, strict=True) if n != "detections"]
    if half:
        return HALF_TOLERANCE, HALF_RTOL, [HALF_TOLERANCE + HALF_RTOL * np.abs(r) for r in reference]
    tol = TOLERANCE[fmt] * max(1.0, *(float(np.abs(r).max()) for r in raw))
    allowed = [detector.decoded_tolerance(r, tol) if n == "detections" else np.full_like(r, tol)
               for n, r in zip(names, reference, strict=True)]
    return tol, tol, allowed


def check_parity(path: Path, names: list[str], reference: list[np.ndarray], outputs: list[np.ndarray],
                 detector: Detector, fmt: str, half: bool) -> tuple[float, float, float]:
    """(largest difference, tolerance, relative part) of an exported model against PyTorch.

    Raises:
        StateError: an output misses its tolerance (nothing is written).
    """
    tol, rtol, allowed = parity_tolerance(reference, names, fmt, half, detector)
    for name, a, b, limit in zip(names, reference, outputs, allowed, strict=True):
        if a.shape != b.shape:
            raise StateError(f"{path}: the exported model's {name} has shape {b.shape}, PyTorch's {a.shape}; "
                             "nothing written")
        excess = np.abs(a - b) - limit
        if not (excess <= 0).all():
            worst = np.unravel_index(int(np.argmax(excess)), excess.shape)
            raise StateError(f"{path}: the exported model's {name} differs from PyTorch by "
                             f"{float(abs(a[worst] - b[worst])):.3g} at {tuple(int(i) for i in worst)} (value "
                             f"{float(a[worst]):.4g}, allowed {float(limit[worst]):.3g}); nothing written")
    return max(float(np.abs(a - b).max()) for a, b in zip(reference, outputs, strict=True)), tol, rtol


def _export_onnx(wrapper: ExportedDetector, example: torch.Tensor, path: Path, opset: int, dynamic: bool,
                 meta: dict) -> None:
    import onnx

    names = meta["outputs"]
    axes = {"images": {0: "batch", 2: "height", 3: "width"} if dynamic else {0: "batch"},
            "detections": {0: "batch", 1: "anchors"}, **wrapper.detector.dynamic_axes(dynamic)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript-based exporter announces its deprecation
        try:
            torch.onnx.export(wrapper, (example,), str(path), opset_version=opset, input_names=["images"],
                              output_names=names, dynamic_axes={k: v for k, v in axes.items() if k in
                                                                [*names, "images"]},
                              dynamo=False, do_constant_folding=True)
        except RuntimeError as err:
            if "opset" in str(err).lower():
                raise ConfigError(f"--opset {opset}: {str(err).strip().splitlines()[-1][:200]}") from err
            raise
    proto = onnx.load(str(path))
    declared = next((o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")), None)
    if declared != opset:
        raise StateError(f"the exporter wrote opset {declared}, not the {opset} asked for; nothing written")
    _declare_fixed_dims(proto, meta["output_shapes"], axes)
    onnx.checker.check_model(proto)
    _put_metadata(proto, meta)
    onnx.save(proto, str(path))


def _declare_fixed_dims(proto: object, shapes: dict[str, list], axes: dict[str, dict[int, str]]) -> None:
    """Declare every output dimension that is not dynamic with its size (the exporter leaves some symbolic,
    e.g. the 9 + C columns of ``detections``, computed through a reshape)."""
    for output in proto.graph.output:  # type: ignore[attr-defined]
        dynamic = axes.get(output.name, {})
        for i, (dim, size) in enumerate(zip(output.type.tensor_type.shape.dim, shapes[output.name], strict=True)):
            if i not in dynamic:
                dim.Clear()
                dim.dim_value = int(size)


def _onnx_session(path: Path) -> object:
    import onnxruntime as ort

    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def _run_onnx(path: Path, x: np.ndarray) -> list[np.ndarray]:
    session = _onnx_session(path)
    return [o.astype(np.float32) for o in session.run(None, {"images": x})]  # type: ignore[attr-defined]


def _decoded_rows(session: object, x: np.ndarray, req: _Request, meta: dict) -> torch.Tensor:
    """The (N, 9 + C) decoded rows of one image (batch 1) through an ONNX session of the export."""
    outs = dict(zip(meta["outputs"], session.run(None, {"images": x}), strict=True))  # type: ignore[attr-defined]
    if "detections" in outs:
        return torch.from_numpy(outs["detections"])[0]
    detector, anchors = req.ckpt.meta.detector, torch.tensor(meta["anchors"], dtype=torch.float32).reshape(-1, 2)
    raw = tuple(torch.from_numpy(outs[n]) for n in detector.raw_outputs)
    return detector.decode(raw, anchors, len(meta["classes"]))[0]


def _put_metadata(proto: object, meta: dict) -> None:
    """``meta`` as the ONNX model's metadata_props, replacing what it had (JSON for what is not a string)."""
    del proto.metadata_props[:]  # type: ignore[attr-defined]
    for key, value in meta.items():
        entry = proto.metadata_props.add()  # type: ignore[attr-defined]
        entry.key, entry.value = key, value if isinstance(value, str) else json.dumps(value)


def _set_metadata(path: Path, meta: dict) -> None:
    """Rewrite the ONNX file ``path`` with ``meta`` as its metadata (the quantized file's)."""
    import onnx

    proto = onnx.load(str(path))
    _put_metadata(proto, meta)
    onnx.save(proto, str(path))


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
    except Exception as err:
        raise InputError(f"{path}: not a readable ONNX file (truncated or damaged?): {str(err)[:200]}") from err
    return _check_meta(path, {p.key: p.value for p in proto.metadata_props})


def read_torchscript_metadata(extra: str, path: Path) -> dict:
    """The fusion metadata stored beside a TorchScript module."""
    if not extra:
        raise InputError(f"{path}: a TorchScript file without fusion metadata (not exported by fusion export)")
    try:
        raw = json.loads(extra)
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: damaged fusion metadata ({err})") from err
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
    meta.setdefault("architecture", DEFAULT_ARCHITECTURE)  # exports written before architectures had names
    if meta["architecture"] not in architectures():
        raise InputError(f"{path}: exported {meta['architecture']!r} model; this fusion knows "
                         f"{', '.join(architectures())}")
    expected = get_detector(meta["architecture"]).anchor_count
    if meta["modality"] not in ("fused", "rgb", "xyz") or (expected is not None and len(meta["anchors"]) != expected):
        raise InputError(f"{path}: fusion metadata with modality {meta['modality']!r} and {len(meta['anchors'])} "
                         f"anchors (expected fused, rgb or xyz, and {expected})")
    return meta

