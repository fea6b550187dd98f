"""fusion export: ONNX and TorchScript files that reproduce PyTorch, carry their metadata, and fail loudly."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from fusion_train.checkpoint import load_checkpoint, save_checkpoint
from fusion_train.config import ModelConfig
from fusion_train.data import DetectionDataset, Normalization
from fusion_train.decode import decode
from fusion_train.detectors import get_detector
from fusion_train.export import (
    TOLERANCE,
    ExportedDetector,
    export,
    load_torchscript,
    model_from_checkpoint,
    read_onnx_metadata,
)
from fusion_train.model import build_model

from fusion_data.dataset.reader import Dataset
from fusion_data.errors import InputError, StateError

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

NANO = ModelConfig(name="nano", width=0.125, depth=0.1)


def _trained_scale(model: torch.nn.Module, channels: int) -> None:
    """BatchNorm as in a trained network: scales and shifts of trained magnitude, and running statistics that
    are the statistics of the inputs they see, so every layer's activations keep unit scale (default
    initialisation lets them shrink layer after layer, which hides float32 rounding)."""
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.3, 0.3)
                m.reset_running_stats()
                m.momentum = None  # a cumulative average over the calibration batch
        model.train()
        model(torch.rand(4, channels, 128, 128))
        model.eval()


def _checkpoint(path: Path, modality: str, config: ModelConfig = NANO, imgsz=(96, 64),
                trained_scale: bool = False) -> Path:
    """A checkpoint of a randomly initialised model with trained-looking BN statistics."""
    torch.manual_seed(3)
    model = build_model(config, modality, 1)
    if trained_scale:
        _trained_scale(model, 6 if modality == "fused" else 3)
    else:
        with torch.no_grad():
            for m in model.modules():
                if isinstance(m, torch.nn.BatchNorm2d):
                    m.running_mean.uniform_(-0.2, 0.2)
                    m.running_var.uniform_(0.5, 2.0)
    scale = [1.0, 1.0, 1.0] if modality == "rgb" else [12.0, 3.0, 1.5]
    save_checkpoint(path, {"model": config.model_dump(mode="json"), "modality": modality, "classes": ["target"],
                           "channels": [], "normalization": Normalization(xyz_scale=tuple(scale)).to_dict(),
                           "anchors": [list(a) for a in config.anchors], "imgsz": list(imgsz),
                           "state_dict": model.state_dict()})
    return path


def _real_input(dataset: Path, modality: str, imgsz=(96, 64)) -> torch.Tensor:
    ds = Dataset(dataset)
    data = DetectionDataset(ds, ds.rows[:2], modality, Normalization(xyz_scale=(12.0, 3.0, 1.5)), imgsz)
    return torch.stack([data[i][0] for i in range(2)])


@pytest.mark.parametrize("modality", ["fused", "xyz"])
def test_onnx_matches_pytorch_on_random_and_real_inputs(tmp_path: Path, small_dataset: Path, modality: str) -> None:
    ckpt = _checkpoint(tmp_path / "m.pt", modality)
    summary = export(ckpt, "onnx", tmp_path / "m.onnx", dynamic=True)
    assert summary.max_abs_diff <= 1e-4
    reference = ExportedDetector(model_from_checkpoint(load_checkpoint(ckpt))).eval()
    session = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
    channels = 6 if modality == "fused" else 3
    for x in (torch.rand(3, channels, 64, 96), torch.rand(1, channels, 128, 160), _real_input(small_dataset, modality)):
        with torch.no_grad():
            expected = [t.numpy() for t in reference(x)]
        got = session.run(None, {"images": x.numpy()})
        assert [g.shape for g in got] == [e.shape for e in expected]
        assert max(float(np.abs(g - e).max()) for g, e in zip(got, expected)) <= 1e-4


@pytest.mark.parametrize("modality", ["fused", "rgb"])
def test_torchscript_matches_pytorch(tmp_path: Path, small_dataset: Path, modality: str) -> None:
    ckpt = _checkpoint(tmp_path / "m.pt", modality)
    summary = export(ckpt, "torchscript", tmp_path / "m.torchscript")
    assert summary.max_abs_diff <= 1e-5
    reference = ExportedDetector(model_from_checkpoint(load_checkpoint(ckpt))).eval()
    extra = {"fusion.json": ""}
    module = load_torchscript(tmp_path / "m.torchscript", torch.device("cpu"), extra)
    meta = json.loads(extra["fusion.json"])
    assert meta["modality"] == modality and meta["classes"] == ["target"] and meta["format_version"] == 1
    channels = 6 if modality == "fused" else 3
    for x in (torch.rand(2, channels, 64, 96), _real_input(small_dataset, modality)):
        with torch.no_grad():
            for g, e in zip(module(x), reference(x)):
                assert float((g - e).abs().max()) <= 1e-5


def test_onnx_declares_the_opset_asked_for_and_carries_metadata(tmp_path: Path) -> None:
    ckpt = _checkpoint(tmp_path / "m.pt", "fused")
    for opset in (13, 17):
        path = export(ckpt, "onnx", tmp_path / f"m{opset}.onnx", opset=opset).path
        proto = onnx.load(str(path))
        assert [o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")] == [opset]
        onnx.checker.check_model(proto)
        props = {p.key: p.value for p in proto.metadata_props}
        for key in ("classes", "modality", "channels", "imgsz", "normalization", "anchors", "strides",
                    "format_version"):
            assert key in props, key
        assert json.loads(props["channels"]) == ["R", "G", "B", "X", "Y", "Z"]
        assert json.loads(props["strides"]) == [32, 16, 8]
        assert json.loads(props["normalization"])["xyz_scale"] == [12.0, 3.0, 1.5]
        assert [o.name for o in proto.graph.output] == ["detections", "head32", "head16", "head8"]
        batch = proto.graph.input[0].type.tensor_type.shape.dim[0]
        assert batch.dim_param == "batch"
    meta = read_onnx_metadata(tmp_path / "m17.onnx")
    assert meta["modality"] == "fused" and meta["anchors"][0] == [7, 10]


def test_raw_only_export_and_fixed_size(tmp_path: Path) -> None:
    ckpt = _checkpoint(tmp_path / "m.pt", "rgb")
    path = export(ckpt, "onnx", tmp_path / "raw.onnx", raw_only=True, imgsz=(64, 64)).path
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [o.name for o in session.get_outputs()] == ["head32", "head16", "head8"]
    out = session.run(None, {"images": np.random.rand(2, 3, 64, 64).astype(np.float32)})
    assert out[0].shape == (2, 30, 2, 2)


@pytest.mark.slow
def test_the_deployment_model_exports_at_512(tmp_path: Path) -> None:
    """The paper's full 6-channel model at 512x512 with activations of trained scale: heads reach several units,
    decoded sizes thousands of pixels, and the export passes its parity check."""
    ckpt = _checkpoint(tmp_path / "full.pt", "fused", ModelConfig(), imgsz=(512, 512), trained_scale=True)
    summary = export(ckpt, "onnx", tmp_path / "full.onnx")
    assert summary.tolerance > TOLERANCE["onnx"]  # the heads' scale is above 1: their tolerance grows with it
    assert summary.max_abs_diff > 10 * summary.tolerance  # decoded sizes in pixels differ by more than the heads
    assert (tmp_path / "full.onnx").stat().st_size > 200e6  # 61.5 M float32 parameters
    dims = [d.dim_value for d in onnx.load(str(summary.path), load_external_data=False).graph.output[0]
            .type.tensor_type.shape.dim]
    assert dims[2] == 10


def test_decoded_tolerance_bounds_what_a_head_difference_does() -> None:
    """The derivation behind the decoded tolerance: heads moved by up to tol move every decoded value by no more
    than the allowance (w, h: |w| tol, their relative error is the heads' absolute error)."""
    torch.manual_seed(0)
    model = build_model(NANO, "fused", 2).eval()
    with torch.no_grad():
        heads = [h * 4 for h in model(torch.rand(2, 6, 64, 96))]  # heads of trained magnitude
    tol = 1e-3
    moved = [h + (torch.rand_like(h) * 2 - 1) * tol for h in heads]
    detector = get_detector("gaussian-yolov3")
    a = decode(tuple(heads), model.anchors, 2).numpy()
    b = decode(tuple(moved), model.anchors, 2).numpy()
    allowed = detector.decoded_tolerance(a, tol)
    assert (np.abs(a - b) <= allowed).all()
    assert np.abs(a - b)[..., 2:4].max() > tol  # sizes do move by more than the heads: a relative term is needed
    assert allowed[..., 2:4].max() > 100 * tol and allowed[..., 4:].max() == pytest.approx(1.25 * tol)


def test_every_output_dimension_but_the_dynamic_ones_is_declared(tmp_path: Path) -> None:
    ckpt = _checkpoint(tmp_path / "m.pt", "fused")
    for dynamic in (False, True):
        summary = export(ckpt, "onnx", tmp_path / f"m{dynamic}.onnx", dynamic=dynamic)
        graph = onnx.load(str(summary.path)).graph
        shapes = {o.name: [d.dim_value or d.dim_param for d in o.type.tensor_type.shape.dim] for o in graph.output}
        assert shapes["detections"] == ["batch", "anchors", 10]  # 9 + 1 class, fixed
        assert shapes["head32"] == (["batch", 30, "head32_h", "head32_w"] if dynamic else ["batch", 30, 2, 3])
        assert summary.metadata["output_shapes"]["head8"] == ["batch", 30, 8, 12]


def test_bad_inputs_are_one_line_errors(tmp_path: Path) -> None:
    ckpt = _checkpoint(tmp_path / "m.pt", "fused")
    old = load_checkpoint(ckpt)
    torch.save({**old, "format_version": 0}, tmp_path / "old.pt")
    with pytest.raises(InputError, match="format version 0"):
        export(tmp_path / "old.pt", "onnx")
    path = export(ckpt, "onnx", tmp_path / "m.onnx").path
    (tmp_path / "cut.onnx").write_bytes(path.read_bytes()[:5000])
    with pytest.raises(InputError, match="not a readable ONNX"):
        read_onnx_metadata(tmp_path / "cut.onnx")
    env = {**os.environ}
    for args, message in ((["export", str(tmp_path / "old.pt")], "format version 0"),
                          (["export", str(ckpt), "--imgsz", "100"], "multiples of 32"),
                          (["export", str(tmp_path / "missing.pt")], "no such checkpoint")):
        r = subprocess.run([sys.executable, "-m", "fusion_cli.cli", *args], capture_output=True, text=True, env=env,
                           check=False)
        assert r.returncode == 2 and message in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert not list(tmp_path.glob(".*.tmp"))


def test_cli_export_writes_beside_the_checkpoint(tmp_path: Path) -> None:
    ckpt = _checkpoint(tmp_path / "m.pt", "xyz")
    r = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "export", str(ckpt), "--format", "torchscript"],
                       capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "m.torchscript").is_file() and "max |difference|" in r.stdout


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_half_precision_export_runs_in_its_runtime(tmp_path: Path, fmt: str) -> None:
    ckpt = _checkpoint(tmp_path / "m.pt", "fused")
    summary = export(ckpt, fmt, tmp_path / f"h.{fmt}", half=True)
    assert summary.metadata["dtype"] == "float16"
    from fusion_eval.runner import load_runner

    runner = load_runner(summary.path)
    rows = runner.decoded(torch.rand(1, 6, 64, 96))
    assert rows.dtype == torch.float32 and torch.isfinite(rows).all()


