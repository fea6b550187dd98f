"""Label sources of a build: each gives a frame's boxes or says why the frame has none."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fusion_data.dataset.config import BuildConfig, LabelConfig
from fusion_data.dataset.label_sources import (
    ImportedLabels,
    LabelQuery,
    NoLabels,
    PoseLabels,
    TruthLabels,
    label_source,
)
from fusion_data.dataset.labels import Box
from fusion_data.dataset.sidecar import write_truth
from fusion_data.dataset.skips import SKIP_REASONS, Skip
from fusion_data.errors import InputError
from fusion_data.preprocess.camera import CameraModel
from fusion_data.preprocess.trajectory import PoseTrajectory
from fusion_data.rig import load_rig

RIG = load_rig("bit-mid40-zed2")
CAMERA = CameraModel.from_rig(RIG.camera)


def _query(sid="flight_10", raw=10, targets=None) -> LabelQuery:
    return LabelQuery(sid, "flight", raw, raw, np.eye(4), targets)


def test_truth_labels_keep_the_dataset_classes_and_boxes_above_the_floor(tmp_path):
    rec = tmp_path / "flight.bag"
    write_truth(tmp_path / "flight.truth.json", {}, [
        {"stamp_ns": 10, "objects": [{"class": "target", "box": [10, 20, 30, 40]},
                                     {"class": "target", "box": [5, 5, 6, 6]},  # 1 px: under the floor
                                     {"class": "distractor", "box": [50, 50, 80, 80]},
                                     {"class": "target", "box": None}]}])
    labels = TruthLabels(BuildConfig(labels=LabelConfig(min_box_px=2)), rec)
    assert labels.boxes(_query()) == [Box(0, 10, 20, 30, 40)]
    skip = labels.boxes(_query(raw=11))
    assert isinstance(skip, Skip) and skip.reason == "no_truth" and "11" in skip.example
    with pytest.raises(InputError, match="does not exist"):
        TruthLabels(BuildConfig(), tmp_path / "other.bag")


def test_imported_labels_report_a_missing_file_and_leave_the_sample(tmp_path):
    (tmp_path / "flight_10.txt").write_text("0 0.5 0.5 0.1 0.1\n")
    labels = ImportedLabels(BuildConfig(labels=LabelConfig(source="dir", path=str(tmp_path))), CAMERA)
    assert len(labels.boxes(_query())) == 1 and labels.problems == []
    skip = labels.boxes(_query(sid="flight_20"))
    assert isinstance(skip, Skip) and skip.reason == "no_label"
    assert labels.problems == [f"{tmp_path / 'flight_20'}.txt: missing (every sample needs a label file; an empty "
                               "file is a negative)"]


def test_pose_labels_need_the_target_pose():
    labels = PoseLabels(BuildConfig(labels=LabelConfig(source="topic", topic="/t")), CAMERA, RIG)
    skip = labels.boxes(_query())
    assert isinstance(skip, Skip) and skip.reason == "no_target_pose"
    far = PoseTrajectory(np.array([10_000_000_000]), np.eye(4)[None], 100_000_000, source="target")
    skip = labels.boxes(_query(targets=far))
    assert isinstance(skip, Skip) and skip.reason == "no_target_pose"


def test_every_source_by_name_and_every_skip_reason_explained(tmp_path):
    assert isinstance(label_source(BuildConfig(labels=LabelConfig(source="none")), Path("x.bag"), CAMERA, RIG),
                      NoLabels)
    assert NoLabels().boxes(_query()) == []
    with pytest.raises(ValueError, match="resolved"):
        label_source(BuildConfig(), Path("x.bag"), CAMERA, RIG)  # auto: the build resolves it first
    assert {"no_truth", "no_label", "no_target_pose"} <= set(SKIP_REASONS)
