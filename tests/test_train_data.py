"""Training data: the augmentations (fusion_train.augment) and the torch dataset, sampler and collate.

The dataset folders are written here by hand in the documented format
(dataset.yaml, samples.csv, BGR PNGs, 16-bit XYZ PNGs with
v = round(c / 0.01) + 32768 and 0 for no data, YOLO labels), so every
expected value is known without the project's writer.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml
from fusion_train import augment
from fusion_train.config import AugmentConfig
from fusion_train.data import (
    DetectionDataset,
    EpochSampler,
    Normalization,
    collate,
    estimate_xyz_scale,
    read_split,
)

from fusion_data.dataset.format import SAMPLE_COLUMNS, decode_xyz, encode_xyz
from fusion_data.dataset.reader import Dataset
from fusion_data.errors import InputError

NO_AUG = {"hflip": 0.0, "scale": 0.0, "translate": 0.0, "hue": 0.0, "saturation": 1.0, "exposure": 1.0,
          "mosaic": 0.0}
NORM = Normalization(xyz_scale=(20.0, 4.0, 0.5))


# ----------------------------------------------------------------------------------------------------------
# a dataset by hand


@dataclass
class Hand:
    root: Path
    width: int
    height: int
    bgr: list[np.ndarray]
    xyz: list[np.ndarray]  # metres, float64, 0 where invalid
    valid: list[np.ndarray]
    boxes: list[list[tuple[int, float, float, float, float]]]  # class, x0, y0, x1, y1 (edge coordinates)
    splits: list[str]


def write_dataset(root: Path, width: int, height: int, splits: tuple[str, ...] = ("train", "train", "train", "val"),
                  seed: int = 0, valid_fraction: float = 0.7) -> Hand:
    rng = np.random.default_rng(seed)
    for sub in ("rgb", "xyz", "labels"):
        (root / sub).mkdir(parents=True)
    hand = Hand(root, width, height, [], [], [], [], list(splits))
    rows = []
    for i, split in enumerate(splits):
        sid = f"s{i}"
        bgr = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
        cm = np.stack([rng.integers(100, 5000, (height, width)), rng.integers(-1000, 1000, (height, width)),
                       rng.integers(-300, 300, (height, width))], -1)
        valid = rng.random((height, width)) < valid_fraction
        png = np.where(valid[..., None], cm + 32768, 0).astype(np.uint16)
        assert cv2.imwrite(str(root / "rgb" / f"{sid}.png"), bgr)
        assert cv2.imwrite(str(root / "xyz" / f"{sid}.png"), png[..., ::-1])  # PNG R, G, B = X, Y, Z
        boxes = [(0, 4.0 + i, 6.0, 0.5 * width + i, 0.5 * height),
                 (1, 0.6 * width, 10.0 + i, width, height)][: 2 - i % 2]  # the second touches two edges
        if split == "val":
            boxes = []
        lines = []
        for c, x0, y0, x1, y1 in boxes:
            lines.append(f"{c} {(x0 + x1) / 2 / width:.10f} {(y0 + y1) / 2 / height:.10f} "
                         f"{(x1 - x0) / width:.10f} {(y1 - y0) / height:.10f}\n")
        (root / "labels" / f"{sid}.txt").write_text("".join(lines))
        hand.bgr.append(bgr)
        hand.xyz.append(np.where(valid[..., None], cm * 0.01, 0.0))
        hand.valid.append(valid)
        hand.boxes.append(boxes)
        rows.append({"id": sid, "split": split, "subset": "GL", "source": "hand", "stamp_ns": i, "n_points": 0,
                     "xyz_pixels": int(valid.sum()), "n_boxes": len(boxes), "rgb": f"rgb/{sid}.png",
                     "xyz": f"xyz/{sid}.png", "label": f"labels/{sid}.txt"})
    meta = {"format_version": 1, "classes": ["uav", "bird"], "image_size": [width, height]}
    (root / "dataset.yaml").write_text(yaml.safe_dump(meta))
    with open(root / "samples.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(SAMPLE_COLUMNS))
        w.writeheader()
        w.writerows(rows)
    return hand


@pytest.fixture(scope="module")
def flat(tmp_path_factory) -> Hand:
    """64 x 48 images: the letterbox into 64 x 64 is scale 1, shift (0, 8)."""
    return write_dataset(tmp_path_factory.mktemp("data") / "flat", 64, 48)


@pytest.fixture(scope="module")
def wide(tmp_path_factory) -> Hand:
    """96 x 48 images: the letterbox into 64 x 64 is scale 2/3, shift (0, 16)."""
    return write_dataset(tmp_path_factory.mktemp("data") / "wide", 96, 48, seed=1)


def train_set(hand: Hand, modality: str = "fused", aug: AugmentConfig | None = None, seed: int = 0,
              imgsz: tuple[int, int] = (64, 64)) -> DetectionDataset:
    ds = Dataset(hand.root)
    return DetectionDataset(ds, read_split(ds, "train"), modality, NORM, imgsz, aug, seed)


def test_hand_dataset_reads_back(flat):
    ds = Dataset(flat.root)
    assert [r.split for r in ds.rows] == flat.splits
    for i, row in enumerate(ds.rows):
        s = ds.load(row)
        assert np.array_equal(s.bgr, flat.bgr[i])
        assert np.array_equal(s.valid, flat.valid[i])
        np.testing.assert_allclose(s.xyz, flat.xyz[i], atol=1e-5)
        assert len(s.boxes) == len(flat.boxes[i])


# ----------------------------------------------------------------------------------------------------------
# the torch dataset


def expected_input(hand: Hand, i: int, modality: str) -> np.ndarray:
    """The 64 x 64 input of the 64 x 48 dataset: rows 8..55 hold the image, the rest is padding."""
    assert (hand.width, hand.height) == (64, 48)
    rgb = np.full((64, 64, 3), 127 / 255)
    rgb[8:56] = hand.bgr[i][..., ::-1] / 255.0  # R, G, B order
    xyz = np.zeros((64, 64, 3))
    xyz[8:56] = hand.xyz[i] / np.array(NORM.xyz_scale)
    parts = {"fused": [rgb, xyz], "rgb": [rgb], "xyz": [xyz]}[modality]
    return np.concatenate(parts, -1).transpose(2, 0, 1)


@pytest.mark.parametrize("modality,channels", [("fused", 6), ("rgb", 3), ("xyz", 3)])
def test_input_channels_by_modality(flat, modality, channels):
    data = train_set(flat, modality)
    for i in range(len(data)):
        x, _, index = data[i]
        assert index == i
        assert x.dtype == torch.float32 and x.shape == (channels, 64, 64)
        np.testing.assert_allclose(x.numpy(), expected_input(flat, i, modality), rtol=1e-6, atol=1e-6)


def test_invalid_xyz_is_zero_after_normalisation(flat):
    x, _, _ = train_set(flat, "fused")[0]
    xyz = x[3:, 8:56].numpy()
    invalid = ~flat.valid[0]
    assert invalid.any() and flat.valid[0].any()
    assert (xyz[:, invalid] == 0).all()
    assert (xyz[0, flat.valid[0]] > 0).all()  # x (forward) is positive wherever there is a return


def expected_targets(hand: Hand, i: int, scale: float, shift: tuple[float, float]) -> np.ndarray:
    out = []
    for c, x0, y0, x1, y1 in hand.boxes[i]:
        out.append([c, scale * (x0 + x1) / 2 + shift[0], scale * (y0 + y1) / 2 + shift[1], scale * (x1 - x0),
                    scale * (y1 - y0)])
    return np.array(out, np.float64).reshape(-1, 5)


@pytest.mark.parametrize("which,scale,shift", [("flat", 1.0, (0.0, 8.0)), ("wide", 2 / 3, (0.0, 16.0))])
def test_targets_are_labels_through_the_letterbox(flat, wide, which, scale, shift):
    hand = {"flat": flat, "wide": wide}[which]
    data = train_set(hand, "rgb")
    lb = data.letterbox(0)
    assert lb.scale == pytest.approx(scale) and lb.shift == pytest.approx(shift)
    for i in range(len(data)):
        _, t, _ = data[i]
        assert t.dtype == torch.float32 and t.shape == (len(hand.boxes[i]), 5)
        np.testing.assert_allclose(t.numpy(), expected_targets(hand, i, scale, shift), atol=2e-4)
        # and back to dataset pixels
        cx, cy, w, h = t[:, 1:].double().numpy().T
        back = lb.to_image(np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1))
        np.testing.assert_allclose(back, np.array([b[1:] for b in hand.boxes[i]]).reshape(-1, 4), atol=5e-4)


def test_negative_sample_has_no_targets(flat):
    ds = Dataset(flat.root)
    data = DetectionDataset(ds, read_split(ds, "val"), "fused", NORM, (64, 64))
    x, t, _ = data[0]
    assert t.shape == (0, 5) and x.shape == (6, 64, 64)


def test_hflip_augmentation_mirrors_image_xyz_and_targets(flat):
    plain = train_set(flat, "fused")
    flipped = train_set(flat, "fused", AugmentConfig(**{**NO_AUG, "hflip": 1.0}))
    for i in range(len(plain)):
        x, t, _ = plain[i]
        fx, ft, _ = flipped[(i, 3)]
        expect = x.numpy()[:, :, ::-1].copy()
        expect[4] *= -1  # the LiDAR y channel changes sign, x and z stay
        np.testing.assert_array_equal(fx.numpy(), expect)
        mirrored = t.clone()
        mirrored[:, 1] = 64 - t[:, 1]
        torch.testing.assert_close(ft, mirrored, rtol=0, atol=1e-4)


def test_no_augmentation_config_equals_evaluation(flat):
    a = train_set(flat, "fused")
    b = train_set(flat, "fused", AugmentConfig(**NO_AUG))
    for i in range(len(a)):
        assert torch.equal(a[i][0], b[(i, 5)][0])
        torch.testing.assert_close(a[i][1], b[(i, 5)][1])


def test_colour_jitter_leaves_xyz_alone(flat):
    aug = AugmentConfig(**{**NO_AUG, "hue": 0.3, "saturation": 2.0, "exposure": 2.0})
    plain = train_set(flat, "fused")[1][0]
    jit = train_set(flat, "fused", aug)[(1, 0)][0]
    assert torch.equal(jit[3:], plain[3:])
    assert not torch.equal(jit[:3], plain[:3])
    assert torch.equal(train_set(flat, "xyz", aug)[(1, 0)][0], plain[3:])


@pytest.mark.parametrize("mosaic", [0.0, 1.0])
def test_same_key_same_sample_other_epoch_differs(flat, mosaic):
    aug = AugmentConfig(mosaic=mosaic)
    a, b = train_set(flat, "fused", aug, seed=7), train_set(flat, "fused", aug, seed=7)
    for i in range(len(a)):
        xa, ta, _ = a[(i, 2)]
        xb, tb, _ = b[(i, 2)]
        assert torch.equal(xa, xb) and torch.equal(ta, tb)
        assert xa.shape == (6, 64, 64)
        if len(ta):
            assert (ta[:, 1:3] >= 0).all() and (ta[:, 1:3] <= 64).all() and (ta[:, 3:] > 0).all()
        assert not torch.equal(a[(i, 3)][0], xa)
    assert torch.equal(a[1][0], a[(1, 0)][0])  # a plain index is epoch 0
    assert not torch.equal(train_set(flat, "fused", aug, seed=8)[(0, 2)][0], a[(0, 2)][0])


def test_unknown_modality(flat):
    ds = Dataset(flat.root)
    with pytest.raises(InputError, match="modality"):
        DetectionDataset(ds, ds.rows, "depth", NORM, (64, 64))


def test_estimate_xyz_scale_is_rms_of_valid_pixels(flat):
    ds = Dataset(flat.root)
    rows = read_split(ds, "train")

    def rms(indices):
        v = np.concatenate([flat.xyz[i][flat.valid[i]] for i in indices])
        return np.sqrt((v * v).mean(0))

    np.testing.assert_allclose(estimate_xyz_scale(ds, rows), rms([0, 1, 2]), rtol=1e-5)
    # up to n evenly spaced rows: the first and the last of three
    np.testing.assert_allclose(estimate_xyz_scale(ds, rows, n=2), rms([0, 2]), rtol=1e-5)
    with pytest.raises(InputError, match=str(flat.root)):
        estimate_xyz_scale(ds, [])


def test_estimate_xyz_scale_without_lidar_data(tmp_path):
    hand = write_dataset(tmp_path / "dark", 32, 32, splits=("train",), valid_fraction=0.0)
    ds = Dataset(hand.root)
    assert estimate_xyz_scale(ds, ds.rows) == (1.0, 1.0, 1.0)


def test_normalization_round_trip():
    n = Normalization(xyz_scale=(12.5, 3.25, 1.0))
    assert Normalization.from_dict(n.to_dict()) == n
    assert n.rgb_pad == pytest.approx(127 / 255) and n.xyz_pad == 0.0


def test_read_split_missing_names_the_splits(flat):
    ds = Dataset(flat.root)
    assert [r.id for r in read_split(ds, "train")] == ["s0", "s1", "s2"]
    with pytest.raises(InputError) as err:
        read_split(ds, "test")
    msg = str(err.value)
    assert str(flat.root) in msg and "'test'" in msg and "train" in msg and "val" in msg


# ----------------------------------------------------------------------------------------------------------
# sampler and collate


def test_epoch_sampler_permutations():
    s = EpochSampler(10, seed=3)
    e0 = list(s)
    assert all(epoch == 0 for _, epoch in e0)
    assert sorted(i for i, _ in e0) == list(range(10))
    assert list(EpochSampler(10, seed=3)) == e0
    s.set_epoch(1)
    e1 = list(s)
    assert all(epoch == 1 for _, epoch in e1) and sorted(i for i, _ in e1) == list(range(10))
    assert [i for i, _ in e1] != [i for i, _ in e0]
    other = EpochSampler(10, seed=3)
    other.set_epoch(1)
    assert list(other) == e1
    assert [i for i, _ in EpochSampler(10, seed=4)] != [i for i, _ in e0]
    assert [i for i, _ in EpochSampler(10, seed=3, shuffle=False)] == list(range(10))
    assert len(s) == 10


@pytest.mark.parametrize("n", [10, 11, 1])
def test_epoch_sampler_shards(n):
    ranks = [EpochSampler(n, seed=5, rank=r, world=2) for r in range(2)]
    for r in ranks:
        r.set_epoch(4)
    keys = [list(r) for r in ranks]
    assert len(keys[0]) == len(keys[1]) == len(ranks[0]) == len(ranks[1]) == -(-n // 2)
    assert {i for k in keys for i, _ in k} == set(range(n))
    assert all(epoch == 4 for k in keys for _, epoch in k)
    if n % 2 == 0:  # no padding needed: the shards are disjoint
        assert not {i for i, _ in keys[0]} & {i for i, _ in keys[1]}


def test_collate():
    batch = [(torch.full((3, 4, 4), float(k)), torch.arange(5 * m, dtype=torch.float32).view(m, 5) + 100 * k, 7 + k)
             for k, m in enumerate((2, 0, 1))]
    images, targets, indices = collate(batch)
    assert images.shape == (3, 3, 4, 4) and torch.equal(images[2], batch[2][0])
    assert targets.shape == (3, 6)
    assert targets[:, 0].tolist() == [0.0, 0.0, 2.0]
    assert torch.equal(targets[:2, 1:], batch[0][1]) and torch.equal(targets[2, 1:], batch[2][1][0])
    assert indices == [7, 8, 9]
    _, empty, _ = collate([(torch.zeros(3, 4, 4), torch.zeros(0, 5), 0)])
    assert empty.shape == (0, 6)


def test_data_loader_with_sampler(flat):
    data = train_set(flat, "rgb", AugmentConfig())
    loader = torch.utils.data.DataLoader(data, batch_size=2, sampler=EpochSampler(len(data), seed=1),
                                         collate_fn=collate)
    seen = []
    for images, targets, indices in loader:
        assert images.shape[1:] == (3, 64, 64)
        assert targets.shape[1] == 6
        seen += indices
    assert sorted(seen) == [0, 1, 2]


# ----------------------------------------------------------------------------------------------------------
# augmentations


def test_hflip_values():
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    xyz = rng.standard_normal((5, 7, 3)).astype(np.float32)
    boxes = np.array([[0, 1.0, 2.0, 3.5, 4.0], [1, 0.0, 0.0, 7.0, 5.0]])
    keep = bgr.copy(), xyz.copy(), boxes.copy()
    fb, fx, fbox = augment.hflip(bgr, xyz, boxes)
    for r in range(5):
        for c in range(7):
            assert (fb[r, c] == bgr[r, 6 - c]).all()
            assert fx[r, c, 0] == xyz[r, 6 - c, 0] and fx[r, c, 2] == xyz[r, 6 - c, 2]
            assert fx[r, c, 1] == -xyz[r, 6 - c, 1]
    np.testing.assert_array_equal(fbox, [[0, 7 - 3.5, 2.0, 7 - 1.0, 4.0], [1, 0.0, 0.0, 7.0, 5.0]])
    for a, b in zip((bgr, xyz, boxes), keep):  # inputs untouched
        assert np.array_equal(a, b)
    back = augment.hflip(fb, fx, fbox)
    for a, b in zip(back, keep):
        assert np.array_equal(a, b)


def test_hflip_without_boxes():
    _, _, b = augment.hflip(np.zeros((2, 3, 3), np.uint8), np.zeros((2, 3, 3), np.float32), np.zeros((0, 5)))
    assert b.shape == (0, 5)


def _edges(mask: np.ndarray) -> tuple[float, float, float, float]:
    rows, cols = np.nonzero(mask)
    return cols.min(), rows.min(), cols.max() + 1, rows.max() + 1


@pytest.mark.parametrize("scale,shift", [(1, (3, 4)), (2, (3, 4)), (2, (-6, -2)), (3, (1, 0)), (0.5, (2, 3))])
def test_affine_moves_a_drawn_box_where_its_label_goes(scale, shift):
    bgr = np.zeros((30, 40, 3), np.uint8)
    xyz = np.zeros((30, 40, 3), np.float32)
    x0, y0, x1, y1 = 10, 6, 20, 16
    bgr[y0:y1, x0:x1] = 255
    xyz[y0:y1, x0:x1] = (1.0, 2.0, 3.0)
    boxes = np.array([[1, x0, y0, x1, y1]], np.float64)
    out_b, out_x, out_boxes = augment.affine(bgr, xyz, boxes, scale, shift, (100, 80))
    assert out_b.shape == (80, 100, 3) and out_b.dtype == np.uint8
    assert out_x.shape == (80, 100, 3) and out_x.dtype == np.float32
    expect = (scale * x0 + shift[0], scale * y0 + shift[1], scale * x1 + shift[0], scale * y1 + shift[1])
    np.testing.assert_allclose(out_boxes, [[1, *expect]])
    np.testing.assert_allclose(augment.transform_boxes(boxes, scale, shift, (100, 80)), out_boxes)
    np.testing.assert_allclose(_edges((out_b > 191).all(-1)), expect, atol=1)
    np.testing.assert_allclose(_edges((out_x != 0).any(-1)), expect, atol=1)
    inside = (out_x != 0).any(-1)
    assert (out_x[inside] == (1.0, 2.0, 3.0)).all()


@pytest.mark.parametrize("scale,shift", [(1.37, (2.3, -1.7)), (0.63, (5.1, 4.4)), (2.0, (-10.5, -3.25))])
def test_affine_xyz_is_nearest_neighbour(scale, shift):
    rng = np.random.default_rng(1)
    xyz = rng.uniform(-20, 20, (30, 40, 3)).astype(np.float32)
    xyz[rng.random((30, 40)) < 0.3] = 0
    bgr = np.zeros((30, 40, 3), np.uint8)
    _, out, _ = augment.affine(bgr, xyz, np.zeros((0, 5)), scale, shift, (50, 40))
    have = {tuple(v) for v in xyz.reshape(-1, 3)} | {(0.0, 0.0, 0.0)}
    assert all(tuple(v) in have for v in out.reshape(-1, 3))
    assert (out != 0).any()


def test_affine_padding_and_exact_copy():
    rng = np.random.default_rng(2)
    bgr = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    xyz = rng.uniform(1, 5, (20, 30, 3)).astype(np.float32)
    out_b, out_x, _ = augment.affine(bgr, xyz, np.zeros((0, 5)), 1.0, (5, 7), (42, 35))
    assert np.array_equal(out_b[7:27, 5:35], bgr)
    assert np.array_equal(out_x[7:27, 5:35], xyz)
    pad = np.ones((35, 42), bool)
    pad[7:27, 5:35] = False
    assert (out_b[pad] == 127).all()
    assert (out_x[pad] == 0).all()


def test_affine_padding_when_zoomed_out():
    bgr = np.full((20, 30, 3), 255, np.uint8)
    xyz = np.ones((20, 30, 3), np.float32)
    out_b, out_x, _ = augment.affine(bgr, xyz, np.zeros((0, 5)), 0.7, (10.3, 12.6), (60, 50))
    # far outside the image's footprint (10.3 .. 31.3 x 12.6 .. 26.6)
    for sl in (np.s_[:, :9], np.s_[:, 33:], np.s_[:11, :], np.s_[28:, :]):
        assert (out_b[sl] == 127).all() and (out_x[sl] == 0).all()


def test_transform_boxes_clips_and_drops():
    boxes = np.array([[0, -10, 0, 10, 10],   # half outside: clipped, kept
                      [1, -19, 0, 1, 10],    # 1 px left: dropped (under 2 px)
                      [2, -90, 0, 10, 10],   # a tenth left: dropped (under 20 % of its area)
                      [3, 200, 0, 220, 10],  # outside: dropped
                      [4, 95, 95, 105, 105],  # a quarter left: kept
                      [5, 10, 10, 11.5, 30]])  # thinner than 2 px but whole: kept (a far-away target)
    out = augment.transform_boxes(boxes.astype(np.float64), 1.0, (0, 0), (100, 100))
    np.testing.assert_allclose(out, [[0, 0, 0, 10, 10], [4, 95, 95, 100, 100], [5, 10, 10, 11.5, 30]])
    assert augment.transform_boxes(np.zeros((0, 5)), 2.0, (1, 1), (10, 10)).shape == (0, 5)


def test_hsv_identity_and_jitter():
    rng = np.random.default_rng(3)
    bgr = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    assert np.array_equal(augment.hsv(bgr, np.random.default_rng(0), 0.0, 1.0, 1.0), bgr)
    out = augment.hsv(bgr, np.random.default_rng(0), 0.2, 1.5, 1.5)
    assert out.shape == bgr.shape and out.dtype == np.uint8 and not np.array_equal(out, bgr)
    assert np.array_equal(augment.hsv(bgr, np.random.default_rng(0), 0.2, 1.5, 1.5), out)


def test_letterbox_params_zed_into_square():
    s, (dx, dy) = augment.letterbox_params((672, 376), (512, 512))
    assert s == pytest.approx(512 / 672)
    assert dx == pytest.approx(0.0)
    assert dy == pytest.approx((512 - 376 * 512 / 672) / 2)  # 112.76...
    assert dy == pytest.approx(112.7619, abs=1e-4)
    s, (dx, dy) = augment.letterbox_params((376, 672), (512, 512))
    assert s == pytest.approx(512 / 672) and dx == pytest.approx(112.7619, abs=1e-4) and dy == pytest.approx(0)


def test_random_affine_without_jitter_is_the_letterbox():
    rng = np.random.default_rng(0)
    assert augment.random_affine((672, 376), (512, 512), rng, 0.0, 0.0) == augment.letterbox_params((672, 376),
                                                                                                    (512, 512))
    for _ in range(20):  # a zoom about the canvas centre keeps the image centre there
        s, (dx, dy) = augment.random_affine((672, 376), (512, 512), rng, 0.3, 0.0)
        assert 0.7 * 512 / 672 - 1e-9 <= s <= 1.3 * 512 / 672 + 1e-9
        assert s * 336 + dx == pytest.approx(256) and s * 188 + dy == pytest.approx(256)


@pytest.mark.parametrize("seed", range(5))
def test_mosaic_puts_each_sample_in_its_quadrant(seed):
    sizes = [(40, 30), (30, 40), (50, 50), (64, 32)]  # (w, h)
    samples = []
    for c, (w, h) in enumerate(sizes):
        bgr = np.full((h, w, 3), 40 * (c + 1), np.uint8)
        xyz = np.full((h, w, 3), (c + 1.0, -(c + 1.0), 0.5), np.float32)
        samples.append((bgr, xyz, np.array([[c, 0, 0, w, h]], np.float64)))
    bgr, xyz, boxes = augment.mosaic(samples, (96, 80), np.random.default_rng(seed))
    assert bgr.shape == (80, 96, 3) and bgr.dtype == np.uint8
    assert xyz.shape == (80, 96, 3) and xyz.dtype == np.float32
    assert sorted(boxes[:, 0].tolist()) == [0, 1, 2, 3]
    by = {int(b[0]): b[1:] for b in boxes}
    for c, (x0, y0, x1, y1) in by.items():
        assert 0 <= x0 < x1 <= 96 and 0 <= y0 < y1 <= 80
        inner = np.s_[int(np.ceil(y0)) + 1:int(np.floor(y1)) - 1, int(np.ceil(x0)) + 1:int(np.floor(x1)) - 1]
        assert bgr[inner].size and (bgr[inner] == 40 * (c + 1)).all()
        assert (xyz[inner] == (c + 1.0, -(c + 1.0), 0.5)).all()
    eps = 1e-6
    assert by[0][2] <= by[1][0] + eps and by[2][2] <= by[3][0] + eps  # left column | right column
    assert by[0][3] <= by[2][1] + eps and by[1][3] <= by[3][1] + eps  # top row over bottom row
    # everything outside the four boxes is padding (RGB: bilinear reaches one pixel further)
    for margin, image, pad in ((0, xyz, 0), (1, bgr, 127)):
        covered = np.zeros((80, 96), bool)
        for x0, y0, x1, y1 in by.values():
            covered[max(0, int(np.floor(y0)) - margin):int(np.ceil(y1)) + margin,
                    max(0, int(np.floor(x0)) - margin):int(np.ceil(x1)) + margin] = True
        assert (image[~covered] == pad).all()


def test_mosaic_cuts_boxes_at_the_quadrant():
    """A box of a sample stays inside that sample's letterboxed footprint."""
    rng = np.random.default_rng(0)
    samples = []
    for c in range(4):
        bgr = np.zeros((40, 40, 3), np.uint8)
        samples.append((bgr, np.zeros((40, 40, 3), np.float32),
                        np.array([[c, 0, 0, 40, 40], [c, 35, 35, 40, 40]], np.float64)))
    _, _, boxes = augment.mosaic(samples, (64, 64), rng)
    whole = {int(b[0]): b[1:] for b in boxes if (b[3] - b[1]) > 10}
    for b in boxes:
        x0, y0, x1, y1 = whole[int(b[0])]
        assert x0 - 1e-9 <= b[1] and b[3] <= x1 + 1e-9 and y0 - 1e-9 <= b[2] and b[4] <= y1 + 1e-9


