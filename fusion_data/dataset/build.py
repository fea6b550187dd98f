"""Building the RGBXYZ dataset from recordings (``fusion build-dataset``).

Each recording streams through once in log-time order. LiDAR scans and
poses go into small buffers (the newest k scans plus those that arrive while
a frame waits, the poses those scans need); a camera frame waits
``sync_window_ms`` for late scans and poses, then is built: accumulate, project,
up-sample (``fusion_data.preprocess``), label, and written as rgb/, xyz/ and
labels/ files plus a row of its job's part list. Memory stays bounded by those
buffers, whatever the recording's size.

Frames that cannot be built are skipped and counted by reason (no pose within
tolerance, fewer than k scans yet, an image that does not decode or has the
wrong size, ...). Every file is written under a temporary name and renamed;
the part lists record finished samples, so a build killed at any moment
continues with ``resume`` and ends with the same dataset as an uninterrupted
one. Recordings (or time chunks of one long recording) run in parallel with
``workers``.
"""

from __future__ import annotations

import bisect
import csv
import hashlib
import io
import json
import shutil
import time
import warnings
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from fusion_data.dataset.autolabel import project_target, target_points
from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.format import (
    CHANNELS,
    FORMAT_VERSION,
    SAMPLE_COLUMNS,
    SPLITS,
    SUBSETS,
    XYZ_ENCODING,
    encode_xyz,
    safe_name,
    sample_id,
    write_atomic,
    write_png,
)
from fusion_data.dataset.labels import Box, read_coco, read_label_dir, to_yolo_lines
from fusion_data.dataset.manifest import Entry, assign_splits
from fusion_data.errors import FusionError, InputError, StateError
from fusion_data.ingest.decode import (
    CAMERA_TYPES,
    LIDAR_TYPES,
    POSE_TYPES,
    decode_cloud,
    image_to_bgr,
    poses_of,
)
from fusion_data.ingest.recording import Recording, TopicInfo
from fusion_data.preprocess.accumulate import Scan
from fusion_data.preprocess.camera import CameraModel
from fusion_data.preprocess.geometry import invert
from fusion_data.preprocess.pipeline import FramePreprocessor
from fusion_data.preprocess.trajectory import PoseLookupError, PoseTrajectory
from fusion_data.preprocess.upsample import UpsampleParams
from fusion_data.rig import Rig

BUILD_DIR = ".build"
NS = 1_000_000_000

#: Why a camera frame did not become a sample.
SKIP_REASONS = {
    "few_scans": "fewer than k LiDAR scans before the frame",
    "no_pose": "no detector pose within tolerance of a scan",
    "no_target_pose": "no target pose within tolerance (automatic labels)",
    "image_decode": "the image could not be decoded",
    "image_size": "the image size differs from the rig's camera",
    "duplicate_stamp": "a second frame with the same stamp",
    "no_truth": "no ground-truth entry for the frame (synthetic sidecar)",
}


@dataclass
class Job:
    """A recording, or a time chunk of one, to build."""

    index: int
    name: str
    paths: list[str]
    subset: str
    split: str | None  # None: split by frame
    start_ns: int | None = None  # camera stamps in [start, stop)
    stop_ns: int | None = None
    chunk: int = 0

    @property
    def key(self) -> str:
        return f"{self.index:04d}-{safe_name(self.name)}-{self.chunk:03d}"


@dataclass
class JobResult:
    """What one job did."""

    key: str
    name: str
    chunk: int
    frames: int = 0
    samples: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    examples: dict[str, str] = field(default_factory=dict)  # a first message per skip reason
    dropped_points: dict[str, int] = field(default_factory=dict)
    damage: list[str] = field(default_factory=list)
    label_problems: list[str] = field(default_factory=list)
    seconds: float = 0.0


@dataclass
class BuildSummary:
    """The whole build: dataset folder, counts, per-job results."""

    out: Path
    samples: int
    frames: int
    skipped: dict[str, int]
    seconds: float
    jobs: list[JobResult]
    counts: dict[str, dict[str, int]]
    damage: list[str]

    @property
    def rate(self) -> float:
        return self.samples / max(self.seconds, 1e-9)


# -- the per-recording work ----------------------------------------------------------------

