"""Detection metrics as pure functions over arrays (numpy and a numba kernel; no torch).

Inputs, per image: detections (N, 6) ``x0, y0, x1, y1, score, class`` and
ground truth (M, 5) ``class, x0, y0, x1, y1`` (corner boxes, continuous
coordinates: IoU without darknet's old +1 pixel), optionally with a boolean
``ignored`` flag per ground-truth box (difficult / don't-care: neither a true
nor a false positive).

Two matchings, each as its reference defines it:

- ``darknet`` (darknet's ``detector map``, also VOC's): per class, the
  detections of all images best score first; a detection's candidate is the
  ground truth of its class with which it has the highest IoU. IoU above the
  threshold and candidate not taken yet: true positive (the candidate is
  taken); candidate ignored: the detection is dropped; otherwise a false
  positive. A detection whose best ground truth is taken does not fall back
  to the second best.
- ``coco`` (pycocotools' ``COCOeval.evaluateImg``): per image and class, the
  best ``max_dets`` (100) detections, best first, each matched to the
  not-yet-matched ground truth of highest IoU >= the threshold, preferring
  boxes that are not ignored; a detection matched to an ignored box is
  dropped. Ignored boxes are pycocotools' crowd regions (``iscrowd``, the
  only ignore flag it honours): their overlap is the share of the detection
  inside them, and they absorb any number of detections.

Average precision from the resulting precision-recall curve:

- ``all_point_ap``: the area under the precision envelope (darknet's default
  and VOC 2010+), the headline mAP-50 of the paper's Table III;
- ``voc11_ap``: the mean of the envelope at recall 0, 0.1, ..., 1 (VOC 2007);
- ``coco101_ap``: pycocotools' 101 recall points, reproduced operation for
  operation (so the numbers agree with pycocotools to rounding).

mAP is the mean over classes that have ground truth (pycocotools' rule;
classes without any are reported as None).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusion_data.compiled import kernel

#: pycocotools' IoU thresholds (0.5:0.05:0.95) and recall points (0:0.01:1), built as it builds them.
COCO_IOUS = np.linspace(0.5, 0.95, int(np.round((0.95 - 0.5) / 0.05)) + 1, endpoint=True)
COCO_RECALLS = np.linspace(0.0, 1.00, int(np.round((1.00 - 0.0) / 0.01)) + 1, endpoint=True)
TP, FP, DROPPED = 1, 0, 2


@kernel()
def _iou(a: np.ndarray, b: np.ndarray, crowd: bool) -> float:
    """IoU of detection ``a`` and ground truth ``b``; of a crowd region: the share of ``a`` inside ``b``."""
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    area_a = (a[2] - a[0]) * (a[3] - a[1])
    union = area_a if crowd else area_a + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


@kernel()
def _match_darknet(ious: np.ndarray, d: int, g0: int, gt_ignored: np.ndarray, thresholds: np.ndarray,
                   taken: np.ndarray, flags: np.ndarray) -> None:
    """Darknet / VOC: the detection's best-IoU truth, a TP where it clears a threshold and is still free."""
    best = 0
    for k in range(1, ious.shape[0]):
        if ious[k] > ious[best]:
            best = k
    g = g0 + best
    for t in range(thresholds.shape[0]):
        if ious[best] > thresholds[t]:
            if gt_ignored[g]:
                flags[t, d] = DROPPED
            elif not taken[t, g]:
                taken[t, g] = True
                flags[t, d] = TP


@kernel()
def _match_coco(ious: np.ndarray, d: int, g0: int, gt_ignored: np.ndarray, thresholds: np.ndarray,
                taken: np.ndarray, flags: np.ndarray) -> None:
    """COCO: per threshold, the best free truth, preferring regular over ignored truth (pycocotools' loop)."""
    g1 = g0 + ious.shape[0]
    for t in range(thresholds.shape[0]):
        iou = min(thresholds[t], 1 - 1e-10)
        m = -1
        for g in range(g0, g1):
            if taken[t, g] and not gt_ignored[g]:
                continue
            if m > -1 and not gt_ignored[m] and gt_ignored[g]:
                break
            if ious[g - g0] < iou:
                continue
            iou = ious[g - g0]
            m = g
        if m > -1:
            taken[t, m] = True
            flags[t, d] = DROPPED if gt_ignored[m] else TP


