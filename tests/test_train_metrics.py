"""Validation mAP-50 (fusion_train.metrics) against a brute-force darknet ``detector map``, and anchor k-means.

The reference below is written for clarity, not speed: plain Python loops,
one detection at a time, in the order darknet uses (all detections of a class
over all images sorted by score; a detection is a true positive when the
ground truth of its class with the highest IoU has IoU > 0.5 and was not
taken by a better detection), then the all-point interpolated AP.
"""

from __future__ import annotations

import numpy as np
import pytest
from fusion_train.anchors import kmeans_anchors, mean_best_iou, size_span
from fusion_train.metrics import all_point_ap, match_class, mean_ap

from fusion_data.errors import InputError

# ----------------------------------------------------------------------------------------------------------
# the reference


def ref_iou(a, b) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def ref_match(detections, truths, cls, thr=0.5):
    """(scores best first, TP flags, GT count) of one class."""
    dets = []
    for img, d in enumerate(detections):
        for row in d:
            if int(row[5]) == cls:
                dets.append((float(row[4]), img, [float(v) for v in row[:4]]))
    dets.sort(key=lambda t: -t[0])
    gts = [[[float(v) for v in g[1:5]] for g in t if int(g[0]) == cls] for t in truths]
    taken = set()
    flags = []
    for _, img, box in dets:
        best, best_iou = None, -1.0
        for j, g in enumerate(gts[img]):
            iou = ref_iou(box, g)
            if iou > best_iou:
                best, best_iou = j, iou
        if best is not None and best_iou > thr and (img, best) not in taken:
            taken.add((img, best))
            flags.append(True)
        else:
            flags.append(False)
    return [s for s, _, _ in dets], flags, sum(len(g) for g in gts)


def ref_ap_from_flags(flags, n_truth) -> float:
    """All-point AP: sum over recall steps of the step times the best precision at or after it."""
    recall, precision, tp = [], [], 0
    for k, f in enumerate(flags, 1):
        tp += f
        recall.append(tp / n_truth)
        precision.append(tp / k)
    ap, prev = 0.0, 0.0
    for k in range(len(flags)):
        if recall[k] > prev:
            ap += (recall[k] - prev) * max(precision[k:])
            prev = recall[k]
    return ap


def ref_map(detections, truths, num_classes):
    aps = []
    for c in range(num_classes):
        _, flags, n = ref_match(detections, truths, c)
        aps.append(None if n == 0 else ref_ap_from_flags(flags, n))
    valid = [a for a in aps if a is not None]
    return (sum(valid) / len(valid) if valid else 0.0), aps


def det(*rows) -> np.ndarray:
    return np.array(rows, np.float64).reshape(-1, 6)


def gt(*rows) -> np.ndarray:
    return np.array(rows, np.float64).reshape(-1, 5)


# ----------------------------------------------------------------------------------------------------------
# randomised cases


def random_case(seed: int, num_classes: int = 3, images: int = 7):
    rng = np.random.default_rng(seed)
    detections, truths = [], []
    for i in range(images):
        n_gt = 0 if i % 4 == 3 else int(rng.integers(0, 6))
        xy = rng.uniform(0, 200, (n_gt, 2))
        wh = rng.uniform(8, 60, (n_gt, 2))
        g = np.column_stack([rng.integers(0, num_classes, n_gt), xy, xy + wh])
        rows = []
        if i % 5 != 2:  # some images without detections
            for c, x0, y0, x1, y1 in g:
                for _ in range(int(rng.integers(0, 3))):  # misses, hits and duplicates
                    j = rng.normal(0, 0.15, 4) * [x1 - x0, y1 - y0, x1 - x0, y1 - y0]
                    cls = c if rng.random() < 0.85 else rng.integers(0, num_classes)
                    rows.append([x0 + j[0], y0 + j[1], x1 + j[2], y1 + j[3], 0.0, cls])
            for _ in range(int(rng.integers(0, 4))):  # false positives anywhere
                x, y = rng.uniform(0, 200, 2)
                w, h = rng.uniform(8, 60, 2)
                rows.append([x, y, x + w, y + h, 0.0, rng.integers(0, num_classes)])
        d = np.array(rows, np.float64).reshape(-1, 6)
        d[:, 4] = rng.random(len(d))
        d[:, [0, 2]] = np.sort(d[:, [0, 2]], 1)
        d[:, [1, 3]] = np.sort(d[:, [1, 3]], 1)
        detections.append(d)
        truths.append(g.reshape(-1, 5))
    return detections, truths