class _Labeler:
    """Boxes for a frame from the configured source."""

    def __init__(self, cfg: BuildConfig, job: Job, camera: CameraModel, rig: Rig) -> None:
        self.cfg, self.camera = cfg, camera
        self.source = cfg.labels.source
        self.truth: dict[int, list[Box]] = {}
        self.imported: dict[str, list[Box]] = {}
        self.problems: list[str] = []
        if self.source == "truth":
            self._load_truth(Path(job.paths[0]))
        elif self.source == "dir":
            self.imported = read_imported_labels(Path(cfg.labels.path), camera.width, camera.height,  # type: ignore[arg-type]
                                                 cfg.classes)
        elif self.source == "topic":
            self.points = target_points(cfg.labels.target)
            T_cam_lidar = rig.extrinsics.T_cam_lidar.matrix()
            self.T_cam_body = T_cam_lidar @ invert(rig.extrinsics.T_body_lidar.matrix())

    def _load_truth(self, recording: Path) -> None:
        from fusion_data.synth.truth import load_truth, truth_path

        path = truth_path(recording)
        if not path.is_file():
            raise InputError(f"{recording}: labels from the synthetic sidecar, but {path} does not exist")
        doc = load_truth(path)
        classes = self.cfg.classes
        for frame in doc["frames"]:
            boxes = []
            for obj in frame["objects"]:
                if obj["class"] in classes and obj["box"] is not None:
                    b = np.asarray(obj["box"])
                    if b[2] - b[0] >= self.cfg.labels.min_box_px and b[3] - b[1] >= self.cfg.labels.min_box_px:
                        boxes.append(Box(classes.index(obj["class"]), *(float(v) for v in b)))
            self.truth[int(frame["stamp_ns"])] = boxes

    def boxes(self, sid: str, raw_stamp_ns: int, T_world_body: np.ndarray | None,
              T_world_target: np.ndarray | None) -> list[Box] | None:
        """The frame's boxes; None when the source has nothing for it or a problem (the sample is not written)."""
        if self.source == "none":
            return []
        if self.source == "truth":
            return self.truth.get(raw_stamp_ns)
        if self.source == "topic":
            if T_world_target is None:
                return []
            T = self.T_cam_body @ invert(T_world_body) @ T_world_target  # type: ignore[arg-type]
            box = project_target(self.points, T, self.camera, 0, self.cfg.labels.min_box_px)
            return [box] if box is not None else []
        # labels made in a tool (read and checked once for the job)
        boxes = self.imported.get(sid)
        if boxes is None:
            path = Path(self.cfg.labels.path)  # type: ignore[arg-type]
            self.problems.append(f"{path}: no image entry for sample {sid}" if path.suffix.lower() == ".json" else
                                 f"{path / sid}.txt: missing (every sample needs a label file; an empty file is a "
                                 "negative)")
        return boxes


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


def _frame_split(sid: str, ratios: list[float], seed: int) -> str:
    """A frame's split when splitting by frame: a deterministic hash of its id."""
    h = int.from_bytes(hashlib.sha256(f"{seed}:{sid}".encode()).digest()[:8], "little") / 2**64
    edges = np.cumsum(ratios) / sum(ratios)
    return SPLITS[int(np.searchsorted(edges, h, side="right"))] if h < edges[-1] else SPLITS[-1]


def _camera_topic(rec: Recording, rig: Rig) -> str:
    """The rig's camera topic, or its ``/compressed`` sibling when only that was recorded."""
    topic = rig.topics.camera
    if topic not in rec.topics and f"{topic.rstrip('/')}/compressed" in rec.topics:
        return f"{topic.rstrip('/')}/compressed"
    return topic


def _topics(rec: Recording, rig: Rig, cfg: BuildConfig) -> tuple[str, TopicInfo, TopicInfo, TopicInfo | None]:
    """The camera topic and the LiDAR, pose and (automatic labels) target-pose topics, checked by type.

    Raises:
        InputError: a topic is missing or of the wrong type (with the recording's topics).
    """
    cam_topic = _camera_topic(rec, rig)
    rec.require("camera", cam_topic, CAMERA_TYPES)
    lidar = rec.require("lidar", rig.topics.lidar, LIDAR_TYPES)
    pose = rec.require("pose", rig.topics.pose, POSE_TYPES)
    target = None
    if cfg.labels.source == "topic":
        target = rec.require("target pose", cfg.labels.topic, POSE_TYPES)  # type: ignore[arg-type]
    return cam_topic, lidar, pose, target


