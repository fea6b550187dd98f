"""A confidence interval for each Table III cell: a stratified bootstrap over the test images.

The cell is darknet's all-point mAP (``map_darknet``). A replicate draws,
within each subset, as many images as the subset has, with replacement:
image i is drawn w_i times. Darknet matching is greedy per image (a detection
competes only for the ground truth of its own image), so no detection's TP /
FP flag changes under resampling, nor the global order of the detections
(best score first): a replicate only reweights the images. For one class:

- recall after detection k: the weighted TPs up to k over sum_i w_i n_i
  (n_i: the image's ground-truth boxes of the class);
- precision after k: the weighted TPs over the weighted detections up to k;
- AP: the area under the monotone precision envelope, as
  ``fusion_train.metrics.all_point_ap``.

That is the AP of the image list in which image i is repeated w_i times (the
tests check it against ``mean_ap`` on such lists). Only a true positive
widens the recall, and the envelope at a true positive is the best precision
at a true positive at or after it, so a replicate needs its weighted counts
at the true positives only: the TPs as a cumulative sum of their images'
weights, and the FPs ranked before each TP either as one matrix product
(replicates x images) @ (images x TPs) of per-image counts, or as a
cumulative sum of the FPs' image weights read at each TP, whichever touches
fewer numbers for the class (images x TPs against FPs): the table for a test
split of a few hundred images, the sum for thousands of images with many
true positives, whose table would not fit in memory. 288 images in 4 subsets
with 300 detections each, 1000 replicates, took 0.2 s with one target per
image and 1.0 s with ten (two classes) on two busy CPU cores, where the
cumulative sums over every detection took 14 s for the same intervals.

Each row reweights the one curve of all images, the images outside the row
weighted 0 (their removal leaves the order of the others, so the row's own
curve, unchanged). The counts take (images x TPs) floats per class.

mAP is the mean over the classes with ground truth in the replicate; a
replicate without any ground truth of the row is left out. One draw of
weights per replicate serves every row (a pooled row such as SUM keeps its
subsets' image counts) and, with the same seed and the same test images in
the same order, every model: the models' intervals are paired. The interval
is the ``(1 - level) / 2`` and ``(1 + level) / 2`` percentiles of the
replicates' mAP.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from fusion_train.metrics import Curve, match

from fusion_data.errors import ConfigError

#: The bootstrap of ``fusion eval`` unless told otherwise.
REPLICATES, LEVEL, SEED = 1000, 0.95, 0
#: Bytes of one (replicates x columns) array of a chunk of replicates.
_CHUNK_BYTES = 16 * 2**20


@dataclass(frozen=True)
class ClassCounts:
    """One class's darknet curve over all images, reduced to what a replicate needs.

    Attributes:
        tp_image: (m,) the image of each true positive, in the curve's order.
        truth: (images,) per image, its ground-truth boxes of the class.
        fp_image: (f,) the image of each false positive, in the curve's order.
        fp_count: (m,) the false positives ranked before each true positive.
        fp_before: (images, m) per image, its false positives ranked before each true positive; None where
            that table would hold more numbers than there are false positives (then the FPs are summed).
    """

    tp_image: np.ndarray
    truth: np.ndarray
    fp_image: np.ndarray
    fp_count: np.ndarray
    fp_before: np.ndarray | None

    def weighted_fp(self, weights: np.ndarray) -> np.ndarray:
        """(replicates, m) the weighted false positives ranked before each true positive."""
        if self.fp_before is not None:
            return weights @ self.fp_before
        summed = np.zeros((len(weights), len(self.fp_image) + 1))
        np.cumsum(weights[:, self.fp_image], axis=1, out=summed[:, 1:])
        return summed[:, self.fp_count]


def class_counts(curve: Curve, truth: np.ndarray, table: bool | None = None) -> ClassCounts:
    """The counts of one class from its darknet curve and its ground-truth boxes per image; ``table`` forces
    the per-image table on or off (None: the cheaper, see the module docstring)."""
    tp = curve.tp.astype(bool)
    fp_count = np.cumsum(~tp)[tp]
    if table is None:
        table = len(truth) * int(tp.sum()) <= int((~tp).sum())
    fp_before = None
    if table:
        tps_before = np.cumsum(tp)[~tp]  # an FP after s TPs ranks before TP s, s + 1, ...
        grid = np.zeros((len(truth), int(tp.sum()) + 1))
        np.add.at(grid, (curve.image[~tp], tps_before), 1.0)
        fp_before = np.cumsum(grid, axis=1)[:, :-1]
    return ClassCounts(curve.image[tp], truth.astype(float), curve.image[~tp], fp_count, fp_before)


def all_class_counts(dets: Sequence[np.ndarray], truths: Sequence[np.ndarray], n_classes: int,
                     iou: float = 0.5, table: bool | None = None) -> list[ClassCounts]:
    """The counts of every class over all the images (darknet matching at ``iou``); the inputs as
    :func:`row_intervals`', ``table`` as :func:`class_counts`'."""
    dets = [d[:, :6] for d in dets]
    return [class_counts(match(dets, truths, c, (iou,))[0],
                         np.array([int((t[:, 0] == c).sum()) if len(t) else 0 for t in truths]), table)
            for c in range(n_classes)]


def weighted_ap(counts: ClassCounts, weights: np.ndarray) -> np.ndarray:
    """All-point AP of one class per replicate (a row of ``weights``, (replicates, images)); NaN where the
    replicate holds none of the class's ground truth."""
    n_truth = weights @ counts.truth
    step = weights[:, counts.tp_image]  # each TP widens the recall by its image's weight / n_truth
    ctp = np.cumsum(step, axis=1)
    precision = ctp / np.maximum(ctp + counts.weighted_fp(weights), np.finfo(float).tiny)
    envelope = np.maximum.accumulate(precision[:, ::-1], axis=1)[:, ::-1]
    return np.divide((step * envelope).sum(axis=1), n_truth, out=np.full(len(weights), np.nan), where=n_truth > 0)