@kernel()
def _match_kernel(det_boxes: np.ndarray, det_image: np.ndarray, gt_boxes: np.ndarray, gt_ignored: np.ndarray,
                  gt_start: np.ndarray, gt_end: np.ndarray, thresholds: np.ndarray, coco: bool) -> np.ndarray:
    """Flags (T, N) of detections sorted by (image, score desc); ground truth sorted by image (ignored last)."""
    n, t_count = det_boxes.shape[0], thresholds.shape[0]
    flags = np.full((t_count, n), FP, np.int8)
    taken = np.zeros((t_count, gt_boxes.shape[0]), np.bool_)
    for d in range(n):
        img = det_image[d]
        g0, g1 = gt_start[img], gt_end[img]
        if g1 == g0:
            continue  # false positive at every threshold
        ious = np.empty(g1 - g0)
        for g in range(g0, g1):
            ious[g - g0] = _iou(det_boxes[d], gt_boxes[g], coco and gt_ignored[g])
        if coco:
            _match_coco(ious, d, g0, gt_ignored, thresholds, taken, flags)
        else:
            _match_darknet(ious, d, g0, gt_ignored, thresholds, taken, flags)
    return flags


@dataclass
class Curve:
    """One class at one IoU threshold: detection scores best first, their TP flags, the ground-truth count, and
    the image (index into the lists given to :func:`match`) of each detection, which the bootstrap of
    ``fusion_eval.bootstrap`` reweights."""

    scores: np.ndarray
    tp: np.ndarray
    n_truth: int
    image: np.ndarray

    def recall_precision(self) -> tuple[np.ndarray, np.ndarray]:
        """Cumulative recall and precision after each detection."""
        ctp = np.cumsum(self.tp)
        cfp = np.cumsum(~self.tp)
        return ctp / max(self.n_truth, 1), ctp / np.maximum(ctp + cfp, 1)


def match(detections: Sequence[np.ndarray], truths: Sequence[np.ndarray], cls: int,
          iou_thresholds: Sequence[float] = (0.5,), matching: str = "darknet", max_dets: int | None = None,
          ignored: Sequence[np.ndarray] | None = None) -> list[Curve]:
    """The precision-recall data of class ``cls`` at each IoU threshold (see the module docstring)."""
    det_boxes, det_scores, det_image = [], [], []
    gt_boxes, gt_ign, gt_start, gt_end = [], [], [], []
    count = 0
    for i, (det, gt) in enumerate(zip(detections, truths, strict=True)):
        d = det[det[:, 5] == cls] if len(det) else np.zeros((0, 6))
        order = np.argsort(-d[:, 4], kind="mergesort")
        if max_dets is not None:
            order = order[:max_dets]
        det_boxes.append(d[order, :4])
        det_scores.append(d[order, 4])
        det_image.append(np.full(len(order), i, np.int64))
        keep = gt[:, 0] == cls if len(gt) else np.zeros(0, bool)
        g = gt[keep, 1:5]
        ign = ignored[i][keep].astype(bool) if ignored is not None and len(gt) else np.zeros(len(g), bool)
        if matching == "coco":  # pycocotools puts ignored ground truth last (stable)
            o = np.argsort(ign, kind="mergesort")
            g, ign = g[o], ign[o]
        gt_boxes.append(g)
        gt_ign.append(ign)
        gt_start.append(count)
        count += len(g)
        gt_end.append(count)
    boxes = np.concatenate(det_boxes).astype(np.float64) if det_boxes else np.zeros((0, 4))
    scores = np.concatenate(det_scores) if det_scores else np.zeros(0)
    image = np.concatenate(det_image) if det_image else np.zeros(0, np.int64)
    gts = np.concatenate(gt_boxes).astype(np.float64) if gt_boxes else np.zeros((0, 4))
    ign = np.concatenate(gt_ign) if gt_ign else np.zeros(0, bool)
    flags = _match_kernel(boxes.reshape(-1, 4), image, gts.reshape(-1, 4), ign, np.asarray(gt_start, np.int64),
                          np.asarray(gt_end, np.int64), np.asarray(iou_thresholds, np.float64), matching == "coco")
    n_truth = int((~ign).sum())
    order = np.argsort(-scores, kind="mergesort")  # images in order, then score: pycocotools' global order
    curves = []
    for f in flags:
        f = f[order]
        kept = f != DROPPED
        curves.append(Curve(scores[order][kept], f[kept] == TP, n_truth, image[order][kept]))
    return curves


