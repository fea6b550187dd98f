"""``fusion bench eval``: how fast the metrics are, against pycocotools on the same data.

A synthetic evaluation (default 5,000 images with 20 detections each, 1-5
targets per image, one class): detections scattered around the targets
with noise, scores uniform. Timed: darknet's AP50 (all-point), COCO's AP50
(101 points, our matching), the whole report (:func:`fusion_train.metrics.summary`:
all-point, 11-point, COCO AP50, AP75, AP50:95), and pycocotools' evaluate +
accumulate for the same data; medians, and pycocotools' COCO AP50 beside
ours (they must be equal).
"""

from __future__ import annotations

import contextlib
import io
import statistics
import time
from dataclasses import dataclass

import numpy as np
from fusion_train.metrics import coco101_ap, match, mean_ap, summary

from fusion_data.bench import BenchReport
from fusion_data.errors import ConfigError


@dataclass
class MetricRow:
    """One timed computation."""

    what: str
    median_s: float
    value: float


def synthetic_case(images: int = 5000, per_image: int = 20, seed: int = 0) -> tuple[list, list]:
    """Detections (N, 6) and ground truth (M, 5) per image."""
    rng = np.random.default_rng(seed)
    dets, gts = [], []
    for _ in range(images):
        n = int(rng.integers(1, 6))
        xy = rng.uniform(0, 600, (n, 2))
        g = np.column_stack([np.zeros(n), xy, xy + rng.uniform(5, 100, (n, 2))])
        d = np.repeat(g[:, 1:5], per_image // n + 1, 0)[:per_image] + rng.normal(0, 4, (per_image, 4))
        d[:, 2:] = np.maximum(d[:, 2:], d[:, :2] + 1)
        dets.append(np.column_stack([d, rng.random(per_image), np.zeros(per_image)]))
        gts.append(g)
    return dets, gts


def _pycocotools(dets: list, gts: list) -> float:
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    anns = [{"id": k + 1, "image_id": i + 1, "category_id": 1, "bbox": [x0, y0, x1 - x0, y1 - y0],
             "area": (x1 - x0) * (y1 - y0), "iscrowd": 0}
            for k, (i, (c, x0, y0, x1, y1)) in enumerate((i, row) for i, g in enumerate(gts) for row in g.tolist())]
    res = [{"image_id": i + 1, "category_id": 1, "bbox": [x0, y0, x1 - x0, y1 - y0], "score": s}
           for i, d in enumerate(dets) for x0, y0, x1, y1, s, _ in d.tolist()]
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = {"images": [{"id": i + 1} for i in range(len(gts))], "annotations": anns,
                      "categories": [{"id": 1, "name": "target"}]}
        gt.createIndex()
        e = COCOeval(gt, gt.loadRes(res), "bbox")
        e.evaluate()
        e.accumulate()
    p = e.eval["precision"][0, :, 0, 0, 2]
    return float(p[p > -1].mean())


def run_metric_bench(images: int = 5000, per_image: int = 20, repeats: int = 3,
                     reference: bool = True) -> list[MetricRow]:
    """The timings (medians of ``repeats``; pycocotools once, it takes seconds)."""
    dets, gts = synthetic_case(images, per_image)
    mean_ap(dets[:2], gts[:2], 1)  # compile the matching kernel outside the timings
    rows = []
    for what, fn in (("darknet AP50 (all-point)", lambda: mean_ap(dets, gts, 1)[0]),
                     ("COCO AP50 (101 points)", lambda: coco101_ap(match(dets, gts, 0, (0.5,), "coco", 100)[0])),
                     ("full report (5 metrics, 11 thresholds)", lambda: summary(dets, gts, 1)["map_coco"])):
        times, value = [], 0.0
        for _ in range(repeats):
            t = time.perf_counter()
            value = fn()
            times.append(time.perf_counter() - t)
        rows.append(MetricRow(what, statistics.median(times), float(value)))
    if reference:
        t = time.perf_counter()
        value = _pycocotools(dets, gts)
        rows.append(MetricRow("pycocotools evaluate + accumulate", time.perf_counter() - t, value))
    return rows


def format_metric_table(rows: list[MetricRow]) -> str:
    """Markdown table with each row's speed-up over pycocotools."""
    ref = next((r for r in rows if r.what.startswith("pycocotools")), None)
    lines = ["| computation | median s | AP | vs pycocotools |", "|---|---|---|---|"]
    for r in rows:
        ratio = f"{ref.median_s / r.median_s:.0f}x" if ref is not None and r is not ref else "-"
        lines.append(f"| {r.what} | {r.median_s:.3f} | {r.value:.6f} | {ratio} |")
    return "\n".join(lines)


def metric_report(images: int = 5000, per_image: int = 20, repeats: int = 3) -> BenchReport:
    """``fusion bench eval``: :func:`run_metric_bench` with pycocotools as the reference.

    Raises:
        ConfigError: pycocotools is not installed.
    """
    try:
        import pycocotools  # noqa: F401 - only whether it is there
    except ImportError as err:
        raise ConfigError("bench eval compares with pycocotools: pip install pycocotools") from err
    rows = run_metric_bench(images, per_image, repeats)
    return BenchReport({"images": images, "per_image": per_image, "repeats": repeats}, rows, [
        f"{images} images, {per_image} detections each, one class; median of {repeats} (pycocotools once)",
        format_metric_table(rows)])