def weighted_map(classes: Sequence[ClassCounts], weights: np.ndarray) -> np.ndarray:
    """mAP per replicate: the mean AP of the classes with ground truth in it (NaN where none has any)."""
    aps = np.stack([weighted_ap(c, weights) for c in classes]) if classes else np.full((1, len(weights)), np.nan)
    has = ~np.isnan(aps)
    n = has.sum(axis=0)
    return np.divide(np.where(has, aps, 0.0).sum(axis=0), n, out=np.full(len(weights), np.nan), where=n > 0)


def resample_weights(strata: np.ndarray, replicates: int, seed: int) -> np.ndarray:
    """(replicates, images) draw counts: per replicate, each stratum's images drawn with replacement as many
    times as the stratum has images (strata in sorted order, so the draws depend only on seed and labels)."""
    rng = np.random.default_rng(seed)
    strata = np.asarray(strata)
    weights = np.zeros((replicates, len(strata)))
    for s in sorted(set(strata.tolist())):
        idx = np.nonzero(strata == s)[0]
        draws = rng.integers(0, len(idx), size=(replicates, len(idx))) + len(idx) * np.arange(replicates)[:, None]
        weights[:, idx] = np.bincount(draws.ravel(), minlength=replicates * len(idx)).reshape(replicates, len(idx))
    return weights


def percentile_interval(values: np.ndarray, level: float) -> tuple[float, float] | None:
    """The central ``level`` percentile interval of the defined (not NaN) values; None when there are none."""
    kept = values[~np.isnan(values)]
    if not len(kept):
        return None
    low, high = np.percentile(kept, [50 * (1 - level), 50 * (1 + level)])
    return float(low), float(high)


def row_intervals(dets: Sequence[np.ndarray], truths: Sequence[np.ndarray], subset_of: np.ndarray,
                  rows: Mapping[str, Sequence[str]], n_classes: int, iou: float = 0.5, replicates: int = REPLICATES,
                  seed: int = SEED, level: float = LEVEL) -> dict[str, tuple[float, float] | None]:
    """The interval of each row's darknet mAP (None for a row without ground truth).

    Args:
        dets: per image, (N, >= 6) detections ``x0, y0, x1, y1, score, class, ...``.
        truths: per image, (M, 5) ground truth ``class, x0, y0, x1, y1``.
        subset_of: per image, its subset: the strata of the resampling.
        rows: row name -> the subsets it pools (``fusion_eval.rows.rows_for``).

    Raises:
        ConfigError: fewer than one replicate, or a level outside (0, 1).
    """
    if replicates < 1 or not 0 < level < 1:
        raise ConfigError(f"bootstrap of {replicates} replicates at level {level:g}: need at least one replicate "
                          "and a level between 0 and 1")
    classes = all_class_counts(dets, truths, n_classes, iou)
    weights = resample_weights(subset_of, replicates, seed)
    masks = {name: np.isin(subset_of, list(subsets)) for name, subsets in rows.items()}
    maps = {name: np.empty(replicates) for name in rows}
    columns = max([len(truths), *(len(c.tp_image) + (0 if c.fp_before is not None else len(c.fp_image))
                                  for c in classes)])
    chunk = max(1, _CHUNK_BYTES // (8 * columns))
    for start in range(0, replicates, chunk):
        w = weights[start:start + chunk]
        for name, mask in masks.items():
            maps[name][start:start + chunk] = weighted_map(classes, w * mask)
    return {name: percentile_interval(values, level) for name, values in maps.items()}
