"""How a model's boxes fit the target, per test recording: the diagnosis behind a low row of Table III.

A row of the test split is a few flights of alike frames, so a model wins or
loses whole flights: a box drawn too narrow or too high in one flight sinks
its subset's AP-50 though every frame "finds" the target. For each truth box
of an evaluation folder (what ``fusion eval`` writes: ground_truth.coco.json
and detections.coco.json), the match is the highest-scoring detection of its
class that overlaps it by IoU > 0.1; per recording (and per subset) the
table gives the matches' median width and height over the truth's, the
median centre offset in truth widths and heights (negative: left, up), the
share of matches at IoU > 0.5, and the truths without a match.

    python experiments/box_fit.py runs/demo/eval/fused [runs/demo/eval/xyz ...]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any, NamedTuple

from fusion_data.errors import FusionError, InputError

#: Overlap a detection needs to count as finding the truth box (the looser test of Table III's IoU sweep).
FOUND_IOU = 0.1
COLUMNS = ("w ratio", "h ratio", "dx", "dy", "IoU > 0.5")


class Match(NamedTuple):
    """One truth box and the detection matched to it, in the truth's units."""

    w_ratio: float
    h_ratio: float
    dx: float
    dy: float
    iou: float


def iou(a: list[float], b: list[float]) -> float:
    """IoU of two COCO boxes ``[x, y, w, h]``."""
    iw = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0


def matches(folder: Path) -> dict[str, tuple[list[Match], int]]:
    """Per recording of ``folder``'s test images: the matches and the count of truths without one."""
    truth, detections = (_load(folder / name) for name in ("ground_truth.coco.json", "detections.coco.json"))
    recording = {im["id"]: im["sample_id"].rsplit("_", 1)[0] for im in truth["images"]}
    by_image: dict[int, list[dict]] = defaultdict(list)
    for det in detections:
        by_image[det["image_id"]].append(det)
    out: dict[str, tuple[list[Match], int]] = {}
    for ann in truth["annotations"]:
        found, missed = out.get(recording[ann["image_id"]], ([], 0))
        g = ann["bbox"]
        cands = [d for d in by_image[ann["image_id"]]
                 if d["category_id"] == ann["category_id"] and iou(g, d["bbox"]) > FOUND_IOU]
        if cands:
            p = max(cands, key=lambda d: d["score"])["bbox"]
            found.append(Match(p[2] / g[2], p[3] / g[3], (p[0] + p[2] / 2 - g[0] - g[2] / 2) / g[2],
                               (p[1] + p[3] / 2 - g[1] - g[3] / 2) / g[3], iou(g, p)))
        else:
            missed += 1
        out[recording[ann["image_id"]]] = (found, missed)
    return out


def _load(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise InputError(f"{path}: cannot read it ({err.strerror}); give an evaluation folder of fusion eval") from err
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: not JSON ({err})") from err


def fit_table(folder: Path) -> str:
    """The Markdown table of :func:`matches`, a row per recording and then per subset (recordings grouped by the
    name before ``-test``)."""
    rows = matches(folder)
    subsets: dict[str, tuple[list[Match], int]] = {}
    for name, (found, missed) in rows.items():
        subset = name.split("-test")[0].upper()
        f, m = subsets.get(subset, ([], 0))
        subsets[subset] = (f + found, m + missed)
    lines = [f"{folder}", "", "| recording | matched | missed | " + " | ".join(COLUMNS) + " |",
             "|---|---|---|" + "---|" * len(COLUMNS)]
    lines += [_row(name, *rows[name]) for name in sorted(rows)]
    lines += [_row(f"**{name}**", *subsets[name]) for name in sorted(subsets)]
    return "\n".join(lines)


def _row(name: str, found: list[Match], missed: int) -> str:
    if not found:
        return f"| {name} | 0 | {missed} |" + " - |" * len(COLUMNS)
    med = [statistics.median(getattr(m, f) for m in found) for f in ("w_ratio", "h_ratio", "dx", "dy")]
    share = sum(m.iou > 0.5 for m in found) / len(found)
    return (f"| {name} | {len(found)} | {missed} | {med[0]:.2f} | {med[1]:.2f} | {med[2]:+.2f} | {med[3]:+.2f} "
            f"| {share:.2f} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", type=Path, nargs="+", help="evaluation folders (fusion eval --out, or a demo's "
                        "eval/<modality>)")
    for folder in parser.parse_args().folders:
        print(fit_table(folder), end="\n\n")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except FusionError as e:
        print(f"box_fit: error: {e}", file=sys.stderr)
        sys.exit(2)
