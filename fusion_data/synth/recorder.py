"""The synthetic recorder: runs the world, the sensors and the clocks, and writes one recording.

Streams and their clocks, as on the real drone:

- camera (10 Hz from the rig), Image bgra8 or CompressedImage jpeg, plus
  CameraInfo with the same stamp; stamps jitter by a fraction of a
  millisecond and arrive 25-35 ms late (exposure, rectification, USB);
- LiDAR scans at the rig's rate (100 Hz), header stamp = timebase = time of
  the first point, per-point offsets 10 us apart; logged 1-3 ms after the
  scan ends;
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
import os
import shutil
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from fusion_data.errors import InputError, StateError
from fusion_data.preprocess.geometry import invert, rot_to_quat
from fusion_data.rig import Rig, load_rig
from fusion_data.synth.camera import CameraSim
from fusion_data.synth.config import FORMAT_SUFFIX, SynthConfig
from fusion_data.synth.encode import CUSTOM_POINT_ROS1, LIVOX_PC2_DTYPE, MessageEncoder
from fusion_data.synth.lidar import Mid40
from fusion_data.synth.scene import Scene
from fusion_data.synth.truth import BOX_CONVENTION, CLASSES, TRUTH_FORMAT, TRUTH_VERSION, TruthRecorder, truth_path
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


def synthesize(cfg: SynthConfig, out: Path, *, overwrite: bool = False, progress: bool = False,
               rig: Rig | None = None) -> SynthSummary:
    """Write one synthetic recording and its ground-truth sidecar.

    Args:
        cfg: what to record.
        out: recording path (``.bag`` / ``.mcap`` file, or a ROS2 bag directory).
        overwrite: replace an existing recording at ``out``.
        progress: show a progress bar.
        rig: the rig (loaded from ``cfg.rig`` when not given).

    Raises:
        StateError: ``out`` exists and ``overwrite`` is false.
        InputError: ``out``'s folder cannot be written.
    """
    wall0 = time.perf_counter()
    rig = rig or load_rig(cfg.rig)
    out = Path(out)
    truth_file = truth_path(out)
    if (out.exists() or truth_file.exists()) and not overwrite:
        raise StateError(f"{out}: already exists (use --overwrite to replace it)")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"{out.parent}: cannot create output folder: {err.strerror}") from None
    staging = out.parent / f".{out.name}.partial"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir()
    try:
        summary = _record(cfg, rig, staging / out.name, out, staging / truth_file.name, progress)
        # the recording first, its sidecar last: a sidecar never exists without its recording
        _commit(staging / out.name, out)
        _commit(staging / truth_file.name, truth_file)
        summary.path, summary.truth = out, truth_file
        summary.bytes = _recording_size(out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    summary.wall_s = time.perf_counter() - wall0
    return summary


def _commit(src: Path, dst: Path) -> None:
    """Move a finished file or folder into place, replacing what was there only once it is ready."""
    if not dst.exists() or (src.is_file() and dst.is_file()):
        os.replace(src, dst)  # atomic, also over an existing file
        return
    old = dst.with_name(f".{dst.name}.old")
    if old.exists():
        shutil.rmtree(old) if old.is_dir() else old.unlink()
    os.replace(dst, old)
    os.replace(src, dst)
    shutil.rmtree(old) if old.is_dir() else old.unlink()


def _record(cfg: SynthConfig, rig: Rig, path: Path, final: Path, truth_file: Path, progress: bool) -> SynthSummary:
    """Record into ``path`` and write the sidecar to ``truth_file`` (both in the staging folder)."""
    seq = np.random.SeedSequence([cfg.seed, 0x5EED])
    r_time, r_cam, r_lidar, r_imu, r_noise = (np.random.default_rng(s) for s in seq.spawn(5))
    world = build_world(cfg.scenario, cfg.flight, cfg.seed, cfg.world.layout, cfg.world.look_away_fraction)
    scene = Scene(world)
    T_body_lidar = rig.extrinsics.T_body_lidar.matrix()
    T_cam_lidar = rig.extrinsics.T_cam_lidar.matrix()
    T_lidar_cam = invert(T_cam_lidar)
    T_body_cam = T_body_lidar @ T_lidar_cam
    camera = CameraSim(rig.camera, scene, T_body_cam, r_noise)
    lidar = Mid40(scene, world.detector, T_body_lidar, rig.lidar.fov_deg, rig.lidar.points_per_second, r_lidar)
    enc = MessageEncoder(profile_of(cfg.format))
    writer = open_writer(cfg.format, path, cfg.compression)
    t0_ns = cfg.start_time_ns
    dur = cfg.duration_s
    fr = rig.frames
    tp = rig.topics

    def stamp(t: float) -> int:
        return t0_ns + int(round(t * NS))

    # -- topics ------------------------------------------------------------------------
    if cfg.image == "raw":
        cam_topic, cam_type = tp.camera, "sensor_msgs/msg/Image"
    else:
        cam_topic, cam_type = tp.camera.rstrip("/") + "/compressed", "sensor_msgs/msg/CompressedImage"
    lidar_type = enc.livox_type if cfg.lidar_msg == "custom" else "sensor_msgs/msg/PointCloud2"
    tf_h = writer.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latched=True)
    streams: dict[str, _Stream] = {}
    cam_times = _stamps(r_time, rig.camera.rate_hz, dur, 0.5 / rig.camera.rate_hz, 3e-4)
    streams["camera"] = _Stream(writer.add_topic(cam_topic, cam_type, sensor=True), cam_times, (0.025, 0.035), r_time)
    info_h = writer.add_topic(tp.camera_info, "sensor_msgs/msg/CameraInfo") if tp.camera_info else None
    scan_period = 1.0 / rig.lidar.scan_rate_hz
    scan_times = _stamps(r_time, rig.lidar.scan_rate_hz, dur - scan_period + 1e-9, 0.0, 0.0)
    streams["lidar"] = _Stream(writer.add_topic(tp.lidar, lidar_type, sensor=True), scan_times,
                               (scan_period + 0.001, scan_period + 0.003), r_time)
    pose_times = _stamps(r_time, cfg.rates.pose_hz, dur, 0.0, 2e-4)
    streams["pose"] = _Stream(writer.add_topic(tp.pose, "geometry_msgs/msg/PoseStamped"), pose_times,
                              (0.001, 0.004), r_time)
    if tp.velocity:
        streams["velocity"] = _Stream(writer.add_topic(tp.velocity, "geometry_msgs/msg/TwistStamped"),
                                      pose_times, (0.001, 0.004), r_time)
    if tp.imu:
        streams["imu"] = _Stream(writer.add_topic(tp.imu, "sensor_msgs/msg/Imu", sensor=True),
                                 _stamps(r_time, cfg.rates.imu_hz, dur, 0.0, 1e-4), (0.0005, 0.002), r_time)
    mocap_topics = {"target": tp.target_pose, "distractor": tp.distractor_pose}
    for name in world.bodies:
        if mocap_topics[name]:
            streams[f"mocap:{name}"] = _Stream(
                writer.add_topic(mocap_topics[name], "geometry_msgs/msg/PoseStamped"),
                _stamps(r_time, cfg.rates.mocap_hz, dur, 0.0, 0.0), (0.002, 0.005), r_time)

    header = {
        "format": TRUTH_FORMAT, "version": TRUTH_VERSION, "recording": final.name,
        "scenario": cfg.scenario, "seed": cfg.seed, "flight": cfg.flight, "layout": world.layout,
        "dark_background": world.flight["dark_background"], "classes": list(CLASSES),
        "uavs": sorted(world.bodies), "camera_topic": cam_topic, "image_size": [rig.camera.width, rig.camera.height],
        "box_convention": BOX_CONVENTION, "start_time_ns": t0_ns,
        "flight_params": {k: v for k, v in world.flight.items() if k != "dark_background"},
        "config": cfg.model_dump(mode="json"), "rig": rig.model_dump(mode="json"),
    }
    truth = TruthRecorder(camera, T_lidar_cam, rig.lidar.fov_deg, header)

    heap: list[tuple[int, int, object, bytes]] = []
    order = 0

    def push(log_ns: int, handle: object, data: bytes) -> None:
        nonlocal order
        heapq.heappush(heap, (log_ns, order, handle, data))
        order += 1

    def flush(before_ns: int) -> None:
        while heap and heap[0][0] < before_ns:
            log_ns, _, handle, data = heapq.heappop(heap)
            writer.write(handle, log_ns, data)

    q_bl = rot_to_quat(T_body_lidar[:3, :3])
    q_lc = rot_to_quat(T_lidar_cam[:3, :3])
    push(t0_ns, tf_h, enc.tf_message(t0_ns, [
        (fr.body, fr.lidar, T_body_lidar[:3, 3], q_bl),
        (fr.lidar, fr.camera, T_lidar_cam[:3, 3], q_lc),
    ]))
    model, D = rig.camera.distortion
    pts_per_scan = int(round(rig.lidar.points_per_second / rig.lidar.scan_rate_hz))
    recent_hits: deque[tuple[float, dict[str, int]]] = deque()
    body_names = list(world.bodies)
    body_id = np.full(len(scene.owner), -1)
    for b, name in enumerate(body_names):
        body_id[list(scene.body_range[name])] = b
    frames_with_target = 0

    n_windows = int(np.ceil(dur / WINDOW_S))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_windows, unit="win", desc=f"synth {final.name}", leave=False)
    try:
        for w in range(n_windows):
            t_end = min((w + 1) * WINDOW_S, dur + 1e-9)
            # LiDAR: all scans of the window in one cast, then one message per scan
            s = streams["lidar"]
            idx = s.take(t_end)
            if len(idx):
                pts = lidar.measure(float(s.times[idx[0]]), pts_per_scan * len(idx))
                for j, i in enumerate(idx):
                    sl = slice(j * pts_per_scan, (j + 1) * pts_per_scan)
                    ts = stamp(s.times[i])
                    offsets = pts.offset_ns[sl] - pts.offset_ns[sl][0]
                    if cfg.lidar_msg == "custom":
                        arr = np.zeros(pts_per_scan, CUSTOM_POINT_ROS1)
                        arr["offset_time"] = offsets
                        arr["x"], arr["y"], arr["z"] = pts.xyz[sl, 0], pts.xyz[sl, 1], pts.xyz[sl, 2]
                        arr["reflectivity"], arr["tag"], arr["line"] = pts.reflectivity[sl], pts.tag[sl], pts.line[sl]
                        data = enc.livox_custom(ts, fr.lidar, s.count, ts, arr)
                    else:
                        arr = np.zeros(pts_per_scan, LIVOX_PC2_DTYPE)
                        arr["x"], arr["y"], arr["z"] = pts.xyz[sl, 0], pts.xyz[sl, 1], pts.xyz[sl, 2]
                        arr["intensity"] = pts.reflectivity[sl]
                        arr["tag"], arr["line"] = pts.tag[sl], pts.line[sl]
                        arr["timestamp"] = ts + offsets.astype(np.float64)
                        data = enc.pointcloud2(ts, fr.lidar, s.count, arr)
                    push(ts + int(s.lat[i] * NS), s.handle, data)
                    s.count += 1
                    hit_body = body_id[pts.shape[sl][pts.shape[sl] >= 0]]
                    counts = np.bincount(hit_body[hit_body >= 0], minlength=len(body_names))
                    recent_hits.append((float(s.times[i]), dict(zip(body_names, counts.tolist()))))

            # pose, velocity (same clock as the pose), IMU, motion capture
            s = streams["pose"]
            idx = s.take(t_end)
            if len(idx):
                tt = s.times[idx]
                R, p = world.detector.pose(tt)
                q = rot_to_quat(R)
                for j, i in enumerate(idx):
                    ts = stamp(tt[j])
                    push(ts + int(s.lat[i] * NS), s.handle, enc.pose_stamped(ts, fr.world, s.count, p[j], q[j]))
                    s.count += 1
                if "velocity" in streams:
                    sv = streams["velocity"]
                    sv.take(t_end)
                    v_world = world.detector.velocity(tt)
                    v_body = np.einsum("nji,nj->ni", R, v_world)
                    w_body = world.detector.angular_velocity_body(tt)
                    for j, i in enumerate(idx):
                        ts = stamp(tt[j])
                        push(ts + int(sv.lat[i] * NS), sv.handle,
                             enc.twist_stamped(ts, fr.body, sv.count, v_body[j], w_body[j]))
                        sv.count += 1
            if "imu" in streams:
                s = streams["imu"]
                idx = s.take(t_end)
                if len(idx):
                    tt = s.times[idx]
                    R, _ = world.detector.pose(tt)
                    q = rot_to_quat(R)
                    gyro = world.detector.angular_velocity_body(tt) + r_imu.normal(0, 0.002, (len(tt), 3))
                    acc = world.detector.specific_force_body(tt) + r_imu.normal(0, 0.02, (len(tt), 3))
                    for j, i in enumerate(idx):
                        ts = stamp(tt[j])
                        push(ts + int(s.lat[i] * NS), s.handle, enc.imu(ts, fr.body, s.count, q[j], gyro[j], acc[j]))
                        s.count += 1
            for name, (_, motion) in world.bodies.items():
                key = f"mocap:{name}"
                if key not in streams:
                    continue
                s = streams[key]
                idx = s.take(t_end)
                if len(idx):
                    tt = s.times[idx]
                    R, p = motion.pose(tt)
                    q = rot_to_quat(R)
                    for j, i in enumerate(idx):
                        ts = stamp(tt[j])
                        push(ts + int(s.lat[i] * NS), s.handle, enc.pose_stamped(ts, fr.world, s.count, p[j], q[j]))
                        s.count += 1

            # camera frames (and their CameraInfo)
            s = streams["camera"]
            for i in s.take(t_end):
                t = float(s.times[i])
                ts = stamp(t)
                render = camera.render(t, r_cam)
                log = ts + int(s.lat[i] * NS)
                if cfg.image == "raw":
                    bgra = cv2.cvtColor(render.bgr, cv2.COLOR_BGR2BGRA)
                    data = enc.image(ts, fr.camera, s.count, bgra, "bgra8")
                else:
                    ok, jpg = cv2.imencode(".jpg", render.bgr, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
                    data = enc.compressed_image(ts, fr.camera, s.count, jpg.tobytes(), "bgr8; jpeg compressed bgr8")
                push(log, s.handle, data)
                if info_h is not None:
                    push(log + 10_000, info_h, enc.camera_info(ts, fr.camera, s.count, rig.camera.width,
                                                                rig.camera.height, rig.camera.K, D, model))
                while recent_hits and recent_hits[0][0] < t - 0.1:
                    recent_hits.popleft()
                lidar_counts = {n: sum(c[n] for tt_, c in recent_hits if tt_ <= t) for n in body_names}
                truth.add_frame(s.count, ts, t, render, lidar_counts)
                frames_with_target += any(o["class"] == "target" and o["visible"] for o in truth.frames[-1]["objects"])
                s.count += 1

            flush(stamp(t_end))
            if bar is not None:
                bar.update(1)
        flush(2**63 - 1)
        writer.close()
    except BaseException:
        if bar is not None:
            bar.close()
        raise
    if bar is not None:
        bar.close()
    truth.write(truth_file)
    counts = {cam_topic: streams["camera"].count, tp.lidar: streams["lidar"].count, tp.pose: streams["pose"].count,
              "/tf_static": 1}
    if info_h is not None:
        counts[tp.camera_info] = streams["camera"].count
    for key, topic in (("velocity", tp.velocity), ("imu", tp.imu)):
        if key in streams:
            counts[topic] = streams[key].count
    for name in world.bodies:
        if f"mocap:{name}" in streams:
            counts[mocap_topics[name]] = streams[f"mocap:{name}"].count
    return SynthSummary(path=final, truth=truth_file, format=cfg.format, duration_s=dur, counts=counts, bytes=0,
                        wall_s=0.0, layout=world.layout, frames_with_target=frames_with_target,
                        frames=streams["camera"].count)
