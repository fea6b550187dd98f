"""Darknet-53, the backbone of YOLOv3: conv-BN-leaky(0.1) layers and residual stages of 1, 2, 8, 8, 4 blocks.

Layer for layer the network of darknet's ``yolov3.cfg`` (layers 0-74, the part
that ``darknet53.conv.74`` holds), so darknet weight files load in order.
Width and depth multipliers give smaller members of the same family; at 1.0
and 1.0 it is the paper's backbone.
"""

from __future__ import annotations

import math

import torch
from torch import nn

#: Residual blocks per stage and output channels per stage of Darknet-53.
STAGE_BLOCKS = (1, 2, 8, 8, 4)
STAGE_CHANNELS = (64, 128, 256, 512, 1024)
STEM_CHANNELS = 32


def scale_width(channels: int, width: float) -> int:
    """Channels of a scaled layer: a multiple of 8, at least 8 (full width keeps darknet's numbers)."""
    return max(8, int(math.ceil(channels * width / 8) * 8))


def scale_depth(blocks: int, depth: float) -> int:
    """Residual blocks of a scaled stage, at least one."""
    return max(1, round(blocks * depth))


class ConvBN(nn.Module):
    """Darknet's ``[convolutional] batch_normalize=1 activation=leaky``: conv without bias, BN, leaky ReLU 0.1."""

    def __init__(self, c_in: int, c_out: int, k: int, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, k, stride, padding=k // 2, bias=False)
        # running statistics: PyTorch's momentum 0.1, not darknet's 0.01, which needs thousands of
        # iterations before evaluation-mode outputs are right (short CPU runs never get there)
        self.bn = nn.BatchNorm2d(c_out, eps=1e-5, momentum=0.1)
        self.act = nn.LeakyReLU(0.1, inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class Residual(nn.Module):
    """A 1x1 conv halving the channels, a 3x3 conv restoring them, and the shortcut."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.reduce = ConvBN(c, c // 2, 1)
        self.expand = ConvBN(c // 2, c, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.expand(self.reduce(x))


class Stage(nn.Sequential):
    """A stride-2 3x3 conv followed by residual blocks."""

    def __init__(self, c_in: int, c_out: int, blocks: int) -> None:
        super().__init__(ConvBN(c_in, c_out, 3, stride=2), *(Residual(c_out) for _ in range(blocks)))


class Darknet53(nn.Module):
    """The backbone; ``forward`` returns the outputs of the last three stages (strides 8, 16, 32).

    Args:
        in_channels: 3 for RGB or XYZ, 6 for early-fused RGBXYZ.
        width: channel multiplier.
        depth: residual-block multiplier.
    """

    def __init__(self, in_channels: int = 3, width: float = 1.0, depth: float = 1.0) -> None:
        super().__init__()
        self.in_channels = in_channels
        stem = scale_width(STEM_CHANNELS, width)
        self.stem = ConvBN(in_channels, stem, 3)
        channels = [scale_width(c, width) for c in STAGE_CHANNELS]
        self.channels = tuple(channels)
        ins = [stem, *channels[:-1]]
        self.stages = nn.ModuleList(Stage(ci, co, scale_depth(n, depth)) for ci, co, n in
                                    zip(ins, channels, STAGE_BLOCKS, strict=True))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.stem(x)
        outs = []
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        return outs[2], outs[3], outs[4]