def _done_rows(part: Path) -> list[list[str]]:
    """Complete rows of a part list (a line cut by a kill is dropped, and the file truncated to match)."""
    if not part.exists():
        return []
    data = part.read_bytes()
    end = data.rfind(b"\n") + 1
    if end != len(data):
        with open(part, "r+b") as f:
            f.truncate(end)
    return list(csv.reader(io.StringIO(data[:end].decode("utf-8"))))


class _Stamped:
    """Items kept sorted by stamp, with the stamps in a parallel list for bisection; duplicates refused."""

    def __init__(self) -> None:
        self.stamps: list[int] = []
        self.items: list = []

    def __len__(self) -> int:
        return len(self.stamps)

    def insert(self, stamp: int, item: object) -> bool:
        i = bisect.bisect_left(self.stamps, stamp)
        if i < len(self.stamps) and self.stamps[i] == stamp:
            return False
        self.stamps.insert(i, stamp)
        self.items.insert(i, item)
        return True

    def count_until(self, t: int) -> int:
        """How many items have stamp <= t."""
        return bisect.bisect_right(self.stamps, t)

    def keep_last(self, n: int) -> None:
        if len(self.stamps) > n:
            del self.stamps[: len(self.stamps) - n], self.items[: len(self.items) - n]

    def drop_before(self, t: int) -> None:
        """Drop items older than t, keeping the last one before it (a pose lookup may need it)."""
        i = bisect.bisect_left(self.stamps, t) - 1
        if i > 0:
            del self.stamps[:i], self.items[:i]

    def trajectory(self, tolerance_ns: int, source: str) -> PoseTrajectory:
        return PoseTrajectory(np.array(self.stamps, np.int64), np.array(self.items), tolerance_ns, source=source)


class _SampleWriter:
    """Encodes and writes samples on a thread beside the build (OpenCV's PNG encoder releases the GIL).

    A sample's files are written first, its row of the part list last, in
    submission order; at most ``depth`` samples wait, which bounds memory.
    """

    def __init__(self, out: Path, part_file: io.TextIOBase, depth: int = 4) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self.out, self.part_file = out, part_file
        self.rows = csv.writer(part_file)
        self.pool = ThreadPoolExecutor(max_workers=1)
        self.waiting: deque = deque()
        self.depth = depth

    def submit(self, sid: str, bgr: np.ndarray, xyz: np.ndarray, valid: np.ndarray, label: str, row: list) -> None:
        while len(self.waiting) >= self.depth:
            self.waiting.popleft().result()
        self.waiting.append(self.pool.submit(self._write, sid, bgr, xyz, valid, label, row))

    def _write(self, sid: str, bgr: np.ndarray, xyz: np.ndarray, valid: np.ndarray, label: str, row: list) -> None:
        write_png(self.out / "rgb" / f"{sid}.png", bgr)
        write_png(self.out / "xyz" / f"{sid}.png", encode_xyz(xyz, valid))
        write_atomic(self.out / "labels" / f"{sid}.txt", label.encode())
        self.rows.writerow(row)
        self.part_file.flush()

    def close(self) -> None:
        """Wait for every waiting sample; raise the first error."""
        try:
            while self.waiting:
                self.waiting.popleft().result()
        finally:
            self.pool.shutdown(wait=True)