def test_hflip_on_the_uint16_encoding_equals_the_flip_in_metres():
    """The loader flips the stored encoding; decoding it gives the flip of the decoded XYZ, bit for bit."""
    from fusion_data.dataset.format import decode_xyz, encode_xyz

    rng = np.random.default_rng(3)
    xyz = rng.uniform(-300, 300, (6, 7, 3)).astype(np.float32)
    valid = rng.random((6, 7)) > 0.3
    png = encode_xyz(xyz, valid)
    bgr = np.zeros((6, 7, 3), np.uint8)
    boxes = np.array([[0, 1.0, 1.0, 3.0, 4.0]])
    _, flipped_png, b1 = augment.hflip(bgr, png, boxes)
    metres, ok = decode_xyz(png)
    _, flipped_metres, b2 = augment.hflip(bgr, metres, boxes)
    decoded, ok_flipped = decode_xyz(flipped_png)
    np.testing.assert_array_equal(ok_flipped, ok[:, ::-1])
    np.testing.assert_array_equal(decoded, flipped_metres)
    np.testing.assert_array_equal(b1, b2)
    assert (flipped_png[~ok_flipped] == 0).all()


def _render_square(range_m: float, side_m: float, f: float, wh: tuple[int, int]) -> np.ndarray:
    """XYZ image (X forward, Y left, Z up) of a fronto-parallel square at ``range_m`` seen by a centred pinhole."""
    w, h = wh
    u, v = np.meshgrid(np.arange(w) + 0.5 - w / 2, np.arange(h) + 0.5 - h / 2)
    y, z = -u * range_m / f, -v * range_m / f  # the ray of each pixel centre at the square's range
    inside = (np.abs(y) <= side_m / 2) & (np.abs(z) <= side_m / 2)
    xyz = np.zeros((h, w, 3), np.float32)
    xyz[inside] = np.stack([np.full(inside.sum(), range_m), y[inside], z[inside]], 1)
    return xyz


