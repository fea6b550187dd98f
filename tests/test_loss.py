"""The Gaussian YOLOv3 loss against hand computations (the loss.py docstring).

Raw head outputs are built by hand: zero tensors of shape (B, 3 (9 + C), H, W)
for strides 32, 16, 8, with chosen logits at the responsible cell and anchor.
Unless a test says otherwise every other anchor predicts a tiny box (log-size
logits of -10), so no negative overlaps a ground truth and the ignore rule
stays out of the way. The expected values are computed in float64 with the
``math`` module from the formulas:

    N = exp(-z^2 / 2) / (sqrt(2 pi) (sigma + 0.3)), z = (t - mu) / sigma
    box = sum over x, y, w, h of -(scale / 2) log(N + 1e-9), scale = 2 - w h / (W H)
    obj = BCE(sigmoid(o), 1) at the responsible anchor, BCE(sigmoid(o), 0) at non-ignored negatives
    cls = sum over classes of BCE at the responsible anchor
    total = (box + obj + cls) / batch
"""

from __future__ import annotations

import math

import pytest
import torch
from fusion_train.config import REFERENCE_ANCHORS, LossConfig
from fusion_train.loss import GaussianYoloLoss, gaussian_nll, giou

ANCHORS = [tuple(map(float, a)) for a in REFERENCE_ANCHORS]
# masks 6-8 at stride 32, 3-5 at 16, 0-2 at 8
HEADS = [(32, (6, 7, 8)), (16, (3, 4, 5)), (8, (0, 1, 2))]
TINY = -10.0  # log-size logit of the boxes that must not overlap anything


# --- hand-written references ---------------------------------------------------------------------------------


def val(t: torch.Tensor) -> float:
    return float(t.detach())


