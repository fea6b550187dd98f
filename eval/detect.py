"""``fusion detect``: a trained model on recordings, frame by frame, to detections and the target's 3D track.

One pass over each recording in log order, through the build's own loop
(:class:`fusion_data.dataset.stream.FrameLoop`) and frame checks and pc_pre
(:class:`fusion_data.dataset.frames.FramePreparer`), so a frame's XYZ image
is exactly the one a dataset built with the same settings would hold. Frames
are fitted to the size the model was trained on (the dataset's image size in
its metadata, else the rig's camera), letterboxed as in evaluation, and run
through the model in small batches (:mod:`fusion_eval.runner`: checkpoints,
ONNX and TorchScript alike). For the best box of the target class,
Algorithm 1 (:mod:`fusion_data.tracking.observation`) gives the target's
position from the frame's accumulated cloud, and the vEKF
(:mod:`fusion_eval.detect_track`) fuses it with the detector's velocity and
angular rate.

Outputs (:mod:`fusion_eval.detect_outputs`), each written as frames come, so
a stopped run leaves whole lines: ``detections.jsonl``, ``track.csv``, then
``detections.coco.json`` and ``summary.json`` at the end, and optionally a
video.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from fusion_eval.detect_mcap import McapOutput
from fusion_eval.detect_outputs import Outputs
from fusion_eval.detect_track import Streams, Tracker
from fusion_eval.runner import Runner, load_runner
from fusion_train.data import letterboxed, to_input
from fusion_train.decode import postprocess
from fusion_train.model import MASKS, STRIDES

from fusion_data.dataset.camera_fit import CameraFit, fit_camera
from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.format import quantize_xyz, sample_id
from fusion_data.dataset.frames import FramePreparer, preprocessor
from fusion_data.dataset.jobs import Job, JobResult
from fusion_data.dataset.skips import Skip
from fusion_data.dataset.stream import FrameLoop
from fusion_data.dataset.sync import FrameSync
from fusion_data.dataset.topics import job_topics
from fusion_data.errors import ConfigError, InputError, Interrupted
from fusion_data.files import check_out_dir
from fusion_data.ingest.recording import RawMessage, Recording, recording_name
from fusion_data.preprocess.pipeline import FrameXYZ
from fusion_data.processes import sigterm_raises
from fusion_data.rig import Rig
from fusion_data.tracking.observation import Detection, Miss, Observation, ObservationConfig, observe

#: Stages timed per frame (summary.json): pc_pre, the network (with its letterbox and NMS), Algorithm 1, the vEKF.
STAGES = ("pc_pre", "detector", "algorithm1", "vekf")


@dataclass(frozen=True)
class DetectOptions:
    """What ``fusion detect`` does besides the model and the recordings."""

    conf: float = 0.25  # detections kept above this score
    nms: float = 0.45
    every: int = 1  # every n-th camera frame
    batch: int = 4  # frames per network call
    target_class: int = 0  # the class whose best box feeds Algorithm 1
    motion: str = "static"  # the vEKF's target model: static (the paper) or constant_velocity
    video: Path | None = None
    mcap: Path | None = None  # the run as a Foxglove recording
    observation: ObservationConfig = field(default_factory=ObservationConfig)


@dataclass
class Frame:
    """A camera frame ready for the network: its time, the fitted image, its XYZ and the poses Algorithm 1
    needs (T_world_lidar at the frame and at the cloud's newest scan)."""

    stamp_ns: int
    bgr: np.ndarray
    xyz: FrameXYZ
    T_world_lidar: np.ndarray


@dataclass
class DetectSummary:
    """What a run did: frames, detections, estimates, time per stage, and the outputs' paths."""

    out: Path
    frames: int = 0
    with_detection: int = 0
    with_estimate: int = 0
    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    wall_s: float = 0.0
    skipped: dict[str, int] = field(default_factory=dict)
    table4: dict | None = None
    damage: list[str] = field(default_factory=list)

    @property
    def fps(self) -> float:
        """Camera frames per second of wall time."""
        return self.frames / max(self.wall_s, 1e-9)


def detect(recordings: Sequence[Path], model: Path, out: Path, rig: Rig, cfg: BuildConfig | None = None,
           opts: DetectOptions = DetectOptions(), device: str = "cpu", progress: bool = False,
           say: Callable[[str], None] = lambda s: None) -> DetectSummary:
    """Run ``model`` on every camera frame of ``recordings`` and write the outputs into ``out``.

    ``cfg``: the accumulation and up-sampling (default: those of the model's dataset where its file records
    them, else the build's defaults).

    Raises:
        InputError: a recording or topic is missing (every model needs the LiDAR: Algorithm 1 reads its cloud).
        StateError: ``out`` is a file.
        Interrupted: Ctrl-C or SIGTERM (the lines written so far are whole).
    """
    out = check_out_dir(Path(out), "detect folder")
    runner = load_runner(model, device)
    size = _model_size(runner, rig)
    cfg = (cfg or detect_config(BuildConfig(), runner)).model_copy(update={"frame_stride": opts.every})
    summary = DetectSummary(out)
    t0 = time.perf_counter()
    mcap = None if opts.mcap is None else McapOutput(opts.mcap, fit_camera(rig.camera, *size).camera, rig.frames,
                                                     rig.extrinsics.T_cam_lidar.matrix())
    with sigterm_raises(), Outputs(out, runner.classes, opts.video, rig.camera.rate_hz / opts.every,
                                   mcap) as outputs:
        try:
            for path in recordings:
                _one(Path(path), runner, rig, cfg, size, opts, outputs, summary, progress)
        except KeyboardInterrupt as err:
            raise Interrupted(f"detect stopped after {summary.frames} frames: the lines of {out}/detections.jsonl "
                              "and track.csv are whole; run it again for the rest (nothing resumes)") from err
        summary.wall_s = time.perf_counter() - t0
        summary.table4 = outputs.finish(summary)
    say(f"  {summary.frames} frames, {summary.with_detection} with a detection, {summary.with_estimate} with a "
        f"position estimate, {summary.fps:.1f} frames/s")
    return summary


def _model_size(runner: Runner, rig: Rig) -> tuple[int, int]:
    """The image size the model was trained on (its dataset's), else the rig's camera size."""
    size = (runner.dataset or {}).get("image_size")
    if isinstance(size, list) and len(size) == 2:
        w, h = int(size[0]), int(size[1])
        if (w, h) != (rig.camera.width, rig.camera.height):
            warnings.warn(f"{runner.path} was trained on {w}x{h} images; the rig's {rig.camera.width}x"
                          f"{rig.camera.height} frames are resized to that size, intrinsics with them",
                          stacklevel=3)
        return w, h
    return rig.camera.width, rig.camera.height


def _one(path: Path, runner: Runner, rig: Rig, cfg: BuildConfig, size: tuple[int, int], opts: DetectOptions,
         outputs: Outputs, summary: DetectSummary, progress: bool) -> None:
    """One recording through the loop, the network, Algorithm 1 and the vEKF."""
    if not path.exists():
        raise InputError(f"{path}: no such recording")
    name = recording_name(path)
    job = Job(0, name, [str(path)], "", None)
    result = JobResult(job.key, name, 0)
    fit = fit_camera(rig.camera, size[0], size[1], "resize", str(path))
    with Recording([path], name=name) as rec:
        topics = job_topics(rec, rig, cfg)
        streams = Streams.of(rec, rig)
        tracker = Tracker(rig, opts.motion, streams, outputs, name)
        pre = preprocessor(rig, cfg, fit.camera)
        prep = FramePreparer(job, cfg, rec, topics, pre, fit, rig.time_offsets.camera_ns, result)
        handler = _FrameHandler(name, prep, fit, runner, rig, opts, outputs, tracker, summary)
        FrameLoop(job, rig, cfg, rec, topics, result, handler, streams.handlers(rec)).run()
        handler.flush()
        tracker.finish()
        outputs.damage.extend(rec.damage)
        summary.damage.extend(rec.damage)
    for reason, n in result.skipped.items():
        summary.skipped[reason] = summary.skipped.get(reason, 0) + n


class _FrameHandler:
    """Ready frames: pc_pre, then batched through the network, then Algorithm 1 and the vEKF in time order."""

    def __init__(self, name: str, prep: FramePreparer, fit: CameraFit, runner: Runner, rig: Rig,
                 opts: DetectOptions, outputs: Outputs, tracker: Tracker, summary: DetectSummary) -> None:
        self.name, self.prep, self.fit, self.runner, self.opts = name, prep, fit, runner, opts
        self.outputs, self.tracker, self.summary = outputs, tracker, summary
        self.T_cam_lidar = rig.extrinsics.T_cam_lidar.matrix()
        self.T_body_lidar = rig.extrinsics.T_body_lidar.matrix()
        self.pending: list[Frame] = []

    def __call__(self, msg: RawMessage, sync: FrameSync[RawMessage]) -> None:
        frame = self.prep.frame(msg)
        if frame is None:
            return
        _, t, bgr = frame
        t0 = time.perf_counter()
        lidar = self.prep.lidar(t, bgr, sync)
        self.summary.seconds["pc_pre"] += time.perf_counter() - t0
        if isinstance(lidar, Skip):
            self.prep.result.skip(lidar)
            self.outputs.frame(self.name, t, sample_id(self.name, t), np.zeros((0, 10)), None, lidar.reason)
            self.summary.frames += 1
            return
        xyz, T_world_body = lidar
        self.pending.append(Frame(t, self.fit.image(bgr), xyz, T_world_body @ self.T_body_lidar))
        if len(self.pending) >= self.opts.batch:
            self.flush()

    def flush(self) -> None:
        """Run the network on the frames waiting, then each through Algorithm 1 and the vEKF, oldest first."""
        if not self.pending:
            return
        t0 = time.perf_counter()
        dets = self._detect(self.pending)
        self.summary.seconds["detector"] += time.perf_counter() - t0
        for frame, det in zip(self.pending, dets, strict=True):
            self._track(frame, det)
        self.pending = []

    def _detect(self, frames: list[Frame]) -> list[np.ndarray]:
        """(M, 10) detections per frame (:data:`fusion_train.decode.DETECTION_COLUMNS`), in image pixels (edge
        coordinates), sigmas of x and y in image pixels."""
        r = self.runner
        inputs, boxes = [], []
        for f in frames:
            # the XYZ the dataset's files would hold, letterboxed as evaluation letterboxes their codes
            bgr, xyz, _, lb = letterboxed(f.bgr, quantize_xyz(f.xyz.xyz, f.xyz.valid), np.zeros((0, 5)), r.imgsz)
            inputs.append(to_input(bgr, xyz, r.modality, r.normalization))
            boxes.append(lb)
        with torch.no_grad():
            rows = r.decoded(torch.from_numpy(np.stack(inputs)).to(r.device))
        out = []
        for det, lb in zip(postprocess(rows, self.opts.conf, self.opts.nms), boxes, strict=True):
            d = det.float().cpu().numpy().astype(np.float64)
            strides = _strides(d, r.anchors)
            d[:, :4] = lb.to_image(d[:, :4])
            d[:, 6:8] *= strides[:, None] / lb.scale  # grid cells of the head -> image pixels
            out.append(d)
        return out

    def _track(self, frame: Frame, det: np.ndarray) -> None:
        """Algorithm 1 on the best box of the target class, the vEKF update, the frame's line."""
        obs: Observation | Miss | None = None
        best = det[det[:, 5] == self.opts.target_class]
        t0 = time.perf_counter()
        if len(best):
            x0, y0, x1, y1, _, _, sx, sy = best[0, :8]
            detection = Detection.from_edge_box(x0, y0, x1, y1, sx, sy)
            T_S_Sj = np.linalg.inv(frame.T_world_lidar) @ frame.xyz.cloud.T_world_lidar
            obs = observe(frame.xyz.cloud.points, detection, self.prep.pre.camera, self.T_cam_lidar,
                          self.opts.observation, T_S_Sj=T_S_Sj)
        self.summary.seconds["algorithm1"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        est = self.tracker.frame(frame.stamp_ns, obs if isinstance(obs, Observation) else None,
                                 frame.T_world_lidar)
        self.summary.seconds["vekf"] += time.perf_counter() - t0
        self.summary.frames += 1
        self.summary.with_detection += bool(len(det))
        self.summary.with_estimate += isinstance(obs, Observation)
        self.outputs.frame(self.name, frame.stamp_ns, sample_id(self.name, frame.stamp_ns), det, est, None,
                           obs.reason if isinstance(obs, Miss) else None, frame.bgr, frame.xyz)
        if self.outputs.mcap is not None:
            self.outputs.mcap.frame(frame.stamp_ns, frame.bgr, det, self.runner.classes, frame.xyz.cloud.points,
                                    frame.T_world_lidar, est.world, est.truth,
                                    T_world_cloud=frame.xyz.cloud.T_world_lidar)


def _strides(det: np.ndarray, anchors: list[list[float]]) -> np.ndarray:
    """The stride of the head that most likely made each box: that of the anchor closest in shape (IoU of the
    box and anchor sizes in input pixels), since NMS mixes the heads' boxes."""
    if not len(det):
        return np.zeros(0)
    a = np.asarray(anchors, np.float64)
    w = (det[:, 2] - det[:, 0])[:, None]
    h = (det[:, 3] - det[:, 1])[:, None]
    inter = np.minimum(w, a[None, :, 0]) * np.minimum(h, a[None, :, 1])
    iou = inter / (w * h + a[None, :, 0] * a[None, :, 1] - inter)
    head = {i: s for mask, s in zip(MASKS, STRIDES, strict=True) for i in mask}
    return np.array([head[int(i)] for i in iou.argmax(1)], np.float64)


def detect_config(cfg: BuildConfig, runner: Runner) -> BuildConfig:
    """The build settings of the model's dataset (k, up-sampling) where its metadata has them; a user's own
    settings otherwise.

    Raises:
        ConfigError: the metadata holds a value the build config refuses.
    """
    recorded = {k: v for k, v in ((runner.dataset or {}).get("build") or {}).items() if v is not None}
    try:
        return cfg.model_validate({**cfg.model_dump(), **recorded})
    except ValueError as err:
        raise ConfigError(f"{runner.path}: its dataset's build settings: {err}") from err