def all_point_ap(recall: np.ndarray, precision: np.ndarray) -> float:
    """Area under the monotone envelope of a precision-recall curve (darknet, VOC 2010+)."""
    r = np.concatenate([[0.0], recall, [1.0]])
    p = np.concatenate([[0.0], precision, [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]
    step = np.nonzero(r[1:] != r[:-1])[0]
    return float(((r[step + 1] - r[step]) * p[step + 1]).sum())


def voc11_ap(recall: np.ndarray, precision: np.ndarray) -> float:
    """VOC 2007's 11-point AP: the mean over t = 0, 0.1, ..., 1 of the best precision at recall >= t.

    The points are exact tenths (``k / 10``): a recall of exactly 0.3 counts at t = 0.3. (VOC's own code and
    py-faster-rcnn step with ``arange(0, 1.1, 0.1)``, whose 0.30000000000000004 misses it.)
    """
    return float(np.mean([precision[recall >= t].max() if (recall >= t).any() else 0.0
                          for t in np.arange(11) / 10]))


def coco101_ap(curve: Curve) -> float:
    """pycocotools' AP of one class at one threshold (``accumulate``'s arithmetic, step by step)."""
    tp = np.cumsum(curve.tp).astype(float)
    fp = np.cumsum(~curve.tp).astype(float)
    rc = tp / curve.n_truth
    pr = tp / (fp + tp + np.spacing(1))
    pr = np.maximum.accumulate(pr[::-1])[::-1] if len(pr) else pr
    inds = np.searchsorted(rc, COCO_RECALLS, side="left")
    q = np.zeros(len(COCO_RECALLS))
    ok = inds < len(pr)
    q[ok] = pr[inds[ok]]
    return float(q.mean())


def _mean(values: list[float | None]) -> float | None:
    valid = [v for v in values if v is not None]
    return float(np.mean(valid)) if valid else None


def match_class(detections: Sequence[np.ndarray], truths: Sequence[np.ndarray],
                iou_threshold: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Darknet matching of one class given as (N, 5) ``x0, y0, x1, y1, score`` and (M, 4) boxes per image.

    Returns the scores best first, their TP flags and the ground-truth count.
    """
    dets = [np.concatenate([d, np.zeros((len(d), 1))], 1) if len(d) else np.zeros((0, 6)) for d in detections]
    gts = [np.concatenate([np.zeros((len(g), 1)), g], 1) if len(g) else np.zeros((0, 5)) for g in truths]
    c = match(dets, gts, 0, (iou_threshold,))[0]
    return c.scores, c.tp, c.n_truth


def mean_ap(detections: Sequence[np.ndarray], truths: Sequence[np.ndarray], num_classes: int,
            iou_threshold: float = 0.5) -> tuple[float, list[float | None]]:
    """Darknet's mAP (all-point, darknet matching) and the per-class AP (None without ground truth)."""
    aps: list[float | None] = []
    for c in range(num_classes):
        curve = match(detections, truths, c, (iou_threshold,))[0]
        if curve.n_truth == 0:
            aps.append(None)
            continue
        aps.append(all_point_ap(*curve.recall_precision()) if len(curve.tp) else 0.0)
    m = _mean(aps)
    return (m if m is not None else 0.0), aps


def summary(detections: Sequence[np.ndarray], truths: Sequence[np.ndarray], num_classes: int,
            iou: float = 0.5, ignored: Sequence[np.ndarray] | None = None) -> dict:
    """Every number of a report: darknet AP (all-point) and VOC 11-point at ``iou``; COCO AP at ``iou``,
    0.75 and 0.5:0.95; per class; and the counts."""
    per_class: list[dict[str, Any]] = []
    for c in range(num_classes):
        dk = match(detections, truths, c, (iou,), "darknet", None, ignored)[0]
        thresholds = sorted({float(iou), *COCO_IOUS.tolist()})
        coco = match(detections, truths, c, thresholds, "coco", 100, ignored)
        by_t = dict(zip(thresholds, coco, strict=True))
        has = dk.n_truth > 0
        rec, prec = dk.recall_precision()
        entry = {
            "class": c, "ground_truth": dk.n_truth, "detections": len(dk.tp), "true_positives": int(dk.tp.sum()),
            "ap_darknet": (all_point_ap(rec, prec) if len(dk.tp) else 0.0) if has else None,
            "ap_voc11": (voc11_ap(rec, prec) if len(dk.tp) else 0.0) if has else None,
            "ap_coco": coco101_ap(by_t[float(iou)]) if has else None,
            "ap75_coco": coco101_ap(by_t[float(COCO_IOUS[5])]) if has else None,
            "ap_coco_50_95": float(np.mean([coco101_ap(by_t[float(t)]) for t in COCO_IOUS])) if has else None,
            "recall": float(rec[-1]) if has and len(rec) else (0.0 if has else None),
        }
        per_class.append(entry)
    keys = ("ap_darknet", "ap_voc11", "ap_coco", "ap75_coco", "ap_coco_50_95")
    out: dict[str, Any] = {f"m{k}": _mean([p[k] for p in per_class]) for k in keys}
    out.update(images=len(truths), ground_truth=sum(p["ground_truth"] for p in per_class),
               detections=sum(p["detections"] for p in per_class), per_class=per_class)
    return out
