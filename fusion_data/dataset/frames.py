"""One camera frame into one sample: decode, check, accumulate + project + up-sample, label, split.

Frames are checked in a fixed order (the first failing check names the skip):
the image decodes and belongs to the job's chunk, its stamp is new, the frame
stride keeps it, it is not built already (``--resume``), it has the size of
the recording's rig (then it is fitted to the dataset's size), k scans and
the detector's pose are there (a rig without a pose topic stands still:
identity poses), and the label source has its boxes. Every check that fails
counts under its reason in the job's result.
"""

from __future__ import annotations

import hashlib

import cv2
import numpy as np

from fusion_data.dataset.camera_fit import CameraFit
from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.format import SPLITS, SampleRow, sample_id
from fusion_data.dataset.jobs import Job, JobResult
from fusion_data.dataset.label_sources import LabelQuery, LabelSource
from fusion_data.dataset.labels import to_yolo_lines
from fusion_data.dataset.skips import Skip
from fusion_data.dataset.sync import FrameSync
from fusion_data.dataset.topics import JobTopics
from fusion_data.dataset.writer import Sample
from fusion_data.errors import FusionError
from fusion_data.ingest.decode import image_to_bgr
from fusion_data.ingest.recording import RawMessage, Recording
from fusion_data.preprocess.camera import CameraModel
from fusion_data.preprocess.pipeline import FramePreprocessor, FrameXYZ
from fusion_data.preprocess.trajectory import FixedPose, PoseLookupError
from fusion_data.preprocess.upsample import UpsampleParams
from fusion_data.rig import Camera, Rig


def frame_split(sid: str, ratios: list[float], seed: int) -> str:
    """A frame's split when splitting by frame: a deterministic hash of its id."""
    h = int.from_bytes(hashlib.sha256(f"{seed}:{sid}".encode()).digest()[:8], "little") / 2**64
    edges = np.cumsum(ratios) / sum(ratios)
    return SPLITS[int(np.searchsorted(edges, h, side="right"))] if h < edges[-1] else SPLITS[-1]


def preprocessor(rig: Rig, cfg: BuildConfig, camera_config: Camera | None = None) -> FramePreprocessor:
    """Accumulation, projection and up-sampling as the config and rig say (through ``camera_config`` instead
    of the rig's camera when the frames are fitted to another size)."""
    camera = CameraModel.from_rig(camera_config or rig.camera)
    params = UpsampleParams(cfg.method, cfg.kernel, cfg.gamma, cfg.kd_cap, cfg.kr_mode, cfg.sign)
    return FramePreprocessor(camera, rig.extrinsics.T_cam_lidar.matrix(), rig.extrinsics.T_body_lidar.matrix(),
                             cfg.scans(rig.lidar), params, cfg.deskew, cfg.pose_mode)


