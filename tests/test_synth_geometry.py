"""Geometry ties of the synthetic world, checked through the recording itself.

Everything here reads the written messages with rosbags and re-derives the
geometry independently: poses interpolated from the recorded pose topic,
extrinsics from the rig, projection with OpenCV.
"""

from __future__ import annotations

import copy

import cv2
import numpy as np
import pytest
from readback import read_messages

from fusion_data.dataset.sidecar import load_truth
from fusion_data.rig import load_rig

RIG = load_rig("bit-mid40-zed2")
T_CAM_LIDAR = RIG.extrinsics.T_cam_lidar.matrix()
T_BODY_LIDAR = RIG.extrinsics.T_body_lidar.matrix()


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


class Poses:
    """A recorded PoseStamped stream, interpolated (linear position, normalised-lerp quaternion)."""

    def __init__(self, msgs: list) -> None:
        self.t = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs], np.int64)
        self.p = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in msgs])
        q = np.array([[m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w]
                      for m in msgs])
        for i in range(1, len(q)):  # continuity: no sign flips between neighbouring samples
            if q[i] @ q[i - 1] < 0:
                q[i] *= -1
        self.q = q

    def covers(self, t_ns: np.ndarray) -> np.ndarray:
        return (t_ns >= self.t[0]) & (t_ns <= self.t[-1])

    def at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t_ns = np.atleast_1d(t_ns)
        i = np.clip(np.searchsorted(self.t, t_ns) - 1, 0, len(self.t) - 2)
        a = ((t_ns - self.t[i]) / (self.t[i + 1] - self.t[i]))[:, None]
        assert np.all((a >= -1e-9) & (a <= 1 + 1e-9)), "time outside the recorded poses"
        p = (1 - a) * self.p[i] + a * self.p[i + 1]
        return _quat_matrix((1 - a) * self.q[i] + a * self.q[i + 1]), p


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


@pytest.fixture(scope="module")
def hover(recording):
    s = recording(format="bag", duration_s=3.0, seed=11, flight="line")
    return s, read_messages(s.path), load_truth(s.truth)


def _good_frames(truth, need_lidar: bool):
    w, h = truth["image_size"]
    for frame in truth["frames"]:
        for obj in frame["objects"]:
            if obj["class"] != "target" or not obj["visible"] or (obj["visible_fraction"] or 0) < 0.9:
                continue
            x0, y0, x1, y1 = obj["box"]
            if x0 < 1 or y0 < 1 or x1 > w - 2 or y1 > h - 2:
                continue
            if need_lidar and not (obj["in_lidar_fov"] and obj["lidar_points"] >= 5):
                continue
            yield frame, obj


def _project(points_cam: np.ndarray) -> np.ndarray:
    uv, _ = cv2.projectPoints(points_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), RIG.camera.K, np.zeros(5))
    return uv.reshape(-1, 2)


