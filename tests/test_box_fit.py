"""experiments/box_fit.py: per-recording box fit of an evaluation folder, checked on hand-made COCO files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from experiment_scripts import EXPERIMENTS, load_script

SCRIPT = EXPERIMENTS / "box_fit.py"


def _box_fit():
    return load_script("box_fit")


def _write(folder: Path, truths: list[tuple[str, list[float]]], detections: list[tuple[int, list[float], float]]):
    folder.mkdir()
    images = [{"id": i + 1, "sample_id": f"{rec}_{i}", "file_name": f"rgb/{rec}_{i}.png"} for i, (rec, _) in
              enumerate(truths)]
    anns = [{"id": i + 1, "image_id": i + 1, "category_id": 1, "bbox": box} for i, (_, box) in enumerate(truths)]
    (folder / "ground_truth.coco.json").write_text(json.dumps({"images": images, "annotations": anns}))
    (folder / "detections.coco.json").write_text(json.dumps(
        [{"image_id": i, "category_id": 1, "bbox": b, "score": s} for i, b, s in detections]))


def test_iou_agrees_with_pycocotools() -> None:
    mask = pytest.importorskip("pycocotools.mask")
    box_fit = _box_fit()
    rng = np.random.default_rng(0)
    a = np.c_[rng.uniform(0, 50, (40, 2)), rng.uniform(1, 30, (40, 2))].tolist()
    b = np.c_[rng.uniform(0, 50, (40, 2)), rng.uniform(1, 30, (40, 2))].tolist()
    ref = mask.iou(a, b, [0] * len(b))
    for i in range(len(a)):
        for j in range(len(b)):
            assert box_fit.iou(a[i], b[j]) == pytest.approx(ref[i, j], abs=1e-9)


def test_each_recording_gets_its_matches_width_offset_and_misses(tmp_path: Path) -> None:
    box_fit = _box_fit()
    truths = [("ll-test-forest-square", [100, 50, 40, 20])] * 2 + [("gl-test-field-line", [10, 10, 20, 10])]
    detections = [
        (1, [110, 45, 20, 20], 0.9),   # half as wide, centred 0.25 box heights up: IoU 1/3
        (1, [100, 50, 40, 20], 0.2),   # the exact box, but a lower score: not the match
        (2, [100, 50, 40, 20], 0.8),   # exact
        (3, [60, 60, 20, 10], 0.9),    # nowhere near: the truth is missed
    ]
    _write(tmp_path / "eval", truths, detections)
    got = box_fit.matches(tmp_path / "eval")
    assert got["gl-test-field-line"] == ([], 1)
    (first, exact), missed = got["ll-test-forest-square"]
    assert missed == 0
    assert first.w_ratio == pytest.approx(0.5) and first.h_ratio == pytest.approx(1.0)
    assert first.dx == pytest.approx(0.0) and first.dy == pytest.approx(-0.25) and first.iou == pytest.approx(
        (20 * 15) / (40 * 20 + 20 * 20 - 20 * 15))
    assert exact == box_fit.Match(1.0, 1.0, 0.0, 0.0, 1.0)
    table = box_fit.fit_table(tmp_path / "eval")
    assert "| gl-test-field-line | 0 | 1 | - | - | - | - | - |" in table
    assert "| ll-test-forest-square | 2 | 0 | 0.75 | 1.00 | +0.00 | -0.12 | 0.50 |" in table
    assert "| **LL** | 2 | 0 |" in table


def test_a_folder_without_the_coco_files_is_one_line_exit_2(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "missing")], capture_output=True, text=True,
                       check=False, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "ground_truth.coco.json" in r.stderr
