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


def kmeans_anchors(wh: np.ndarray, k: int = 9, seed: int = 0, iterations: int = 300,
                   restarts: int = 5) -> np.ndarray:
    """``k`` anchors (w, h) maximising the mean IoU of boxes with their nearest anchor, smallest first.

    k-means++ seeding (probability proportional to the squared distance
    ``(1 - IoU)^2``), then Lloyd iterations with the median of each cluster
    (robust to outlying box sizes) until no box changes cluster; the best of
    ``restarts`` seeded runs by mean best IoU.

    Raises:
        InputError: fewer than ``k`` distinct box sizes.
    """
    wh = np.asarray(wh, np.float64).reshape(-1, 2)
    wh = wh[(wh > 0).all(1)]
    distinct = len(np.unique(wh, axis=0))
    if distinct < k:
        raise InputError(f"--anchors auto: {distinct} distinct box sizes in the training labels, at least {k} "
                         f"needed")
    rng = np.random.default_rng(seed)
    runs = [_lloyd(wh, _seed_centroids(wh, k, rng), iterations) for _ in range(restarts)]
    best = max(runs, key=lambda c: mean_best_iou(wh, c))
    return best[np.argsort(best.prod(1))]


def _seed_centroids(wh: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    centroids = wh[[rng.integers(len(wh))]]
    while len(centroids) < k:
        d2 = (1 - _shape_iou(wh, centroids).max(1)) ** 2
        total = d2.sum()
        pick = rng.choice(len(wh), p=d2 / total) if total > 0 else rng.integers(len(wh))
        centroids = np.vstack([centroids, wh[pick]])
    return centroids


def _lloyd(wh: np.ndarray, centroids: np.ndarray, iterations: int) -> np.ndarray:
    centroids = centroids.copy()
    assign = np.full(len(wh), -1)
    for _ in range(iterations):
        new = _shape_iou(wh, centroids).argmax(1)
        if (new == assign).all():
            break
        assign = new
        for c in range(len(centroids)):
            if (assign == c).any():
                centroids[c] = np.median(wh[assign == c], 0)
    return centroids


def mean_best_iou(wh: np.ndarray, anchors: np.ndarray) -> float:
    """Mean over boxes of the IoU with their best anchor (how well the anchors fit)."""
    return float(_shape_iou(np.asarray(wh, np.float64).reshape(-1, 2), np.asarray(anchors, np.float64)).max(1).mean())


def size_span(anchors: np.ndarray) -> float:
    """Largest over smallest anchor size (the square root of the area): how many scales the anchors cover."""
    sizes = np.sqrt(np.asarray(anchors, np.float64).reshape(-1, 2).prod(1))
    return float(sizes.max() / sizes.min())
