"""Decoding, the Gaussian score and NMS, against hand computations and brute-force references.

The rules: sigmoid on mu_x, mu_y, the sigmas, objectness and classes;
exp on mu_w, mu_h times the anchor; score = obj * p_class * (1 - mean(sigma));
NMS per class.
"""

from __future__ import annotations

import math

import pytest
import torch
from fusion_train.config import REFERENCE_ANCHORS
from fusion_train.decode import DETECTION_COLUMNS, box_iou, decode, nms, postprocess, split_head

ANCHORS = torch.tensor(REFERENCE_ANCHORS, dtype=torch.float32)
HEADS = [(32, (6, 7, 8)), (16, (3, 4, 5)), (8, (0, 1, 2))]


def sig(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def raw_zeros(num_classes: int, hw: tuple[int, int], batch: int = 1) -> list[torch.Tensor]:
    return [torch.zeros(batch, 3 * (9 + num_classes), hw[0] // s, hw[1] // s) for s, _ in HEADS]


# --- brute-force references ----------------------------------------------------------------------------------


def brute_decode(outs: list[torch.Tensor], hw: tuple[int, int], num_classes: int) -> torch.Tensor:
    """Loops over heads, anchors, rows and columns, in that order; float64 math."""
    k = 9 + num_classes
    batch = outs[0].shape[0]
    images = []
    for b in range(batch):
        rows = []
        for o, (_, mask) in zip(outs, HEADS):
            gh, gw = o.shape[2:]
            sx, sy = hw[1] / gw, hw[0] / gh
            for a, anchor in enumerate(mask):
                aw, ah = REFERENCE_ANCHORS[anchor]
                for j in range(gh):
                    for i in range(gw):
                        v = [float(o[b, a * k + c, j, i]) for c in range(k)]
                        rows.append([(i + sig(v[0])) * sx, (j + sig(v[2])) * sy, math.exp(v[4]) * aw,
                                     math.exp(v[6]) * ah, sig(v[1]), sig(v[3]), sig(v[5]), sig(v[7]),
                                     *(sig(x) for x in v[8:])])
        images.append(rows)
    return torch.tensor(images, dtype=torch.float64)


def brute_iou(a: list[float], b: list[float]) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = max(0.0, a[2] - a[0]) * max(0.0, a[3] - a[1]) + max(0.0, b[2] - b[0]) * max(0.0, b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def brute_nms(boxes: list[list[float]], scores: list[float], thr: float) -> list[int]:
    """Greedy: take the best remaining box, drop every remaining box overlapping it by more than thr."""
    remaining = sorted(range(len(boxes)), key=lambda n: -scores[n])
    keep = []
    while remaining:
        best = remaining.pop(0)
        keep.append(best)
        remaining = [n for n in remaining if brute_iou(boxes[best], boxes[n]) <= thr]
    return keep


def random_boxes(n: int, seed: int, size: float = 100.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Crowded boxes (corners within 0.4 size, sides 1 to size / 3 + 1): many overlaps above any threshold."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g) * size * 0.4
    wh = torch.rand(n, 2, generator=g) * size / 3 + 1
    return torch.cat([xy, xy + wh], 1), torch.rand(n, generator=g)


def det_row(x0: float, y0: float, x1: float, y1: float, cls_probs: list[float], obj: float = 1.0,
            sigmas: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)) -> list[float]:
    """A decoded row (cx, cy, w, h, 4 sigmas, obj, classes) for a corner box."""
    return [(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0, *sigmas, obj, *cls_probs]


# --- decode --------------------------------------------------------------------------------------------------


def test_split_head_layout() -> None:
    raw = torch.arange(2 * 3 * 11 * 2 * 3, dtype=torch.float32).view(2, 33, 2, 3)
    p = split_head(raw, 2)
    assert p.shape == (2, 3, 2, 3, 11)
    # value v of anchor k at (j, i) is channel k * 11 + v
    assert float(p[1, 2, 1, 0, 4]) == float(raw[1, 2 * 11 + 4, 1, 0])
    assert float(p[0, 1, 0, 2, 10]) == float(raw[0, 1 * 11 + 10, 0, 2])


def test_decode_hand_set_logits() -> None:
    c, hw = 2, (64, 96)  # grids 2x3, 4x6, 8x12
    outs = raw_zeros(c, hw)
    # stride 16 head, local anchor 2 = anchor 5 (92 x 109), row 2, column 4
    logits = [0.4, -1.0, -0.3, 0.2, 0.5, 1.5, -0.25, -2.0, 2.0, -1.0, 0.8]
    for v, x in enumerate(logits):
        outs[1][0, 2 * 11 + v, 2, 4] = x
    d = decode(outs, ANCHORS, c)
    assert d.shape == (1, 3 * (6 + 24 + 96), 11)
    # rows: stride 32 first (3 anchors x 6 cells), then anchor 2 of stride 16 after anchors 0, 1 (24 cells each)
    row = d[0, 18 + 2 * 24 + 2 * 6 + 4].tolist()
    expected = [(4 + sig(0.4)) * 16, (2 + sig(-0.3)) * 16, math.exp(0.5) * 92, math.exp(-0.25) * 109,
                sig(-1.0), sig(0.2), sig(1.5), sig(-2.0), sig(2.0), sig(-1.0), sig(0.8)]
    assert row == pytest.approx(expected, rel=1e-6)
    # a zero cell elsewhere: centre of its cell, the anchor's size, every probability 0.5
    first = d[0, 0].tolist()
    assert first == pytest.approx([16.0, 16.0, 73.0, 175.0] + [0.5] * 7)
    last = d[0, -1].tolist()  # stride 8, anchor 2 (27 x 43), row 7, column 11
    assert last == pytest.approx([(11 + 0.5) * 8, (7 + 0.5) * 8, 27.0, 43.0] + [0.5] * 7)


@pytest.mark.parametrize("hw, c, batch", [((64, 64), 1, 1), ((64, 96), 3, 2), ((96, 32), 2, 1)])
def test_decode_against_brute_force(hw: tuple[int, int], c: int, batch: int) -> None:
    g = torch.Generator().manual_seed(sum(hw) + c)
    outs = [torch.randn(batch, 3 * (9 + c), hw[0] // s, hw[1] // s, generator=g) for s, _ in HEADS]
    got = decode(tuple(outs), ANCHORS, c)
    ref = brute_decode(outs, hw, c)
    assert got.dtype == torch.float32
    assert got.shape == ref.shape == (batch, sum(3 * (hw[0] // s) * (hw[1] // s) for s, _ in HEADS), 9 + c)
    assert torch.allclose(got.double(), ref, rtol=1e-5, atol=1e-4)


def test_decode_huge_size_logit_stays_finite() -> None:
    outs = raw_zeros(1, (64, 64))
    outs[0][0, 4, 0, 0] = 1000.0
    outs[0][0, 6, 0, 0] = 90.0
    d = decode(outs, ANCHORS, 1)
    assert torch.isfinite(d).all()


def test_decode_half_precision_input() -> None:
    outs = raw_zeros(1, (64, 64))
    outs[2][0, 0, 3, 5] = 1.0
    d16 = decode([o.half() for o in outs], ANCHORS, 1)
    assert d16.dtype == torch.float32
    assert torch.allclose(d16, decode(outs, ANCHORS, 1), atol=1e-3)


# --- postprocess ---------------------------------------------------------------------------------------------


def test_detection_columns() -> None:
    assert DETECTION_COLUMNS == ("x0", "y0", "x1", "y1", "score", "class", "sigma_x", "sigma_y", "sigma_w",
                                 "sigma_h")


def test_postprocess_gaussian_score_and_columns() -> None:
    sigmas = (0.1, 0.2, 0.3, 0.4)
    rows = torch.tensor([[det_row(10, 20, 30, 60, [0.2, 0.9], obj=0.8, sigmas=sigmas)]])
    (det,) = postprocess(rows, conf=0.005, iou=0.45)
    assert det.shape == (2, 10)  # one box, a detection for each class above the threshold
    certainty = 1 - (0.1 + 0.2 + 0.3 + 0.4) / 4
    # best first: class 1 (0.8 * 0.9 * 0.75), then class 0 (0.8 * 0.2 * 0.75)
    assert det[0].tolist() == pytest.approx([10, 20, 30, 60, 0.8 * 0.9 * certainty, 1, *sigmas], rel=1e-6)
    assert det[1].tolist() == pytest.approx([10, 20, 30, 60, 0.8 * 0.2 * certainty, 0, *sigmas], rel=1e-6)


def test_postprocess_threshold_is_on_the_gaussian_score() -> None:
    # obj * p = 0.5 passes 0.3, but with mean sigma 0.5 the score is 0.25
    rows = torch.tensor([[det_row(0, 0, 10, 10, [0.5], obj=1.0, sigmas=(0.5, 0.5, 0.5, 0.5)),
                          det_row(50, 50, 60, 60, [0.5], obj=1.0, sigmas=(0.2, 0.2, 0.2, 0.2))]])
    (det,) = postprocess(rows, conf=0.3)
    assert det.shape == (1, 10)
    assert det[0, :4].tolist() == pytest.approx([50, 50, 60, 60])
    assert float(det[0, 4]) == pytest.approx(0.5 * 0.8)
    # just above / below the threshold
    assert len(postprocess(rows, conf=0.2499)[0]) == 2
    assert len(postprocess(rows, conf=0.2501)[0]) == 1
    assert len(postprocess(rows, conf=0.41)[0]) == 0


def test_postprocess_empty_and_batch() -> None:
    rows = torch.tensor([[det_row(0, 0, 10, 10, [0.001])], [det_row(5, 5, 15, 25, [0.9])]])
    out = postprocess(rows, conf=0.005)
    assert len(out) == 2
    assert out[0].shape == (0, 10)
    assert out[1].shape == (1, 10)
    assert out[1][0, :4].tolist() == pytest.approx([5, 5, 15, 25])


def test_postprocess_same_class_suppressed_other_class_kept() -> None:
    a = [10, 10, 50, 50]
    b = [12, 12, 52, 52]  # IoU with a: 38^2 / (2 * 1600 - 38^2) = 0.82
    same = torch.tensor([[det_row(*a, [0.9, 0.0]), det_row(*b, [0.8, 0.0])]])
    (det,) = postprocess(same, conf=0.01, iou=0.45)
    assert det.shape == (1, 10) and float(det[0, 4]) == pytest.approx(0.9)
    other = torch.tensor([[det_row(*a, [0.9, 0.0]), det_row(*b, [0.0, 0.8])]])
    (det,) = postprocess(other, conf=0.01, iou=0.45)
    assert det.shape == (2, 10)
    assert det[:, 5].tolist() == [0, 1]
    assert det[:, 4].tolist() == pytest.approx([0.9, 0.8])


def test_postprocess_classes_kept_apart_with_negative_corners() -> None:
    # class 0 at the far corner, class 1 partly outside the image at the origin; they do not overlap at all
    rows = torch.tensor([[det_row(90, 90, 100, 100, [0.9, 0.0]), det_row(-9, -9, 1, 1, [0.0, 0.8])]])
    (det,) = postprocess(rows, conf=0.01, iou=0.45)
    assert det.shape == (2, 10)


def test_postprocess_max_det() -> None:
    # 20 disjoint boxes of one class with distinct scores
    rows = torch.tensor([[det_row(20 * n, 0, 20 * n + 10, 10, [0.05 + 0.04 * n]) for n in range(20)]])
    (det,) = postprocess(rows, conf=0.01, max_det=5)
    assert det.shape == (5, 10)
    assert det[:, 4].tolist() == pytest.approx([0.05 + 0.04 * n for n in (19, 18, 17, 16, 15)])
    assert len(postprocess(rows, conf=0.01, max_det=300)[0]) == 20


def test_postprocess_max_candidates_keeps_the_best() -> None:
    rows = torch.tensor([[det_row(20 * n, 0, 20 * n + 10, 10, [0.05 + 0.04 * n]) for n in range(20)]])
    (det,) = postprocess(rows, conf=0.01, max_candidates=3)
    assert det[:, 4].tolist() == pytest.approx([0.05 + 0.04 * n for n in (19, 18, 17)])


def test_postprocess_against_brute_force_per_class() -> None:
    g = torch.Generator().manual_seed(11)
    n, c = 60, 3
    boxes, _ = random_boxes(n, 5)
    probs = torch.rand(n, c, generator=g)
    obj = torch.rand(n, generator=g)
    sigmas = torch.rand(n, 4, generator=g) * 0.5
    rows = torch.tensor([[det_row(*boxes[m].tolist(), probs[m].tolist(), float(obj[m]), tuple(sigmas[m].tolist()))
                          for m in range(n)]])
    (det,) = postprocess(rows, conf=0.1, iou=0.45)
    expected = []
    for k in range(c):
        score = (obj * probs[:, k] * (1 - sigmas.mean(1))).tolist()
        cand = [m for m in range(n) if score[m] > 0.1]
        kept = brute_nms([boxes[m].tolist() for m in cand], [score[m] for m in cand], 0.45)
        expected += [(score[cand[q]], k, *boxes[cand[q]].tolist()) for q in kept]
    expected.sort(key=lambda e: -e[0])
    assert det.shape == (len(expected), 10)
    assert det[:, 4].tolist() == pytest.approx([e[0] for e in expected], rel=1e-5)
    assert det[:, 5].tolist() == [e[1] for e in expected]
    assert torch.allclose(det[:, :4], torch.tensor([e[2:] for e in expected]), atol=1e-4)


# --- nms and box_iou -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
@pytest.mark.parametrize("thr", [0.3, 0.45, 0.7])
def test_nms_against_brute_force(seed: int, thr: float) -> None:
    boxes, scores = random_boxes(150, seed)
    keep = nms(boxes, scores, thr)
    expected = brute_nms(boxes.tolist(), scores.tolist(), thr)
    assert keep.tolist() == expected
    assert 1 < len(expected) < len(boxes)  # the case exercises suppression


def test_nms_hand_case() -> None:
    boxes = torch.tensor([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30], [0, 0, 10, 9.0]])
    scores = torch.tensor([0.5, 0.9, 0.3, 0.4])
    # 1 is best; 0 overlaps it by 81/119 = 0.68 -> dropped; 3 overlaps 1 by 72/118 = 0.61 -> dropped; 2 alone
    assert nms(boxes, scores, 0.45).tolist() == [1, 2]
    # at 0.65 box 3 survives box 1 (0.61) but box 0 does not (0.68)
    assert nms(boxes, scores, 0.65).tolist() == [1, 3, 2]


def test_nms_empty() -> None:
    assert nms(torch.zeros(0, 4), torch.zeros(0), 0.45).tolist() == []


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_box_iou_against_brute_force(seed: int) -> None:
    a, _ = random_boxes(30, seed)
    b, _ = random_boxes(25, seed + 100)
    b[0] = torch.tensor([5.0, 5.0, 5.0, 9.0])  # zero area
    b[1] = a[3]  # identical
    got = box_iou(a, b)
    ref = torch.tensor([[brute_iou(x, y) for y in b.tolist()] for x in a.tolist()])
    assert got.shape == (30, 25)
    assert torch.allclose(got, ref, atol=1e-6)
    assert float(got[3, 1]) == pytest.approx(1.0)
    assert (got[:, 0] == 0).all()


def test_box_iou_hand_values() -> None:
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0]])
    b = torch.tensor([[1.0, 1.0, 3.0, 3.0], [2.0, 0.0, 4.0, 2.0], [0.5, 0.5, 1.5, 1.5]])
    assert box_iou(a, b)[0].tolist() == pytest.approx([1 / 7, 0.0, 1 / 4])
