"""Gaussian YOLOv3 / Darknet-53: parameter counts and FLOPs against known fixed points, output shapes,
the width / depth presets and the model config's validation.

The references here are written independently of the code: fixed points
computed by hand from yolov3.cfg (the full model's parameter counts, its
FLOPs at 512x512, the reference anchors), and layer-by-layer parameter and MAC counts of the yolov3.cfg
architecture (Darknet-53 layers 0-74, then the three YOLO scales) with the
channel lists typed in by hand.
"""

from __future__ import annotations

import math

import pytest
import torch
from fusion_train.config import REFERENCE_ANCHORS, ModelConfig
from fusion_train.darknet import Residual
from fusion_train.model import GaussianYOLOv3, build_model, count_flops, count_parameters
from pydantic import ValidationError
from torch import nn

from fusion_data.config import load_model, preset_names, resolve_preset, validate
from fusion_data.errors import ConfigError

# fixed points, computed by hand from yolov3.cfg
REF_FULL_6CH_1CLS = 61_546_138
REF_BASE_3CH = 61_491_424
REF_PER_VALUE = 5_385
REF_6CH_EXTRA = 864
REF_YOLOV3_80CLS = 61_949_149
REF_FLOPS_512 = 99.5e9
REF_ANCHORS = [(7, 10), (14, 24), (27, 43), (32, 97), (57, 64), (92, 109), (73, 175), (141, 178), (144, 291)]

# channel plans typed in by hand: (stem, five stages, neck widths at strides 32/16/8, residual blocks per stage)
FULL = {"stem": 32, "stages": (64, 128, 256, 512, 1024), "neck": (512, 256, 128), "blocks": (1, 2, 8, 8, 4)}
# nano: width 0.125 (multiples of 8, at least 8), depth 0.1 (at least one block)
NANO = {"stem": 8, "stages": (8, 16, 32, 64, 128), "neck": (64, 32, 16), "blocks": (1, 1, 1, 1, 1)}
# small: width 0.5, depth 0.33 -> round(0.33), round(0.66), round(2.64), round(2.64), round(1.32), at least 1
SMALL = {"stem": 16, "stages": (32, 64, 128, 256, 512), "neck": (256, 128, 64), "blocks": (1, 1, 3, 3, 1)}


# --- independent references ----------------------------------------------------------------------------------


