"""The synthetic recorder: runs the world, the sensors and the clocks, and writes one recording.

Streams and their clocks, as on the real drone:

- camera (10 Hz from the rig), Image bgra8 or CompressedImage jpeg, plus
  CameraInfo with the same stamp; stamps jitter by a fraction of a
  millisecond and arrive 25-35 ms late (exposure, rectification, USB);
- LiDAR scans at the rig's rate (100 Hz), header stamp = timebase = time of
  the first point, per-point offsets (10 us apart on the Mid-40); logged 1-3 ms
  after the scan ends. A Livox sensor writes CustomMsg or PointCloud2
  (PointXYZRTLT) as ``lidar_msg`` says, a spinning one PointCloud2 as
  velodyne_pointcloud does (PointXYZIRT, its no-return beams left out).
  ``SynthConfig.lidar`` names a preset that replaces the rig's LiDAR: the
  whole recording, its sidecar's rig included, is then that sensor's;
- mavros pose and body velocity (100 Hz), IMU (200 Hz), motion-capture
  poses of the target or distractor (100 Hz), static TF at the start.

Work is done in windows of 0.1 s; messages wait in a heap and are written in
log-time order once no later window can produce an earlier one. Memory stays
bounded by one window whatever the duration.

Everything random comes from independent streams of one seed, so a seed gives
byte-identical message payloads on every run.
"""

from __future__ import annotations

import heapq
import shutil
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from fusion_data.dataset.sidecar import BOX_CONVENTION, TRUTH_FORMAT, TRUTH_VERSION, truth_path
from fusion_data.errors import ConfigError, InputError, StateError
from fusion_data.files import check_out_dir, fs_error, os_error_cause
from fusion_data.lidar_models import Lidar
from fusion_data.preprocess.geometry import invert, rot_to_quat
from fusion_data.rig import Rig, load_rig
from fusion_data.staging import replace_path, staging_path
from fusion_data.synth.camera import CameraSim
from fusion_data.synth.config import FORMAT_SUFFIX, LidarMessage, SynthConfig
from fusion_data.synth.encode import CUSTOM_POINT_ROS1, LIVOX_PC2_DTYPE, VELODYNE_PC2_DTYPE, MessageEncoder
from fusion_data.synth.lidar import ScanPoints, sim_lidar
from fusion_data.synth.scene import Scene
from fusion_data.synth.truth import CLASSES, TruthRecorder
from fusion_data.synth.world import build_world
from fusion_data.synth.writers import open_writer, profile_of

WINDOW_S = 0.1
NS = 1_000_000_000


@dataclass
class SynthSummary:
    """What a synthetic recording run wrote."""

    path: Path
    truth: Path
    format: str
    duration_s: float
    counts: dict[str, int]
    bytes: int
    wall_s: float
    layout: str
    frames_with_target: int = 0
    frames: int = 0


def default_output(cfg: SynthConfig, folder: Path = Path("data")) -> Path:
    """``data/gl-hover-s0.bag`` style name for a config."""
    return folder / f"{cfg.scenario.lower()}-{cfg.flight}-s{cfg.seed}{FORMAT_SUFFIX[cfg.format]}"


def _recording_size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size


def _stamps(rng: np.random.Generator, rate: float, duration: float, offset: float, jitter: float) -> np.ndarray:
    """Sample times (s) of a periodic stream with Gaussian jitter (clipped to 3 sigma)."""
    n = int(np.floor((duration - offset) * rate - 1e-9)) + 1 if duration > offset else 0
    base = offset + np.arange(n) / rate
    if jitter > 0:
        base = base + np.clip(rng.normal(0, jitter, n), -3 * jitter, 3 * jitter)
    return np.clip(base, 0, None)


class _Stream:
    """A topic with its precomputed sample times and a cursor."""

    def __init__(self, handle: object, times: np.ndarray, latency: tuple[float, float], rng: np.random.Generator):
        self.handle = handle
        self.times = times
        self.lat = rng.uniform(latency[0], latency[1], len(times))
        self.cursor = 0
        self.count = 0

    def take(self, t_end: float) -> np.ndarray:
        """Indices of the samples with time < t_end not taken yet."""
        start = self.cursor
        stop = int(np.searchsorted(self.times, t_end, side="left"))
        self.cursor = max(stop, start)
        return np.arange(start, self.cursor)


def pose_topic(rig: Rig) -> str:
    """The rig's pose topic: the synthetic detector flies, so a rig without one cannot record it.

    Raises:
        ConfigError: the rig has no ``topics.pose``.
    """
    if rig.topics.pose is None:
        raise ConfigError(f"rig {rig.name!r}: the synthetic detector flies, so its rig needs topics.pose")
    return rig.topics.pose


