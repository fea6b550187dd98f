"""AP against independent references: pycocotools (COCO 101-point) and brute force (all-point, VOC 11-point)."""

from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest
from fusion_train.metrics import COCO_IOUS, match, summary

pycocotools = pytest.importorskip("pycocotools")
COCO = pytest.importorskip("pycocotools.coco").COCO
COCOeval = pytest.importorskip("pycocotools.cocoeval").COCOeval


def random_case(seed: int, classes: int = 3, images: int = 30, crowded: bool = False, ignored: bool = False):
    """Images with 0-6 (crowded: 15-30) boxes; detections near them plus clutter; empty images and images
    without detections included."""
    rng = np.random.default_rng(seed)
    dets, gts, igns = [], [], []
    for i in range(images):
        n = 0 if i % 7 == 3 else int(rng.integers(15, 31) if crowded else rng.integers(0, 7))
        xy = rng.uniform(0, 600, (n, 2))
        wh = rng.uniform(5, 120, (n, 2))
        cls = rng.integers(0, classes, n)
        gt = np.column_stack([cls, xy, xy + wh])
        ign = rng.random(n) < (0.2 if ignored else 0.0)
        d = []
        if i % 5 != 1:  # some images have no detections
            for c, x0, y0, x1, y1 in gt:
                for _ in range(int(rng.integers(0, 3))):
                    jitter = rng.normal(0, 0.15, 4) * [x1 - x0, y1 - y0, x1 - x0, y1 - y0]
                    b = np.array([x0, y0, x1, y1]) + jitter
                    b[2:] = np.maximum(b[2:], b[:2] + 1)
                    c2 = c if rng.random() > 0.1 else rng.integers(0, classes)
                    d.append([*b, rng.random(), c2])
            for _ in range(int(rng.integers(0, 8))):
                p = rng.uniform(0, 600, 2)
                s = rng.uniform(5, 100, 2)
                d.append([*p, *(p + s), rng.random() * 0.5, rng.integers(0, classes)])
        dets.append(np.array(d, float).reshape(-1, 6))
        gts.append(gt.reshape(-1, 5))
        igns.append(ign)
    return dets, gts, igns


def pycoco(dets, gts, igns, classes: int) -> np.ndarray:
    """pycocotools' precision array (T, R, K) for area 'all', maxDets 100 (ignored boxes as crowd regions)."""
    images = [{"id": i + 1, "width": 800, "height": 800} for i in range(len(gts))]
    anns, k = [], 1
    for i, (g, ign) in enumerate(zip(gts, igns, strict=True)):
        for (c, x0, y0, x1, y1), flag in zip(g, ign, strict=True):
            anns.append({"id": k, "image_id": i + 1, "category_id": int(c) + 1, "bbox": [x0, y0, x1 - x0, y1 - y0],
                         "area": (x1 - x0) * (y1 - y0), "iscrowd": int(flag)})
            k += 1
    gt = COCO()
    gt.dataset = {"images": images, "annotations": anns,
                  "categories": [{"id": c + 1, "name": str(c)} for c in range(classes)]}
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
        res = [{"image_id": i + 1, "category_id": int(c) + 1, "bbox": [x0, y0, x1 - x0, y1 - y0], "score": s}
               for i, d in enumerate(dets) for x0, y0, x1, y1, s, c in d]
        dt = gt.loadRes(res) if res else COCO()
        e = COCOeval(gt, dt, "bbox")
        e.evaluate()
        e.accumulate()
    return e.eval["precision"][:, :, :, 0, 2]


def pycoco_ap(precision: np.ndarray, t: int | None, k: int | None) -> float:
    p = precision if t is None else precision[[t]]
    p = p if k is None else p[:, :, [k]]
    p = p[p > -1]
    return float(p.mean()) if p.size else -1.0


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("kind", ["plain", "crowded", "ignored"])
def test_coco_ap_agrees_with_pycocotools(seed: int, kind: str) -> None:
    dets, gts, igns = random_case(seed, crowded=kind == "crowded", ignored=kind == "ignored",
                                  images=12 if kind == "crowded" else 30)
    ref = pycoco(dets, gts, igns, 3)
    ours = summary(dets, gts, 3, ignored=igns)
    assert ours["map_coco"] == pytest.approx(pycoco_ap(ref, 0, None), abs=1e-9)
    assert ours["map_coco_50_95"] == pytest.approx(pycoco_ap(ref, None, None), abs=1e-9)
    assert ours["map75_coco"] == pytest.approx(pycoco_ap(ref, 5, None), abs=1e-9)
    for c, entry in enumerate(ours["per_class"]):
        expected = pycoco_ap(ref, 0, c)
        assert (entry["ap_coco"] if entry["ap_coco"] is not None else -1.0) == pytest.approx(expected, abs=1e-9)


def test_many_detections_per_image_respect_max_dets() -> None:
    """pycocotools keeps the best 100 detections per image and class."""
    rng = np.random.default_rng(5)
    gts = [np.column_stack([np.zeros(40), rng.uniform(0, 500, (40, 2)), np.zeros((40, 2))]) for _ in range(3)]
    for g in gts:
        g[:, 3:] = g[:, 1:3] + rng.uniform(10, 60, (40, 2))
    dets = []
    for g in gts:
        d = np.repeat(g[:, 1:5], 4, 0) + rng.normal(0, 3, (160, 4))
        d[:, 2:] = np.maximum(d[:, 2:], d[:, :2] + 1)  # (pycocotools ignores unmatched boxes of negative area)
        dets.append(np.column_stack([d, rng.random(160), np.zeros(160)]))
    igns = [np.zeros(40, bool)] * 3
    ref = pycoco(dets, gts, igns, 1)
    assert summary(dets, gts, 1)["map_coco"] == pytest.approx(pycoco_ap(ref, 0, None), abs=1e-9)


