"""Initial weights (darknet ``.weights`` files, checkpoints of another modality) and checkpoint files.

The darknet files are written here from known random numbers in darknet's
layout (header, then per convolution BN beta, gamma, running mean, running
variance and the kernel, or bias and kernel for the output convolutions), in
the layer order of ``yolov3.cfg`` as the test enumerates it from the model's
documented module structure, not from :func:`fusion_train.weights.darknet_layers`.
"""

from __future__ import annotations

import os
import pickle
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from fusion_train.checkpoint import load_checkpoint, save_checkpoint
from fusion_train.config import ModelConfig
from fusion_train.data import Normalization
from fusion_train.model import build_model
from fusion_train.rng import rng_state, set_rng_state
from fusion_train.weights import darknet_layers, is_darknet_file, load_darknet_weights, load_shared_weights

from fusion_data.errors import InputError

NANO = ModelConfig(width=0.125, depth=0.1)
STEM = "backbone.stem.conv.weight"
OUTPUTS = [f"head{s}.out.{p}" for s in (32, 16, 8) for p in ("weight", "bias")]


def nano(modality: str = "rgb", classes: int = 2, config: ModelConfig = NANO) -> torch.nn.Module:
    return build_model(config, modality, classes)


# ----------------------------------------------------------------------------------------------------------
# the cfg's layer order, from the documented module structure


def cfg_layers(model: torch.nn.Module) -> list[tuple[str, bool]]:
    """(module name, batch-normalised) of every convolution in yolov3.cfg order.

    Backbone: the stem, then per stage the stride-2 conv and each residual block's
    1x1 reduce and 3x3 expand. Neck and heads: head32 (five body convs, the 3x3
    expand, the output conv), lateral16, head16 (...), lateral8, head8 (...).
    """
    names = ["backbone.stem"]
    for i, stage in enumerate(model.backbone.stages):
        names.append(f"backbone.stages.{i}.0")
        for j in range(1, len(stage)):
            names += [f"backbone.stages.{i}.{j}.reduce", f"backbone.stages.{i}.{j}.expand"]
    layers = [(n, True) for n in names]
    for lateral, head in ((None, "head32"), ("lateral16", "head16"), ("lateral8", "head8")):
        if lateral:
            layers.append((lateral, True))
        layers += [(f"{head}.body.{k}", True) for k in range(5)] + [(f"{head}.expand", True), (f"{head}.out", False)]
    return layers


def backbone_count(model: torch.nn.Module) -> int:
    return sum(1 for name, _ in cfg_layers(model) if name.startswith("backbone."))


def tensor_names(layer: str, bn: bool) -> list[str]:
    """State-dict names in darknet's storage order."""
    if bn:
        return [f"{layer}.bn.bias", f"{layer}.bn.weight", f"{layer}.bn.running_mean", f"{layer}.bn.running_var",
                f"{layer}.conv.weight"]
    return [f"{layer}.bias", f"{layer}.weight"]


def write_darknet(path: Path, model: torch.nn.Module, seed: int = 0, version: tuple[int, int, int] = (0, 2, 0),
                  layers: int | None = None, seen: int = 123456) -> dict[str, np.ndarray]:
    """A darknet weight file for ``model`` (3 input channels); returns name -> values written."""
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    rng = np.random.default_rng(seed)
    written: dict[str, np.ndarray] = {}
    chunks = []
    for i, (layer, bn) in enumerate(cfg_layers(model)[:layers]):
        for name in tensor_names(layer, bn):
            shape = shapes[name]
            if i == 0 and name.endswith("weight") and len(shape) == 4:
                shape = (shape[0], 3, *shape[2:])  # darknet files are RGB
            if name.endswith("running_var"):
                v = rng.uniform(0.5, 2.0, shape)
            else:
                v = rng.standard_normal(shape)
            v = v.astype(np.float32)
            written[name] = v
            chunks.append(v.ravel())  # row-major (out, in, k, k)
    major, minor, revision = version
    header = np.array([major, minor, revision], "<i4").tobytes()
    header += np.array([seen], "<i8" if major * 10 + minor >= 2 else "<i4").tobytes()
    path.write_bytes(header + np.concatenate(chunks).astype("<f4").tobytes())
    return written


