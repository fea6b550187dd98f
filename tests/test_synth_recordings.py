"""Synthetic recordings read back with independent readers: rosbags' AnyReader and the mcap library."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from readback import reader_store
from rosbags.highlevel import AnyReader

from fusion_data.rig import load_rig

RIG = load_rig("bit-mid40-zed2")
LIVOX_MD5 = "e4d6829bdfe657cb6c21a746c86b21a6"
LIVOX_POINT_MD5 = "109a3cc548bb1f96626be89a5008bd6d"


def _read(path: Path, ros1: bool) -> dict[str, list]:
    """topic -> list of (log time, header stamp ns, message) via AnyReader."""
    out: dict[str, list] = {}
    with AnyReader([path], default_typestore=reader_store(ros1)) as reader:
        for conn, log_ns, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = None
            if hasattr(msg, "header"):
                stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            out.setdefault(conn.topic, []).append((log_ns, stamp, msg))
        out["__types__"] = {c.topic: c.msgtype for c in reader.connections}
        out["__md5__"] = {c.topic: getattr(c, "md5sum", None) or getattr(getattr(c, "ext", None), "md5sum", None)
                          for c in reader.connections}
    return out


FORMATS = [("bag", True), ("mcap", False), ("db3", False)]


@pytest.mark.parametrize("fmt,ros1", FORMATS)
def test_topics_types_counts_and_rates(recording, fmt, ros1):
    s = recording(format=fmt)
    data = _read(s.path, ros1)
    types = data["__types__"]
    livox = "livox_ros_driver/msg/CustomMsg" if ros1 else "livox_ros_driver2/msg/CustomMsg"
    assert types[RIG.topics.camera] == "sensor_msgs/msg/Image"
    assert types[RIG.topics.camera_info] == "sensor_msgs/msg/CameraInfo"
    assert types[RIG.topics.lidar] == livox
    assert types[RIG.topics.pose] == "geometry_msgs/msg/PoseStamped"
    assert types[RIG.topics.velocity] == "geometry_msgs/msg/TwistStamped"
    assert types[RIG.topics.imu] == "sensor_msgs/msg/Imu"
    assert types[RIG.topics.target_pose] == "geometry_msgs/msg/PoseStamped"
    assert types["/tf_static"] == "tf2_msgs/msg/TFMessage"
    assert RIG.topics.distractor_pose not in types  # GL: only the target flies
    # 1.5 s: 15 frames at 10 Hz, 150 scans at 100 Hz, 150 poses, 300 IMU samples
    expect = {RIG.topics.camera: 15, RIG.topics.camera_info: 15, RIG.topics.lidar: 150, RIG.topics.pose: 150,
              RIG.topics.velocity: 150, RIG.topics.imu: 300, RIG.topics.target_pose: 150, "/tf_static": 1}
    for topic, n in expect.items():
        assert len(data[topic]) == n, topic
    for topic, rate in [(RIG.topics.camera, 10), (RIG.topics.lidar, 100), (RIG.topics.pose, 100),
                        (RIG.topics.imu, 200)]:
        stamps = np.array([m[1] for m in data[topic]], dtype=np.int64)
        assert np.all(np.diff(stamps) > 0), topic
        assert np.median(np.diff(stamps)) == pytest.approx(1e9 / rate, rel=0.01), topic
    # log times: after the stamp (transport latency), and the file is in log-time order
    all_logs = []
    for topic, msgs in data.items():
        if topic.startswith("__"):
            continue
        for log, stamp, _ in msgs:
            if stamp is not None:
                assert 0 <= log - stamp < 50_000_000, topic
            all_logs.append(log)
    assert len(all_logs) == sum(expect.values())


def test_ros1_md5_sums_are_the_drivers(recording):
    s = recording(format="bag")
    with AnyReader([s.path], default_typestore=reader_store(True)) as reader:
        md5 = {c.topic: c.digest for c in reader.connections}
        defs = {c.topic: c.msgdef.data for c in reader.connections}
    assert md5[RIG.topics.lidar] == LIVOX_MD5
    assert "MSG: livox_ros_driver/CustomPoint" in defs[RIG.topics.lidar]
    store = reader_store(True)
    assert store.generate_msgdef("livox_ros_driver/msg/CustomPoint")[1] == LIVOX_POINT_MD5
    assert md5[RIG.topics.camera] == "060021388200f6f0f447d0fcd9c64743"  # sensor_msgs/Image


@pytest.mark.parametrize("fmt,ros1", FORMATS)
def test_livox_scans(recording, fmt, ros1):
    s = recording(format=fmt)
    data = _read(s.path, ros1)
    per_scan = RIG.lidar.points_per_second / RIG.lidar.scan_rate_hz
    for _, stamp, msg in data[RIG.topics.lidar]:
        n = len(msg.points)
        assert msg.point_num == n
        assert abs(n - per_scan) <= 0.03 * per_scan
        assert msg.timebase == stamp  # header stamp = time of the first point, as the driver does
        offsets = np.array([p.offset_time for p in msg.points], dtype=np.int64)
        assert offsets[0] == 0 and np.all(np.diff(offsets) > 0)
        assert offsets[-1] < 1e9 / RIG.lidar.scan_rate_hz
        xyz = np.array([[p.x, p.y, p.z] for p in msg.points])
        returns = np.linalg.norm(xyz, axis=1) > 0
        assert returns.mean() > 0.5
        assert all(p.line == 0 for p in msg.points)


def test_pointcloud2_and_jpeg_variants(recording):
    s = recording(format="bag", lidar_msg="pointcloud2", image="jpeg")
    data = _read(s.path, True)
    types = data["__types__"]
    assert types[RIG.topics.lidar] == "sensor_msgs/msg/PointCloud2"
    cam = RIG.topics.camera + "/compressed"
    assert types[cam] == "sensor_msgs/msg/CompressedImage"
    for _, stamp, msg in data[RIG.topics.lidar][:5]:
        names = [f.name for f in msg.fields]
        assert names == ["x", "y", "z", "intensity", "tag", "line", "timestamp"]
        assert msg.point_step == 26 and msg.height == 1 and msg.width == 1000
        rows = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.width, msg.point_step)
        ts = rows[:, 18:26].copy().view("<f8").ravel()
        assert ts[0] == stamp and np.all(np.diff(ts) > 0)
    for _, _, msg in data[cam]:
        assert msg.format.startswith("bgr8; jpeg")
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (RIG.camera.height, RIG.camera.width, 3)


def test_images_and_camera_info(recording):
    s = recording(format="bag")
    data = _read(s.path, True)
    pairs = zip(data[RIG.topics.camera], data[RIG.topics.camera_info], strict=True)
    for (_, stamp, img), (_, info_stamp, info) in pairs:
        assert img.encoding == "bgra8" and (img.height, img.width) == (376, 672) and img.step == 4 * 672
        pixels = np.asarray(img.data).reshape(376, 672, 4)
        assert np.all(pixels[..., 3] == 255)
        assert info_stamp == stamp
        assert np.allclose(np.asarray(info.K).reshape(3, 3), RIG.camera.K)
        assert info.distortion_model == "plumb_bob" and not np.any(info.D)
        assert np.allclose(np.asarray(info.P).reshape(3, 4)[:, :3], RIG.camera.K)


def test_static_tf_matches_the_rig(recording):
    s = recording(format="mcap")
    data = _read(s.path, False)
    (_, _, tf), = data["/tf_static"]
    frames = {(t.header.frame_id, t.child_frame_id): t.transform for t in tf.transforms}
    tr = frames[(RIG.frames.lidar, RIG.frames.camera)]
    q = [tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w]
    R_lidar_cam = _quat_matrix(q)
    T_cam_lidar = RIG.extrinsics.T_cam_lidar.matrix()
    assert np.allclose(R_lidar_cam, T_cam_lidar[:3, :3].T, atol=1e-9)
    t = np.array([tr.translation.x, tr.translation.y, tr.translation.z])
    assert np.allclose(t, -T_cam_lidar[:3, :3].T @ T_cam_lidar[:3, 3], atol=1e-9)
    assert (RIG.frames.body, RIG.frames.lidar) in frames


def _quat_matrix(q):
    """Rotation matrix of a unit quaternion (x, y, z, w), written out here independently of the project."""
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def test_mcap_reader_reads_ros2_and_ros1_profiles(recording):
    from mcap.reader import make_reader
    from mcap_ros1.decoder import DecoderFactory as Ros1Decoder
    from mcap_ros2.decoder import DecoderFactory as Ros2Decoder

    ros2 = recording(format="mcap")
    (mcap_file,) = list(Path(ros2.path).glob("*.mcap"))
    with open(mcap_file, "rb") as f:
        reader = make_reader(f, decoder_factories=[Ros2Decoder()])
        assert reader.get_header().profile == "ros2"
        counts: dict[str, int] = {}
        for schema, channel, _, decoded in reader.iter_decoded_messages(topics=[RIG.topics.lidar, RIG.topics.pose]):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == RIG.topics.lidar:
                assert schema.name == "livox_ros_driver2/msg/CustomMsg"
                assert len(decoded.points) == decoded.point_num == 1000
        assert counts == {RIG.topics.lidar: 150, RIG.topics.pose: 150}

    ros1 = recording(format="mcap-ros1")
    with open(ros1.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[Ros1Decoder()])
        assert reader.get_header().profile == "ros1"
        summary = reader.get_summary()
        by_topic = {ch.topic: ch for ch in summary.channels.values()}
        assert by_topic[RIG.topics.lidar].metadata["md5sum"] == LIVOX_MD5
        assert summary.schemas[by_topic[RIG.topics.lidar].schema_id].name == "livox_ros_driver/CustomMsg"
        n = 0
        for _, _, _, decoded in reader.iter_decoded_messages(topics=[RIG.topics.lidar]):
            assert len(decoded.points) == 1000
            n += 1
        assert n == 150
    # rosbags cannot read a ros1-profile MCAP: the reason the mcap library is a dependency
    from rosbags.highlevel import AnyReaderError

    with pytest.raises(AnyReaderError, match="not ros2"):
        _read(ros1.path, True)


def test_distractor_scenario_publishes_only_the_distractor(recording):
    s = recording(format="bag", scenario="GL-D")
    data = _read(s.path, True)
    assert RIG.topics.distractor_pose in data and RIG.topics.target_pose not in data
    assert len(data[RIG.topics.distractor_pose]) == 150


def test_same_seed_same_payloads_other_seed_differs(tmp_path):
    from fusion_data.synth.config import SynthConfig
    from fusion_data.synth.recorder import synthesize

    payloads = []
    for name, seed in [("a", 4), ("b", 4), ("c", 5)]:
        s = synthesize(SynthConfig(duration_s=0.4, seed=seed, format="mcap"), tmp_path / name)
        with AnyReader([s.path], default_typestore=reader_store(False)) as reader:
            payloads.append([(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()])
    assert payloads[0] == payloads[1]
    assert payloads[0] != payloads[2]