@pytest.mark.parametrize("zoom", [0.8, 1.25])
def test_range_zoom_shows_the_scene_at_a_new_range(zoom):
    """Zoom + range_zoom of a square at 20 m is the square rendered at 20 / zoom m (pixel for pixel)."""
    wh, f = (160, 96), 120.0
    near = _render_square(20.0 / zoom, 1.6, f, wh)
    far = _render_square(20.0, 1.6, f, wh)
    centre = (wh[0] / 2 * (1 - zoom), wh[1] / 2 * (1 - zoom))  # a zoom about the image centre
    bgr = np.zeros((wh[1], wh[0], 3), np.uint8)
    _, warped, _ = augment.affine(bgr, far, np.zeros((0, 5)), zoom, centre, wh)
    got = augment.range_zoom(warped, zoom)
    both = (got[..., 0] > 0) & (near[..., 0] > 0)
    assert both.sum() >= 0.95 * min((got[..., 0] > 0).sum(), (near[..., 0] > 0).sum())  # same pixels hold it
    np.testing.assert_allclose(got[both, 0], near[both, 0], rtol=1e-6)  # its range
    np.testing.assert_allclose(got[both, 1:], near[both, 1:], atol=1.6 / (2 * f / (20 / zoom)) * 2 + 1e-6)
    _, kept, _ = augment.affine(bgr, far, np.zeros((0, 5)), zoom, centre, wh)
    assert np.allclose(kept[both, 0], 20.0)  # without range_zoom a zoom keeps the range: a bigger square at 20 m


