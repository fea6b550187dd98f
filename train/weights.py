"""Initial weights: darknet ``.weights`` files and checkpoints of another modality.

Darknet weight files (e.g. ``darknet53.conv.74``, ``yolov3.weights``): a
header of three int32 (major, minor, revision) and the images seen (int64
from version 0.2 on, int32 before), then float32 values layer by layer in the
cfg's order. A convolution with batch norm stores BN beta (its "biases"),
gamma ("scales"), running mean, running variance, then the kernel
(out, in, k, k); one without stores its bias, then the kernel. The modules of
:class:`~fusion_train.model.GaussianYOLOv3` are ordered exactly as the
layers of ``yolov3.cfg``, so a file fills them in order until it ends; a
file of the backbone only (``conv.74``) fills the 52 backbone convolutions,
and a whole standard YOLOv3 file (``yolov3.weights``, 255 outputs per head)
everything but the three output convolutions.

Input channels (one rule for both sources). Darknet files were trained on
RGB. For a ``fused`` model, the first layer's RGB filters are copied and each
of the X, Y, Z filters is set to the mean of the three RGB filters; the whole
6-channel kernel is then halved, so an input whose XYZ part excites the
filters as the RGB part does gives the same pre-BN response. For an ``xyz``
model, X, Y and Z each get the mean RGB filter. The same rule maps a
checkpoint of one modality to another (a ``rgb`` or ``xyz`` checkpoint into
``fused``: its channels copied, the other three from their mean, halved;
``fused`` into ``rgb`` or ``xyz``: its channels taken as they are).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from fusion_train.config import MODALITY_CHANNELS, Modality
from fusion_train.darknet import ConvBN
from fusion_train.model import GaussianYOLOv3
from torch import nn

from fusion_data.errors import InputError

FIRST_CONV = "backbone.stem.conv.weight"


def darknet_layers(model: GaussianYOLOv3) -> list[tuple[nn.Conv2d, nn.BatchNorm2d | None]]:
    """The model's convolutions in darknet cfg order, each with its batch norm (None for the output convs)."""
    out: list[tuple[nn.Conv2d, nn.BatchNorm2d | None]] = []
    heads = [(model.head32, None), (model.head16, model.lateral16), (model.head8, model.lateral8)]
    for module in [model.backbone] + [m for pair in heads for m in (pair[1], pair[0]) if m is not None]:
        for m in module.modules():
            if isinstance(m, ConvBN):
                out.append((m.conv, m.bn))
            elif isinstance(m, nn.Conv2d) and m.bias is not None:
                out.append((m, None))
    return out


def adapt_first_conv(weight: torch.Tensor, src: Modality, dst: Modality) -> torch.Tensor:
    """A first-layer kernel of modality ``src`` (``rgb`` for darknet files) for modality ``dst``."""
    have = MODALITY_CHANNELS[src]
    want = MODALITY_CHANNELS[dst]
    if have == want:
        return weight
    if len(want) < len(have):  # fused -> rgb or xyz: take that modality's channels
        return weight[:, [have.index(c) for c in want]].clone()
    mean = weight.mean(1, keepdim=True)
    if len(want) == len(have):  # rgb <-> xyz: the mean filter on every channel
        return mean.expand(-1, len(want), -1, -1).clone()
    # rgb or xyz -> fused: copy the given channels, the others from their mean, all halved
    parts = [weight[:, [have.index(c)]] if c in have else mean for c in want]
    return torch.cat(parts, 1) * 0.5


