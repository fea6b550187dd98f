"""Where a build's labels come from: one class per source, each giving a frame's boxes or why it has none.

- :class:`TruthLabels`: the synthetic world's ground-truth sidecar, by image stamp;
- :class:`ImportedLabels`: a labelling tool's YOLO folder or COCO JSON, by sample id;
- :class:`PoseLabels`: automatic labels, the target's shape projected from its recorded pose;
- :class:`NoLabels`: every sample a negative (to label later and import).

A source returns the frame's boxes, or a :class:`~fusion_data.dataset.skips.Skip`
when the frame must not become a sample. Adding a source: a class with
``boxes(frame)``, its name in ``LabelConfig.source``, and a line in
:func:`label_source`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from fusion_data.dataset.autolabel import project_target, target_points
from fusion_data.dataset.camera_fit import CameraFit
from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.labels import Box, read_coco, read_label_dir
from fusion_data.dataset.sidecar import load_truth, truth_path
from fusion_data.dataset.skips import Skip
from fusion_data.errors import InputError
from fusion_data.preprocess.camera import CameraModel
from fusion_data.preprocess.geometry import invert
from fusion_data.preprocess.trajectory import PoseLookupError, PoseTrajectory
from fusion_data.rig import Rig


@dataclass(frozen=True)
class LabelQuery:
    """What a source may need to label one frame."""

    sid: str  # the sample id
    where: str  # the recording's name, for messages
    stamp_ns: int  # the frame's time (rig offsets applied)
    raw_stamp_ns: int  # the image header's stamp as recorded
    T_world_body: np.ndarray  # the detector's pose at the frame
    targets: PoseTrajectory | None  # the target's buffered poses (automatic labels)


class LabelSource(Protocol):
    """A frame's boxes, or why it has none."""

    #: problems to fix before the build can finish (the frames they concern are left for --resume)
    problems: list[str]

    def boxes(self, frame: LabelQuery) -> list[Box] | Skip: ...


class NoLabels:
    """Every sample a negative: empty label files, to label in a tool and import later."""

    def __init__(self) -> None:
        self.problems: list[str] = []

    def boxes(self, frame: LabelQuery) -> list[Box] | Skip:
        return []


class TruthLabels:
    """Boxes from the recording's ground-truth sidecar, by the image's recorded stamp.

    Objects of the dataset's classes with a visible box at least
    ``labels.min_box_px`` wide and high; a frame the sidecar lacks is skipped.
    """

    def __init__(self, cfg: BuildConfig, recording: Path, fit: CameraFit | None = None) -> None:
        self.problems: list[str] = []
        path = truth_path(recording)
        if not path.is_file():
            raise InputError(f"{recording}: labels from the synthetic sidecar, but {path} does not exist")
        classes, floor = cfg.classes, cfg.labels.min_box_px
        self.truth: dict[int, list[Box]] = {}
        for frame in load_truth(path)["frames"]:
            boxes = []
            for obj in frame["objects"]:
                b = obj.get("box")
                if b is not None and fit is not None:  # the recording's pixels moved into the dataset's image
                    b = fit.box((b[0], b[1], b[2], b[3]))
                if obj["class"] in classes and b is not None and b[2] - b[0] >= floor and b[3] - b[1] >= floor:
                    boxes.append(Box(classes.index(obj["class"]), *(float(v) for v in b)))
            self.truth[int(frame["stamp_ns"])] = boxes

    def boxes(self, frame: LabelQuery) -> list[Box] | Skip:
        found = self.truth.get(frame.raw_stamp_ns)
        if found is None:
            return Skip("no_truth", f"{frame.where}: no sidecar entry for the frame at {frame.raw_stamp_ns}")
        return found


def read_imported_labels(path: Path, width: int, height: int, classes: list[str]) -> dict[str, list[Box]]:
    """Boxes by sample id of a labelling tool's YOLO folder (``<id>.txt``) or COCO JSON, every file checked.

    The build reads them before it writes anything (so bad labels stop it at
    once) and once per job. Which samples need a label is known only as frames
    build: a missing one is reported at the end, that sample left for ``--resume``.

    Raises:
        InputError: the folder or file is missing, or any label in it is bad (all listed).
    """
    if path.suffix.lower() == ".json":
        return read_coco(path, None, width, height, classes)
    if not path.is_dir():
        raise InputError(f"{path}: no such label folder (YOLO files named by sample id, or a COCO .json)")
    return read_label_dir(path, sorted(f.stem for f in path.glob("*.txt")), width, height, len(classes))


class ImportedLabels:
    """Boxes made in a labelling tool, by sample id; a sample without a label is a problem, left for --resume."""

    def __init__(self, cfg: BuildConfig, camera: CameraModel) -> None:
        self.problems: list[str] = []
        self.path = Path(cfg.labels.path or "")
        self.labels = read_imported_labels(self.path, camera.width, camera.height, cfg.classes)

    def boxes(self, frame: LabelQuery) -> list[Box] | Skip:
        found = self.labels.get(frame.sid)
        if found is not None:
            return found
        if self.path.suffix.lower() == ".json":
            problem = f"{self.path}: no image entry for sample {frame.sid}"
        else:
            problem = (f"{self.path / frame.sid}.txt: missing (every sample needs a label file; an empty file is a "
                       "negative)")
        self.problems.append(problem)
        return Skip("no_label", problem)


class PoseLabels:
    """Automatic labels: the target model's points moved by the recorded poses into the camera, and boxed.

    T_cam_target = T_cam_lidar T_lidar_body T_body_world(t) T_world_target(t);
    no box when the target is not (wholly) in view.
    """

    def __init__(self, cfg: BuildConfig, camera: CameraModel, rig: Rig) -> None:
        self.problems: list[str] = []
        self.camera, self.min_box_px, self.pose_mode = camera, cfg.labels.min_box_px, cfg.pose_mode
        self.points = target_points(cfg.labels.target)
        T_cam_lidar = rig.extrinsics.T_cam_lidar.matrix()
        self.T_cam_body = T_cam_lidar @ invert(rig.extrinsics.T_body_lidar.matrix())

    def boxes(self, frame: LabelQuery) -> list[Box] | Skip:
        if frame.targets is None:
            return Skip("no_target_pose", f"{frame.where}: no target pose before {frame.stamp_ns} ns")
        try:
            T_world_target = frame.targets.at(frame.stamp_ns, self.pose_mode)[0]
        except PoseLookupError as err:
            return Skip("no_target_pose", str(err))
        T = self.T_cam_body @ invert(frame.T_world_body) @ T_world_target
        box = project_target(self.points, T, self.camera, 0, self.min_box_px)
        return [box] if box is not None else []


def label_source(cfg: BuildConfig, recording: Path, camera: CameraModel, rig: Rig,
                 fit: CameraFit | None = None) -> LabelSource:
    """The configured source for one recording (``auto`` is resolved before the build starts); ``camera`` is
    the dataset's image, ``fit`` how the recording's frames became it (sidecar boxes follow it)."""
    source = cfg.labels.source
    if source == "truth":
        return TruthLabels(cfg, recording, None if fit is None or fit.identity else fit)
    if source == "dir":
        return ImportedLabels(cfg, camera)
    if source == "topic":
        return PoseLabels(cfg, camera, rig)
    if source == "none":
        return NoLabels()
    raise ValueError(f"labels.source {source!r} must be resolved before a job runs")
