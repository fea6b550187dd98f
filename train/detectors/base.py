"""What the rest of the package needs from a detector architecture, and the one decoded layout.

Training, validation, ``fusion eval`` and ``fusion export`` know an
architecture only through a :class:`Detector`, looked up by the model
config's ``architecture`` name (:mod:`fusion_train.detectors`). An entry
builds the network, gives its loss, decodes its raw outputs into rows of the
one layout below, names its raw outputs for export, and checks that a model
config describes one of its members.

Decoded layout, one row per prediction (anchor and cell for an anchor-based
detector), ``9 + C`` columns: ``cx, cy, w, h`` in input pixels, the four
localisation sigmas in (0, 1) (``sigma_x, sigma_y, sigma_w, sigma_h``; an
architecture without uncertainty reports 0), objectness, then the C class
probabilities. :func:`fusion_train.decode.postprocess` turns such rows into
scored detections after NMS, whatever the architecture.

A network built by :meth:`Detector.build` is an ``nn.Module`` whose forward
takes (B, in_channels, H, W) and returns a tuple of tensors (its raw
outputs, in the order of :attr:`Detector.raw_outputs`), with the attributes
``config`` (its :class:`~fusion_train.config.ModelConfig`), ``in_channels``,
``num_classes`` and ``anchors`` (an (A, 2) tensor of anchor sizes in input
pixels, A = 0 for an anchor-free detector).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
from fusion_train.config import LossConfig, Modality, ModelConfig
from torch import nn

from fusion_data.errors import ConfigError, InputError

#: The columns of a decoded row before the class probabilities.
DECODED_COLUMNS = ("cx", "cy", "w", "h", "sigma_x", "sigma_y", "sigma_w", "sigma_h", "objectness")


@dataclass
class LossParts:
    """The loss and its parts (each already divided by the batch size); the parts are what ``log.csv`` shows."""

    total: torch.Tensor
    box: torch.Tensor
    obj: torch.Tensor
    cls: torch.Tensor

    def items(self) -> dict[str, float]:
        """Plain floats for logs and progress bars."""
        return {k: float(getattr(self, "total" if k == "loss" else k).detach()) for k in ("loss", "box", "obj", "cls")}


#: ``loss(raw outputs, targets, (input height, input width))``; targets one row per box,
#: ``(image index, class, cx, cy, w, h)`` in input pixels.
LossFn = Callable[[tuple[torch.Tensor, ...], torch.Tensor, tuple[int, int]], LossParts]


class Detector(ABC):
    """One architecture: build, loss, decode, export names and config checks.

    Subclasses set :attr:`name` (the ``architecture`` value of a model config),
    :attr:`raw_outputs` and :attr:`strides`, and implement :meth:`build`,
    :meth:`loss` and :meth:`decode`.
    """

    #: The model config's ``architecture`` value that selects this entry.
    name: ClassVar[str]
    #: Names of the raw outputs, in the order ``forward`` returns them (the exported graph's names).
    raw_outputs: ClassVar[tuple[str, ...]]
    #: Output strides in input pixels, one per raw output (recorded in export metadata).
    strides: ClassVar[tuple[int, ...]]
    #: How many anchors a model config must hold (None: the architecture does not use them).
    anchor_count: ClassVar[int | None] = None

    def check_config(self, config: ModelConfig) -> None:
        """Refuse a model config that is no member of this architecture.

        Raises:
            ValueError: with the reason (pydantic reports it with the config's source).
        """
        if self.anchor_count is not None and len(config.anchors) != self.anchor_count:
            raise ValueError(f"{self.name}: {self.anchor_count} anchors expected, got {len(config.anchors)}")

    @abstractmethod
    def build(self, config: ModelConfig, in_channels: int, num_classes: int) -> nn.Module:
        """The network (see the module docstring for what it must expose)."""

    @abstractmethod
    def loss(self, anchors: torch.Tensor, num_classes: int, config: LossConfig) -> LossFn:
        """The training loss for a network of ``num_classes`` with these anchors."""

    @abstractmethod
    def decode(self, outputs: tuple[torch.Tensor, ...], anchors: torch.Tensor, num_classes: int) -> torch.Tensor:
        """Raw outputs -> (B, N, 9 + C) rows of the decoded layout.

        Runs inside exported graphs, so it must trace: no data-dependent Python
        control flow, no device or input-size constants.
        """

    def decoded_tolerance(self, decoded: np.ndarray, tol: float) -> np.ndarray:
        """Per decoded value, how far it may move when each raw value moves by at most ``tol`` (first order).

        The default is the derivation for YOLO-style decoding (override for another): ``cx, cy = (cell +
        sigmoid(t)) * stride`` move by at most ``max(strides) / 4 * tol`` (sigmoid's slope is at most 1/4);
        ``w, h = exp(t) * anchor`` by ``|w| * tol`` (their relative error is the raw value's absolute
        error); the sigmoid outputs (sigmas, objectness, classes) by ``tol / 4``. ``tol`` more on every value
        covers the rounding of the decoding itself. Used by the export's parity check.
        """
        allowed = np.full_like(decoded, tol)
        allowed[..., 0:2] += tol * max(self.strides) / 4
        allowed[..., 2:4] += tol * np.abs(decoded[..., 2:4])
        allowed[..., 4:] += tol / 4
        return allowed

    def dynamic_axes(self, dynamic: bool) -> dict[str, dict[int, str]]:
        """ONNX dynamic axes of the raw outputs: the batch, and with ``dynamic`` height and width.

        The default suits raw outputs that are (B, C, H, W) feature maps.
        """
        return {n: ({0: "batch", 2: f"{n}_h", 3: f"{n}_w"} if dynamic else {0: "batch"}) for n in self.raw_outputs}

    def load_darknet(self, model: nn.Module, path: Path, modality: Modality) -> int:
        """Initial weights from a darknet file; the number of layers filled.

        Raises:
            ConfigError: the architecture has no darknet counterpart (the default).
        """
        raise ConfigError(f"{path}: darknet weights fit gaussian-yolov3 models only, not {self.name}")

    def load_shared(self, model: nn.Module, state: dict[str, torch.Tensor], src: Modality,
                    dst: Modality) -> tuple[int, list[str]]:
        """Initial weights from a checkpoint of this architecture; (tensors copied, names left as they were).

        The default copies a checkpoint of the same modality whole.

        Raises:
            InputError: the weights do not fit the model.
            ConfigError: another modality (the architecture cannot adapt the input layer).
        """
        if src != dst:
            raise ConfigError(f"{self.name} cannot start a {dst} model from {src} weights")
        try:
            model.load_state_dict(state)
        except RuntimeError as err:
            raise InputError(f"the checkpoint does not fit this {self.name} model: "
                             f"{str(err).strip().splitlines()[-1].strip()[:200]}") from err
        return len(state), []