def load_darknet_weights(model: GaussianYOLOv3, path: str | Path, modality: Modality) -> int:
    """Fill the model's layers from a darknet weight file (trained on RGB); returns the layers filled.

    A file of the whole network whose heads have another size (standard
    YOLOv3's ``yolov3.weights``: 255 outputs per head) fills every layer but
    the three output convolutions, which keep their initialisation.

    Raises:
        InputError: not a darknet file, or its layer sizes do not fit this
            model (another width, class count or architecture).
    """
    path = Path(path)
    raw = path.read_bytes()
    if len(raw) < 16:
        raise InputError(f"{path}: too short for a darknet weight file")
    major, minor, _revision = (int(v) for v in np.frombuffer(raw[:12], np.int32))
    if not (0 <= major < 1000 and 0 <= minor < 1000):
        raise InputError(f"{path}: not a darknet weight file (header version {major}.{minor})")
    seen_bytes = 8 if major * 10 + minor >= 2 else 4
    body = raw[12 + seen_bytes:]
    if len(body) % 4:
        raise InputError(f"{path}: truncated darknet weight file ({len(body)} bytes after the header)")
    values = np.frombuffer(body, np.float32)
    pos = 0
    layers = darknet_layers(model)
    head_channels = _file_head_channels(layers, len(values))
    filled = 0
    for i, (conv, bn) in enumerate(layers):
        if pos == len(values):
            break
        out_c, in_c, kh, kw = conv.weight.shape
        if bn is None and head_channels is not None and head_channels != out_c:
            pos += head_channels * (in_c * kh * kw + 1)  # an output layer of another class count: left as it is
            continue
        file_in = 3 if i == 0 else in_c
        need = out_c * (4 if bn is not None else 1) + out_c * file_in * kh * kw
        if pos + need > len(values):
            raise InputError(f"{path}: layer {i} ({file_in}->{out_c}, {kh}x{kw}) needs {need} values, "
                             f"{len(values) - pos} left: the file is of another architecture, width or class "
                             f"count, or truncated")
        with torch.no_grad():
            if bn is not None:
                for target in (bn.bias, bn.weight, bn.running_mean, bn.running_var):
                    assert target is not None  # darknet's BN layers are affine and track statistics
                    target.copy_(_take(values, pos, out_c))
                    pos += out_c
            else:
                assert conv.bias is not None  # darknet_layers pairs only convs with a bias with no BN
                conv.bias.copy_(_take(values, pos, out_c))
                pos += out_c
            kernel = _take(values, pos, out_c * file_in * kh * kw).view(out_c, file_in, kh, kw)
            pos += kernel.numel()
            conv.weight.copy_(adapt_first_conv(kernel, "rgb", modality) if i == 0 else kernel)
        filled += 1
    if pos != len(values):
        raise InputError(f"{path}: {len(values) - pos} values left after the model's {len(layers)} layers: "
                         f"the file is of a larger architecture")
    return filled


def _file_head_channels(layers: list[tuple[nn.Conv2d, nn.BatchNorm2d | None]], n_values: int) -> int | None:
    """Output channels per head of a whole-network file whose heads differ from ours, else None.

    A complete file holds every layer; if everything but the three output
    convolutions fits and the rest divides into three heads of one size (e.g.
    standard YOLOv3's 255 = 3 x (5 + 80)), that size is returned.
    """
    fixed = per_channel = ours = 0
    for i, (conv, bn) in enumerate(layers):
        out_c, in_c, kh, kw = conv.weight.shape
        if bn is None:
            per_channel += in_c * kh * kw + 1
            ours += out_c * (in_c * kh * kw + 1)
        else:
            fixed += out_c * 4 + out_c * (3 if i == 0 else in_c) * kh * kw
    rest = n_values - fixed
    if rest <= 0 or rest == ours or rest % per_channel:
        return None
    return rest // per_channel


def _take(values: np.ndarray, pos: int, n: int) -> torch.Tensor:
    return torch.from_numpy(values[pos:pos + n].copy())


def load_shared_weights(model: GaussianYOLOv3, state: dict[str, torch.Tensor], src: Modality,
                        dst: Modality) -> tuple[int, list[str]]:
    """Copy the layers of a checkpoint's ``state_dict`` (modality ``src``) into the model (``dst``).

    Every tensor of the same name and shape is copied; the first convolution is
    adapted by the module's rule; the output layers (``head*.out``) of another
    class count are left at their initialisation. Returns the number of
    tensors copied and the names left at their initialisation.

    Raises:
        InputError: a convolution of the checkpoint has another shape than the
            model's (a checkpoint of another width), or the checkpoint lacks
            some of the model's convolutions (of another depth).
    """
    own = model.state_dict()
    copied, skipped, misfit = 0, [], []
    for name, tensor in own.items():
        value = state.get(name)
        if name == FIRST_CONV and value is not None:
            value = adapt_first_conv(value, src, dst)
        if value is not None and value.shape == tensor.shape:
            own[name] = value.to(tensor.dtype)
            copied += 1
            continue
        skipped.append(name)
        if not name.split(".")[0].startswith("head") or ".out." not in name:
            misfit.append(name)
    if misfit:
        first = misfit[0]
        have = tuple(state[first].shape) if first in state else "none"
        raise InputError(f"the checkpoint does not fit this model: {len(misfit)} tensors differ, e.g. {first} "
                         f"{have} vs {tuple(own[first].shape)} (a checkpoint of another model size?)")
    unused = [n for n in state if n not in own]
    if unused:
        raise InputError(f"the checkpoint has {len(unused)} tensors this model lacks, e.g. {unused[0]} "
                         f"(a checkpoint of a deeper model?)")
    model.load_state_dict(own)
    return copied, skipped


def is_darknet_file(path: str | Path) -> bool:
    """Darknet weight files by name (``.weights``, ``.conv.N``); everything else is taken as a checkpoint."""
    name = Path(path).name
    return name.endswith(".weights") or ".conv." in name
