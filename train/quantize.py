"""int8 post-training quantization of an exported ONNX detector (``fusion export --int8 DATASET``).

Why: on a CPU the full Gaussian YOLOv3 at 512x512 runs at about 1 frame/s in
float32; ONNX Runtime's int8 convolutions (VNNI or AVX2 integer dot
products) run it 2-3x faster, which is what the paper's whole chain needs on
a drone's CPU.

How: ONNX Runtime's static quantization (``onnxruntime.quantization``):

- the float32 file of :func:`fusion_train.export.export` is pre-processed
  (shape inference and graph folding, ``quant_pre_process``);
- activation ranges are calibrated on samples of the dataset's training
  split, prepared exactly as ``fusion eval`` prepares its inputs, spread
  evenly over the split so every lighting subset is in them; by default as
  the 0.001-99.999 percentiles of each tensor's histogram (``percentile``),
  or as its minimum and maximum (``minmax``);
- weights are int8 per output channel, activations uint8 per tensor (ONNX
  Runtime's U8S8, the fast path on x86), in the QDQ format, which ONNX
  Runtime fuses into integer kernels and other runtimes read too;
- the convolutions of the network's body (every node the heads' output
  convolutions depend on) are quantized; the activations, residual
  additions, concatenations and up-sampling between them run in float32,
  and so do the first convolution, which reads the input (256 levels over
  XYZ channels that span tens of metres would be steps of centimetres), the
  three 1x1 output convolutions of the heads (their raw outputs are
  exponentiated into box sizes) and the decoding.

Why these choices: measured on the demo's models (BENCHMARKS.md, *int8
accuracy*): with every operator quantized, or with min-max ranges, the
LiDAR-only model loses half its mAP; convolutions only with percentile
ranges keep every model within about 4 points of float32, at about 2x the
float32 speed instead of 3x.

The caller compares the result with the float32 file on held-out samples
(:func:`agreement`) and reports it; ``fusion eval`` of the int8 file is the
measure of its accuracy. On x86 CPUs without VNNI, ONNX Runtime's U8S8
kernels may saturate (its documentation's caveat); compare with ``fusion
eval`` there.
"""

from __future__ import annotations

import contextlib
import io
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from fusion_train.data import DetectionDataset, Normalization, read_split
from fusion_train.decode import box_iou, postprocess

from fusion_data.dataset.reader import Dataset
from fusion_data.errors import ConfigError, StateError

#: Calibration methods: name -> ONNX Runtime's CalibrationMethod member.
METHODS = {"minmax": "MinMax", "percentile": "Percentile"}
DEFAULT_METHOD = "percentile"
#: Samples of the training split the ranges are calibrated on, and held-out validation samples compared.
CALIBRATION_SAMPLES = 64
CHECK_SAMPLES = 16
#: Operators quantized (the rest of the graph stays float32): the convolutions only (see the module docstring).
QUANTIZED_OPS = ("Conv",)
#: Detections compared by :func:`agreement`: ``fusion detect``'s score threshold and NMS, IoU for a match.
AGREE_CONF, AGREE_NMS, AGREE_IOU = 0.25, 0.45, 0.5


@dataclass(frozen=True)
class Calibration:
    """What the quantized file records about its calibration (its metadata's ``quantization``)."""

    method: str
    samples: int
    split: str  # where the calibration samples came from
    compared_on: str  # where the held-out samples of :func:`agreement` came from
    dataset_fingerprint: str | None

    def to_dict(self, float32_nodes: Sequence[str]) -> dict:
        return {"type": "int8 static (ONNX Runtime QDQ, U8S8, weights per channel)", "method": self.method,
                "samples": self.samples, "split": self.split, "compared_on": self.compared_on,
                "dataset_fingerprint": self.dataset_fingerprint, "float32_nodes": list(float32_nodes)}


def check_method(method: str) -> None:
    """Raises ConfigError for a calibration method not in :data:`METHODS`."""
    if method not in METHODS:
        raise ConfigError(f"--calibration {method!r}: expected one of {', '.join(METHODS)}")


def sample_inputs(ds: Dataset, split: str, n: int, modality: str, norm: Normalization,
                  imgsz: tuple[int, int]) -> list[np.ndarray]:
    """``n`` network inputs (1, C, H, W) float32 of a split, evenly spaced over it, as ``fusion eval`` makes them.

    Raises:
        InputError: the split has no samples.
    """
    rows = read_split(ds, split)
    picked = [rows[int(i)] for i in np.unique(np.linspace(0, len(rows) - 1, min(n, len(rows))).round())]
    data = DetectionDataset(ds, picked, modality, norm, imgsz)
    return [data[i][0].numpy()[None] for i in range(len(data))]