class FramePreparer:
    """A job's camera messages as images with their XYZ: the checks and pc_pre the build and ``fusion detect``
    share, every skip counted in the job's result.

    :meth:`frame` decodes and keeps the frames of this job the stride keeps
    (cheap); :meth:`lidar` checks the size, scans and pose and runs pc_pre
    (the expensive part, after the caller's own checks).
    """

    def __init__(self, job: Job, cfg: BuildConfig, rec: Recording, topics: JobTopics, pre: FramePreprocessor,
                 fit: CameraFit, camera_offset_ns: int, result: JobResult) -> None:
        self.job, self.cfg, self.rec, self.topics = job, cfg, rec, topics
        self.pre, self.fit, self.camera_offset_ns, self.result = pre, fit, camera_offset_ns, result
        self.seen: set[int] = set()
        self.kept = 0  # frames past the duplicate check, for the stride

    def frame(self, msg: RawMessage) -> tuple[int, int, np.ndarray] | None:
        """(recorded stamp, time, image) of a frame of this job the stride keeps; skips counted."""
        name = self.job.name
        try:
            raw_stamp, bgr = image_to_bgr(self.rec.deserialize(msg))
        except (FusionError, ValueError, cv2.error) as err:
            if self.job.holds(msg.log_ns):  # no stamp: the log time says which chunk counts it
                self.result.frames += 1
                self.result.skip(Skip("image_decode", f"{name}: frame logged at {msg.log_ns}: {err}"))
            return None
        t = raw_stamp + self.camera_offset_ns
        if not self.job.holds(t):  # a frame of the chunk before, read for this chunk's scans
            return None
        self.result.frames += 1
        if t in self.seen:
            self.result.skip(Skip("duplicate_stamp", f"{name}: two frames at {t} ns"))
            return None
        self.seen.add(t)
        self.kept += 1
        if (self.kept - 1) % self.cfg.frame_stride:
            return None
        return raw_stamp, t, bgr

    def lidar(self, t: int, bgr: np.ndarray, sync: FrameSync[RawMessage]) -> tuple[FrameXYZ, np.ndarray] | Skip:
        """The frame's XYZ image and the detector's pose T_world_body at ``t``, or why there is none (not
        counted: the caller counts what it skips)."""
        name, k, source = self.job.name, self.pre.k, self.fit.source
        if bgr.shape[:2] != (source.height, source.width):
            return Skip("image_size", f"{name}: image {bgr.shape[1]}x{bgr.shape[0]}, rig camera "
                        f"{source.width}x{source.height}")
        scans = sync.scans_before(t)
        if len(scans) < k:
            return Skip("few_scans", f"{name}: {len(scans)} scans before {t} ns, k = {k}")
        pose = self.topics.pose
        track = FixedPose() if pose is None else sync.pose_track(f"{name} {pose.topic}")
        if track is None:
            return Skip("no_pose", f"{name}: no pose message before {t} ns")
        try:
            return self.pre(scans, track, t), track.at(t, self.cfg.pose_mode)[0]
        except PoseLookupError as err:
            return Skip("no_pose", str(err))


class FrameBuilder:
    """Turns one job's camera messages into samples (or counted skips), in the order they come."""

    def __init__(self, prep: FramePreparer, labels: LabelSource, done: set[str]) -> None:
        self.prep, self.labels, self.done, self.result = prep, labels, done, prep.result
        self.job, self.cfg, self.camera = prep.job, prep.cfg, prep.pre.camera

    def build(self, msg: RawMessage, sync: FrameSync[RawMessage]) -> Sample | None:
        """The sample of a camera message, or None (skipped, not this chunk's, or built before)."""
        frame = self.prep.frame(msg)
        if frame is None:
            return None
        raw_stamp, t, bgr = frame
        sid = sample_id(self.job.name, t)
        if sid in self.done:
            return None
        built = self._sample(sid, raw_stamp, t, bgr, sync)
        if isinstance(built, Skip):
            self.result.skip(built)
            return None
        self.result.samples += 1
        return built

    def _sample(self, sid: str, raw_stamp: int, t: int, bgr: np.ndarray,
                sync: FrameSync[RawMessage]) -> Sample | Skip:
        lidar = self.prep.lidar(t, bgr, sync)
        if isinstance(lidar, Skip):
            return lidar
        xyz, T_world_body = lidar
        name, cam, target = self.job.name, self.camera, self.prep.topics.target
        targets = sync.target_track(f"{name} {target.topic}") if target is not None else None
        boxes = self.labels.boxes(LabelQuery(sid, name, t, raw_stamp, T_world_body, targets))
        if isinstance(boxes, Skip):
            return boxes
        self.result.drop(xyz.cloud.dropped)
        split = self.job.split or frame_split(sid, self.cfg.splits.ratios, self.cfg.splits.seed)
        row = SampleRow(sid, split, self.job.subset, name, t, xyz.projected, int(xyz.valid.sum()), len(boxes),
                        f"rgb/{sid}.png", f"xyz/{sid}.png", f"labels/{sid}.txt")
        return Sample(self.prep.fit.image(bgr), xyz.xyz, xyz.valid, to_yolo_lines(boxes, cam.width, cam.height),
                      row)