def mean_filter(k: np.ndarray) -> np.ndarray:
    return k.astype(np.float64).mean(1, keepdims=True)


def test_cfg_enumeration_covers_every_convolution():
    model = nano("fused")
    convs = {n for n, m in model.named_modules() if isinstance(m, torch.nn.Conv2d)}
    mine = {f"{n}.conv" if bn else n for n, bn in cfg_layers(model)}
    assert mine == convs
    assert len(cfg_layers(model)) == 16 + 2 + 3 * 7  # nano: one block per stage


def test_full_depth_has_the_cfg_layer_counts():
    model = nano("rgb", config=ModelConfig(width=0.125, depth=1.0))
    assert backbone_count(model) == 52  # darknet53.conv.74: 52 convolutions
    assert len(cfg_layers(model)) == 75  # yolov3.cfg: 75 convolutions


# ----------------------------------------------------------------------------------------------------------
# darknet files


@pytest.mark.parametrize("version", [(0, 2, 0), (0, 1, 0), (1, 0, 0), (0, 2, 5)])
def test_darknet_file_fills_every_tensor(tmp_path, version):
    model = nano("rgb")
    path = tmp_path / "yolov3.weights"
    written = write_darknet(path, model, seed=1, version=version)
    untouched = {k: v.clone() for k, v in model.state_dict().items() if k.endswith("num_batches_tracked")}
    assert load_darknet_weights(model, path, "rgb") == len(cfg_layers(model))
    state = model.state_dict()
    for name, v in written.items():
        assert torch.equal(state[name], torch.from_numpy(v)), name
    assert set(written) | set(untouched) == set(state)


def test_darknet_backbone_only_file_leaves_heads(tmp_path):
    model = nano("rgb")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    path = tmp_path / "darknet53.conv.74"
    n = backbone_count(model)
    written = write_darknet(path, model, seed=2, layers=n)
    assert load_darknet_weights(model, path, "rgb") == n
    state = model.state_dict()
    assert all(name.startswith("backbone.") for name in written)
    for name, v in state.items():
        if name in written:
            assert torch.equal(v, torch.from_numpy(written[name])), name
        else:
            assert torch.equal(v, before[name]), name
    assert any(name.startswith("head") for name in state if name not in written)


def test_darknet_backbone_only_file_full_depth(tmp_path):
    model = nano("rgb", config=ModelConfig(width=0.125, depth=1.0))
    path = tmp_path / "darknet53.conv.74"
    written = write_darknet(path, model, seed=3, layers=52)
    assert load_darknet_weights(model, path, "rgb") == 52
    last = cfg_layers(model)[51][0]
    assert last == "backbone.stages.4.4.expand"
    assert torch.equal(model.state_dict()[f"{last}.conv.weight"], torch.from_numpy(written[f"{last}.conv.weight"]))


@pytest.mark.parametrize("damage", ["cut_mid_layer", "cut_odd_bytes", "extra_values", "header_only_short"])
def test_darknet_damaged_file_names_the_file(tmp_path, damage):
    model = nano("rgb")
    path = tmp_path / "bad.weights"
    write_darknet(path, model, seed=4)
    raw = path.read_bytes()
    if damage == "cut_mid_layer":
        raw = raw[:-4 * 10]  # ten values short of the last layer
    elif damage == "cut_odd_bytes":
        raw = raw[:-2]
    elif damage == "extra_values":
        raw = raw + np.arange(5, dtype="<f4").tobytes()
    else:
        raw = raw[:10]
    path.write_bytes(raw)
    with pytest.raises(InputError) as err:
        load_darknet_weights(nano("rgb"), path, "rgb")
    assert str(path) in str(err.value)
    assert "\n" not in str(err.value)


def test_darknet_wrong_seen_size_is_an_error(tmp_path):
    # a 0.1 header followed by an int64 'seen': every value shifts by one
    model = nano("rgb")
    path = tmp_path / "shifted.weights"
    write_darknet(path, model, seed=5, version=(0, 2, 0))
    raw = path.read_bytes()
    path.write_bytes(np.array([0, 1, 0], "<i4").tobytes() + raw[12:])
    with pytest.raises(InputError, match=str(path).replace("\\", "\\\\")):
        load_darknet_weights(nano("rgb"), path, "rgb")