# brute force: darknet all-point and VOC 11-point, written as plainly as possible


def brute_curve(dets, gts, igns, cls, thr=0.5):
    flat = [(d[4], i, d[:4]) for i, ds in enumerate(dets) for d in ds if d[5] == cls]
    flat.sort(key=lambda r: -r[0])
    taken = {}
    flags = []
    n_truth = sum(1 for g, ig in zip(gts, igns, strict=True) for row, f in zip(g, ig, strict=True)
                  if row[0] == cls and not f)
    for _, i, box in flat:
        best, best_iou = None, 0.0
        for j, row in enumerate(gts[i]):
            if row[0] != cls:
                continue
            x0, y0 = max(box[0], row[1]), max(box[1], row[2])
            x1, y1 = min(box[2], row[3]), min(box[3], row[4])
            inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
            union = (box[2] - box[0]) * (box[3] - box[1]) + (row[3] - row[1]) * (row[4] - row[2]) - inter
            iou = inter / union
            if iou > best_iou:
                best, best_iou = j, iou
        if best is not None and best_iou > thr:
            if igns[i][best]:
                continue
            if not taken.get((i, best)):
                taken[(i, best)] = True
                flags.append(True)
                continue
        flags.append(False)
    tp = fp = 0
    rec, prec = [], []
    for f in flags:
        tp += f
        fp += not f
        rec.append(tp / n_truth)
        prec.append(tp / (tp + fp))
    return rec, prec, n_truth


def brute_all_point(rec, prec):
    ap, last_r = 0.0, 0.0
    for k, r in enumerate(rec):
        if r > last_r:
            ap += (r - last_r) * max(prec[k:])
            last_r = r
    return ap


def brute_voc11(rec, prec):
    total = 0.0
    for t in [i / 10 for i in range(11)]:
        ps = [p for r, p in zip(rec, prec, strict=True) if r >= t - 1e-12]
        total += max(ps) if ps else 0.0
    return total / 11


@pytest.mark.parametrize("seed", range(8))
def test_all_point_and_voc11_match_brute_force(seed: int) -> None:
    dets, gts, igns = random_case(100 + seed, ignored=seed % 2 == 1)
    ours = summary(dets, gts, 3, ignored=igns)
    for c in range(3):
        rec, prec, n = brute_curve(dets, gts, igns, c)
        if n == 0:
            assert ours["per_class"][c]["ap_darknet"] is None
            continue
        assert ours["per_class"][c]["ap_darknet"] == pytest.approx(brute_all_point(rec, prec), abs=1e-12)
        assert ours["per_class"][c]["ap_voc11"] == pytest.approx(brute_voc11(rec, prec), abs=1e-12)


def test_voc11_counts_a_recall_of_exactly_three_tenths() -> None:
    """10 targets: 3 hits, a miss, 7 hits; recall passes 0.3 exactly (VOC's arange(0, 1.1, 0.1) would miss it)."""
    gts = [np.array([[0, 20 * i, 0, 20 * i + 10, 10] for i in range(10)], float)]
    rows = [[20 * i, 0, 20 * i + 10, 10, 1 - 0.01 * k, 0] for k, i in enumerate([0, 1, 2])]
    rows.append([500, 500, 510, 510, 0.96, 0])
    rows += [[20 * i, 0, 20 * i + 10, 10, 0.9 - 0.01 * k, 0] for k, i in enumerate(range(3, 10))]
    dets = [np.array(rows, float)]
    rec, prec, _ = brute_curve(dets, gts, [np.zeros(10, bool)], 0)
    assert summary(dets, gts, 1)["map_voc11"] == pytest.approx(brute_voc11(rec, prec), abs=1e-12)
    assert summary(dets, gts, 1)["map_voc11"] == pytest.approx((4 * 1.0 + 7 * 10 / 11) / 11)


def test_an_ignored_box_is_neither_true_nor_false_positive() -> None:
    gts = [np.array([[0, 0, 0, 10, 10], [0, 50, 50, 60, 60]], float)]
    dets = [np.array([[0, 0, 10, 10, 0.9, 0], [50, 50, 60, 60, 0.8, 0]], float)]
    plain = summary(dets, gts, 1)
    ignored = summary(dets, gts, 1, ignored=[np.array([False, True])])
    assert plain["per_class"][0]["ground_truth"] == 2 and ignored["per_class"][0]["ground_truth"] == 1
    assert ignored["per_class"][0]["detections"] == 1 and ignored["map_darknet"] == 1.0
    assert ignored["map_coco"] == pytest.approx(1.0)


def test_thresholds_are_strict_for_darknet_and_inclusive_for_coco() -> None:
    gts = [np.array([[0, 0, 0, 10, 10]], float)]
    dets = [np.array([[0, 0, 10, 5, 0.9, 0]], float)]  # IoU exactly 0.5
    assert match(dets, gts, 0, (0.5,), "darknet")[0].tp.tolist() == [False]
    assert match(dets, gts, 0, (0.5,), "coco")[0].tp.tolist() == [True]
    assert len(COCO_IOUS) == 10
