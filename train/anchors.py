"""Anchors from the training labels: k-means with the IoU distance (YOLOv2's ``1 - IoU(box, centroid)``).

Box sizes are first scaled as the letterbox scales them into the network
input, so the anchors are in input pixels like the config's.
"""

from __future__ import annotations

import numpy as np

from fusion_data.errors import InputError


def _shape_iou(wh: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    inter = np.minimum(wh[:, None], centroids[None]).prod(-1)
    return inter / (wh.prod(-1)[:, None] + centroids.prod(-1)[None] - inter)


def kmeans_anchors(wh: np.ndarray, k: int = 9, seed: int = 0, iterations: int = 300) -> np.ndarray:
    """``k`` anchors (w, h) minimising the mean ``1 - IoU`` of boxes to their nearest anchor, smallest first.

    k-means++ seeding on the IoU distance, then Lloyd iterations with the
    median of each cluster (robust to outlying box sizes) until no box changes
    cluster.

    Raises:
        InputError: fewer than ``k`` distinct box sizes.
    """
    wh = np.asarray(wh, np.float64).reshape(-1, 2)
    wh = wh[(wh > 0).all(1)]
    if len(np.unique(wh, axis=0)) < k:
        raise InputError(f"--anchors auto: {len(np.unique(wh, axis=0))} distinct box sizes in the training "
                         f"labels, at least {k} needed")
    rng = np.random.default_rng(seed)
    centroids = wh[[rng.integers(len(wh))]]
    while len(centroids) < k:
        d = 1 - _shape_iou(wh, centroids).max(1)
        centroids = np.vstack([centroids, wh[rng.choice(len(wh), p=d / d.sum())]])
    assign = np.full(len(wh), -1)
    for _ in range(iterations):
        new = _shape_iou(wh, centroids).argmax(1)
        if (new == assign).all():
            break
        assign = new
        for c in range(k):
            if (assign == c).any():
                centroids[c] = np.median(wh[assign == c], 0)
    return centroids[np.argsort(centroids.prod(1))]


def mean_best_iou(wh: np.ndarray, anchors: np.ndarray) -> float:
    """Mean over boxes of the IoU with their best anchor (how well the anchors fit)."""
    return float(_shape_iou(np.asarray(wh, np.float64).reshape(-1, 2), np.asarray(anchors, np.float64)).max(1).mean())
