"""fusion export --int8: an int8 ONNX file, calibrated on the dataset, that finds what float32 finds."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from fusion_eval.evaluate import EvalSettings, evaluate
from fusion_eval.runner import load_runner
from fusion_train.export import Int8Request, export, read_onnx_metadata
from fusion_train.quantize import Agreement, agreement

from fusion_data.errors import ConfigError, InputError

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime.quantization")


@pytest.fixture(scope="module")
def int8_model(overfit_run: tuple[Path, float], eight_samples: Path,
               tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    """The overfitted nano model as int8, calibrated on its eight training samples."""
    out = tmp_path_factory.mktemp("int8") / "model.int8.onnx"
    summary = export(overfit_run[0] / "last.pt", "onnx", out, int8=Int8Request(eight_samples, samples=8))
    return out, summary


def test_int8_file_is_quantized_and_says_how(int8_model: tuple[Path, object], eight_samples: Path) -> None:
    path, _ = int8_model
    meta = read_onnx_metadata(path)
    q = meta["quantization"]
    assert meta["dtype"] == "int8" and q["method"] == "percentile" and q["samples"] == 8
    assert q["split"] == "train" and q["compared_on"] == "train"  # the eight samples have no validation split
    assert q["dataset_fingerprint"] == read_fingerprint(eight_samples)
    graph = onnx.load(str(path)).graph
    ops = [n.op_type for n in graph.node]
    convs = [n for n in graph.node if n.op_type == "Conv"]
    assert ops.count("QuantizeLinear") > 20 and ops.count("DequantizeLinear") > 20
    # every convolution's weight is int8 behind a DequantizeLinear, except the input's and the three head
    # outputs' (float32); the residual additions run in float32 (each adds its block's float LeakyReLU output;
    # with every operator quantized both of an Add's inputs are dequantized int8)
    producer = {o: n for n in graph.node for o in n.output}
    float_weight = [c for c in convs if producer.get(c.input[1]) is None
                    or producer[c.input[1]].op_type != "DequantizeLinear"]
    assert sorted(c.name for c in float_weight) == sorted(q["float32_nodes"]) and len(float_weight) == 4
    assert sum("images" in c.input for c in float_weight) == 1
    int8_weights = [t for t in graph.initializer if t.data_type == onnx.TensorProto.INT8]
    assert len(int8_weights) >= len(convs) - 4
    adds = [n for n in graph.node if n.op_type == "Add" and n.name.startswith("/model/backbone")]
    assert adds and all(any(producer[i].op_type == "LeakyRelu" for i in n.input if i in producer) for n in adds)


def read_fingerprint(dataset: Path) -> str:
    from fusion_data.dataset.reader import Dataset

    return Dataset(dataset).meta["fingerprint"]


def test_int8_finds_what_float32_finds(int8_model: tuple[Path, object]) -> None:
    _, summary = int8_model
    found = summary.int8
    assert found.samples == 8 and found.detections >= 6  # the overfitted model sees its targets
    assert found.fraction >= 0.8, found
    assert found.max_score_diff < 0.2, found


def test_int8_model_scores_close_to_its_checkpoint(int8_model: tuple[Path, object], overfit_run: tuple[Path, float],
                                                   eight_samples: Path, tmp_path: Path) -> None:
    settings = EvalSettings(split="train", bootstrap=0, examples=0)
    fp32 = evaluate(overfit_run[0] / "last.pt", eight_samples, settings, tmp_path / "fp32").rows["GL"].map_darknet
    int8 = evaluate(int8_model[0], eight_samples, settings, tmp_path / "int8").rows["GL"].map_darknet
    assert fp32 > 0.9 and int8 >= fp32 - 0.1, (fp32, int8)
    assert load_runner(int8_model[0]).kind == "onnx"


def _rows(boxes: list[tuple[float, float, float, float]], score: float = 0.9) -> torch.Tensor:
    """Decoded rows (cx, cy, w, h, four sigmas, objectness, one class) of confident boxes, plus a weak one."""
    rows = [[cx, cy, w, h, 0.0, 0.0, 0.0, 0.0, score, 1.0] for cx, cy, w, h in boxes]
    rows.append([5.0, 5.0, 4.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.1, 1.0])  # below the 0.25 score: not counted
    return torch.tensor(rows)


def test_agreement_counts_matches_misses_and_extras_by_hand() -> None:
    ref = [_rows([(50, 50, 20, 20), (150, 60, 30, 30)])]
    same = agreement(ref, [_rows([(51, 50, 20, 20), (150, 61, 30, 30)], score=0.8)])
    assert same == Agreement(1, 2, 2, 0, pytest.approx(0.1))
    assert same.fraction == 1.0
    # one box moved off its target (IoU 0), and a box float32 did not find
    moved = agreement(ref, [_rows([(50, 50, 20, 20), (150, 140, 30, 30), (300, 300, 10, 10)])])
    assert (moved.detections, moved.matched, moved.extra) == (2, 1, 2)
    assert moved.fraction == pytest.approx(1 / 4)
    assert agreement([_rows([])], [_rows([])]).fraction == 1.0  # nothing to find, nothing found


@pytest.mark.parametrize("fmt,half,samples,match", [("torchscript", False, 8, "--format onnx"),
                                                    ("onnx", True, 8, "no --half"),
                                                    ("onnx", False, 0, "--calibration-samples 0")])
def test_int8_option_errors(overfit_run: tuple[Path, float], eight_samples: Path, tmp_path: Path, fmt: str,
                            half: bool, samples: int, match: str) -> None:
    out = tmp_path / "m.int8.onnx"
    with pytest.raises(ConfigError, match=match):
        export(overfit_run[0] / "last.pt", fmt, out, half=half, int8=Int8Request(eight_samples, samples=samples))
    assert not out.exists()
    with pytest.raises(ConfigError, match="--calibration 'entropy'"):
        export(overfit_run[0] / "last.pt", "onnx", out, int8=Int8Request(eight_samples, method="entropy"))


def test_int8_without_a_dataset_is_one_line_and_writes_nothing(overfit_run: tuple[Path, float],
                                                               tmp_path: Path) -> None:
    ckpt = overfit_run[0] / "last.pt"
    with pytest.raises(InputError, match="nowhere"):
        export(ckpt, "onnx", tmp_path / "m.onnx", int8=Int8Request(tmp_path / "nowhere"))
    res = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "export", str(ckpt), "--int8",
                          str(tmp_path / "nowhere"), "--out", str(tmp_path / "m.onnx")], capture_output=True,
                         text=True)
    assert res.returncode == 2 and "nowhere" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert "Traceback" not in res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_default_int8_file_sits_beside_the_checkpoint_without_replacing_float32(
        overfit_run: tuple[Path, float], eight_samples: Path, tmp_path: Path) -> None:
    import shutil

    ckpt = tmp_path / "best.pt"
    shutil.copy(overfit_run[0] / "last.pt", ckpt)
    fp32 = export(ckpt, "onnx").path
    int8 = export(ckpt, "onnx", int8=Int8Request(eight_samples, samples=2)).path
    assert (fp32.name, int8.name) == ("best.onnx", "best.int8.onnx")
    assert read_onnx_metadata(fp32)["dtype"] == "float32" and read_onnx_metadata(int8)["dtype"] == "int8"
    x = np.random.default_rng(0).random((1, 6, *read_onnx_metadata(fp32)["imgsz"][::-1]), np.float32)
    assert load_runner(int8).decoded(torch.from_numpy(x)).shape == load_runner(fp32).decoded(torch.from_numpy(x)).shape


def test_percentile_on_a_constant_tensor_says_to_use_minmax(tmp_path: Path) -> None:
    """A first convolution of tiny weights and a bias of 1 makes the second's input 1 to within a few float32
    steps: numpy cannot cut that range into the calibrator's 2048 bins."""
    from fusion_train.checkpoint import save_checkpoint
    from fusion_train.config import ModelConfig
    from fusion_train.data import Normalization
    from fusion_train.model import build_model

    from fusion_data.errors import StateError

    cfg = ModelConfig(name="nano", width=0.125, depth=0.1)
    torch.manual_seed(0)
    state = build_model(cfg, "fused", 1).eval().state_dict()
    first = next(k for k, v in state.items() if v.ndim == 4)
    state[first].fill_(1e-8)
    bias = next(k for k in state if k.endswith("bias") and k.startswith(first.rsplit(".", 2)[0]))
    state[bias].fill_(1.0)
    ckpt = tmp_path / "zero.pt"
    save_checkpoint(ckpt, {"model": cfg.model_dump(mode="json"), "modality": "fused", "classes": ["target"],
                           "normalization": Normalization().to_dict(), "anchors": [list(a) for a in cfg.anchors],
                           "imgsz": [96, 64], "state_dict": state})
    x = np.random.default_rng(0).random((1, 6, 64, 96), np.float32)
    with pytest.raises(StateError, match=r"constant .* use --calibration minmax"):
        export(ckpt, "onnx", tmp_path / "m.onnx", int8=Int8Request(None, method="percentile", inputs=(x,)))
    assert not (tmp_path / "m.onnx").exists()
    assert export(ckpt, "onnx", tmp_path / "m.onnx", int8=Int8Request(None, method="minmax", inputs=(x,))).int8