def _layers(plan: dict, c_in: int, n_out: int, h: int, w: int) -> list[tuple[int, int, int, int, int, bool]]:
    """Every conv of the network as (c_in, c_out, k, H_out, W_out, has_bn), in yolov3.cfg order."""
    layers = []
    stem = plan["stem"]
    layers.append((c_in, stem, 3, h, w, True))
    prev, size = stem, (h, w)
    feats = []
    for c, n in zip(plan["stages"], plan["blocks"]):
        size = (size[0] // 2, size[1] // 2)
        layers.append((prev, c, 3, *size, True))
        for _ in range(n):
            layers.append((c, c // 2, 1, *size, True))
            layers.append((c // 2, c, 3, *size, True))
        feats.append((c, size))
        prev = c
    (c3, s8), (c4, s16), (c5, s32) = feats[2:]
    m5, m4, m3 = plan["neck"]

    def head(ci: int, m: int, size: tuple[int, int]) -> None:
        for a, b, k in ((ci, m, 1), (m, 2 * m, 3), (2 * m, m, 1), (m, 2 * m, 3), (2 * m, m, 1), (m, 2 * m, 3)):
            layers.append((a, b, k, *size, True))
        layers.append((2 * m, n_out, 1, *size, False))

    head(c5, m5, s32)
    layers.append((m5, m4, 1, *s32, True))  # lateral 1x1 before the upsample
    head(c4 + m4, m4, s16)
    layers.append((m4, m3, 1, *s16, True))
    head(c3 + m3, m3, s8)
    return layers


def expected_params(plan: dict, c_in: int, num_classes: int, box_values: int = 9) -> int:
    """Conv weights, BN weight + bias (2 per channel), bias only on the output convs."""
    n_out = 3 * (box_values + num_classes)
    total = 0
    for ci, co, k, _, _, bn in _layers(plan, c_in, n_out, 32, 32):
        total += ci * co * k * k + (2 * co if bn else co)
    return total


def expected_flops(plan: dict, c_in: int, num_classes: int, h: int, w: int) -> int:
    """2 x the multiply-accumulates of every conv (stride-2 3x3 convs with padding 1 halve the size)."""
    n_out = 3 * (9 + num_classes)
    return 2 * sum(co * ho * wo * ci * k * k for ci, co, k, ho, wo, _ in _layers(plan, c_in, n_out, h, w))


@pytest.fixture(scope="module")
def full_fused() -> GaussianYOLOv3:
    return build_model(ModelConfig(), "fused", 1)


def _meta(config: ModelConfig, in_channels: int, num_classes: int, **kw: int) -> GaussianYOLOv3:
    """A model built on the meta device: shapes without storage or initialisation (fast, for counting)."""
    with torch.device("meta"):
        return GaussianYOLOv3(config, in_channels, num_classes, **kw)


def _nano() -> ModelConfig:
    return load_model(ModelConfig, resolve_preset("model", "nano"))


def _small() -> ModelConfig:
    return load_model(ModelConfig, resolve_preset("model", "small"))


# --- parameter counts --------------------------------------------------------------------------------------


def test_reference_formula_reproduces_the_fixed_points() -> None:
    # the hand-written layer list is itself checked against every fixed point
    assert expected_params(FULL, 6, 1) == REF_FULL_6CH_1CLS
    assert expected_params(FULL, 3, 80, box_values=5) == REF_YOLOV3_80CLS
    for c in (1, 2, 80):
        assert expected_params(FULL, 3, c) == REF_BASE_3CH + REF_PER_VALUE * (c + 9)
        assert expected_params(FULL, 6, c) - expected_params(FULL, 3, c) == REF_6CH_EXTRA


def test_full_fused_one_class_parameter_count(full_fused: GaussianYOLOv3) -> None:
    assert count_parameters(full_fused) == REF_FULL_6CH_1CLS


def test_full_rgb_one_class_parameter_count() -> None:
    model = build_model(ModelConfig(), "rgb", 1)
    assert model.in_channels == 3
    assert count_parameters(model) == 61_545_274


@pytest.mark.parametrize("num_classes", [1, 3, 20, 80])
def test_parameter_formula_over_classes(num_classes: int) -> None:
    expected = REF_BASE_3CH + REF_PER_VALUE * (num_classes + 9)
    assert count_parameters(_meta(ModelConfig(), 3, num_classes)) == expected
    assert count_parameters(_meta(ModelConfig(), 6, num_classes)) == expected + REF_6CH_EXTRA


def test_standard_yolov3_80_classes_parameter_count() -> None:
    model = _meta(ModelConfig(), 3, 80, box_values=5)
    assert count_parameters(model) == REF_YOLOV3_80CLS
    assert model.head8.out.out_channels == 3 * 85


def test_count_parameters_counts_only_trainable_and_not_running_stats(full_fused: GaussianYOLOv3) -> None:
    # the BN running statistics are buffers: all parameters are trainable, buffers are not counted
    assert count_parameters(full_fused) == sum(p.numel() for p in full_fused.parameters())
    frozen = nn.Conv2d(3, 4, 1, bias=True)
    frozen.bias.requires_grad_(False)
    assert count_parameters(frozen) == 12


def test_count_parameters_of_a_tiny_module() -> None:
    m = nn.Sequential(nn.Conv2d(2, 3, 3, bias=False), nn.BatchNorm2d(3), nn.Conv2d(3, 5, 1))
    assert count_parameters(m) == 2 * 3 * 9 + 2 * 3 + 3 * 5 + 5


# --- FLOPs ---------------------------------------------------------------------------------------------------


def test_flops_full_fused_512(full_fused: GaussianYOLOv3) -> None:
    flops = count_flops(full_fused, 512, 512)
    assert flops == expected_flops(FULL, 6, 1, 512, 512)
    assert abs(flops - REF_FLOPS_512) / REF_FLOPS_512 < 0.005


def test_flops_nano_rectangular_matches_layer_count() -> None:
    model = build_model(_nano(), "rgb", 2)
    assert count_flops(model, 64, 96) == expected_flops(NANO, 3, 2, 64, 96)


def test_count_flops_single_conv() -> None:
    conv = nn.Conv2d(3, 8, 3, padding=1)  # has .in_channels, so it is a model for count_flops
    # output 8 x 10 x 12, each 3 * 3 * 3 MACs
    assert count_flops(conv, 10, 12) == 2 * 8 * 10 * 12 * 27


def test_count_flops_strided_grouped_conv() -> None:
    conv = nn.Conv2d(4, 8, 3, stride=2, padding=1, groups=2)
    # output 8 x 5 x 6; per output 3 * 3 * (4 / 2) MACs
    assert count_flops(conv, 10, 12) == 2 * 8 * 5 * 6 * 18


def test_count_flops_leaves_the_model_unchanged() -> None:
    model = build_model(_nano(), "rgb", 1)  # freshly built: training mode
    state = {k: v.clone() for k, v in model.state_dict().items()}
    count_flops(model, 64, 64)
    assert model.training
    assert all(torch.equal(state[k], v) for k, v in model.state_dict().items())


def test_count_flops_smallest_input_in_training_mode() -> None:
    model = build_model(_nano(), "rgb", 1)
    assert count_flops(model, 32, 32) == expected_flops(NANO, 3, 1, 32, 32)


def test_count_flops_smallest_input_in_eval_mode() -> None:
    model = build_model(_nano(), "rgb", 1).eval()
    assert count_flops(model, 32, 32) == expected_flops(NANO, 3, 1, 32, 32)


class _Tiny(nn.Module):
    in_channels = 2

    def __init__(self) -> None:
        super().__init__()
        self.a = nn.Conv2d(2, 4, 1)
        self.pool = nn.MaxPool2d(2)
        self.b = nn.Conv2d(4, 6, (3, 1), padding=(1, 0))
        self.fc = nn.Linear(6, 3)  # not a conv: not counted

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.b(self.pool(self.a(x)))
        return self.fc(y.mean((2, 3)))


def test_count_flops_wrapper_counts_only_convs_and_removes_hooks() -> None:
    m = _Tiny()
    # a: 4 x 8 x 10 outputs x 2 MACs; b: 6 x 4 x 5 outputs x 12 MACs
    expected = 2 * (4 * 8 * 10 * 2 + 6 * 4 * 5 * 12)
    assert count_flops(m, 8, 10) == expected
    assert count_flops(m, 8, 10) == expected  # hooks of the first call are gone
    assert not m.a._forward_hooks and not m.b._forward_hooks


# --- output shapes -------------------------------------------------------------------------------------------


def _check_shapes(model: GaussianYOLOv3, c_in: int, num_classes: int, h: int, w: int, batch: int = 1) -> None:
    model.eval()
    with torch.no_grad():
        outs = model(torch.randn(batch, c_in, h, w))
    assert len(outs) == 3
    for out, s in zip(outs, (32, 16, 8)):
        assert out.shape == (batch, 3 * (9 + num_classes), h // s, w // s)
        assert torch.isfinite(out).all()


@pytest.mark.parametrize("modality, channels", [("fused", 6), ("rgb", 3), ("xyz", 3)])
def test_build_model_modalities_full_64(modality: str, channels: int) -> None:
    model = build_model(ModelConfig(), modality, 1)
    assert model.in_channels == channels
    assert model.backbone.stem.conv.in_channels == channels
    _check_shapes(model, channels, 1, 64, 64)


def test_full_model_rectangular_96x160(full_fused: GaussianYOLOv3) -> None:
    _check_shapes(full_fused, 6, 1, 96, 160)


@pytest.mark.parametrize("h, w", [(32, 32), (64, 96), (96, 64), (128, 224)])
@pytest.mark.parametrize("num_classes", [1, 4])
def test_nano_output_shapes(h: int, w: int, num_classes: int) -> None:
    _check_shapes(build_model(_nano(), "fused", num_classes), 6, num_classes, h, w, batch=2)


def test_wrong_input_channels_fail() -> None:
    model = build_model(_nano(), "rgb", 1)
    with pytest.raises(RuntimeError):
        model(torch.zeros(1, 6, 64, 64))


def test_output_bias_init(full_fused: GaussianYOLOv3) -> None:
    # zero biases, objectness (value 8 of each anchor) at logit(0.01)
    for head in (full_fused.head32, full_fused.head16, full_fused.head8):
        bias = head.out.bias.detach().view(3, 10)
        assert torch.allclose(bias[:, 8], torch.full((3,), math.log(0.01 / 0.99)), atol=1e-3)
        assert (bias[:, :8] == 0).all() and (bias[:, 9:] == 0).all()


def test_anchors_buffer(full_fused: GaussianYOLOv3) -> None:
    assert full_fused.anchors.shape == (9, 2)
    assert full_fused.anchors.tolist() == [list(map(float, a)) for a in REF_ANCHORS]


# --- width / depth presets -----------------------------------------------------------------------------------


def _stage_blocks(model: GaussianYOLOv3) -> list[int]:
    return [sum(isinstance(m, Residual) for m in stage) for stage in model.backbone.stages]


def _stage_channels(model: GaussianYOLOv3) -> list[int]:
    return [stage[0].conv.out_channels for stage in model.backbone.stages]


@pytest.mark.parametrize("preset, plan", [("nano", NANO), ("small", SMALL), ("full", FULL)])
def test_presets_structure_and_size(preset: str, plan: dict) -> None:
    cfg = load_model(ModelConfig, resolve_preset("model", preset))
    model = _meta(cfg, 6, 1)
    assert model.backbone.stem.conv.out_channels == plan["stem"]
    assert _stage_channels(model) == list(plan["stages"])
    assert _stage_blocks(model) == list(plan["blocks"])
    # every stage: one stride-2 conv then the residual blocks
    assert [len(stage) - 1 for stage in model.backbone.stages] == list(plan["blocks"])
    assert count_parameters(model) == expected_params(plan, 6, 1)


def test_presets_get_smaller() -> None:
    sizes = [count_parameters(_meta(load_model(ModelConfig, resolve_preset("model", p)), 6, 1))
             for p in ("nano", "small", "full")]
    assert sizes[0] < sizes[1] < sizes[2] == REF_FULL_6CH_1CLS
    assert sizes[0] < 1_000_000


def test_small_preset_forward_64() -> None:
    _check_shapes(build_model(_small(), "xyz", 3), 3, 3, 64, 64)


def test_depth_multiplier_keeps_at_least_one_block() -> None:
    model = _meta(ModelConfig(width=0.25, depth=0.01), 3, 1)
    assert _stage_blocks(model) == [1, 1, 1, 1, 1]
    deep = _meta(ModelConfig(width=0.125, depth=1.5), 3, 1)
    # 1.5 x (1, 2, 8, 8, 4), rounded half to even as Python's round: 2, 3, 12, 12, 6
    assert _stage_blocks(deep) == [2, 3, 12, 12, 6]


# --- configs -------------------------------------------------------------------------------------------------


def test_model_presets_load() -> None:
    names = preset_names("model")
    assert {"full", "nano", "small"} <= set(names)
    for name in names:
        cfg = load_model(ModelConfig, resolve_preset("model", name))
        assert cfg.name == name
        assert [tuple(a) for a in cfg.anchors] == REF_ANCHORS
    full = load_model(ModelConfig, resolve_preset("model", "full"))
    assert (full.width, full.depth) == (1.0, 1.0)
    assert full == ModelConfig()
    assert [tuple(a) for a in REFERENCE_ANCHORS] == REF_ANCHORS


@pytest.mark.parametrize("anchors", [
    REF_ANCHORS[:8],
    REF_ANCHORS + [(10, 10)],
    [],
    REF_ANCHORS[:8] + [(0, 10)],
    REF_ANCHORS[:8] + [(10, -1)],
    [(-7, 10)] + REF_ANCHORS[1:],
])
def test_model_config_rejects_bad_anchors(anchors: list) -> None:
    with pytest.raises(ValidationError):
        ModelConfig(anchors=anchors)
    with pytest.raises(ConfigError):
        validate(ModelConfig, {"anchors": [list(a) for a in anchors]}, "model.yaml")


def test_model_config_error_names_the_source() -> None:
    with pytest.raises(ConfigError, match="model.yaml"):
        validate(ModelConfig, {"anchors": [[1, 1]] * 8}, "model.yaml")


@pytest.mark.parametrize("key, value", [("width", 0), ("width", -0.5), ("depth", 0), ("width", 3.0),
                                        ("unknown_key", 1)])
def test_model_config_rejects_bad_values(key: str, value: object) -> None:
    with pytest.raises(ConfigError):
        validate(ModelConfig, {key: value}, "model.yaml")


def test_model_config_accepts_custom_positive_anchors() -> None:
    anchors = [(float(i), float(2 * i)) for i in range(1, 10)]
    cfg = ModelConfig(anchors=anchors)
    model = build_model(ModelConfig(width=0.125, depth=0.1, anchors=anchors), "rgb", 1)
    assert [tuple(a) for a in cfg.anchors] == anchors
    assert model.anchors.tolist() == [list(a) for a in anchors]