def sig(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def softplus(x: float) -> float:
    return max(x, 0.0) + math.log1p(math.exp(-abs(x)))


def bce_logit(x: float, target: float) -> float:
    """-(t log s + (1 - t) log(1 - s)) with s = sigmoid(x)."""
    return target * softplus(-x) + (1 - target) * softplus(x)


def nll(t: float, mu: float, sigma: float, scale: float) -> float:
    """The reference's Gaussian NLL, written directly (float64)."""
    n = math.exp(-0.5 * ((t - mu) / sigma) ** 2) / (math.sqrt(2 * math.pi) * (sigma + 0.3))
    return -(scale / 2) * math.log(n + 1e-9)


def nll_grads(t: float, mu: float, sigma: float, scale: float) -> tuple[float, float]:
    """d nll / d mu and d nll / d sigma, by hand."""
    z = (t - mu) / sigma
    n = math.exp(-0.5 * z * z) / (math.sqrt(2 * math.pi) * (sigma + 0.3))
    f = -(scale / 2) * n / (n + 1e-9)  # d(-(s/2) log(N + eps)) = f * d log N
    return f * z / sigma, f * (z * z / sigma - 1.0 / (sigma + 0.3))


def centred_iou(a: tuple[float, float], b: tuple[float, float]) -> float:
    inter = min(a[0], b[0]) * min(a[1], b[1])
    return inter / (a[0] * a[1] + b[0] * b[1] - inter)


def brute_best_anchor(w: float, h: float) -> int:
    ious = [centred_iou((w, h), a) for a in ANCHORS]
    return max(range(9), key=lambda k: ious[k])


def corner_iou(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> float:
    """IoU of two centre-size boxes."""
    ax0, ay0, ax1, ay1 = a[0] - a[2] / 2, a[1] - a[3] / 2, a[0] + a[2] / 2, a[1] + a[3] / 2
    bx0, by0, bx1, by1 = b[0] - b[2] / 2, b[1] - b[3] / 2, b[0] + b[2] / 2, b[1] + b[3] / 2
    inter = max(0.0, min(ax1, bx1) - max(ax0, bx0)) * max(0.0, min(ay1, by1) - max(ay0, by0))
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)


def giou_ref(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    """GIoU of two centre-size boxes: IoU - (hull - union) / hull."""
    ax0, ay0, ax1, ay1 = a[0] - a[2] / 2, a[1] - a[3] / 2, a[0] + a[2] / 2, a[1] + a[3] / 2
    bx0, by0, bx1, by1 = b[0] - b[2] / 2, b[1] - b[3] / 2, b[0] + b[2] / 2, b[1] + b[3] / 2
    inter = max(0.0, min(ax1, bx1) - max(ax0, bx0)) * max(0.0, min(ay1, by1) - max(ay0, by0))
    union = a[2] * a[3] + b[2] * b[3] - inter
    hull = (max(ax1, bx1) - min(ax0, bx0)) * (max(ay1, by1) - min(ay0, by0))
    return inter / union - (hull - union) / hull


# --- building raw outputs by hand ----------------------------------------------------------------------------


def ch(k: int, value: int, num_classes: int) -> int:
    """Channel of value ``value`` (0 mu_x, 1 sigma_x, ..., 8 objectness, 9+ classes) of local anchor k."""
    return k * (9 + num_classes) + value


def make_raw(num_classes: int, hw: tuple[int, int], batch: int = 1, log_size: float = TINY,
             obj: float = 0.0) -> list[torch.Tensor]:
    h, w = hw
    outs = []
    for s, _ in HEADS:
        t = torch.zeros(batch, 3 * (9 + num_classes), h // s, w // s)
        for k in range(3):
            t[:, ch(k, 4, num_classes)] = log_size
            t[:, ch(k, 6, num_classes)] = log_size
            t[:, ch(k, 8, num_classes)] = obj
        outs.append(t)
    return outs


def leaf(outs: list[torch.Tensor]) -> list[torch.Tensor]:
    return [o.clone().requires_grad_(True) for o in outs]


def locate(anchor: int, cx: float, cy: float) -> tuple[int, int, int, int]:
    """(head index, local anchor, row j, column i) responsible for a box whose best anchor is ``anchor``."""
    for hi, (s, mask) in enumerate(HEADS):
        if anchor in mask:
            return hi, mask.index(anchor), math.floor(cy / s), math.floor(cx / s)
    raise AssertionError(anchor)


def n_anchors(hw: tuple[int, int]) -> int:
    return sum(3 * (hw[0] // s) * (hw[1] // s) for s, _ in HEADS)


# one box of the hand-computed cases: input 128 (H) x 192 (W), so x and y scale differently
HW = (128, 192)
C = 2
BOX = {"cls": 1, "cx": 45.0, "cy": 70.0, "w": 30.0, "h": 45.0}
# best anchor of 30x45: 27x43 (IoU 0.86; 32x97: 0.435, 57x64: 0.37): anchor 2, stride 8, local 2;
# cell i = floor(45 / 8) = 5, j = floor(70 / 8) = 8; t_x = 0.625, t_y = 0.75
LOC = (2, 2, 8, 5)
LOGITS = {0: 0.3, 1: -1.0, 2: -0.2, 3: 0.5, 4: 0.1, 5: -0.5, 6: -0.05, 7: 0.2, 8: 1.5, 9: 0.7, 10: -0.4}


def one_box_case(batch: int = 1, image: int = 0, logits: dict | None = None) -> tuple[list[torch.Tensor], torch.Tensor]:
    outs = make_raw(C, HW, batch)
    hi, k, j, i = LOC
    for v, x in (logits or LOGITS).items():
        outs[hi][image, ch(k, v, C), j, i] = x
    targets = torch.tensor([[image, BOX["cls"], BOX["cx"], BOX["cy"], BOX["w"], BOX["h"]]])
    return leaf(outs), targets


def expected_one_box(logits: dict = LOGITS) -> dict[str, float]:
    """box, obj and cls sums of the one-box case, batch 1, by hand."""
    stride, anchor = 8, ANCHORS[2]
    scale = 2 - (BOX["w"] / HW[1]) * (BOX["h"] / HW[0])
    t = [BOX["cx"] / stride - 5, BOX["cy"] / stride - 8, math.log(BOX["w"] / anchor[0]),
         math.log(BOX["h"] / anchor[1])]
    mu = [sig(logits[0]), sig(logits[2]), logits[4], logits[6]]
    sigma = [sig(logits[v]) for v in (1, 3, 5, 7)]
    box = sum(nll(t[q], mu[q], sigma[q], scale) for q in range(4))
    negatives = n_anchors(HW) - 1
    obj = negatives * bce_logit(0.0, 0) + bce_logit(logits[8], 1)
    cls = bce_logit(logits[9], 0) + bce_logit(logits[10], 1)
    return {"box": box, "obj": obj, "cls": cls, "t": t, "mu": mu, "sigma": sigma, "scale": scale}


# --- hand-computed values ------------------------------------------------------------------------------------


def test_anchor_and_cell_of_the_hand_case() -> None:
    assert brute_best_anchor(BOX["w"], BOX["h"]) == 2
    assert locate(2, BOX["cx"], BOX["cy"]) == LOC


def test_one_box_loss_by_hand() -> None:
    outs, targets = one_box_case()
    parts = GaussianYoloLoss(torch.tensor(ANCHORS), C)(outs, targets, HW)
    e = expected_one_box()
    assert val(parts.box) == pytest.approx(e["box"], rel=1e-5)
    assert val(parts.obj) == pytest.approx(e["obj"], rel=1e-5)
    assert val(parts.cls) == pytest.approx(e["cls"], rel=1e-5)
    assert val(parts.total) == pytest.approx(e["box"] + e["obj"] + e["cls"], rel=1e-5)
    assert parts.items() == pytest.approx({"loss": val(parts.total), "box": e["box"], "obj": e["obj"],
                                               "cls": e["cls"]}, rel=1e-5)


def test_nll_term_equals_the_density_formula() -> None:
    # the loss's box part is the sum of the four per-coordinate terms of the hand formula
    e = expected_one_box()
    per_coord = [nll(e["t"][q], e["mu"][q], e["sigma"][q], e["scale"]) for q in range(4)]
    outs, targets = one_box_case()
    parts = GaussianYoloLoss(torch.tensor(ANCHORS), C)(outs, targets, HW)
    assert val(parts.box) == pytest.approx(sum(per_coord), rel=1e-5)
    # and the elementwise function over a spread of values, near and far from the target, small and large sigma
    g = torch.Generator().manual_seed(1)
    t = torch.rand(400, generator=g, dtype=torch.float64) * 4 - 2
    mu = torch.rand(400, generator=g, dtype=torch.float64) * 4 - 2
    sigma = torch.rand(400, generator=g, dtype=torch.float64) ** 3 * 0.999 + 1e-3
    scale = 1 + torch.rand(400, generator=g, dtype=torch.float64)
    got = gaussian_nll(t, mu, sigma, scale)
    ref = torch.tensor([nll(*v) for v in zip(t.tolist(), mu.tolist(), sigma.tolist(), scale.tolist())],
                       dtype=torch.float64)
    assert torch.allclose(got, ref, rtol=1e-9, atol=1e-9)
    assert (ref <= -(scale / 2) * math.log(1e-9) + 1e-9).all()  # never above the eps plateau
    assert (ref > -(scale / 2) * math.log(1e-9) - 1e-6).any()  # which is reached for far targets
    assert got.min() < 0 < got.max()  # both sides of zero are exercised (N > 1 for small sigma)


def test_nll_far_from_the_target_saturates_at_eps() -> None:
    # mu_w far off (t_w - mu_w = 8, sigma 0.5): N ~ exp(-128) << 1e-9, the term is -(scale/2) log(1e-9)
    logits = {**LOGITS, 4: 8.0 + math.log(30 / 27), 5: 0.0}
    outs, targets = one_box_case(logits=logits)
    parts = GaussianYoloLoss(torch.tensor(ANCHORS), C)(outs, targets, HW)
    e = expected_one_box(logits)
    w_term = nll(e["t"][2], e["mu"][2], e["sigma"][2], e["scale"])
    assert w_term == pytest.approx(-(e["scale"] / 2) * math.log(1e-9), rel=1e-9)
    assert val(parts.box) == pytest.approx(e["box"], rel=1e-5)


def test_batch_division_and_image_index() -> None:
    # the box in image 1 of 2: the same sums, objectness over both images, all divided by 2
    outs, targets = one_box_case(batch=2, image=1)
    parts = GaussianYoloLoss(torch.tensor(ANCHORS), C)(outs, targets, HW)
    e = expected_one_box()
    obj = e["obj"] + n_anchors(HW) * bce_logit(0.0, 0)
    assert val(parts.box) == pytest.approx(e["box"] / 2, rel=1e-5)
    assert val(parts.obj) == pytest.approx(obj / 2, rel=1e-5)
    assert val(parts.cls) == pytest.approx(e["cls"] / 2, rel=1e-5)
    # the positive sits in image 1: image 0's anchor there is a plain negative
    parts.total.backward()
    hi, k, j, i = LOC
    g = outs[hi].grad
    assert float(g[1, ch(k, 8, C), j, i]) == pytest.approx((sig(LOGITS[8]) - 1) / 2, rel=1e-5)
    assert float(g[0, ch(k, 8, C), j, i]) == pytest.approx(sig(0.0) / 2, rel=1e-5)
    assert g[0, [ch(k, v, C) for v in range(8)]].abs().sum() == 0


def test_obj_normalizer_scales_the_whole_objectness_term() -> None:
    """As the AlexeyAB port: obj_normalizer * (t - output) for positives and negatives alike."""
    outs, targets = one_box_case()
    parts = GaussianYoloLoss(torch.tensor(ANCHORS), C, LossConfig(obj_normalizer=2.5))(outs, targets, HW)
    negatives = n_anchors(HW) - 1
    assert val(parts.obj) == pytest.approx(2.5 * (negatives * math.log(2) + softplus(-LOGITS[8])), rel=1e-5)


def test_later_box_overwrites_earlier_at_same_anchor_and_cell() -> None:
    outs, targets = one_box_case()
    # a first box of class 0 at the same anchor (31x44 -> 27x43) and cell (5, 8), then the hand box
    first = torch.tensor([[0, 0, 41.0, 66.0, 31.0, 44.0]])
    assert brute_best_anchor(31, 44) == 2 and locate(2, 41, 66) == LOC
    parts = GaussianYoloLoss(torch.tensor(ANCHORS), C)(outs, torch.cat([first, targets]), HW)
    e = expected_one_box()
    assert val(parts.box) == pytest.approx(e["box"], rel=1e-5)
    assert val(parts.cls) == pytest.approx(e["cls"], rel=1e-5)


# --- which anchor is responsible -----------------------------------------------------------------------------

# (w, h) -> best anchor by centred IoU, chosen by hand to hit each of the nine
SHAPES = [((8, 11), 0), ((15, 22), 1), ((30, 45), 2), ((35, 95), 3), ((60, 60), 4), ((95, 105), 5),
          ((70, 170), 6), ((140, 180), 7), ((150, 280), 8)]


@pytest.mark.parametrize("wh, anchor", SHAPES)
def test_responsible_anchor_head_and_cell(wh: tuple[int, int], anchor: int) -> None:
    hw = (320, 320)
    cx, cy = 201.0, 77.0  # cells: stride 32 (6, 2), 16 (12, 4), 8 (25, 9)
    assert brute_best_anchor(*wh) == anchor
    outs = leaf(make_raw(1, hw, log_size=0.0))
    targets = torch.tensor([[0, 0, cx, cy, float(wh[0]), float(wh[1])]])
    GaussianYoloLoss(torch.tensor(ANCHORS), 1)(outs, targets, hw).total.backward()
    hi, k, j, i = locate(anchor, cx, cy)
    for h, o in enumerate(outs):
        g = o.grad[0].view(3, 10, *o.shape[2:])
        box_g = g[:, :8]
        nonzero = box_g.abs().sum(1) != 0
        expect = torch.zeros_like(nonzero)
        if h == hi:
            expect[k, j, i] = True
            # the sigmas always have a gradient at the positive; objectness target 1: sigmoid(0) - 1
            assert (g[k, [1, 3, 5, 7], j, i] != 0).all()
            assert float(g[k, 8, j, i]) == pytest.approx(-0.5)
            assert float(g[k, 9, j, i]) == pytest.approx(-0.5)  # the one class, target 1
        assert torch.equal(nonzero, expect), f"head {h}"
        # no class gradient outside the positive
        cls_g = g[:, 9].clone()
        if h == hi:
            cls_g[k, j, i] = 0
        assert cls_g.abs().sum() == 0


def test_each_box_finds_its_own_head() -> None:
    # three boxes at once, one per head; each positive gets objectness target 1
    hw = (256, 256)
    boxes = [(0, 0, 40.0, 40.0, 8.0, 11.0), (0, 0, 130.0, 70.0, 60.0, 60.0), (0, 0, 200.0, 180.0, 140.0, 180.0)]
    outs = leaf(make_raw(1, hw))
    GaussianYoloLoss(torch.tensor(ANCHORS), 1)(outs, torch.tensor(boxes), hw).total.backward()
    positives = set()
    for h, o in enumerate(outs):
        g = o.grad[0].view(3, 10, *o.shape[2:])[:, 8]
        for k, j, i in (g < 0).nonzero().tolist():
            positives.add((h, k, j, i))
    expected = {locate(brute_best_anchor(b[4], b[5]), b[2], b[3]) for b in boxes}
    assert positives == expected
    assert {p[0] for p in positives} == {0, 1, 2}


def test_box_at_the_right_and_bottom_edges_stays_in_the_grid() -> None:
    hw = (64, 64)
    outs = leaf(make_raw(1, hw))
    targets = torch.tensor([[0, 0, 64.0, 64.0, 8.0, 11.0]])  # centre on the far corner: clamped to the last cell
    parts = GaussianYoloLoss(torch.tensor(ANCHORS), 1)(outs, targets, hw)
    parts.total.backward()
    assert torch.isfinite(parts.total)
    g = outs[2].grad[0].view(3, 10, 8, 8)
    assert float(g[0, 8, 7, 7]) == pytest.approx(-0.5)


def _positive_cells(outs: list[torch.Tensor]) -> set[tuple[int, int, int, int]]:
    """(head, local anchor, j, i) of every objectness gradient below 0: the positives (target 1)."""
    cells = set()
    for h, o in enumerate(outs):
        g = o.grad[0].view(3, 10, *o.shape[2:])[:, 8]
        cells |= {(h, k, j, i) for k, j, i in (g < 0).nonzero().tolist()}
    return cells


@pytest.mark.parametrize("thresh, n_positives", [(0.213, 2), (0.54, 1), (0.9, 1)])
def test_iou_thresh_adds_every_anchor_above_it(thresh: float, n_positives: int) -> None:
    # 20 x 30 has shape IoU 0.56 with anchor 1 (14x24), 0.52 with anchor 2 (27x43), 0.12 with anchor 0 (7x10):
    # each one above the threshold is a positive at the cell of the centre, the best always
    hw, cx, cy, wh = (256, 256), 100.0, 60.0, (20.0, 30.0)
    outs = leaf(make_raw(1, hw))
    loss = GaussianYoloLoss(torch.tensor(ANCHORS), 1, LossConfig(iou_thresh=thresh))
    loss(outs, torch.tensor([[0, 0, cx, cy, *wh]]), hw).total.backward()
    ious = [centred_iou(wh, a) for a in ANCHORS]
    expected = {locate(a, cx, cy) for a in range(9) if ious[a] > thresh or a == brute_best_anchor(*wh)}
    assert len(expected) == n_positives
    assert _positive_cells(outs) == expected


def test_iou_thresh_spans_heads_and_one_keeps_the_best_only() -> None:
    # 30 x 60 overlaps anchors 2 (27x43, stride 8) and 3 (32x97, stride 16) above 0.5: two heads train on it
    hw, cx, cy, wh = (256, 256), 120.0, 90.0, (30.0, 60.0)
    assert centred_iou(wh, ANCHORS[2]) > 0.5 and centred_iou(wh, ANCHORS[3]) > 0.5
    targets = torch.tensor([[0, 0, cx, cy, *wh]])
    both = leaf(make_raw(1, hw))
    GaussianYoloLoss(torch.tensor(ANCHORS), 1, LossConfig(iou_thresh=0.5))(both, targets, hw).total.backward()
    assert _positive_cells(both) == {locate(2, cx, cy), locate(3, cx, cy)}
    best = leaf(make_raw(1, hw))
    GaussianYoloLoss(torch.tensor(ANCHORS), 1, LossConfig(iou_thresh=1.0))(best, targets, hw).total.backward()
    assert _positive_cells(best) == {locate(brute_best_anchor(*wh), cx, cy)}


def test_iou_thresh_positive_terms_equal_a_box_of_each_anchor_alone() -> None:
    # the loss with two matched anchors is the sum of the box and class terms each gives as the only positive
    hw, cx, cy, wh = (256, 256), 120.0, 90.0, (30.0, 60.0)
    targets = torch.tensor([[0, 0, cx, cy, *wh]])
    outs = make_raw(1, hw)
    two = GaussianYoloLoss(torch.tensor(ANCHORS), 1, LossConfig(iou_thresh=0.5))(outs, targets, hw)
    singles = []
    for keep in (2, 3):  # anchors far from every other shape, so that the kept one is the best and only match
        far = [a if i == keep else (1000.0 + i, 1.0) for i, a in enumerate(ANCHORS)]
        singles.append(GaussianYoloLoss(torch.tensor(far), 1)(outs, targets, hw))
    assert val(two.box) == pytest.approx(sum(val(p.box) for p in singles), rel=1e-6)
    assert val(two.cls) == pytest.approx(sum(val(p.cls) for p in singles), rel=1e-6)


def test_iou_thresh_must_be_in_zero_one() -> None:
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="iou_thresh"):
            LossConfig(iou_thresh=bad)


# --- the ignore rule -----------------------------------------------------------------------------------------

IGN_HW = (256, 256)
GT = (100.0, 100.0, 60.0, 60.0)  # best anchor 4 (57x64): stride 16, local 1, cell (6, 6)


def _probe(dx: float, ignore_thresh: float = 0.5, image_of_box: int = 0) -> tuple[float, float]:
    """Objectness gradient and loss with one extra negative (stride 32, anchor 6 at cell (3, 3)) predicting the
    ground truth's box shifted by ``dx`` in x."""
    assert brute_best_anchor(GT[2], GT[3]) == 4
    outs = make_raw(1, IGN_HW, batch=2)
    # stride 32, local 0 = anchor 6 (73 x 175), cell i = j = 3: centre (3 + s) * 32
    sx = (GT[0] + dx) / 32 - 3
    sy = GT[1] / 32 - 3
    o = outs[0]
    o[0, ch(0, 0, 1), 3, 3] = math.log(sx / (1 - sx))
    o[0, ch(0, 2, 1), 3, 3] = math.log(sy / (1 - sy))
    o[0, ch(0, 4, 1), 3, 3] = math.log(GT[2] / 73)
    o[0, ch(0, 6, 1), 3, 3] = math.log(GT[3] / 175)
    outs = leaf(outs)
    targets = torch.tensor([[image_of_box, 0, *GT]])
    parts = GaussianYoloLoss(torch.tensor(ANCHORS), 1, LossConfig(ignore_thresh=ignore_thresh))(
        outs, targets, IGN_HW)
    parts.total.backward()
    return float(outs[0].grad[0, ch(0, 8, 1), 3, 3]), val(parts.obj)


@pytest.mark.parametrize("dx, iou", [(0.0, 1.0), (17.0, 43 / 77), (23.0, 37 / 83), (27.0, 33 / 87)])
def test_ignore_threshold(dx: float, iou: float) -> None:
    assert corner_iou((GT[0] + dx, *GT[1:]), GT) == pytest.approx(iou)
    grad, obj = _probe(dx)
    n = 2 * n_anchors(IGN_HW)
    positive = softplus(-0.0)
    if iou > 0.5:
        # ignored: no objectness loss or gradient at the probe
        assert grad == 0.0
        assert obj == pytest.approx(((n - 2) * math.log(2) + positive) / 2, rel=1e-5)
    else:
        # a plain negative: BCE(sigmoid(0), 0) = log 2, gradient sigmoid(0) / batch
        assert grad == pytest.approx(0.5 / 2, rel=1e-5)
        assert obj == pytest.approx(((n - 1) * math.log(2) + positive) / 2, rel=1e-5)


def test_ignore_thresh_option() -> None:
    # IoU 0.446: kept as a negative at 0.5, ignored at 0.4
    assert _probe(23.0)[0] != 0
    assert _probe(23.0, ignore_thresh=0.4)[0] == 0


def test_ignore_only_against_truths_of_the_same_image() -> None:
    # the box is in image 1, the overlapping prediction in image 0: still a negative
    grad, _ = _probe(0.0, image_of_box=1)
    assert grad == pytest.approx(0.25, rel=1e-5)


# --- gradient modes and normalisers --------------------------------------------------------------------------


def _grads(config: LossConfig, logits: dict = LOGITS) -> tuple[float, torch.Tensor]:
    outs, targets = one_box_case(logits=logits)
    parts = GaussianYoloLoss(torch.tensor(ANCHORS), C, config)(outs, targets, HW)
    parts.total.backward()
    return val(parts.total), outs


def _at(outs: list[torch.Tensor], value: int) -> float:
    hi, k, j, i = LOC
    return float(outs[hi].grad[0, ch(k, value, C), j, i])


def test_autograd_gradients_by_hand() -> None:
    _, outs = _grads(LossConfig())
    e = expected_one_box()
    for q, (mu_ch, sig_ch) in enumerate(((0, 1), (2, 3), (4, 5), (6, 7))):
        d_mu, d_sigma = nll_grads(e["t"][q], e["mu"][q], e["sigma"][q], e["scale"])
        s_mu = e["mu"][q]
        chain_mu = s_mu * (1 - s_mu) if q < 2 else 1.0  # mu_w, mu_h are linear
        s = e["sigma"][q]
        assert _at(outs, mu_ch) == pytest.approx(d_mu * chain_mu, rel=1e-4, abs=1e-7)
        assert _at(outs, sig_ch) == pytest.approx(d_sigma * s * (1 - s), rel=1e-4, abs=1e-7)
    assert _at(outs, 8) == pytest.approx(sig(LOGITS[8]) - 1, rel=1e-5)
    assert _at(outs, 9) == pytest.approx(sig(LOGITS[9]), rel=1e-5)
    assert _at(outs, 10) == pytest.approx(sig(LOGITS[10]) - 1, rel=1e-5)


def test_darknet_gradient_skips_the_sigmoid_derivative() -> None:
    loss_a, auto = _grads(LossConfig(gradient="autograd"))
    loss_d, dark = _grads(LossConfig(gradient="darknet"))
    assert loss_a == pytest.approx(loss_d, rel=1e-7)
    e = expected_one_box()
    for v, q in ((0, 0), (2, 1)):  # mu_x, mu_y
        s = e["mu"][q]
        d_mu, _ = nll_grads(e["t"][q], e["mu"][q], e["sigma"][q], e["scale"])
        assert _at(dark, v) == pytest.approx(d_mu, rel=1e-4)  # d loss / d sigmoid output
        assert _at(dark, v) == pytest.approx(_at(auto, v) / (s * (1 - s)), rel=1e-4)
    for v, q in ((1, 0), (3, 1), (5, 2), (7, 3)):  # the sigmas
        s = e["sigma"][q]
        _, d_sigma = nll_grads(e["t"][q], e["mu"][q], e["sigma"][q], e["scale"])
        assert _at(dark, v) == pytest.approx(d_sigma, rel=1e-4)
        assert _at(dark, v) == pytest.approx(_at(auto, v) / (s * (1 - s)), rel=1e-4)
    # mu_w, mu_h are linear: the same in both modes
    for v in (4, 6):
        assert _at(dark, v) == pytest.approx(_at(auto, v), rel=1e-6)
    # objectness and classes: identical everywhere, in every head
    for a, d in zip(auto, dark):
        ga = a.grad[0].view(3, 9 + C, *a.shape[2:])
        gd = d.grad[0].view(3, 9 + C, *d.shape[2:])
        assert torch.equal(ga[:, 8:], gd[:, 8:])


def test_iou_normalizer_scales_mean_gradients_only() -> None:
    loss1, g1 = _grads(LossConfig())
    loss3, g3 = _grads(LossConfig(iou_normalizer=3.0))
    assert loss3 == pytest.approx(loss1, rel=1e-7)
    for v in (0, 2, 4, 6):
        assert _at(g3, v) == pytest.approx(3.0 * _at(g1, v), rel=1e-5)
    for v in (1, 3, 5, 7, 8, 9, 10):
        assert _at(g3, v) == pytest.approx(_at(g1, v), rel=1e-6)


def test_uc_normalizer_scales_sigma_gradients_only() -> None:
    loss1, g1 = _grads(LossConfig())
    loss5, g5 = _grads(LossConfig(uc_normalizer=0.5))
    assert loss5 == pytest.approx(loss1, rel=1e-7)
    for v in (1, 3, 5, 7):
        assert _at(g5, v) == pytest.approx(0.5 * _at(g1, v), rel=1e-5)
    for v in (0, 2, 4, 6, 8, 9, 10):
        assert _at(g5, v) == pytest.approx(_at(g1, v), rel=1e-6)


def test_zero_normalizers_stop_the_box_gradients() -> None:
    _, g = _grads(LossConfig(iou_normalizer=0.0, uc_normalizer=0.0))
    for v in range(8):
        assert _at(g, v) == 0.0
    assert _at(g, 8) != 0.0


# --- GIoU ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("a, b, expected", [
    ((1, 1, 2, 2), (2, 2, 2, 2), 1 / 7 - 2 / 9),       # corners [0,0,2,2] and [1,1,3,3]: IoU 1/7, hull 9
    ((0.5, 0.5, 1, 1), (2.5, 0.5, 1, 1), -1 / 3),      # disjoint: IoU 0, hull 3, union 2
    ((2, 2, 4, 4), (1.5, 1.5, 1, 1), 1 / 16),          # contained: the hull is the union
    ((3, 4, 2, 6), (3, 4, 2, 6), 1.0),                 # identical
])
def test_giou_hand_examples(a: tuple, b: tuple, expected: float) -> None:
    assert giou_ref(a, b) == pytest.approx(expected)
    got = giou(torch.tensor([a], dtype=torch.float32), torch.tensor([b], dtype=torch.float32))
    assert float(got[0]) == pytest.approx(expected, rel=1e-6, abs=1e-7)


def test_giou_batch_against_reference() -> None:
    g = torch.Generator().manual_seed(3)
    a = torch.cat([torch.rand(50, 2, generator=g) * 10, torch.rand(50, 2, generator=g) * 5 + 0.1], 1)
    b = torch.cat([torch.rand(50, 2, generator=g) * 10, torch.rand(50, 2, generator=g) * 5 + 0.1], 1)
    got = giou(a, b)
    ref = torch.tensor([giou_ref(tuple(x), tuple(y)) for x, y in zip(a.tolist(), b.tolist())])
    assert torch.allclose(got, ref.float(), atol=1e-5)


def test_nll_plus_giou_adds_iou_normalizer_times_one_minus_giou() -> None:
    e = expected_one_box()
    # the predicted box of the responsible anchor (stride 8, cell (5, 8), anchor 27 x 43)
    pred = ((5 + sig(LOGITS[0])) * 8, (8 + sig(LOGITS[2])) * 8, math.exp(LOGITS[4]) * 27, math.exp(LOGITS[6]) * 43)
    gt = (BOX["cx"], BOX["cy"], BOX["w"], BOX["h"])
    for k in (1.0, 2.0):
        outs, targets = one_box_case()
        cfg = LossConfig(box="nll+giou", iou_normalizer=k)
        parts = GaussianYoloLoss(torch.tensor(ANCHORS), C, cfg)(outs, targets, HW)
        assert val(parts.box) == pytest.approx(e["box"] + k * (1 - giou_ref(pred, gt)), rel=1e-5)
        assert val(parts.obj) == pytest.approx(e["obj"], rel=1e-5)
        assert val(parts.cls) == pytest.approx(e["cls"], rel=1e-5)


def test_nll_plus_giou_gradients() -> None:
    _, nll_g = _grads(LossConfig())
    _, gi = _grads(LossConfig(box="nll+giou", iou_normalizer=2.0))
    # the sigmas are still trained by the NLL alone
    for v in (1, 3, 5, 7):
        assert _at(gi, v) == pytest.approx(_at(nll_g, v), rel=1e-6)
    # the means by 2 (1 - GIoU) alone: float64 autograd through the reference GIoU
    raw = torch.tensor([LOGITS[0], LOGITS[2], LOGITS[4], LOGITS[6]], dtype=torch.float64, requires_grad=True)
    cx, cy = (5 + raw[0].sigmoid()) * 8, (8 + raw[1].sigmoid()) * 8
    w, h = raw[2].exp() * 27, raw[3].exp() * 43
    gx0, gy0, gx1, gy1 = 45 - 15, 70 - 22.5, 45 + 15, 70 + 22.5
    px0, py0, px1, py1 = cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2
    inter = (torch.minimum(px1, torch.tensor(gx1)) - torch.maximum(px0, torch.tensor(gx0))).clamp(min=0) * (
        torch.minimum(py1, torch.tensor(gy1)) - torch.maximum(py0, torch.tensor(gy0))).clamp(min=0)
    union = w * h + 30 * 45 - inter
    hull = (torch.maximum(px1, torch.tensor(gx1)) - torch.minimum(px0, torch.tensor(gx0))) * (
        torch.maximum(py1, torch.tensor(gy1)) - torch.minimum(py0, torch.tensor(gy0)))
    (2.0 * (1 - (inter / union - (hull - union) / hull))).backward()
    for v, ref in zip((0, 2, 4, 6), raw.grad.tolist()):
        assert _at(gi, v) == pytest.approx(ref, rel=1e-4, abs=1e-7)


# --- edge cases ----------------------------------------------------------------------------------------------


def test_empty_targets_give_objectness_only() -> None:
    hw = (64, 96)
    g = torch.Generator().manual_seed(0)
    outs = [torch.randn(2, 3 * (9 + C), hw[0] // s, hw[1] // s, generator=g).requires_grad_(True)
            for s, _ in HEADS]
    parts = GaussianYoloLoss(torch.tensor(ANCHORS), C)(outs, torch.zeros((0, 6)), hw)
    expected = 0.0
    for o in outs:
        obj = o.detach().double().view(2, 3, 9 + C, *o.shape[2:])[:, :, 8]
        expected += sum(softplus(x) for x in obj.flatten().tolist())
    assert val(parts.box) == 0.0 and val(parts.cls) == 0.0
    assert val(parts.obj) == pytest.approx(expected / 2, rel=1e-5)
    assert val(parts.total) == pytest.approx(expected / 2, rel=1e-5)
    parts.total.backward()
    for o in outs:
        assert torch.isfinite(o.grad).all()
        gv = o.grad.view(2, 3, 9 + C, *o.shape[2:])
        assert gv[:, :, :8].abs().sum() == 0 and gv[:, :, 9:].abs().sum() == 0
        assert torch.allclose(gv[:, :, 8], o.detach().view(2, 3, 9 + C, *o.shape[2:])[:, :, 8].sigmoid() / 2)


@pytest.mark.parametrize("gradient", ["autograd", "darknet"])
@pytest.mark.parametrize("box", ["nll", "nll+giou"])
def test_tiny_sigma_is_finite(gradient: str, box: str) -> None:
    logits = {**LOGITS, 1: -200.0, 3: -30.0}
    outs, targets = one_box_case(logits=logits)
    parts = GaussianYoloLoss(torch.tensor(ANCHORS), C, LossConfig(gradient=gradient, box=box))(outs, targets, HW)
    assert torch.isfinite(parts.total)
    parts.total.backward()
    for o in outs:
        assert torch.isfinite(o.grad).all()
    if box == "nll":
        # the x and y terms saturate at -(scale/2) log(1e-9); w and h as by hand
        e = expected_one_box(logits)
        sat = -(e["scale"] / 2) * math.log(1e-9)
        rest = sum(nll(e["t"][q], e["mu"][q], e["sigma"][q], e["scale"]) for q in (2, 3))
        assert val(parts.box) == pytest.approx(2 * sat + rest, rel=1e-5)


def test_float64_outputs_work() -> None:
    outs, targets = one_box_case()
    parts = GaussianYoloLoss(torch.tensor(ANCHORS), C)([o.detach().double() for o in outs], targets, HW)
    e = expected_one_box()
    assert val(parts.total) == pytest.approx(e["box"] + e["obj"] + e["cls"], rel=1e-5)


@pytest.mark.parametrize("box", ["nll", "nll+giou"])
def test_loss_is_the_same_for_channels_last_outputs(box: str) -> None:
    """A model trained in the NHWC layout hands the loss strided head outputs: every term and gradient is the
    one of the contiguous outputs (the ignore mask and objectness targets are indexed through flat views)."""
    outs, targets = one_box_case(batch=2, image=1)
    targets = torch.cat([targets, torch.tensor([[0, 0, 100.0, 30.0, 12.0, 20.0]])])
    loss = GaussianYoloLoss(REFERENCE_ANCHORS, C, LossConfig(box=box))
    plain = leaf([o.detach() for o in outs])
    nhwc = [o.detach().contiguous(memory_format=torch.channels_last).requires_grad_(True) for o in outs]
    a, b = loss(plain, targets, HW), loss(nhwc, targets, HW)
    for name in ("total", "box", "obj", "cls"):
        assert val(getattr(b, name)) == pytest.approx(val(getattr(a, name)), rel=1e-6)
    a.total.backward()
    b.total.backward()
    for p, q in zip(plain, nhwc, strict=True):
        torch.testing.assert_close(q.grad, p.grad)
