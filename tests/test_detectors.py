"""The detector seam: a second architecture, registered from here, trains, checkpoints, resumes, exports and
evaluates through the registry alone; the registry's lookups and refusals."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from fusion_train import detectors
from fusion_train.checkpoint import read_checkpoint
from fusion_train.config import LossConfig, ModelConfig, TrainConfig
from fusion_train.detectors.base import Detector, LossFn, LossParts
from fusion_train.trainer import train
from pydantic import ValidationError
from torch import nn

from fusion_data.errors import ConfigError

STRIDE = 32


class TinyNet(nn.Module):
    """Five stride-2 convolutions and a 1x1 output: per cell of stride 32, ``dx, dy, log w, log h, obj, classes``."""

    def __init__(self, config: ModelConfig, in_channels: int, num_classes: int) -> None:
        super().__init__()
        self.config, self.in_channels, self.num_classes = config, in_channels, num_classes
        width = max(8, int(16 * config.width))
        layers: list[nn.Module] = []
        c = in_channels
        for _ in range(5):
            layers += [nn.Conv2d(c, width, 3, 2, 1), nn.ReLU()]
            c = width
        self.body = nn.Sequential(*layers)
        self.out = nn.Conv2d(width, 5 + num_classes, 1)
        self.register_buffer("anchors", torch.zeros(0, 2), persistent=False)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor]:
        return (self.out(self.body(x)),)


def tiny_decode(outputs: tuple[torch.Tensor, ...], num_classes: int) -> torch.Tensor:
    """(B, 5 + C, H, W) -> (B, H W, 9 + C) rows; sizes in units of the stride, no sigmas (zero)."""
    p = outputs[0].float().permute(0, 2, 3, 1)
    ones = torch.ones_like(p[0, :, :, 0])
    gy, gx = ones.cumsum(0) - 1, ones.cumsum(1) - 1
    cx = (gx + p[..., 0].sigmoid()) * STRIDE
    cy = (gy + p[..., 1].sigmoid()) * STRIDE
    wh = torch.exp(p[..., 2:4].clamp(max=10.0)) * STRIDE
    sigmas = torch.zeros_like(p[..., 0:4])
    rest = p[..., 4:].sigmoid()
    return torch.cat([cx[..., None], cy[..., None], wh, sigmas, rest], -1).flatten(1, 2)


class TinyLoss:
    """Objectness BCE on every cell, box L1 and class BCE at the cell of each target's centre."""

    def __init__(self, num_classes: int) -> None:
        self.num_classes = num_classes

    def __call__(self, outputs: tuple[torch.Tensor, ...], targets: torch.Tensor,
                 input_hw: tuple[int, int]) -> LossParts:
        p = outputs[0].float()
        b, _, h, w = p.shape
        obj_target = torch.zeros_like(p[:, 4])
        box = p.new_zeros(())
        cls = p.new_zeros(())
        for img, c, cx, cy, bw, bh in targets.tolist():
            i, j = min(int(cy // STRIDE), h - 1), min(int(cx // STRIDE), w - 1)
            obj_target[int(img), i, j] = 1.0
            cell = p[int(img), :, i, j]
            want = torch.tensor([cx / STRIDE - j, cy / STRIDE - i, np.log(bw / STRIDE), np.log(bh / STRIDE)])
            box = box + (torch.cat([cell[:2].sigmoid(), cell[2:4]]) - want).abs().sum()
            one_hot = F.one_hot(torch.tensor(int(c)), self.num_classes).float()
            cls = cls + F.binary_cross_entropy_with_logits(cell[5:], one_hot, reduction="sum")
        obj = F.binary_cross_entropy_with_logits(p[:, 4], obj_target, reduction="sum")
        return LossParts((box + obj + cls) / b, box / b, obj / b, cls / b)


class TinyDetector(Detector):
    """An anchor-free detector of one output at stride 32: what a second architecture takes."""

    name = "tiny-test"
    raw_outputs = ("grid32",)
    strides = (STRIDE,)

    def build(self, config: ModelConfig, in_channels: int, num_classes: int) -> nn.Module:
        return TinyNet(config, in_channels, num_classes)

    def loss(self, anchors: torch.Tensor, num_classes: int, config: LossConfig) -> LossFn:
        return TinyLoss(num_classes)

    def decode(self, outputs: tuple[torch.Tensor, ...], anchors: torch.Tensor, num_classes: int) -> torch.Tensor:
        return tiny_decode(outputs, num_classes)


QUICK = TrainConfig(epochs=1, batch=16, imgsz=(96, 64), optimizer="adam", lr=0.002, burn_in=0)


@pytest.fixture
def tiny() -> Iterator[ModelConfig]:
    """The tiny architecture registered for one test; its model config."""
    detectors.register(TinyDetector())
    try:
        yield ModelConfig(architecture="tiny-test", name="tiny", anchors=[])
    finally:
        detectors.unregister("tiny-test")


@pytest.fixture
def tiny_run(tiny: ModelConfig, small_dataset: Path, tmp_path: Path) -> Path:
    """A tiny rgb model trained for one epoch of two steps."""
    train(small_dataset, "rgb", tiny, QUICK, tmp_path / "run", say=lambda _: None)
    return tmp_path / "run"


def test_the_registry_knows_gaussian_yolov3_first() -> None:
    assert detectors.architectures()[0] == detectors.DEFAULT_ARCHITECTURE == "gaussian-yolov3"
    assert ModelConfig().architecture == "gaussian-yolov3"
    assert ModelConfig.model_validate({"name": "old", "width": 0.5}).architecture == "gaussian-yolov3"
    with pytest.raises(ConfigError, match="architecture 'nope': expected one of gaussian-yolov3"):
        detectors.get_detector("nope")


def test_an_unregistered_architecture_is_a_config_error() -> None:
    with pytest.raises(ValidationError, match="architecture 'tiny-test'"):
        ModelConfig(architecture="tiny-test", anchors=[])


def test_the_anchor_count_is_the_architectures_check(tiny: ModelConfig) -> None:
    assert tiny.anchors == []  # the tiny architecture uses none
    with pytest.raises(ValidationError, match="nine anchors"):
        ModelConfig(anchors=[])


def test_a_second_architecture_trains_checkpoints_and_resumes(tiny_run: Path, small_dataset: Path) -> None:
    ckpt = read_checkpoint(tiny_run / "last.pt")
    assert ckpt.meta.architecture == "tiny-test" and ckpt.payload["model"]["architecture"] == "tiny-test"
    assert ckpt.payload["iteration"] == 2  # 29 training samples in batches of 16
    model = ckpt.model()
    assert isinstance(model, TinyNet) and model.in_channels == 3
    before = {k: v.clone() for k, v in model.state_dict().items()}
    summary = train(small_dataset, "rgb", ModelConfig(), QUICK, tiny_run, resume=True, epochs=2, say=lambda _: None)
    again = read_checkpoint(tiny_run / "last.pt")
    assert summary.epochs == 2 and again.payload["epoch"] == 2 and again.payload["iteration"] == 4
    assert any(not torch.equal(before[k], v) for k, v in again.model().state_dict().items())


def test_a_second_architecture_exports_and_evaluates_through_the_registry(tiny_run: Path, small_dataset: Path,
                                                                          tmp_path: Path) -> None:
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from fusion_eval.evaluate import EvalSettings, evaluate
    from fusion_eval.runner import load_runner
    from fusion_train.export import export

    ckpt = tiny_run / "best.pt"
    summary = export(ckpt, "onnx", tmp_path / "tiny.onnx")
    assert summary.metadata["architecture"] == "tiny-test"
    assert summary.metadata["outputs"] == ["detections", "grid32"]
    proto = onnx.load(str(summary.path))
    det = [d.dim_value for d in proto.graph.output[0].type.tensor_type.shape.dim]
    assert det[2] == 9 + 1 and summary.metadata["output_shapes"]["detections"] == ["batch", 2 * 3, 10]
    raw = export(ckpt, "torchscript", tmp_path / "tiny.torchscript", raw_only=True)
    x = torch.rand(2, 3, 64, 96)
    rows = [load_runner(p).decoded(x) for p in (ckpt, summary.path, raw.path)]
    assert rows[0].shape == (2, 6, 10)
    for other in rows[1:]:
        assert torch.allclose(rows[0], other, rtol=1e-4, atol=1e-3)
    results = [evaluate(p, small_dataset, EvalSettings(split="val", examples=0), tmp_path / f"eval-{p.name}")
               for p in (ckpt, summary.path)]
    (ll_ckpt, ll_onnx) = (r.rows["LL"] for r in results)  # the val split is one LL flight
    assert ll_ckpt.detections == ll_onnx.detections > 0
    assert ll_ckpt.map_darknet == pytest.approx(ll_onnx.map_darknet, abs=1e-6)


def test_darknet_weights_and_checkpoints_of_another_architecture_are_refused(tiny_run: Path, small_dataset: Path,
                                                                            tiny: ModelConfig, tmp_path: Path) -> None:
    darknet = tmp_path / "darknet53.conv.74"
    darknet.write_bytes(np.zeros(8, np.int32).tobytes())
    with pytest.raises(ConfigError, match="darknet weights fit gaussian-yolov3 models only, not tiny-test"):
        train(small_dataset, "rgb", tiny, QUICK, tmp_path / "a", weights=darknet, say=lambda _: None)
    with pytest.raises(ConfigError, match="a tiny-test checkpoint cannot start a gaussian-yolov3 model"):
        train(small_dataset, "rgb", ModelConfig(name="nano", width=0.125, depth=0.1), QUICK, tmp_path / "b",
              weights=tiny_run / "last.pt", say=lambda _: None)
