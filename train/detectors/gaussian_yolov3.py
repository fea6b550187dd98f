"""Gaussian YOLOv3 (the paper's detector) as a registry entry: :mod:`fusion_train.model`, ``loss`` and ``decode``.

Nine anchors, three per output (strides 32, 16, 8); darknet weight files
and checkpoints of another modality load as :mod:`fusion_train.weights`
describes.
"""

from __future__ import annotations

from pathlib import Path

import torch
from fusion_train.config import LossConfig, Modality, ModelConfig
from fusion_train.decode import decode
from fusion_train.detectors.base import Detector, LossFn
from fusion_train.loss import GaussianYoloLoss
from fusion_train.model import STRIDES, GaussianYOLOv3
from fusion_train.weights import load_darknet_weights, load_shared_weights
from torch import nn


class GaussianYOLOv3Detector(Detector):
    """Darknet-53, the YOLOv3 neck and three Gaussian heads."""

    name = "gaussian-yolov3"
    raw_outputs = ("head32", "head16", "head8")
    strides = STRIDES
    anchor_count = 9

    def check_config(self, config: ModelConfig) -> None:
        if len(config.anchors) != self.anchor_count:
            raise ValueError(f"nine anchors expected (three per output scale), got {len(config.anchors)}")

    def build(self, config: ModelConfig, in_channels: int, num_classes: int) -> nn.Module:
        return GaussianYOLOv3(config, in_channels, num_classes)

    def loss(self, anchors: torch.Tensor, num_classes: int, config: LossConfig) -> LossFn:
        return GaussianYoloLoss(anchors, num_classes, config)

    def decode(self, outputs: tuple[torch.Tensor, ...], anchors: torch.Tensor, num_classes: int) -> torch.Tensor:
        return decode(outputs, anchors, num_classes)

    def load_darknet(self, model: nn.Module, path: Path, modality: Modality) -> int:
        assert isinstance(model, GaussianYOLOv3)
        return load_darknet_weights(model, path, modality)

    def load_shared(self, model: nn.Module, state: dict[str, torch.Tensor], src: Modality,
                    dst: Modality) -> tuple[int, list[str]]:
        assert isinstance(model, GaussianYOLOv3)
        return load_shared_weights(model, state, src, dst)
