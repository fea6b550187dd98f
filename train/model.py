"""Gaussian YOLOv3: Darknet-53, the YOLOv3 neck and three Gaussian heads (strides 32, 16, 8).

Each head predicts, per cell and anchor, 9 + C channels in the reference's
order: mu_x, sigma_x, mu_y, sigma_y, mu_w, sigma_w, mu_h, sigma_h, objectness,
then C class scores. The model returns the raw head outputs; the activations
(sigmoid on mu_x, mu_y, the sigmas, objectness and classes; exp on w and h)
live in :mod:`fusion_train.decode` and :mod:`fusion_train.loss`, so the model
holds no training logic.
"""

from __future__ import annotations

from typing import cast

import torch
from fusion_train.config import MODALITY_CHANNELS, Modality, ModelConfig
from fusion_train.darknet import ConvBN, Darknet53, scale_width
from torch import nn

from fusion_data.errors import ConfigError

#: Values per anchor besides the classes: four (mu, sigma) pairs and the objectness.
BOX_VALUES = 9
#: Anchor indices per output, in the order of the outputs (strides 32, 16, 8).
MASKS = ((6, 7, 8), (3, 4, 5), (0, 1, 2))
STRIDES = (32, 16, 8)


class HeadBlock(nn.Module):
    """The five alternating 1x1 / 3x3 convs of a YOLOv3 scale, then the 3x3 conv and the output 1x1 conv.

    ``forward`` returns the raw output and the branch (the fifth conv) that
    feeds the next, finer scale.
    """

    def __init__(self, c_in: int, c_mid: int, n_out: int) -> None:
        super().__init__()
        self.body = nn.Sequential(ConvBN(c_in, c_mid, 1), ConvBN(c_mid, 2 * c_mid, 3), ConvBN(2 * c_mid, c_mid, 1),
                                  ConvBN(c_mid, 2 * c_mid, 3), ConvBN(2 * c_mid, c_mid, 1))
        self.expand = ConvBN(c_mid, 2 * c_mid, 3)
        self.out = nn.Conv2d(2 * c_mid, n_out, 1, bias=True)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        branch = self.body(x)
        return self.out(self.expand(branch)), branch


class GaussianYOLOv3(nn.Module):
    """The detector.

    Args:
        config: width, depth and anchors.
        in_channels: 6 (fused RGBXYZ), 3 (RGB or XYZ).
        num_classes: C.
        box_values: values per anchor besides the classes; 9 for Gaussian YOLOv3, 5 builds the heads of
            standard YOLOv3 (used to check the architecture against its known size; the loss and the
            decoder of this package are Gaussian only).

    ``forward(x)`` with x of shape (B, in_channels, H, W), H and W multiples of
    32, returns three tensors of shape (B, 3 * (9 + C), H / s, W / s) for
    s = 32, 16, 8.
    """

    def __init__(self, config: ModelConfig, in_channels: int, num_classes: int, box_values: int = BOX_VALUES) -> None:
        super().__init__()
        self.config = config
        self.in_channels = in_channels
        self.num_classes = num_classes
        self.box_values = box_values
        w = config.width
        self.backbone = Darknet53(in_channels, w, config.depth)
        c3, c4, c5 = self.backbone.channels[2:]
        n_out = len(MASKS[0]) * (box_values + num_classes)
        m5, m4, m3 = scale_width(512, w), scale_width(256, w), scale_width(128, w)
        self.head32 = HeadBlock(c5, m5, n_out)
        self.lateral16 = ConvBN(m5, m4, 1)
        self.head16 = HeadBlock(c4 + m4, m4, n_out)
        self.lateral8 = ConvBN(m4, m3, 1)
        self.head8 = HeadBlock(c3 + m3, m3, n_out)
        self.upsample = nn.Upsample(scale_factor=2, mode="nearest")
        self.register_buffer("anchors", torch.tensor(config.anchors, dtype=torch.float32), persistent=False)
        self._init_output_bias()

    def _init_output_bias(self) -> None:
        """Output biases as darknet initialises them (zero); the objectness starts at a low prior.

        A prior of 0.01 on objectness keeps the first iterations from being
        dominated by the thousands of negative cells (the usual focal-loss
        initialisation); darknet reaches the same state after burn-in.
        """
        k = self.box_values + self.num_classes
        for head in (self.head32, self.head16, self.head8):
            bias = head.out.bias
            assert bias is not None  # the output convs are built with a bias
            nn.init.zeros_(bias)
            with torch.no_grad():
                bias.view(len(MASKS[0]), k)[:, self.box_values - 1] = -4.595  # logit(0.01)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        f8, f16, f32 = self.backbone(x)
        p32, b = self.head32(f32)
        p16, b = self.head16(torch.cat([self.upsample(self.lateral16(b)), f16], 1))
        p8, _ = self.head8(torch.cat([self.upsample(self.lateral8(b)), f8], 1))
        return p32, p16, p8


def build_model(config: ModelConfig, modality: Modality, num_classes: int) -> GaussianYOLOv3:
    """The Gaussian YOLOv3 of a modality: ``fused`` takes 6 input channels, ``rgb`` and ``xyz`` 3.

    (Any architecture: ``fusion_train.detectors.get_detector(config.architecture).build``.)

    Raises:
        ConfigError: the config is of another architecture.
    """
    if config.architecture != "gaussian-yolov3":
        raise ConfigError(f"build_model builds gaussian-yolov3 models, not {config.architecture} (build it through "
                          "fusion_train.detectors)")
    return GaussianYOLOv3(config, len(MODALITY_CHANNELS[modality]), num_classes)


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters (BN weights and biases counted, running statistics not)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def count_flops(model: nn.Module, height: int, width: int) -> int:
    """FLOPs of one forward pass, counted as 2 x the multiply-accumulates of the convolutions."""
    macs = 0

    def hook(module: nn.Conv2d, _inputs: tuple, output: torch.Tensor) -> None:
        nonlocal macs
        k = module.kernel_size[0] * module.kernel_size[1] * module.in_channels // module.groups
        macs += output.numel() // output.shape[0] * k

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    was_training = model.training
    model.eval()  # no batch-norm statistics touched, any input size allowed
    try:
        p = next(model.parameters())
        with torch.no_grad():
            in_channels = cast(int, model.in_channels)  # every detector of the registry exposes it
            model(torch.zeros(1, in_channels, height, width, dtype=p.dtype, device=p.device))
    finally:
        model.train(was_training)
        for h in handles:
            h.remove()
    return 2 * macs