def test_darknet_file_of_another_width(tmp_path):
    path = tmp_path / "wide.weights"
    write_darknet(path, nano("rgb", config=ModelConfig(width=0.25, depth=0.1)), seed=6)
    with pytest.raises(InputError) as err:
        load_darknet_weights(nano("rgb"), path, "rgb")
    assert str(path) in str(err.value)


def test_darknet_file_of_another_class_count_leaves_the_output_layers(tmp_path):
    path = tmp_path / "coco.weights"
    write_darknet(path, nano("rgb", classes=80), seed=7)
    model = nano("rgb", classes=2)
    assert load_darknet_weights(model, path, "rgb") == len(darknet_layers(model)) - 3


def test_darknet_into_fused_model(tmp_path):
    model = nano("fused")
    path = tmp_path / "yolov3.weights"
    written = write_darknet(path, model, seed=8)
    load_darknet_weights(model, path, "fused")
    state = model.state_dict()
    k = written[STEM].astype(np.float64)
    m = mean_filter(k)
    expect = 0.5 * np.concatenate([k, m, m, m], 1)  # R, G, B copied, X = Y = Z = mean, all halved
    assert state[STEM].shape == (k.shape[0], 6, *k.shape[2:])
    np.testing.assert_allclose(state[STEM].numpy(), expect, rtol=1e-6, atol=1e-7)
    for name, v in written.items():
        if name != STEM:
            assert torch.equal(state[name], torch.from_numpy(v)), name


def test_fused_first_layer_responds_as_rgb_to_a_grey_input(tmp_path):
    """The documented purpose of the halving: XYZ exciting the filters as RGB does gives the same response."""
    rgb, fused = nano("rgb"), nano("fused")
    path = tmp_path / "yolov3.weights"
    write_darknet(path, rgb, seed=9, layers=1)
    load_darknet_weights(rgb, path, "rgb")
    load_darknet_weights(fused, path, "fused")
    grey = torch.rand(1, 1, 9, 11)
    a = rgb.backbone.stem.conv(grey.expand(1, 3, -1, -1))
    b = fused.backbone.stem.conv(grey.expand(1, 6, -1, -1))
    torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)


def test_darknet_into_xyz_model(tmp_path):
    model = nano("xyz")
    path = tmp_path / "yolov3.weights"
    written = write_darknet(path, model, seed=10)
    load_darknet_weights(model, path, "xyz")
    k = written[STEM]
    m = mean_filter(k)
    np.testing.assert_allclose(model.state_dict()[STEM].numpy(), np.concatenate([m, m, m], 1), rtol=1e-6,
                               atol=1e-7)


def test_is_darknet_file():
    assert is_darknet_file("a/yolov3.weights")
    assert is_darknet_file("darknet53.conv.74")
    assert not is_darknet_file("run/best.pt")


# ----------------------------------------------------------------------------------------------------------
# checkpoints of another modality