def network_parts(path: Path, raw_outputs: Sequence[str]) -> tuple[list[str], list[str], list[str]]:
    """(head convolutions, input convolutions, body nodes) of an exported graph: the Conv nodes that produce
    the raw head outputs (through Identity and Cast nodes), the Conv nodes that read the input ``images``, and
    every other node the head convolutions depend on. What is none of them is the decoding."""
    import onnx

    graph = onnx.load(str(path)).graph
    producer = {out: node for node in graph.node for out in node.output}
    heads = []
    for output in raw_outputs:
        node = producer.get(output)
        while node is not None and node.op_type in ("Identity", "Cast"):
            node = producer.get(node.input[0])
        if node is not None and node.op_type == "Conv":
            heads.append(node)
    body: dict[str, None] = {}
    todo = [name for head in heads for name in head.input]
    while todo:
        node = producer.get(todo.pop())
        if node is not None and node.name not in body:
            body[node.name] = None
            todo.extend(node.input)
    first = [n.name for n in graph.node if n.op_type == "Conv" and "images" in n.input]
    return [h.name for h in heads], first, [name for name in body if name not in first]


def quantize(fp32: Path, out: Path, inputs: Sequence[np.ndarray], raw_outputs: Sequence[str],
             method: str = DEFAULT_METHOD, ops: Sequence[str] = QUANTIZED_OPS) -> list[str]:
    """Write the int8 QDQ model of the float32 ONNX file ``fp32`` to ``out``, calibrated on ``inputs``;
    returns the convolutions kept float32 (the input's and the heads' outputs). ``ops``: the operator types
    quantized in the body (:data:`QUANTIZED_OPS`; ``benchmarks/int8_variants.py`` measures others).

    Raises:
        ConfigError: an unknown calibration method.
        StateError: the graph's head convolutions are not where the export puts them; a percentile
            calibration meets a tensor that is constant over the samples.
    """
    import onnxruntime.quantization as ortq
    from onnxruntime.quantization.shape_inference import quant_pre_process

    check_method(method)

    class Reader(ortq.CalibrationDataReader):
        def __init__(self) -> None:
            self.it: Iterator[np.ndarray] = iter(inputs)

        def get_next(self) -> dict[str, np.ndarray] | None:
            x = next(self.it, None)
            return None if x is None else {"images": x}

    with tempfile.TemporaryDirectory(prefix="fusion-int8-") as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(fp32), str(pre), skip_symbolic_shape=True)  # symbolic: fails on the decoding
        heads, first, body = network_parts(pre, raw_outputs)
        if len(heads) != len(raw_outputs):
            raise StateError(f"{fp32}: found {len(heads)} head convolutions for the {len(raw_outputs)} raw outputs "
                             f"{', '.join(raw_outputs)}; nothing quantized")
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # the percentile calibrator prints its settings
                ortq.quantize_static(str(pre), str(out), Reader(), quant_format=ortq.QuantFormat.QDQ,
                                     per_channel=True, activation_type=ortq.QuantType.QUInt8,
                                     weight_type=ortq.QuantType.QInt8, op_types_to_quantize=list(ops),
                                     nodes_to_quantize=body,
                                     calibrate_method=getattr(ortq.CalibrationMethod, METHODS[method]))
        except ValueError as err:  # numpy's histogram of a tensor that is constant over every sample
            if method != "percentile" or "bins" not in str(err):
                raise
            raise StateError(f"{fp32}: a tensor is constant over the {len(inputs)} calibration samples, so it "
                             "has no percentile histogram; use --calibration minmax or more samples") from err
    return [*first, *heads]


@dataclass(frozen=True)
class Agreement:
    """The int8 file against the float32 one on held-out samples."""

    samples: int
    detections: int  # float32 detections (score > AGREE_CONF) over the samples
    matched: int  # of those, found by the int8 model (same class, IoU >= AGREE_IOU)
    extra: int  # int8 detections matching none of float32's
    max_score_diff: float  # largest score difference of a matched pair

    @property
    def fraction(self) -> float:
        total = self.detections + self.extra
        return 1.0 if total == 0 else self.matched / total


def agreement(reference: Sequence[torch.Tensor], candidate: Sequence[torch.Tensor]) -> Agreement:
    """How far the candidate's detections (per image, decoded rows) agree with the reference's: each reference
    detection is matched to the best-overlapping unmatched candidate detection of its class."""
    n = matched = extra = 0
    worst = 0.0
    for ref_rows, cand_rows in zip(reference, candidate, strict=True):
        ref = postprocess(ref_rows[None], AGREE_CONF, AGREE_NMS)[0]
        cand = postprocess(cand_rows[None], AGREE_CONF, AGREE_NMS)[0]
        n += len(ref)
        free = torch.ones(len(cand), dtype=torch.bool)
        ious = box_iou(ref[:, :4], cand[:, :4]) if len(ref) and len(cand) else torch.zeros(len(ref), len(cand))
        for i in range(len(ref)):
            ok = free & (cand[:, 5] == ref[i, 5]) & (ious[i] >= AGREE_IOU)
            if ok.any():
                j = int(torch.where(ok, ious[i], -1.0).argmax())
                free[j] = False
                matched += 1
                worst = max(worst, float(abs(ref[i, 4] - cand[j, 4])))
        extra += int(free.sum())
    return Agreement(len(reference), n, matched, extra, worst)