def test_range_zoom_on_the_encoding_matches_metres():
    rng = np.random.default_rng(3)
    xyz = np.zeros((6, 7, 3), np.float32)
    xyz[1:5, 2:6] = rng.uniform([5, -3, -2], [40, 3, 2], (4, 4, 3))
    png = encode_xyz(xyz, xyz[..., 0] > 0)
    got, valid = decode_xyz(augment.range_zoom(png, 1.3))
    np.testing.assert_array_equal(valid, xyz[..., 0] > 0)  # no data stays no data
    np.testing.assert_allclose(got, augment.range_zoom(decode_xyz(png)[0], 1.3), atol=0.0051)
    assert augment.range_zoom(png, 1.0) is png


def test_camera_dropout_darkens_the_fused_image_and_keeps_xyz_targets_and_padding(flat):
    plain = train_set(flat, "fused")
    dark = train_set(flat, "fused", AugmentConfig(**{**NO_AUG, "camera_dropout": 1.0}))
    pad = NORM.rgb_pad
    for i in range(len(plain)):
        x, t, _ = plain[i]
        dx, dt, _ = dark[(i, 2)]
        np.testing.assert_array_equal(dx[3:].numpy(), x[3:].numpy())  # XYZ as without it
        torch.testing.assert_close(dt, t)
        np.testing.assert_array_equal(dx[:3, 8:56].numpy(), 0.0)  # the image: black
        np.testing.assert_allclose(dx[:3, :8].numpy(), pad, atol=1e-6)  # the letterbox padding: kept
    half = train_set(flat, "fused", AugmentConfig(**{**NO_AUG, "camera_dropout": 0.5}))
    darkened = [bool((half[(i, e)][0][:3, 8:56] == 0).all()) for e in range(8) for i in range(len(plain))]
    assert 0 < sum(darkened) < len(darkened)
    rgb = train_set(flat, "rgb", AugmentConfig(**{**NO_AUG, "camera_dropout": 1.0}))
    assert torch.equal(rgb[(0, 2)][0], train_set(flat, "rgb")[0][0])  # a vision-only model keeps its camera


