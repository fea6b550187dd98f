"""Validation mAP-50 as darknet's ``detector map`` computes it (pure numpy; no torch).

Per class: the detections of all images sorted by score, best first. A
detection is a true positive if the ground truth of its class with which it
has the highest IoU (continuous, no +1 pixel) has IoU > the threshold and has
not been taken by a better detection; otherwise it is a false positive. AP is
the area under the all-point interpolated precision-recall curve (the
precision made monotone from the right); mAP is the mean over the classes that
have ground truth.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of (N, 4) and (M, 4) corner boxes."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(-1)
    area_a = np.clip(a[:, 2:] - a[:, :2], 0, None).prod(-1)
    area_b = np.clip(b[:, 2:] - b[:, :2], 0, None).prod(-1)
    return inter / np.maximum(area_a[:, None] + area_b[None] - inter, 1e-12)


def all_point_ap(recall: np.ndarray, precision: np.ndarray) -> float:
    """Area under the monotone envelope of a precision-recall curve (VOC 2010+ / darknet)."""
    r = np.concatenate([[0.0], recall, [1.0]])
    p = np.concatenate([[0.0], precision, [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]
    step = np.nonzero(r[1:] != r[:-1])[0]
    return float(((r[step + 1] - r[step]) * p[step + 1]).sum())


def match_class(detections: Sequence[np.ndarray], truths: Sequence[np.ndarray],
                iou_threshold: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Scores and TP flags of one class's detections over all images, and its ground-truth count.

    Args:
        detections: per image, (N, 5) ``x0, y0, x1, y1, score``.
        truths: per image, (M, 4) corner boxes.
    """
    scores, best_of = [], []
    n_truth = 0
    for det, gt in zip(detections, truths):
        n_truth += len(gt)
        if not len(det):
            continue
        scores.append(det[:, 4])
        if len(gt):
            iou = iou_matrix(det[:, :4], gt)
            best = iou.argmax(1)
            ok = iou[np.arange(len(det)), best] > iou_threshold
            best_of.append(np.where(ok, best + n_truth - len(gt), -1))
        else:
            best_of.append(np.full(len(det), -1))
    if not scores:
        return np.zeros(0), np.zeros(0, bool), n_truth
    scores = np.concatenate(scores)
    best_of = np.concatenate(best_of)
    order = np.argsort(-scores, kind="stable")
    taken = np.zeros(n_truth, bool)
    tp = np.zeros(len(order), bool)
    for rank, d in enumerate(order):
        t = best_of[d]
        if t >= 0 and not taken[t]:
            taken[t] = True
            tp[rank] = True
    return scores[order], tp, n_truth


def mean_ap(detections: Sequence[np.ndarray], truths: Sequence[np.ndarray], num_classes: int,
            iou_threshold: float = 0.5) -> tuple[float, list[float | None]]:
    """Darknet mAP and per-class AP (None for a class without ground truth).

    Args:
        detections: per image, (N, 6) ``x0, y0, x1, y1, score, class``.
        truths: per image, (M, 5) ``class, x0, y0, x1, y1``.
    """
    aps: list[float | None] = []
    for c in range(num_classes):
        det_c = [d[d[:, 5] == c, :5] for d in detections]
        gt_c = [g[g[:, 0] == c, 1:5] for g in truths]
        _, tp, n_truth = match_class(det_c, gt_c, iou_threshold)
        if n_truth == 0:
            aps.append(None)
            continue
        ctp = np.cumsum(tp)
        recall = ctp / n_truth
        precision = ctp / np.arange(1, len(tp) + 1)
        aps.append(all_point_ap(recall, precision) if len(tp) else 0.0)
    valid = [a for a in aps if a is not None]
    return (float(np.mean(valid)) if valid else 0.0), aps
