"""Figures of an evaluation, drawn with OpenCV (no plotting library): precision-recall curves and examples."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from fusion_data.dataset.format import write_png

_COLOURS = [(40, 40, 220), (200, 120, 20), (30, 160, 30), (150, 40, 160), (20, 160, 200)]


def pr_curve_png(path: Path, curves: Sequence[tuple[str, np.ndarray, np.ndarray, float | None]], title: str,
                 size: tuple[int, int] = (560, 480)) -> None:
    """Precision (y) over recall (x), one line per (label, recall, precision, AP) on a white canvas."""
    w, h = size
    left, right, top, bottom = 60, 20, 40, 50
    img = np.full((h, w, 3), 255, np.uint8)
    pw, ph = w - left - right, h - top - bottom

    def px(r: float, p: float) -> tuple[int, int]:
        return round(left + r * pw), round(top + (1 - p) * ph)

    for t in np.linspace(0, 1, 6):
        cv2.line(img, px(t, 0), px(t, 1), (225, 225, 225), 1)
        cv2.line(img, px(0, t), px(1, t), (225, 225, 225), 1)
        cv2.putText(img, f"{t:.1f}", (px(t, 0)[0] - 12, h - bottom + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.putText(img, f"{t:.1f}", (left - 32, px(0, t)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.rectangle(img, px(0, 1), px(1, 0), (0, 0, 0), 1)
    cv2.putText(img, "recall", (left + pw // 2 - 20, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.putText(img, "precision", (4, top - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.putText(img, title, (left + 80, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    for k, (label, recall, precision, ap) in enumerate(curves):
        colour = _COLOURS[k % len(_COLOURS)]
        if len(recall):
            env = np.maximum.accumulate(precision[::-1])[::-1]
            pts = np.array([px(0, env[0])] + [px(r, p) for r, p in zip(recall, env, strict=True)], np.int32)
            cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
        text = f"{label}: AP {ap * 100:.2f}" if ap is not None else f"{label}: no ground truth"
        cv2.putText(img, text, (left + 10, top + ph - 14 - 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1)
    write_png(path, img)


def annotate(bgr: np.ndarray, truths: np.ndarray, detections: np.ndarray, classes: Sequence[str],
             threshold: float, caption: str) -> np.ndarray:
    """The image with ground truth (green) and detections above ``threshold`` (red, with score and sigmas).

    Boxes are in edge coordinates (the image's left edge at x = 0).
    """
    img = bgr.copy()
    for _cls, x0, y0, x1, y1 in truths:
        cv2.rectangle(img, (round(x0), round(y0)), (round(x1) - 1, round(y1) - 1),
                      (60, 220, 60), 1)
    for x0, y0, x1, y1, score, c, sx, sy, sw, sh in detections[detections[:, 4] >= threshold]:
        p0, p1 = (round(x0), round(y0)), (round(x1) - 1, round(y1) - 1)
        cv2.rectangle(img, p0, p1, (40, 40, 240), 1)
        label = f"{classes[int(c)]} {score:.2f} s={np.mean([sx, sy, sw, sh]):.2f}"
        cv2.putText(img, label, (p0[0], max(10, p0[1] - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (40, 40, 240), 1)
    cv2.rectangle(img, (0, 0), (img.shape[1] - 1, 16), (0, 0, 0), -1)
    cv2.putText(img, caption, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
    return img