def randomised(model: torch.nn.Module, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state = {}
    for name, v in model.state_dict().items():
        if v.dtype.is_floating_point:
            r = torch.randn(v.shape, generator=g)
            state[name] = r.abs() + 0.5 if name.endswith("running_var") else r
        else:
            state[name] = torch.randint(1, 1000, v.shape, generator=g, dtype=v.dtype)
    return state


def expected_first(k: torch.Tensor, src: str, dst: str) -> np.ndarray:
    """The documented input-channel rule, in numpy."""
    k = k.numpy().astype(np.float64)
    m = mean_filter(k)
    if src == dst:
        return k
    if src == "fused":
        return k[:, :3] if dst == "rgb" else k[:, 3:]
    if dst == "fused":
        return 0.5 * (np.concatenate([k, m, m, m], 1) if src == "rgb" else np.concatenate([m, m, m, k], 1))
    return np.concatenate([m, m, m], 1)  # rgb <-> xyz: the mean filter everywhere


@pytest.mark.parametrize("src,dst", [("rgb", "fused"), ("xyz", "fused"), ("fused", "rgb"), ("fused", "xyz"),
                                     ("rgb", "xyz"), ("fused", "fused")])
def test_shared_weights_across_modalities(src, dst):
    state = randomised(nano(src), seed=11)
    model = nano(dst)
    copied, skipped = load_shared_weights(model, state, src, dst)
    out = model.state_dict()
    assert skipped == []
    assert copied == len(out)
    np.testing.assert_allclose(out[STEM].numpy(), expected_first(state[STEM], src, dst), rtol=1e-6, atol=1e-7)
    for name, v in out.items():
        if name != STEM:
            assert torch.equal(v, state[name]), name


def test_shared_weights_other_class_count_skips_outputs():
    state = randomised(nano("rgb", classes=2), seed=12)
    model = nano("fused", classes=3)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    copied, skipped = load_shared_weights(model, state, "rgb", "fused")
    out = model.state_dict()
    assert sorted(skipped) == sorted(OUTPUTS)
    assert copied == len(out) - len(OUTPUTS)
    for name, v in out.items():
        if name in OUTPUTS:
            assert torch.equal(v, before[name]), name
        elif name != STEM:
            assert torch.equal(v, state[name]), name


def test_shared_weights_nothing_fits():
    with pytest.raises(InputError):
        load_shared_weights(nano("rgb"), {"something.else": torch.zeros(3)}, "rgb", "rgb")


def test_shared_weights_of_another_width_is_an_error():
    state = randomised(nano("rgb", config=ModelConfig(width=0.5, depth=0.1)), seed=13)
    with pytest.raises(InputError):
        load_shared_weights(nano("rgb"), state, "rgb", "rgb")


# ----------------------------------------------------------------------------------------------------------
# checkpoint files


def payload() -> dict:
    model = nano("fused")
    return {"model": NANO.model_dump(mode="json"), "modality": "fused", "channels": ["R", "G", "B", "X", "Y", "Z"],
            "classes": ["uav"], "normalization": Normalization(xyz_scale=(10.0, 3.0, 1.5)).to_dict(),
            "anchors": [[float(w), float(h)] for w, h in NANO.anchors], "imgsz": [64, 64], "state_dict": model.state_dict(), "epoch": 3,
            "rng": rng_state(), "nested": {"a": {"b": [1, 2.5, "x", None, True], "t": torch.arange(4)},
                                           "empty": {}}, "best": None}


def same(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def test_checkpoint_round_trip(tmp_path):
    p = payload()
    path = tmp_path / "last.pt"
    save_checkpoint(path, p)
    back = load_checkpoint(path)
    assert back["format"] == "fusion-checkpoint" and back["format_version"] == 1
    assert same({k: v for k, v in back.items() if not k.startswith("format")}, p)
    raw = torch.load(path, weights_only=True)  # no code runs from a downloaded file
    assert same(raw, back)
    assert sorted(os.listdir(tmp_path)) == ["last.pt"]


def test_checkpoint_overwrite(tmp_path):
    path = tmp_path / "last.pt"
    save_checkpoint(path, {**payload(), "epoch": 1})
    save_checkpoint(path, {**payload(), "epoch": 2})
    assert load_checkpoint(path)["epoch"] == 2
    assert sorted(os.listdir(tmp_path)) == ["last.pt"]


def _damage(path: Path, kind: str) -> None:
    if kind == "truncated":
        save_checkpoint(path, payload())
        raw = path.read_bytes()
        path.write_bytes(raw[: len(raw) // 2])
    elif kind == "cut_end":
        save_checkpoint(path, payload())
        path.write_bytes(path.read_bytes()[:-100])
    elif kind == "random":
        path.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "tensor":
        torch.save(torch.arange(5), path)
    elif kind == "plain_dict":
        torch.save({"state_dict": {}}, path)
    elif kind == "version":
        torch.save({**payload(), "format": "fusion-checkpoint", "format_version": 2}, path)
    elif kind == "lacks":
        torch.save({"format": "fusion-checkpoint", "format_version": 1, "model": {}}, path)
    elif kind == "pickle":
        with open(path, "wb") as f:
            pickle.dump({"format": "fusion-checkpoint"}, f, protocol=2)


@pytest.mark.parametrize("kind", ["truncated", "cut_end", "random", "empty", "tensor", "plain_dict", "version",
                                  "lacks", "pickle", "missing"])
def test_checkpoint_bad_file(tmp_path, kind):
    path = tmp_path / "bad.pt"
    _damage(path, kind)
    with pytest.raises(InputError) as err:
        load_checkpoint(path)
    msg = str(err.value)
    assert str(path) in msg
    assert "\n" not in msg
    if kind == "version":
        assert "2" in msg


def test_checkpoint_directory_is_not_a_checkpoint(tmp_path):
    with pytest.raises(InputError, match="no such checkpoint"):
        load_checkpoint(tmp_path)


def test_rng_state_restores_every_stream():
    np.random.standard_normal()  # leaves a cached Gaussian in numpy's legacy state
    state = rng_state()

    def draw():
        return (torch.rand(6).tolist(), torch.randn(3).tolist(), np.random.standard_normal(5).tolist(),
                np.random.randint(0, 1 << 30, 4).tolist(), [random.random() for _ in range(4)],
                random.getrandbits(64))

    first = draw()
    set_rng_state(state)
    assert draw() == first


def test_rng_state_survives_a_checkpoint(tmp_path):
    random.seed(5)
    np.random.seed(5)
    torch.manual_seed(5)
    path = tmp_path / "rng.pt"
    save_checkpoint(path, {**payload(), "rng": rng_state()})
    first = (torch.rand(4).tolist(), np.random.rand(4).tolist(), random.random())
    torch.manual_seed(99)
    np.random.seed(99)
    random.seed(99)
    set_rng_state(load_checkpoint(path)["rng"])
    assert (torch.rand(4).tolist(), np.random.rand(4).tolist(), random.random()) == first


def test_failed_save_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    save_checkpoint(path, {**payload(), "epoch": 1})
    old = path.read_bytes()

    def fail(*_args, **_kw):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(InputError, match="last.pt: cannot write the checkpoint: disk full"):
        save_checkpoint(path, {**payload(), "epoch": 2})
    monkeypatch.undo()
    assert path.read_bytes() == old
    assert load_checkpoint(path)["epoch"] == 1
    assert sorted(os.listdir(tmp_path)) == ["last.pt"]


def test_unpicklable_payload_keeps_the_old_file(tmp_path):
    path = tmp_path / "last.pt"
    save_checkpoint(path, {**payload(), "epoch": 1})
    old = path.read_bytes()
    with pytest.raises(Exception):  # noqa: B017 - whatever pickle raises for a lambda
        save_checkpoint(path, {**payload(), "hook": lambda: None})
    assert path.read_bytes() == old
    assert sorted(os.listdir(tmp_path)) == ["last.pt"]


def test_shared_weights_of_another_depth_is_an_error():
    state = randomised(nano("rgb", config=ModelConfig(width=0.125, depth=0.5)), seed=14)
    with pytest.raises(InputError, match="deeper model"):
        load_shared_weights(nano("rgb"), state, "rgb", "rgb")


def test_a_standard_yolov3_file_fills_all_but_the_output_layers(tmp_path: Path):
    """yolov3.weights-shaped: heads of 3 x (5 + 80) outputs; everything else loads, the output convs stay."""
    model = nano("rgb", classes=1)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    rng = np.random.default_rng(21)
    chunks = [np.array([0, 2, 0], np.int32).tobytes(), np.array([123], np.int64).tobytes()]
    expected = {}
    for i, (conv, bn) in enumerate(darknet_layers(model)):
        out_c, in_c, k, _ = conv.weight.shape
        if bn is None:
            n = 255
            chunks.append(rng.standard_normal(n + n * in_c * k * k).astype(np.float32).tobytes())
            continue
        vals = rng.standard_normal(out_c * 4 + out_c * in_c * k * k).astype(np.float32)
        vals[out_c * 3:out_c * 4] = np.abs(vals[out_c * 3:out_c * 4])
        chunks.append(vals.tobytes())
        expected[id(conv)] = vals[out_c * 4:].reshape(out_c, in_c, k, k)
    path = tmp_path / "yolov3.weights"
    path.write_bytes(b"".join(chunks))
    filled = load_darknet_weights(model, path, "rgb")
    layers = darknet_layers(model)
    assert filled == len(layers) - 3
    for conv, bn in layers:
        if bn is None:
            assert torch.equal(conv.weight, before[next(k for k, v in model.named_parameters() if v is conv.weight)])
        else:
            np.testing.assert_array_equal(conv.weight.detach().numpy(), expected[id(conv)])