def test_torchscript_graph_is_not_pinned_to_its_tracing_device(tmp_path: Path) -> None:
    """No device constant in the traced graph: the file runs wherever it is loaded (e.g. traced on CPU, run on
    a GPU)."""
    ckpt = _checkpoint(tmp_path / "m.pt", "fused")
    path = export(ckpt, "torchscript", tmp_path / "m.torchscript").path
    graph = str(load_torchscript(path, torch.device("cpu")).inlined_graph)
    assert 'value="cpu"' not in graph and "Device" not in graph


def test_a_trained_model_exports_at_512(overfit_run: tuple[Path, float], tmp_path: Path) -> None:
    """Decoded sizes of a trained model are hundreds of pixels; its ONNX export passes its check at 512x512."""
    run, _ = overfit_run
    summary = export(run / "last.pt", "onnx", tmp_path / "m.onnx", imgsz=(512, 512))
    assert summary.max_abs_diff < 1e-3


def test_exports_carry_the_training_datasets_build_settings(overfit_run: tuple[Path, float], tmp_path: Path) -> None:
    """``fusion detect`` prepares frames with the dataset's k and up-sampling from an export as from its
    checkpoint; the dataset's folder stays out of a file that is shipped."""
    from fusion_eval.runner import load_runner

    run, _ = overfit_run
    recorded = load_checkpoint(run / "last.pt")["dataset"]
    assert recorded["build"]["k"] == 10 and "path" in recorded
    for fmt, name in (("onnx", "m.onnx"), ("torchscript", "m.torchscript")):
        export(run / "last.pt", fmt, tmp_path / name)
        dataset = load_runner(tmp_path / name, "cpu").dataset
        assert dataset == {k: v for k, v in recorded.items() if k != "path"}, fmt