def run_job(job: Job, rig: Rig, cfg: BuildConfig, out: Path, progress: bool = False,
            position: int = 0) -> JobResult:
    """Build one job's samples into ``out`` (its part list records each finished sample).

    ``progress`` shows a bar at line ``position`` (one line per parallel worker).
    """
    t_start = time.perf_counter()
    result = JobResult(job.key, job.name, job.chunk)
    parts = out / BUILD_DIR / "parts"
    part = parts / f"{job.key}.csv"
    done = {row[0] for row in _done_rows(part)}
    skipped: Counter[str] = Counter()
    camera = CameraModel.from_rig(rig.camera)
    T_cam_lidar = rig.extrinsics.T_cam_lidar.matrix()
    T_body_lidar = rig.extrinsics.T_body_lidar.matrix()
    params = UpsampleParams(cfg.method, cfg.kernel, cfg.gamma, cfg.kd_cap, cfg.kr_mode, cfg.sign)
    pre = FramePreprocessor(camera, T_cam_lidar, T_body_lidar, cfg.k, params, cfg.deskew, cfg.pose_mode)
    tol = int(cfg.pose_tolerance_ms * 1e6)
    hold = int(cfg.sync_window_ms * 1e6)
    off = rig.time_offsets
    fr = rig.frames

    with Recording(job.paths, name=job.name) as rec:
        result.damage = rec.damage
        cam_topic, lidar_info, pose_info, target_info = _topics(rec, rig, cfg)
        labeler = _Labeler(cfg, job, camera, rig)
        topics = {cam_topic, lidar_info.topic, pose_info.topic} | ({target_info.topic} if target_info else set())

        scans, poses, targets = _Stamped(), _Stamped(), _Stamped()
        pending: deque = deque()  # camera messages waiting for their scans and poses
        seen_frames: set[int] = set()
        stride_count = 0

        # the reading window: a chunk also reads the second before it, for its first frames' scans
        preroll = int((cfg.k / rig.lidar.scan_rate_hz) * NS) + hold + tol + NS
        start = None if job.start_ns is None else job.start_ns - preroll
        stop = None if job.stop_ns is None else job.stop_ns + hold + tol
        total = rec.topics[cam_topic].count
        if job.start_ns is not None:  # a chunk: its share of the frames, for the bar
            t0, t1 = rec.span_ns
            total = round(total * (job.stop_ns - job.start_ns) / max(t1 - t0 + 1, 1))  # type: ignore[operator]
        bar = None
        if progress:
            from tqdm import tqdm

            desc = job.name if job.start_ns is None else f"{job.name} [{job.chunk + 1}]"
            bar = tqdm(total=total, unit="frame", desc=desc, leave=False, position=position)
        part.parent.mkdir(parents=True, exist_ok=True)
        with open(part, "a", newline="", encoding="utf-8") as part_file:
            writer = _SampleWriter(out, part_file)

            def in_chunk(t: int) -> bool:
                return job.start_ns is None or job.start_ns <= t < job.stop_ns  # type: ignore[operator]

            def build_frame(msg) -> None:
                nonlocal stride_count
                try:
                    obj = rec.deserialize(msg)
                    raw_stamp, bgr = image_to_bgr(obj)
                except (FusionError, ValueError, cv2.error) as err:
                    if in_chunk(msg.log_ns):  # no stamp: the log time says which chunk counts it
                        result.frames += 1
                        _skip(result, skipped, "image_decode", f"{job.name}: frame logged at {msg.log_ns}: {err}")
                    return
                t = raw_stamp + off.camera_ns
                if not in_chunk(t):  # a frame of the chunk before, read for this chunk's scans
                    return
                result.frames += 1
                if bar is not None:
                    bar.update(1)
                if t in seen_frames:
                    _skip(result, skipped, "duplicate_stamp", f"{job.name}: two frames at {t} ns")
                    return
                seen_frames.add(t)
                stride_count += 1
                if (stride_count - 1) % cfg.frame_stride:
                    return
                sid = sample_id(job.name, t)
                if sid in done:
                    return
                if bgr.shape[:2] != (camera.height, camera.width):
                    _skip(result, skipped, "image_size", f"{job.name}: image {bgr.shape[1]}x{bgr.shape[0]}, "
                          f"rig camera {camera.width}x{camera.height}")
                    return
                n_before = scans.count_until(t)
                if n_before < cfg.k:
                    _skip(result, skipped, "few_scans", f"{job.name}: {n_before} scans before {t} ns, k = {cfg.k}")
                    return
                if not poses:
                    _skip(result, skipped, "no_pose", f"{job.name}: no pose message before {t} ns")
                    return
                traj = poses.trajectory(tol, f"{job.name} {pose_info.topic}")
                try:
                    frame = pre(scans.items[n_before - cfg.k : n_before], traj, t)
                    T_world_body = traj.at(t, cfg.pose_mode)[0]
                except PoseLookupError as err:
                    _skip(result, skipped, "no_pose", str(err))
                    return
                T_world_target = None
                if target_info is not None:
                    if not targets:
                        _skip(result, skipped, "no_target_pose", f"{job.name}: no target pose before {t} ns")
                        return
                    ttraj = targets.trajectory(tol, f"{job.name} {target_info.topic}")
                    try:
                        T_world_target = ttraj.at(t, cfg.pose_mode)[0]
                    except PoseLookupError as err:
                        _skip(result, skipped, "no_target_pose", str(err))
                        return
                boxes = labeler.boxes(sid, raw_stamp, T_world_body, T_world_target)
                if boxes is None:  # other sources: a label problem, left unbuilt for --resume after the fix
                    if labeler.source == "truth":
                        _skip(result, skipped, "no_truth", f"{job.name}: no sidecar entry for the frame at "
                              f"{raw_stamp}")
                    return
                for k, v in frame.cloud.dropped.items():
                    result.dropped_points[k] = result.dropped_points.get(k, 0) + v
                split = job.split or _frame_split(sid, cfg.splits.ratios, cfg.splits.seed)
                writer.submit(sid, bgr, frame.xyz, frame.valid, to_yolo_lines(boxes, camera.width, camera.height),
                              [sid, split, job.subset, job.name, t, frame.projected, int(frame.valid.sum()),
                               len(boxes), f"rgb/{sid}.png", f"xyz/{sid}.png", f"labels/{sid}.txt"])
                result.samples += 1

            try:
                for msg in rec.messages(topics, start, stop):
                    if msg.topic == lidar_info.topic:
                        try:
                            cloud = decode_cloud(msg.msgtype, msg.data, msg.serialization)
                        except FusionError as err:
                            result.examples.setdefault("lidar_decode", str(err))
                            result.skipped["lidar_decode"] = result.skipped.get("lidar_decode", 0) + 1
                            continue
                        stamp = cloud.stamp_ns + off.lidar_ns
                        if not scans.insert(stamp, Scan(cloud.xyz, stamp, cloud.offsets_ns)):
                            result.skipped["duplicate_scan"] = result.skipped.get("duplicate_scan", 0) + 1
                    elif msg.topic == pose_info.topic or (target_info and msg.topic == target_info.topic):
                        store, child = (poses, fr.body) if msg.topic == pose_info.topic else \
                            (targets, cfg.labels.target_frame)
                        for stamp, T in poses_of(rec.deserialize(msg), msg.msgtype, fr.world, child):
                            store.insert(stamp + off.pose_ns, T)
                    else:
                        pending.append(msg)
                    # frames whose scans and poses have all arrived
                    while pending and msg.log_ns >= pending[0].log_ns + hold:
                        build_frame(pending.popleft())
                    # keep k scans for the oldest waiting frame plus those arriving while it waits,
                    # and the poses those scans need
                    scans.keep_last(cfg.k + 400)
                    if len(scans):
                        for store in (poses, targets):
                            store.drop_before(scans.stamps[0] - tol - NS)
                while pending:
                    build_frame(pending.popleft())
            finally:
                writer.close()
                if bar is not None:
                    bar.close()
        result.label_problems = labeler.problems
    result.skipped.update(skipped)
    result.seconds = time.perf_counter() - t_start
    if not result.label_problems:  # a job with label problems stays unfinished for --resume
        write_atomic(parts / f"{job.key}.done.json", json.dumps(asdict(result)).encode())
    return result