def test_lidar_dropout_empties_the_fused_xyz_and_keeps_rgb_and_targets(flat):
    plain = train_set(flat, "fused")
    empty = train_set(flat, "fused", AugmentConfig(**{**NO_AUG, "lidar_dropout": 1.0}))
    for i in range(len(plain)):
        x, t, _ = plain[i]
        ex, et, _ = empty[(i, 2)]
        np.testing.assert_array_equal(ex[:3].numpy(), x[:3].numpy())  # RGB as without it
        np.testing.assert_array_equal(ex[3:].numpy(), 0.0)  # XYZ: no data anywhere (as the padding)
        torch.testing.assert_close(et, t)
    xyz = train_set(flat, "xyz", AugmentConfig(**{**NO_AUG, "lidar_dropout": 1.0}))
    assert torch.equal(xyz[(0, 2)][0], train_set(flat, "xyz")[0][0])  # a LiDAR-only model keeps its LiDAR


def test_camera_and_lidar_dropout_never_empty_one_sample_twice(flat):
    both = train_set(flat, "fused", AugmentConfig(**{**NO_AUG, "camera_dropout": 0.5, "lidar_dropout": 0.5}))
    seen = set()
    for e in range(8):
        for i in range(len(both)):
            x = both[(i, e)][0]
            dark, empty = bool((x[:3, 8:56] == 0).all()), bool((x[3:] == 0).all())
            assert dark != empty  # 0.5 + 0.5: every sample loses exactly one
            seen.add(dark)
    assert seen == {True, False}
    with pytest.raises(ValueError, match="exceeds 1"):
        AugmentConfig(camera_dropout=0.6, lidar_dropout=0.5)