@pytest.mark.parametrize("seed", range(12))
def test_mean_ap_matches_brute_force(seed):
    detections, truths = random_case(seed)
    m, aps = mean_ap(detections, truths, 3)
    rm, raps = ref_map(detections, truths, 3)
    assert len(aps) == 3
    for a, r in zip(aps, raps):
        assert (a is None) == (r is None)
        if r is not None:
            assert a == pytest.approx(r, abs=1e-12)
    assert m == pytest.approx(rm, abs=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_match_class_matches_brute_force(seed):
    detections, truths = random_case(100 + seed, num_classes=2)
    for c in range(2):
        det_c = [d[d[:, 5] == c, :5] for d in detections]
        gt_c = [g[g[:, 0] == c, 1:5] for g in truths]
        scores, tp, n = match_class(det_c, gt_c, 0.5)
        rs, rflags, rn = ref_match(detections, truths, c)
        assert n == rn
        np.testing.assert_array_equal(scores, rs)
        assert tp.dtype == bool and tp.tolist() == rflags


def test_random_cases_exercise_every_branch():
    """The random cases hold TPs, FPs, duplicates, images without GT or detections, classes without GT."""
    flags_all, no_gt, no_det = [], 0, 0
    for seed in range(12):
        detections, truths = random_case(seed)
        no_gt += sum(len(t) == 0 for t in truths)
        no_det += sum(len(d) == 0 for d in detections)
        for c in range(3):
            flags_all += ref_match(detections, truths, c)[1]
    assert no_gt and no_det and any(flags_all) and not all(flags_all)


# ----------------------------------------------------------------------------------------------------------
# hand cases


BOX = [10, 10, 50, 50]


def test_perfect_detections():
    truths = [gt([0, *BOX], [1, 60, 60, 90, 100]), gt([1, 0, 0, 20, 20])]
    detections = [det([*BOX, 0.9, 0], [60, 60, 90, 100, 0.8, 1]), det([0, 0, 20, 20, 0.7, 1])]
    m, aps = mean_ap(detections, truths, 2)
    assert m == 1.0 and aps == [1.0, 1.0]


def test_false_positive_ranked_above_the_true_positive():
    # ranks: FP (precision 0, recall 0), TP (precision 1/2, recall 1): AP = 1 x 1/2
    truths = [gt([0, *BOX])]
    detections = [det([*BOX, 0.6, 0], [100, 100, 140, 140, 0.9, 0])]
    assert mean_ap(detections, truths, 1) == (0.5, [0.5])


def test_false_positive_ranked_below_the_true_positive():
    truths = [gt([0, *BOX])]
    detections = [det([*BOX, 0.9, 0], [100, 100, 140, 140, 0.6, 0])]
    assert mean_ap(detections, truths, 1) == (1.0, [1.0])


def test_two_truths_tp_fp_tp():
    # recall 1/2, 1/2, 1; precision 1, 1/2, 2/3: AP = 1/2 x 1 + 1/2 x 2/3 = 5/6
    truths = [gt([0, *BOX]), gt([0, *BOX])]
    detections = [det([*BOX, 0.9, 0], [100, 100, 140, 140, 0.8, 0]), det([*BOX, 0.7, 0])]
    m, aps = mean_ap(detections, truths, 1)
    assert aps[0] == pytest.approx(5 / 6) and m == pytest.approx(5 / 6)


def test_duplicates_are_false_positives():
    truths = [gt([0, *BOX], [0, 100, 100, 140, 140])]
    detections = [det([*BOX, 0.9, 0], [11, 10, 51, 50, 0.8, 0], [100, 100, 140, 140, 0.7, 0])]
    scores, tp, n = match_class([detections[0][:, :5]], [truths[0][:, 1:]], 0.5)
    assert n == 2 and scores.tolist() == [0.9, 0.8, 0.7] and tp.tolist() == [True, False, True]
    # recall 1/2, 1/2, 1; precision 1, 1/2, 2/3
    assert mean_ap(detections, truths, 1)[0] == pytest.approx(0.5 + 0.5 * 2 / 3)


def test_best_truth_taken_is_a_false_positive():
    """Darknet does not fall back to the second-best ground truth when the best one is taken."""
    a, b = [0, 0, 10, 10], [1, 0, 11, 10]  # IoU(a, b) = 9/11
    truths = [gt([0, *a], [0, *b])]
    second = [0.2, 0, 10.2, 10]  # IoU 0.96 with a, 0.85 with b
    assert ref_iou(second, a) > ref_iou(second, b) > 0.5
    detections = [det([*a, 0.9, 0], [*second, 0.8, 0])]
    _, tp, _ = match_class([detections[0][:, :5]], [truths[0][:, 1:]], 0.5)
    assert tp.tolist() == [True, False]
    assert mean_ap(detections, truths, 1)[0] == pytest.approx(0.5)


def test_iou_of_exactly_half_is_not_a_match():
    truths = [gt([0, 0, 0, 10, 10])]
    assert mean_ap([det([0, 0, 10, 5, 0.9, 0])], truths, 1) == (0.0, [0.0])
    assert mean_ap([det([0, 0, 10, 5.1, 0.9, 0])], truths, 1) == (1.0, [1.0])


def test_other_class_does_not_match():
    truths = [gt([0, *BOX])]
    assert mean_ap([det([*BOX, 0.9, 1])], truths, 2) == (0.0, [0.0, None])


def test_truths_match_only_in_their_image():
    truths = [gt([0, *BOX]), gt()]
    detections = [det(), det([*BOX, 0.9, 0])]
    assert mean_ap(detections, truths, 1) == (0.0, [0.0])


def test_class_without_truth_is_left_out_of_the_mean():
    truths = [gt([0, *BOX], [2, 60, 60, 90, 90])]
    detections = [det([*BOX, 0.9, 0], [0, 0, 5, 5, 0.8, 1], [100, 100, 120, 120, 0.7, 2])]
    m, aps = mean_ap(detections, truths, 3)
    assert aps == [1.0, None, 0.0]  # class 1 has detections but no ground truth; class 2 a missed truth
    assert m == 0.5


def test_nothing_at_all():
    assert mean_ap([], [], 2) == (0.0, [None, None])
    assert mean_ap([det(), det()], [gt(), gt()], 1) == (0.0, [None])
    assert mean_ap([det()], [gt([0, *BOX])], 1) == (0.0, [0.0])


def test_iou_threshold_argument():
    truths = [gt([0, 0, 0, 10, 10])]
    detections = [det([0, 0, 10, 6, 0.9, 0])]  # IoU 0.6
    assert mean_ap(detections, truths, 1, 0.5)[0] == 1.0
    assert mean_ap(detections, truths, 1, 0.75)[0] == 0.0


@pytest.mark.parametrize("recall,precision,expect", [
    ([0.5, 1.0], [1.0, 0.5], 0.75),
    ([0.25, 0.5, 0.75], [1.0, 0.5, 2 / 3], 0.25 + 0.25 * 2 / 3 + 0.25 * 2 / 3),  # the envelope lifts 0.5
    ([0.0, 0.5], [0.0, 0.5], 0.25),
    ([1.0], [1.0], 1.0),
    ([0.5, 0.5, 1.0], [1.0, 0.5, 2 / 3], 0.5 + 0.5 * 2 / 3),
])
def test_all_point_ap_by_hand(recall, precision, expect):
    assert all_point_ap(np.array(recall), np.array(precision)) == pytest.approx(expect)


@pytest.mark.parametrize("seed", range(5))
def test_all_point_ap_against_the_reference(seed):
    rng = np.random.default_rng(seed)
    flags = (rng.random(30) < 0.6).tolist()
    n = sum(flags) + int(rng.integers(0, 5))
    ctp = np.cumsum(flags)
    got = all_point_ap(ctp / n, ctp / np.arange(1, 31))
    assert got == pytest.approx(ref_ap_from_flags(flags, n), abs=1e-12)


# ----------------------------------------------------------------------------------------------------------
# anchors


CENTRES = np.array([(6, 9), (16, 30), (34, 18), (40, 80), (80, 50), (90, 160), (180, 100), (200, 280),
                    (340, 190)], float)


def boxes_around(centres: np.ndarray, per: int, jitter: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    wh = np.concatenate([c * rng.uniform(1 - jitter, 1 + jitter, (per, 2)) for c in centres])
    return wh[rng.permutation(len(wh))]


EXPECT = CENTRES[np.argsort(CENTRES.prod(1))]


@pytest.mark.parametrize("seed", range(3))
def test_kmeans_anchors_fit_and_are_sorted(seed):
    wh = boxes_around(CENTRES, 60, 0.04, seed)
    anchors = kmeans_anchors(wh, seed=seed)
    assert anchors.shape == (9, 2)
    assert (np.diff(anchors.prod(1)) > 0).all()  # smallest first
    assert (anchors >= wh.min(0) - 1e-9).all() and (anchors <= wh.max(0) + 1e-9).all()
    assert mean_best_iou(wh, anchors) > 0.85
    np.testing.assert_array_equal(kmeans_anchors(wh, seed=seed), anchors)  # deterministic


def test_kmeans_recovers_known_clusters_for_a_lucky_seed():
    wh = boxes_around(CENTRES, 60, 0.04, 0)
    anchors = kmeans_anchors(wh, seed=0)
    np.testing.assert_allclose(anchors, EXPECT, rtol=0.04)
    assert mean_best_iou(wh, anchors) > 0.95


def test_kmeans_recovers_known_clusters_for_every_seed():
    for seed in range(5):
        wh = boxes_around(CENTRES, 60, 0.04, seed)
        np.testing.assert_allclose(kmeans_anchors(wh, seed=seed), EXPECT, rtol=0.04, err_msg=f"seed {seed}")


def test_kmeans_with_a_few_outliers_keeps_the_centres():
    wh = np.vstack([boxes_around(CENTRES, 60, 0.03, 1), [[1000, 3], [2, 900]]])  # the median resists outliers
    np.testing.assert_allclose(kmeans_anchors(wh), EXPECT, rtol=0.05)


def test_mean_best_iou_by_hand():
    assert mean_best_iou([[10, 10], [20, 10]], [[10, 10]]) == pytest.approx((1 + 0.5) / 2)


def test_kmeans_needs_nine_distinct_sizes():
    wh = np.repeat(CENTRES[:8], 20, axis=0)
    with pytest.raises(InputError, match="8 distinct"):
        kmeans_anchors(wh)
    with pytest.raises(InputError):  # a zero-sized box does not count
        kmeans_anchors(np.vstack([wh, [[0, 10]]]))
    assert kmeans_anchors(np.vstack([wh, [[500, 500]]])).shape == (9, 2)


def test_size_span_is_the_ratio_of_the_largest_to_the_smallest_anchor_size():
    # sizes sqrt(w h): 20, 10, 40 (the order of the rows does not matter)
    assert size_span(np.array([[20.0, 20.0], [5.0, 20.0], [80.0, 20.0]])) == pytest.approx(4.0)
    assert size_span(np.array([[7.0, 7.0]] * 9)) == 1.0
