"""What is in a dataset (``fusion inspect``): counts, boxes, LiDAR coverage, and a preview mosaic."""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path

import cv2
import numpy as np

from fusion_data.dataset.format import SPLITS, write_png
from fusion_data.dataset.reader import Dataset, SampleRow
from fusion_data.errors import InputError
from fusion_data.files import check_out_file, os_error_cause
from fusion_data.subsets import SUBSETS

BOX_WIDTH_BINS = (0, 10, 20, 40, 80, 160, 10_000)


@dataclass
class InspectReport:
    """The numbers ``fusion inspect`` prints."""

    root: Path
    samples: int
    counts: dict[str, dict[str, int]]
    boxes_per_sample: dict[str, int]
    box_widths: dict[str, int]
    xyz_coverage: float  # mean fraction of pixels with XYZ
    boxes_with_lidar: float | None  # fraction of boxes with an XYZ pixel inside (checked samples); None: no boxes
    checked: int  # samples whose XYZ was opened for the box check
    notes: list[str] = field(default_factory=list)

    def text(self) -> str:
        lines = [f"{self.root}: {self.samples} samples", "", "subset  " + "".join(f"{s:>8}" for s in SPLITS)]
        for sub in SUBSETS:
            lines.append(f"{sub:<8}" + "".join(f"{self.counts[sub][s]:>8}" for s in SPLITS))
        lines.append("")
        lines.append("boxes per sample: " + ", ".join(f"{k}: {v}" for k, v in self.boxes_per_sample.items()))
        lines.append("box width (px):   " + ", ".join(f"{k}: {v}" for k, v in self.box_widths.items()))
        if self.boxes_with_lidar is None:
            in_boxes = "no labelled boxes to check for LiDAR pixels"
        else:
            in_boxes = (f"{100 * self.boxes_with_lidar:.1f} % of boxes hold LiDAR pixels "
                        f"(over {self.checked} samples)")
        lines.append(f"LiDAR coverage:   {100 * self.xyz_coverage:.1f} % of pixels have XYZ; {in_boxes}")
        lines += self.notes
        return "\n".join(lines)


def inspect_dataset(ds: Dataset, max_checked: int = 400) -> InspectReport:
    """Counts and coverage of ``ds``; the LiDAR-in-box check opens at most ``max_checked`` labelled samples."""
    counts: dict[str, dict[str, int]] = {sub: {s: 0 for s in SPLITS} for sub in SUBSETS}
    per_sample: dict[str, int] = {"0": 0, "1": 0, "2": 0, "3+": 0}
    widths = {f"{a}-{b}" if b < 10_000 else f"{a}+": 0 for a, b in pairwise(BOX_WIDTH_BINS)}
    labels = list(widths)
    coverage = []
    labelled: list[SampleRow] = []
    for row in ds.rows:
        counts.setdefault(row.subset, {s: 0 for s in SPLITS})[row.split] += 1
        per_sample["3+" if row.n_boxes >= 3 else str(row.n_boxes)] += 1
        coverage.append(row.xyz_pixels / (ds.width * ds.height))
        if row.n_boxes:
            labelled.append(row)
        for b in ds.boxes(row) if row.n_boxes else []:
            i = int(np.searchsorted(BOX_WIDTH_BINS, b.width, side="right")) - 1
            widths[labels[min(max(i, 0), len(labels) - 1)]] += 1
    step = max(len(labelled) // max_checked, 1)
    checked = labelled[::step][:max_checked]
    with_lidar = total = 0
    for row in checked:
        s = ds.load(row)
        for b in s.boxes:
            x0, y0 = max(int(np.floor(b.x0 + 0.5)), 0), max(int(np.floor(b.y0 + 0.5)), 0)
            x1, y1 = int(np.ceil(b.x1 + 0.5)), int(np.ceil(b.y1 + 0.5))
            total += 1
            with_lidar += bool(s.valid[y0:y1, x0:x1].any())
    notes = []
    if not ds.rows:
        notes.append("the dataset has no samples")
    return InspectReport(ds.root, len(ds.rows), counts, per_sample, widths,
                         float(np.mean(coverage)) if coverage else 0.0, with_lidar / total if total else None,
                         len(checked), notes)


def colourise_xyz(xyz: np.ndarray, valid: np.ndarray, max_range: float = 30.0) -> np.ndarray:
    """A BGR picture of an XYZ image: range as a colour map, black where there is no LiDAR data."""
    rng = np.linalg.norm(xyz, axis=2)
    v = np.clip(255 * (1 - rng / max_range), 0, 255).astype(np.uint8)
    out = cv2.applyColorMap(v, cv2.COLORMAP_TURBO)
    out[~valid] = 0
    return out


def preview(ds: Dataset, path: Path, per_subset: int = 3, scale: float = 0.5) -> Path:
    """A mosaic: for a few samples of each subset, the RGB image and the colourised XYZ, both with the boxes.

    Written atomically: a failed write keeps an earlier preview at ``path``.

    Raises:
        StateError: ``path`` is a folder, or its folder cannot be written (checked before any work).
        InputError: a sample is damaged, or the file cannot be written (a full disk).
    """
    path = check_out_file(path, "preview file")
    tiles = []
    for sub in SUBSETS:
        rows = [r for r in ds.rows if r.subset == sub]
        if not rows:
            continue
        # prefer samples with boxes, spread over the recording
        ranked = sorted(rows, key=lambda r: -r.n_boxes)[: max(len(rows) // 2, per_subset)]
        ranked.sort(key=lambda r: (r.source, r.stamp_ns))
        pick = ranked[:: max(len(ranked) // per_subset, 1)][:per_subset]
        for row in pick:
            s = ds.load(row)
            a, b = s.bgr.copy(), colourise_xyz(s.xyz, s.valid)
            for img in (a, b):
                for box in s.boxes:
                    cv2.rectangle(img, (round(box.x0), round(box.y0)), (round(box.x1), round(box.y1)), (0, 255, 0), 1)
            pair = np.hstack([a, b])
            cv2.putText(pair, f"{sub} {row.id}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
            tiles.append(cv2.resize(pair, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA))
    if not tiles:
        tiles = [np.zeros((int(ds.height * scale), int(2 * ds.width * scale), 3), np.uint8)]
    mosaic = np.vstack(tiles)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_png(path, mosaic)
    except OSError as err:  # named by the preview's path, not by the temporary file the error may name
        raise InputError(f"{path}: cannot write the preview: {os_error_cause(err)}") from err
    return path