def test_mosaic_range_zoom_moves_each_quadrant_by_its_own_scale():
    """Each quadrant shows its sample at a smaller scale than the whole canvas would: farther away, so its X
    (range) grows by the ratio of the two letterbox scales, and Y and Z stay."""
    xyz = np.zeros((48, 64, 3), np.float32)
    xyz[10:30, 20:40] = (20.0, 1.5, -0.5)
    parts = [(np.zeros((48, 64, 3), np.uint8), xyz, np.zeros((0, 5)))] * 4
    kept = augment.mosaic(parts, (64, 64), np.random.default_rng(4))[1]
    moved = augment.mosaic(parts, (64, 64), np.random.default_rng(4), range_zoom_xyz=True)[1]
    has = kept[..., 0] > 0
    assert has.any()
    np.testing.assert_array_equal(moved[..., 0] > 0, has)
    np.testing.assert_array_equal(moved[has, 1:], kept[has, 1:])
    ratios = np.unique(np.round(moved[has, 0].astype(np.float64) / kept[has, 0], 3))
    full = augment.letterbox_params((64, 48), (64, 64))[0]
    rng = np.random.default_rng(4)
    cx, cy = int(rng.uniform(0.25, 0.75) * 64), int(rng.uniform(0.25, 0.75) * 64)
    cells = [(cx, cy), (64 - cx, cy), (cx, 64 - cy), (64 - cx, 64 - cy)]
    expected = np.array([full / augment.letterbox_params((64, 48), c)[0] for c in cells])
    assert all(np.isclose(expected, r, rtol=1e-3).any() and r > 1 for r in ratios)


@pytest.mark.parametrize("modality, zoom, called", [("fused", None, True), ("xyz", "range", True),
                                                     ("fused", "keep", False), ("rgb", "range", False)])
def test_zooms_move_the_xyz_scene_in_range_by_default(flat, monkeypatch, modality, zoom, called):
    """The training default zooms XYZ as a sensor would see it nearer or farther (``range``), once per sample with
    the zoom the warp used; ``keep`` and an RGB-only model leave XYZ's values as they are."""
    seen: list[float] = []
    real = augment.range_zoom

    def recording(xyz, z):
        seen.append(z)
        return real(xyz, z)

    monkeypatch.setattr(augment, "range_zoom", recording)
    settings = {"hflip": 0.0, "scale": 0.25, "translate": 0.0, "hue": 0.0, "saturation": 1.0, "exposure": 1.0}
    aug = AugmentConfig(**settings) if zoom is None else AugmentConfig(**settings, xyz_zoom=zoom)
    assert AugmentConfig().xyz_zoom == "range"
    data = train_set(flat, modality, aug)
    data[0]
    assert len(seen) == (1 if called else 0)
    if called:
        assert seen[0] != 1.0 and 0.5 < seen[0] < 2.5