def synthesize(cfg: SynthConfig, out: Path, *, overwrite: bool = False, progress: bool = False,
               rig: Rig | None = None) -> SynthSummary:
    """Write one synthetic recording and its ground-truth sidecar.

    Args:
        cfg: what to record.
        out: recording path (``.bag`` / ``.mcap`` file, or a ROS2 bag directory).
        overwrite: replace an existing recording at ``out``.
        progress: show a progress bar.
        rig: the rig (loaded from ``cfg.rig`` when not given); ``cfg.lidar`` replaces its LiDAR.

    Raises:
        StateError: ``out`` or its sidecar exists and ``overwrite`` is false, or ``out``'s folder is a file
            or cannot be written (checked before any work).
        InputError: the recording cannot be written (a full disk): nothing is left of it, and what was at
            ``out`` before is kept.
    """
    wall0 = time.perf_counter()
    rig = rig or load_rig(cfg.rig)
    if cfg.lidar is not None:
        rig = rig.model_copy(update={"lidar": Lidar.model_validate(cfg.lidar)})
    pose_topic(rig)  # before anything is written
    out = Path(out)
    truth_file = truth_path(out)
    _check_target(out, truth_file, overwrite)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        staging = staging_path(out)
        if staging.exists():
            shutil.rmtree(staging)
        staging.mkdir()
    except OSError as err:
        raise fs_error(out.parent, err, "cannot create the recording's folder") from err
    try:
        recorder = _Recorder(cfg, rig, staging / out.name, out)
        summary = recorder.run(staging / truth_file.name, progress, out.name)
        # the recording first, its sidecar last: a sidecar never exists without its recording
        replace_path(staging / out.name, out)
        replace_path(staging / truth_file.name, truth_file)
        summary.path, summary.truth = out, truth_file
        summary.bytes = _recording_size(out)
    except OSError as err:
        raise InputError(f"{out}: cannot write the recording: {os_error_cause(err)}") from err
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    summary.wall_s = time.perf_counter() - wall0
    return summary