def test_lidar_points_on_the_target_project_into_its_box(hover):
    _, data, truth = hover
    body = Poses(data[RIG.topics.pose])
    target = Poses(data[RIG.topics.target_pose])
    scans = data[RIG.topics.lidar]
    scan_t = np.array([_stamp(m) for m in scans])
    frames = list(_good_frames(truth, need_lidar=True))
    assert len(frames) >= 5, "the recording should show the target in the LiDAR field of view"
    total = 0
    for frame, obj in frames:
        t_f = frame["stamp_ns"]
        pts_world, times = [], []
        for k in np.nonzero((scan_t >= t_f - 60_000_000) & (scan_t <= t_f + 20_000_000))[0]:
            msg = scans[k]
            xyz = np.array([[p.x, p.y, p.z] for p in msg.points])
            t = msg.timebase + np.array([p.offset_time for p in msg.points], np.int64)
            keep = (np.linalg.norm(xyz, axis=1) > 0) & body.covers(t) & target.covers(t)
            R, p = body.at(t[keep])
            p_body = xyz[keep] @ T_BODY_LIDAR[:3, :3].T + T_BODY_LIDAR[:3, 3]
            pts_world.append(np.einsum("nij,nj->ni", R, p_body) + p)
            times.append(t[keep])
        pts_world = np.concatenate(pts_world)
        times = np.concatenate(times)
        _, tgt = target.at(times)
        on_target = np.linalg.norm(pts_world - tgt, axis=1) < 0.35
        if not on_target.any():
            continue
        # move each point with the target from its own time to the frame time
        _, tgt_f = target.at(np.array([t_f]))
        moved = pts_world[on_target] + (tgt_f - tgt[on_target])
        R_f, p_f = body.at(np.array([t_f]))
        p_body = (moved - p_f) @ R_f[0]
        T_lidar_body = np.linalg.inv(T_BODY_LIDAR)
        p_cam = (p_body @ T_lidar_body[:3, :3].T + T_lidar_body[:3, 3]) @ T_CAM_LIDAR[:3, :3].T + T_CAM_LIDAR[:3, 3]
        uv = _project(p_cam)
        x0, y0, x1, y1 = obj["box"]
        tol = 1.5
        inside = (uv[:, 0] >= x0 - tol) & (uv[:, 0] <= x1 + tol) & (uv[:, 1] >= y0 - tol) & (uv[:, 1] <= y1 + tol)
        assert inside.all(), (frame["index"], uv[~inside], obj["box"])
        total += len(uv)
    assert total >= 30


def test_mocap_pose_of_the_target_projects_into_its_box(hover):
    _, data, truth = hover
    body = Poses(data[RIG.topics.pose])
    target = Poses(data[RIG.topics.target_pose])
    T_lidar_body = np.linalg.inv(T_BODY_LIDAR)
    n = 0
    for frame, obj in _good_frames(truth, need_lidar=False):
        t_f = np.array([frame["stamp_ns"]])
        R, p = body.at(t_f)
        _, c = target.at(t_f)
        c_body = (c[0] - p[0]) @ R[0]
        c_cam = T_CAM_LIDAR[:3, :3] @ (T_lidar_body[:3, :3] @ c_body + T_lidar_body[:3, 3]) + T_CAM_LIDAR[:3, 3]
        assert np.allclose(c_cam, obj["position_cam"], atol=2e-3)
        (u, v), = _project(c_cam[None])
        x0, y0, x1, y1 = obj["box"]
        assert x0 < u < x1 and y0 < v < y1
        # a 0.45 m UAV at this distance spans about f * 0.45 / d pixels (pinhole)
        width = obj["box_full"][2] - obj["box_full"][0]
        assert 0.4 < width / (RIG.camera.K[0, 0] * 0.46 / obj["distance_m"]) < 1.3
        n += 1
    assert n >= 10


def test_rendered_target_pixels_lie_in_the_box():
    """Render a frame twice, the second time with a white target (same noise): every changed pixel is in the box."""
    from fusion_data.preprocess.geometry import invert
    from fusion_data.synth.camera import CameraSim
    from fusion_data.synth.scene import Scene
    from fusion_data.synth.shapes import Material
    from fusion_data.synth.truth import TruthRecorder
    from fusion_data.synth.world import build_world

    T_body_cam = T_BODY_LIDAR @ invert(T_CAM_LIDAR)
    checked = 0
    for seed, flight in [(1, "hover"), (2, "circle"), (3, "square"), (5, "line")]:
        world = build_world("GL", flight, seed)
        white = copy.deepcopy(world)
        for shape in white.bodies["target"][0]:
            shape.material = Material((1.0, 1.0, 1.0), shape.material.reflectivity)
        cams = [CameraSim(RIG.camera, Scene(w), T_body_cam, np.random.default_rng(0)) for w in (world, white)]
        truth = TruthRecorder(cams[0], invert(T_CAM_LIDAR), RIG.lidar, {})
        for t in (0.3, 1.1):
            with_t = cams[0].render(t, np.random.default_rng(7))
            without = cams[1].render(t, np.random.default_rng(7))
            truth.add_frame(0, 0, t, with_t, {})
            (obj,) = truth.frames[-1]["objects"]
            changed = np.abs(with_t.bgr.astype(int) - without.bgr.astype(int)).max(axis=2) > 0
            if not obj["visible"]:
                assert not changed.any()
                continue
            ys, xs = np.nonzero(changed)
            x0, y0, x1, y1 = obj["box"]
            margin = 2.0  # the lens blur (sigma 0.5 px) spreads an edge by up to two pixels
            assert xs.min() >= x0 - margin and xs.max() <= x1 + margin
            assert ys.min() >= y0 - margin and ys.max() <= y1 + margin
            # and the box is not larger than what changed
            assert xs.min() <= x0 + 1.5 and xs.max() >= x1 - 1.5 and ys.min() <= y0 + 1.5 and ys.max() >= y1 - 1.5
            checked += 1
    assert checked >= 4