def _skip(result: JobResult, skipped: Counter, reason: str, example: str) -> None:
    skipped[reason] += 1
    result.examples.setdefault(reason, example)


# -- the whole build ---------------------------------------------------------------------------

def _sha256(path: Path) -> tuple[str, int]:
    h = hashlib.sha256()
    n = 0
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
                n += len(block)
    return h.hexdigest(), n


def brightness_stats(paths: list[str], rig: Rig, frames: int = 12) -> dict[str, float]:
    """Mean and percentiles of the grey level of up to ``frames`` images spread over a recording."""
    with Recording(paths) as rec:
        topic = _camera_topic(rec, rig)
        rec.require("camera", topic, CAMERA_TYPES)
        every = max(rec.topics[topic].count // frames, 1)
        values = []
        for i, msg in enumerate(rec.messages([topic])):
            if i % every:
                continue
            try:
                _, bgr = image_to_bgr(rec.deserialize(msg))
            except FusionError:
                continue
            values.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
            if len(values) >= frames:
                break
    if not values:
        return {"frames": 0, "mean": float("nan"), "p10": float("nan"), "p90": float("nan")}
    allpx = np.concatenate([v.ravel() for v in values])
    return {"frames": len(values), "mean": float(allpx.mean()), "p10": float(np.percentile(allpx, 10)),
            "p90": float(np.percentile(allpx, 90))}


def suggest_subset(stats: dict[str, float]) -> str:
    """A lighting subset from image brightness: bright is GL, dim LL, near black CD (GL-D needs a person)."""
    if stats["mean"] >= 60:
        return "GL"
    if stats["mean"] >= 12:
        return "LL"
    return "CD"


def _fingerprint(cfg: BuildConfig, rig: Rig, entries: list[Entry]) -> str:
    doc = {"config": cfg.model_dump(mode="json"), "rig": rig.model_dump(mode="json"),
           "recordings": [{"name": e.name, "paths": [str(Path(p).resolve()) for p in e.paths], "subset": e.subset,
                            "split": e.split}
                          for e in entries]}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _prepare_out(out: Path, fingerprint: str, resume: bool, overwrite: bool) -> bool:
    """Make ``out`` ready: new, resumed (same build), or replaced (``overwrite``); refuse anything else.

    Returns False when ``resume`` finds the same build already finished.
    """
    state = out / BUILD_DIR / "state.json"
    if out.exists() and not out.is_dir():
        raise StateError(f"{out}: is a file, not a dataset folder; choose another --out")
    if out.exists() and any(out.iterdir()):
        ours = (out / "dataset.yaml").is_file() or state.is_file()
        if overwrite:
            if not ours:
                raise StateError(f"{out}: not a fusion dataset; refusing to overwrite it (choose another --out)")
            for name in ("rgb", "xyz", "labels", BUILD_DIR):
                shutil.rmtree(out / name, ignore_errors=True)
            for name in ("samples.csv", "dataset.yaml", "build_report.json"):
                (out / name).unlink(missing_ok=True)
        elif resume and state.is_file():
            old = json.loads(state.read_text())["fingerprint"]
            if old != fingerprint:
                raise StateError(f"{out}: holds a build of other recordings or settings; use --overwrite to replace "
                                 "it, or another --out")
        elif resume and (out / "dataset.yaml").is_file():
            done = yaml.safe_load((out / "dataset.yaml").read_text(encoding="utf-8")).get("fingerprint")
            if done != fingerprint:
                raise StateError(f"{out}: holds a finished build of other recordings or settings; use --overwrite "
                                 "to replace it, or another --out")
            return False  # complete already: nothing to do
        else:
            raise StateError(f"{out}: already exists and is not empty; use --resume to continue a build, "
                             "--overwrite to replace it, or another --out")
    for name in ("rgb", "xyz", "labels", f"{BUILD_DIR}/parts"):
        (out / name).mkdir(parents=True, exist_ok=True)
    # files a killed build was writing (write_atomic's temporary names): never part of the dataset
    for folder in (out, out / "rgb", out / "xyz", out / "labels", out / BUILD_DIR, out / BUILD_DIR / "parts"):
        for tmp in folder.glob(".*.tmp"):
            tmp.unlink()
    write_atomic(state, json.dumps({"fingerprint": fingerprint}).encode())
    return True


def _jobs(entries: list[Entry], workers: int, rig: Rig) -> list[Job]:
    """One job per recording; a long recording is cut into time chunks when there are more cores than recordings."""
    jobs = []
    chunks = max(1, workers // max(len(entries), 1)) if workers > len(entries) else 1
    for i, e in enumerate(entries):
        paths = [str(p) for p in e.paths]
        if chunks == 1:
            jobs.append(Job(i, e.name, paths, e.subset or "", e.split))
            continue
        with Recording(paths) as rec:
            t0, t1 = rec.span_ns
        edges = np.linspace(t0, t1 + 1, chunks + 1).astype(np.int64)
        for c in range(chunks):
            jobs.append(Job(i, e.name, paths, e.subset or "", e.split, int(edges[c]), int(edges[c + 1]), c))
    return jobs


def _run_job_star(args: tuple) -> JobResult:
    return run_job(*args)


def build_dataset(entries: list[Entry], rig: Rig, cfg: BuildConfig, out: Path, *, resume: bool = False,
                  overwrite: bool = False, workers: int = 1, progress: bool = False,
                  say: Callable[[str], None] = lambda s: None) -> BuildSummary:
    """Build the dataset of ``entries`` into ``out``.

    Raises:
        InputError: an untagged recording (with a suggested subset), a missing
            or wrong topic, missing sidecars or label files.
        StateError: ``out`` holds something else (see ``resume`` / ``overwrite``).
    """
    t0 = time.perf_counter()
    if not entries:
        raise InputError("no recordings given")
    for e in entries:
        e.name = e.name or Path(e.paths[0]).name.removesuffix(".bag").removesuffix(".mcap")
    names = [e.name for e in entries]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise InputError(f"two recordings are called {sorted(dup)[0]!r}; give them distinct names in the manifest")
    seen: dict[str, str] = {}
    for name in names:  # names become sample ids: two names of one safe form would share files
        first = seen.setdefault(safe_name(name), name)
        if first != name:
            raise InputError(f"recordings {first!r} and {name!r} both give sample ids {safe_name(name)}_*; "
                             "give them distinct names in the manifest")
    untagged = [e for e in entries if e.subset is None]
    if untagged:
        lines = []
        for e in untagged:
            stats = brightness_stats([str(p) for p in e.paths], rig)
            lines.append(f"{e.paths[0]}: mean grey {stats['mean']:.1f} (10-90 %: {stats['p10']:.0f}-"
                         f"{stats['p90']:.0f}) over {stats['frames']} frames, suggested subset "
                         f"{suggest_subset(stats)}")
        raise InputError(f"{len(untagged)} recording(s) have no subset (GL, LL, CD, GL-D); tag them in a manifest or "
                         "with --subset: " + "; ".join(lines))
    if cfg.labels.source == "auto":
        from fusion_data.synth.truth import truth_path

        missing = [e.paths[0] for e in entries if not truth_path(Path(e.paths[0])).is_file()]
        if missing:
            raise InputError(f"{missing[0]}: no labels: it has no synthetic sidecar; give --labels DIR, "
                             "--auto-label TOPIC or --no-labels")
        cfg = cfg.model_copy(update={"labels": cfg.labels.model_copy(update={"source": "truth"})})
    if cfg.labels.source == "dir":
        read_imported_labels(Path(cfg.labels.path), rig.camera.width, rig.camera.height, cfg.classes)  # type: ignore[arg-type]
    if cfg.splits.by == "recording":
        assign_splits(entries, tuple(cfg.splits.ratios), cfg.splits.seed)  # type: ignore[arg-type]
    else:
        warnings.warn("splitting by frame puts near-identical neighbouring frames of one flight into different "
                      "splits: test results will be optimistic", stacklevel=2)
        for e in entries:
            e.split = None
    for e in entries:  # every recording opens and has its topics before anything is written
        with Recording(e.paths, name=e.name) as rec:
            _topics(rec, rig, cfg)
    out = Path(out)
    fingerprint = _fingerprint(cfg, rig, entries)
    if not _prepare_out(out, fingerprint, resume, overwrite):
        report = json.loads((out / "build_report.json").read_text())
        doc = yaml.safe_load((out / "dataset.yaml").read_text(encoding="utf-8"))
        say(f"  {out}: already complete")
        return BuildSummary(out, report["samples"], report["frames"], report["skipped"], report["seconds"],
                            [JobResult(**j) for j in report["jobs"]], doc["counts"], report["damage"])
    jobs = _jobs(entries, workers, rig)
    parts = out / BUILD_DIR / "parts"
    results: dict[str, JobResult] = {}
    todo = []
    for job in jobs:
        done = parts / f"{job.key}.done.json"
        if resume and done.is_file():
            results[job.key] = JobResult(**json.loads(done.read_text()))
        else:
            todo.append(job)
    if workers <= 1 or len(todo) <= 1:
        for job in todo:
            results[job.key] = run_job(job, rig, cfg, out, progress)
            say(_job_line(results[job.key]))
    else:
        from concurrent.futures import ProcessPoolExecutor
        import multiprocessing

        # fork where there is one: the workers start at once with the compiled kernels loaded
        method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context(method)) as pool:
            args = [(job, rig, cfg, out, progress, i % workers) for i, job in enumerate(todo)]
            for res in pool.map(_run_job_star, args):
                results[res.key] = res
                say(_job_line(res))
    ordered = [results[j.key] for j in jobs]
    problems = [p for r in ordered for p in r.label_problems]
    if problems:
        raise InputError(f"{len(problems)} label problem(s); the other samples are written, fix the labels and run "
                         "again with --resume: " + "; ".join(problems[:20]) + ("; ..." if len(problems) > 20 else ""))
    return _finish(out, entries, jobs, ordered, rig, cfg, fingerprint, time.perf_counter() - t0)


def _job_line(r: JobResult) -> str:
    skipped = ", ".join(f"{k} {v}" for k, v in sorted(r.skipped.items())) or "none"
    chunk = f" (chunk {r.chunk})" if r.chunk else ""
    return f"  {r.name}{chunk}: {r.samples} samples from {r.frames} frames in {r.seconds:.1f} s; skipped: {skipped}"


def _finish(out: Path, entries: list[Entry], jobs: list[Job], results: list[JobResult], rig: Rig,
            cfg: BuildConfig, fingerprint: str, seconds: float) -> BuildSummary:
    """Merge the part lists into samples.csv, write dataset.yaml and build_report.json."""
    parts = out / BUILD_DIR / "parts"
    rows = [row for job in jobs for row in _done_rows(parts / f"{job.key}.csv")]
    order = {e.name: i for i, e in enumerate(entries)}
    rows.sort(key=lambda r: (order[r[3]], int(r[4])))  # recordings in manifest order, frames in time order
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SAMPLE_COLUMNS)
    w.writerows(rows)
    write_atomic(out / "samples.csv", buf.getvalue().encode())
    counts = {s: {sp: 0 for sp in SPLITS} for s in SUBSETS}
    for r in rows:
        counts[r[2]][r[1]] += 1
    per_recording = Counter(r[3] for r in rows)
    recordings = []
    for e in entries:
        files = []
        for p in e.paths:
            digest, size = _sha256(p)
            files.append({"path": str(Path(p).resolve()), "sha256": digest, "bytes": size})
        recordings.append({"name": e.name, "subset": e.subset, "split": e.split or "by frame", "notes": e.notes,
                           "files": files, "samples": per_recording[e.name]})
    doc = {
        "format_version": FORMAT_VERSION,
        "classes": cfg.classes,
        "channels": list(CHANNELS),
        "image_size": [rig.camera.width, rig.camera.height],
        "xyz_encoding": XYZ_ENCODING,
        "samples": len(rows),
        "counts": counts,
        "recordings": recordings,
        "build": cfg.model_dump(mode="json"),
        "rig": rig.model_dump(mode="json"),
        "fingerprint": fingerprint,  # of the config, rig and recordings: lets --resume recognise the build
    }
    write_atomic(out / "dataset.yaml", yaml.safe_dump(doc, sort_keys=False).encode())
    skipped: Counter[str] = Counter()
    for r in results:
        skipped.update(r.skipped)
    damage = [d for r in results for d in r.damage]
    report = {"seconds": seconds, "samples": len(rows), "frames": sum(r.frames for r in results),
              "skipped": dict(skipped), "skip_reasons": SKIP_REASONS, "damage": sorted(set(damage)),
              "jobs": [asdict(r) for r in results]}
    write_atomic(out / "build_report.json", json.dumps(report, indent=1).encode())
    shutil.rmtree(out / BUILD_DIR, ignore_errors=True)
    return BuildSummary(out, len(rows), report["frames"], dict(skipped), seconds, results, counts,
                        sorted(set(damage)))