def _velodyne_cloud(pts: ScanPoints, sl: slice, offsets_ns: np.ndarray) -> np.ndarray:
    """One scan as velodyne_pointcloud publishes it: the beams with a return, their intensity, ring and
    time (s after the header stamp)."""
    returned = np.flatnonzero(np.any(pts.xyz[sl] != 0, axis=1))
    xyz = pts.xyz[sl][returned]
    cloud = np.zeros(len(returned), VELODYNE_PC2_DTYPE)
    cloud["x"], cloud["y"], cloud["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    cloud["intensity"] = pts.reflectivity[sl][returned]
    cloud["ring"] = pts.line[sl][returned]
    cloud["time"] = offsets_ns[returned] * 1e-9
    return cloud


def _check_target(out: Path, truth_file: Path, overwrite: bool) -> None:
    """Refuse an existing recording or sidecar (naming the one that exists), or a folder that cannot take it."""
    check_out_dir(out.parent, "recording's folder")
    if overwrite:
        return
    if out.exists():
        raise StateError(f"{out}: already exists (use --overwrite to replace it)")
    if truth_file.exists():
        raise StateError(f"{truth_file}: already exists, the ground truth of another {out.name} "
                         "(use --overwrite to replace both)")


class _Recorder:
    """One recording in progress: the world, the sensors, the streams and the write heap."""

    def __init__(self, cfg: SynthConfig, rig: Rig, path: Path, final: Path) -> None:
        self.cfg, self.rig = cfg, rig
        seq = np.random.SeedSequence([cfg.seed, 0x5EED])
        r_time, self.r_cam, r_lidar, self.r_imu, r_noise = (np.random.default_rng(s) for s in seq.spawn(5))
        self.world = build_world(cfg.scenario, cfg.flight, cfg.seed, cfg.world.layout, cfg.world.look_away_fraction)
        scene = Scene(self.world)
        self.T_body_lidar = rig.extrinsics.T_body_lidar.matrix()
        self.T_lidar_cam = invert(rig.extrinsics.T_cam_lidar.matrix())
        self.camera = CameraSim(rig.camera, scene, self.T_body_lidar @ self.T_lidar_cam, r_noise)
        self.lidar = sim_lidar(scene, self.world.detector, self.T_body_lidar, rig.lidar, r_lidar)
        # CustomMsg is Livox-only: a spinning LiDAR publishes PointCloud2 the Velodyne way whatever lidar_msg says
        self.lidar_msg: LidarMessage | Literal["velodyne"] = \
            "velodyne" if rig.lidar.kind == "spinning" else cfg.lidar_msg
        self.enc = MessageEncoder(profile_of(cfg.format))
        self.writer = open_writer(cfg.format, path, cfg.compression)
        self.heap: list[tuple[int, int, object, bytes]] = []
        self.order = 0
        self.points_per_scan = self.lidar.points_per_scan
        # which UAV each shape belongs to (-1: the world), to count LiDAR returns per UAV
        self.body_names = list(self.world.bodies)
        self.body_of_shape = np.full(len(scene.owner), -1)
        for b, name in enumerate(self.body_names):
            self.body_of_shape[list(scene.body_range[name])] = b
        self.recent_hits: deque[tuple[float, np.ndarray]] = deque()
        self._open_streams(r_time)
        header = {
            "format": TRUTH_FORMAT, "version": TRUTH_VERSION, "recording": final.name,
            "scenario": cfg.scenario, "seed": cfg.seed, "flight": cfg.flight, "layout": self.world.layout,
            "dark_background": self.world.flight["dark_background"], "classes": list(CLASSES),
            "uavs": sorted(self.world.bodies), "camera_topic": self.topics["camera"],
            "image_size": [rig.camera.width, rig.camera.height], "box_convention": BOX_CONVENTION,
            "start_time_ns": cfg.start_time_ns,
            "flight_params": {k: v for k, v in self.world.flight.items() if k != "dark_background"},
            "config": cfg.model_dump(mode="json"), "rig": rig.model_dump(mode="json"),
        }
        self.truth = TruthRecorder(self.camera, self.T_lidar_cam, rig.lidar, header)

    def _open_streams(self, r_time: np.random.Generator) -> None:
        """Register the topics and draw every stream's sample times and transport latencies."""
        cfg, rig, tp, dur = self.cfg, self.rig, self.rig.topics, self.cfg.duration_s
        w = self.writer
        raw = cfg.image == "raw"
        cam_topic = tp.camera if raw else tp.camera.rstrip("/") + "/compressed"
        cam_type = "sensor_msgs/msg/Image" if raw else "sensor_msgs/msg/CompressedImage"
        lidar_type = self.enc.livox_type if self.lidar_msg == "custom" else "sensor_msgs/msg/PointCloud2"
        scan_period = 1.0 / rig.lidar.scan_rate_hz
        pose_times = _stamps(r_time, cfg.rates.pose_hz, dur, 0.0, 2e-4)
        pose = pose_topic(rig)
        self.topics = {"camera": cam_topic, "lidar": tp.lidar, "pose": pose, "/tf_static": "/tf_static"}
        self.tf = w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latched=True)
        self.streams: dict[str, _Stream] = {
            "camera": _Stream(w.add_topic(cam_topic, cam_type, sensor=True),
                              _stamps(r_time, rig.camera.rate_hz, dur, 0.5 / rig.camera.rate_hz, 3e-4),
                              (0.025, 0.035), r_time),
            "lidar": _Stream(w.add_topic(tp.lidar, lidar_type, sensor=True),
                             _stamps(r_time, rig.lidar.scan_rate_hz, dur - scan_period + 1e-9, 0.0, 0.0),
                             (scan_period + 0.001, scan_period + 0.003), r_time),
            "pose": _Stream(w.add_topic(pose, "geometry_msgs/msg/PoseStamped"), pose_times, (0.001, 0.004),
                            r_time),
        }
        self.info = None
        if tp.camera_info:
            self.info = w.add_topic(tp.camera_info, "sensor_msgs/msg/CameraInfo")
            self.topics["camera_info"] = tp.camera_info
        if tp.velocity:  # mavros publishes the body velocity on the pose's clock
            self.streams["velocity"] = _Stream(w.add_topic(tp.velocity, "geometry_msgs/msg/TwistStamped"),
                                               pose_times, (0.001, 0.004), r_time)
            self.topics["velocity"] = tp.velocity
        if tp.imu:
            self.streams["imu"] = _Stream(w.add_topic(tp.imu, "sensor_msgs/msg/Imu", sensor=True),
                                          _stamps(r_time, cfg.rates.imu_hz, dur, 0.0, 1e-4), (0.0005, 0.002), r_time)
            self.topics["imu"] = tp.imu
        for name in self.world.bodies:
            topic = {"target": tp.target_pose, "distractor": tp.distractor_pose}[name]
            if topic:
                self.streams[f"mocap:{name}"] = _Stream(w.add_topic(topic, "geometry_msgs/msg/PoseStamped"),
                                                        _stamps(r_time, cfg.rates.mocap_hz, dur, 0.0, 0.0),
                                                        (0.002, 0.005), r_time)
                self.topics[f"mocap:{name}"] = topic

    # -- the write heap -----------------------------------------------------------------
    def stamp(self, t: float) -> int:
        """Recording time (s) -> clock (ns)."""
        return self.cfg.start_time_ns + int(round(t * NS))  # noqa: RUF046 - numpy 1.x rounds its scalars to floats

    def push(self, log_ns: int, handle: object, data: bytes) -> None:
        heapq.heappush(self.heap, (log_ns, self.order, handle, data))
        self.order += 1

    def flush(self, before_ns: int) -> None:
        """Write every waiting message logged before ``before_ns`` (no later window can log earlier)."""
        while self.heap and self.heap[0][0] < before_ns:
            log_ns, _, handle, data = heapq.heappop(self.heap)
            self.writer.write(handle, log_ns, data)

    # -- the streams ---------------------------------------------------------------------
    def static_tf(self) -> None:
        fr, t0 = self.rig.frames, self.cfg.start_time_ns
        T_bl, T_lc = self.T_body_lidar, self.T_lidar_cam
        self.push(t0, self.tf, self.enc.tf_message(t0, [
            (fr.body, fr.lidar, T_bl[:3, 3], rot_to_quat(T_bl[:3, :3])),
            (fr.lidar, fr.camera, T_lc[:3, 3], rot_to_quat(T_lc[:3, :3])),
        ]))

    def lidar_scans(self, t_end: float) -> None:
        """All scans starting before ``t_end``: one cast for the window, then one message per scan."""
        s, n, fid = self.streams["lidar"], self.points_per_scan, self.rig.frames.lidar
        idx = s.take(t_end)
        if not len(idx):
            return
        pts = self.lidar.measure(float(s.times[idx[0]]), n * len(idx))
        for j, i in enumerate(idx):
            sl = slice(j * n, (j + 1) * n)
            ts = self.stamp(s.times[i])
            self.push(ts + int(s.lat[i] * NS), s.handle, self._scan_message(pts, sl, ts, fid, s.count))
            s.count += 1
            body = self.body_of_shape[pts.shape[sl][pts.shape[sl] >= 0]]
            self.recent_hits.append((float(s.times[i]), np.bincount(body[body >= 0], minlength=len(self.body_names))))

    def _scan_message(self, pts: ScanPoints, sl: slice, ts: int, fid: str, seq: int) -> bytes:
        """The message of the scan ``pts[sl]`` stamped ``ts`` (its first point's time), in the sensor's format."""
        offsets = pts.offset_ns[sl] - pts.offset_ns[sl][0]
        if self.lidar_msg == "velodyne":
            return self.enc.pointcloud2(ts, fid, seq, _velodyne_cloud(pts, sl, offsets))
        n = len(offsets)
        if self.lidar_msg == "custom":
            arr = np.zeros(n, CUSTOM_POINT_ROS1)
            arr["offset_time"] = offsets
            arr["reflectivity"] = pts.reflectivity[sl]
        else:
            arr = np.zeros(n, LIVOX_PC2_DTYPE)
            arr["intensity"] = pts.reflectivity[sl]
            arr["timestamp"] = ts + offsets.astype(np.float64)
        arr["x"], arr["y"], arr["z"] = pts.xyz[sl, 0], pts.xyz[sl, 1], pts.xyz[sl, 2]
        arr["tag"], arr["line"] = pts.tag[sl], pts.line[sl]
        if self.lidar_msg == "custom":
            return self.enc.livox_custom(ts, fid, seq, ts, arr)
        return self.enc.pointcloud2(ts, fid, seq, arr)

    def _poses(self, key: str, motion: object, t_end: float, frame_id: str) -> tuple[np.ndarray, np.ndarray]:
        """PoseStamped messages of ``motion`` for stream ``key``; returns (times, indices) taken."""
        s = self.streams[key]
        idx = s.take(t_end)
        tt = s.times[idx]
        if len(idx):
            R, p = motion.pose(tt)  # type: ignore[attr-defined]
            q = rot_to_quat(R)
            for j, i in enumerate(idx):
                ts = self.stamp(tt[j])
                self.push(ts + int(s.lat[i] * NS), s.handle, self.enc.pose_stamped(ts, frame_id, s.count, p[j], q[j]))
                s.count += 1
        return tt, idx

    def navigation(self, t_end: float) -> None:
        """mavros pose and body velocity, IMU, and the motion-capture poses of the UAVs."""
        det, fr = self.world.detector, self.rig.frames
        tt, idx = self._poses("pose", det, t_end, fr.world)
        if "velocity" in self.streams and len(idx):
            sv = self.streams["velocity"]
            sv.take(t_end)
            R, _ = det.pose(tt)
            v_body = np.einsum("nji,nj->ni", R, det.velocity(tt))
            w_body = det.angular_velocity_body(tt)
            for j, i in enumerate(idx):
                ts = self.stamp(tt[j])
                self.push(ts + int(sv.lat[i] * NS), sv.handle,
                          self.enc.twist_stamped(ts, fr.body, sv.count, v_body[j], w_body[j]))
                sv.count += 1
        if "imu" in self.streams:
            s = self.streams["imu"]
            idx = s.take(t_end)
            if len(idx):
                tt = s.times[idx]
                R, _ = det.pose(tt)
                q = rot_to_quat(R)
                gyro = det.angular_velocity_body(tt) + self.r_imu.normal(0, 0.002, (len(tt), 3))
                acc = det.specific_force_body(tt) + self.r_imu.normal(0, 0.02, (len(tt), 3))
                for j, i in enumerate(idx):
                    ts = self.stamp(tt[j])
                    self.push(ts + int(s.lat[i] * NS), s.handle,
                              self.enc.imu(ts, fr.body, s.count, q[j], gyro[j], acc[j]))
                    s.count += 1
        for name, (_, motion) in self.world.bodies.items():
            if f"mocap:{name}" in self.streams:
                self._poses(f"mocap:{name}", motion, t_end, fr.world)

    def camera_frames(self, t_end: float) -> None:
        """Render, encode and log each frame before ``t_end`` with its CameraInfo and ground truth."""
        s, cam, fid = self.streams["camera"], self.rig.camera, self.rig.frames.camera
        model, D = cam.distortion
        for i in s.take(t_end):
            t = float(s.times[i])
            ts = self.stamp(t)
            render = self.camera.render(t, self.r_cam)
            log = ts + int(s.lat[i] * NS)
            if self.cfg.image == "raw":
                data = self.enc.image(ts, fid, s.count, cv2.cvtColor(render.bgr, cv2.COLOR_BGR2BGRA), "bgra8")
            else:
                ok, jpg = cv2.imencode(".jpg", render.bgr, [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
                if not ok:
                    raise RuntimeError("OpenCV could not encode a JPEG frame")
                data = self.enc.compressed_image(ts, fid, s.count, jpg.tobytes(), "bgr8; jpeg compressed bgr8")
            self.push(log, s.handle, data)
            if self.info is not None:
                self.push(log + 10_000, self.info,
                          self.enc.camera_info(ts, fid, s.count, cam.width, cam.height, cam.K, D, model))
            # LiDAR returns on each UAV in the 0.1 s before the frame
            while self.recent_hits and self.recent_hits[0][0] < t - 0.1:
                self.recent_hits.popleft()
            hits = sum((c for tt, c in self.recent_hits if tt <= t), np.zeros(len(self.body_names), np.int64))
            self.truth.add_frame(s.count, ts, t, render, dict(zip(self.body_names, hits.tolist(), strict=True)))
            s.count += 1

    def run(self, truth_file: Path, progress: bool, label: str) -> SynthSummary:
        """Record the whole duration window by window, then finish the file and the sidecar."""
        dur = self.cfg.duration_s
        n_windows = int(np.ceil(dur / WINDOW_S))
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n_windows, unit="win", desc=f"synth {label}", leave=False)
        try:
            self.static_tf()
            for w in range(n_windows):
                t_end = min((w + 1) * WINDOW_S, dur + 1e-9)
                self.lidar_scans(t_end)
                self.navigation(t_end)
                self.camera_frames(t_end)
                self.flush(self.stamp(t_end))
                if bar is not None:
                    bar.update(1)
            self.flush(2**63 - 1)
            self.writer.close()
        except BaseException:
            self.writer.abort()
            raise
        finally:
            if bar is not None:
                bar.close()
        self.truth.write(truth_file)
        counts = {self.topics[k]: st.count for k, st in self.streams.items()}
        if self.info is not None:
            counts[self.topics["camera_info"]] = self.streams["camera"].count
        counts["/tf_static"] = 1
        frames = self.truth.frames
        with_target = sum(any(o["class"] == "target" and o["visible"] for o in f["objects"]) for f in frames)
        return SynthSummary(path=Path(), truth=truth_file, format=self.cfg.format, duration_s=dur, counts=counts,
                            bytes=0, wall_s=0.0, layout=self.world.layout, frames_with_target=with_target,
                            frames=len(frames))