def test_an_output_path_that_is_a_folder_is_refused_first(tmp_path: Path) -> None:
    ckpt = _checkpoint(tmp_path / "m.pt", "fused")
    (tmp_path / "taken.onnx").mkdir()
    with pytest.raises(StateError, match=r"taken\.onnx: the export file is an existing folder, not a file"):
        export(tmp_path / "missing.pt", "onnx", tmp_path / "taken.onnx")
    r = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "export", str(ckpt), "-o",
                        str(tmp_path / "taken.onnx")], capture_output=True, text=True, check=False)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "existing folder" in r.stderr, r.stderr


def test_a_full_disk_keeps_the_previous_export(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ckpt = _checkpoint(tmp_path / "m.pt", "fused")
    path = export(ckpt, "torchscript", tmp_path / "m.torchscript").path
    before = path.read_bytes()

    def full(*_args: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(InputError) as err:
        export(ckpt, "torchscript", path)
    assert str(err.value) == f"{path}: cannot write the export: no space left on the device"
    monkeypatch.undo()
    assert path.read_bytes() == before and not list(tmp_path.glob(".*.tmp"))


def test_export_refuses_an_unsupported_opset_and_its_own_checkpoint(tmp_path: Path) -> None:
    from fusion_data.errors import ConfigError

    ckpt = _checkpoint(tmp_path / "m.pt", "fused")
    with pytest.raises(ConfigError, match="opsets 11 to 23"):
        export(ckpt, "onnx", tmp_path / "m.onnx", opset=25)
    with pytest.raises(ConfigError, match="the checkpoint itself"):
        export(ckpt, "torchscript", ckpt)
    assert load_checkpoint(ckpt)["modality"] == "fused"