def test_ground_returns_lie_on_the_ground_with_a_moving_sensor(recording):
    """LiDAR points mapped to the world with per-point poses land on z = 0 within the range noise."""
    s = recording(format="bag", duration_s=2.0, flight="circle", seed=4, world={"layout": "field"})
    data = read_messages(s.path)
    body = Poses(data[RIG.topics.pose])
    zs = []
    for msg in data[RIG.topics.lidar][5:-5]:
        xyz = np.array([[p.x, p.y, p.z] for p in msg.points])
        t = msg.timebase + np.array([p.offset_time for p in msg.points], np.int64)
        keep = (np.linalg.norm(xyz, axis=1) > 0) & body.covers(t)
        R, p = body.at(t[keep])
        pw = np.einsum("nij,nj->ni", R, xyz[keep] @ T_BODY_LIDAR[:3, :3].T + T_BODY_LIDAR[:3, 3]) + p
        zs.append(pw[:, 2])
    z = np.concatenate(zs)
    ground = z[np.abs(z) < 0.15]
    assert len(ground) > 1000
    assert abs(np.median(ground)) < 0.01
    mad = np.median(np.abs(ground - np.median(ground)))
    assert mad < 0.03  # range noise 2 cm, mostly along the beam


def test_no_lidar_point_outside_the_field_of_view(hover):
    _, data, _ = hover
    half = np.radians(RIG.lidar.fov_deg / 2)
    for msg in data[RIG.topics.lidar][::7]:
        xyz = np.array([[p.x, p.y, p.z] for p in msg.points])
        r = np.linalg.norm(xyz, axis=1)
        ret = r > 0
        angle = np.arccos(np.clip(xyz[ret, 0] / r[ret], -1, 1))
        assert angle.max() <= half + 1e-4
        assert r[ret].min() >= 1.0 - 0.1  # the 1 m blind zone (minus range noise)


def test_imu_agrees_with_the_recorded_poses(hover):
    _, data, _ = hover
    body = Poses(data[RIG.topics.pose])
    imu = data[RIG.topics.imu][20:-20]
    t = np.array([_stamp(m) for m in imu])
    gyro = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for m in imu])
    dt = 20_000_000
    R0, _ = body.at(t - dt)
    R1, _ = body.at(t + dt)
    est = np.array([cv2.Rodrigues(a.T @ b)[0].ravel() / (2 * dt * 1e-9) for a, b in zip(R0, R1, strict=True)])
    assert np.median(np.abs(est - gyro)) < 0.01
    acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for m in imu])
    assert np.mean(np.linalg.norm(acc, axis=1)) == pytest.approx(9.80665, abs=0.1)
    twist = data[RIG.topics.velocity][20:-20]
    tv = np.array([_stamp(m) for m in twist])
    v = np.array([[m.twist.linear.x, m.twist.linear.y, m.twist.linear.z] for m in twist])
    _, pa = body.at(tv - dt)
    _, pb = body.at(tv + dt)
    R, _ = body.at(tv)
    v_est = np.einsum("nji,nj->ni", R, (pb - pa) / (2 * dt * 1e-9))  # world velocity into the body frame
    assert np.median(np.abs(v_est - v)) < 0.01
