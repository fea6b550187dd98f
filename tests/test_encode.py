"""MessageEncoder (ROS1 and ROS2 wire formats) checked against rosbags' own (de)serialisers.

The Livox CustomMsg fast path packs bytes by hand; here the reference is
rosbags serialising the same message built from its own message classes.
Everything else is read back with rosbags' deserialisers and compared with the
values given, and PointCloud2 is decoded here from its PointField table.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fusion_data.ingest.typestore import typestore
from fusion_data.synth.encode import CUSTOM_POINT_ROS1, LIVOX_PC2_DTYPE, MessageEncoder

PROFILES = ("ros1", "ros2")
STAMP = 1_717_243_200_123_456_789


@pytest.fixture(scope="module", params=PROFILES)
def enc(request: pytest.FixtureRequest) -> MessageEncoder:
    return MessageEncoder(request.param)


def serialize(enc: MessageEncoder, msg: object, name: str) -> bytes:
    if enc.profile == "ros1":
        return bytes(enc.store.serialize_ros1(msg, name))
    return bytes(enc.store.serialize_cdr(msg, name))


def deserialize(enc: MessageEncoder, raw: bytes, name: str) -> object:
    if enc.profile == "ros1":
        return enc.store.deserialize_ros1(raw, name)
    return enc.store.deserialize_cdr(raw, name)


def check_header(enc: MessageEncoder, header: object, stamp_ns: int, frame_id: str, seq: int) -> None:
    assert header.stamp.sec == stamp_ns // 10**9
    assert header.stamp.nanosec == stamp_ns % 10**9
    assert header.frame_id == frame_id
    if enc.profile == "ros1":
        assert header.seq == seq
    else:
        assert not hasattr(header, "seq")


def random_points(rng: np.random.Generator, n: int) -> np.ndarray:
    pts = np.zeros(n, dtype=CUSTOM_POINT_ROS1)
    pts["offset_time"] = rng.integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32)
    for c in "xyz":
        pts[c] = rng.normal(0, 30, n).astype(np.float32)
    pts["reflectivity"] = rng.integers(0, 256, n)
    pts["tag"] = rng.integers(0, 256, n)
    pts["line"] = rng.integers(0, 256, n)
    return pts


# -- Livox CustomMsg -----------------------------------------------------------------------

def test_livox_md5sums() -> None:
    store = typestore("ros1")
    assert store.generate_msgdef("livox_ros_driver/msg/CustomMsg")[1] == "e4d6829bdfe657cb6c21a746c86b21a6"
    assert store.generate_msgdef("livox_ros_driver/msg/CustomPoint")[1] == "109a3cc548bb1f96626be89a5008bd6d"
    # tf2_msgs/TFMessage, registered by the project for Noetic, has the real package's md5 too
    assert store.generate_msgdef("tf2_msgs/msg/TFMessage")[1] == "94810edda583a504dfda3829e70d7eec"


@pytest.mark.parametrize("n", [0, 1, 2, 7, 1000])
@pytest.mark.parametrize("fid_len", range(10))
@pytest.mark.parametrize("profile", PROFILES)
def test_livox_custom_matches_rosbags(profile: str, n: int, fid_len: int) -> None:
    enc = MessageEncoder(profile)
    rng = np.random.default_rng(1000 * n + fid_len)
    pts = random_points(rng, n)
    frame_id = "livoxfram"[:fid_len]
    stamp = STAMP + fid_len
    seq = int(rng.integers(0, 2**32))
    timebase = int(rng.integers(0, 2**63))
    lidar_id = int(rng.integers(0, 256))

    raw = enc.livox_custom(stamp, frame_id, seq, timebase, pts, lidar_id=lidar_id)
    assert isinstance(raw, bytes)

    t = enc.types
    point_cls = t[enc.livox_type.replace("CustomMsg", "CustomPoint")]
    msg = t[enc.livox_type](
        header=enc.header(stamp, frame_id, seq),
        timebase=timebase,
        point_num=n,
        lidar_id=lidar_id,
        rsvd=np.zeros(3, np.uint8),
        points=[
            point_cls(offset_time=int(p["offset_time"]), x=float(p["x"]), y=float(p["y"]), z=float(p["z"]),
                      reflectivity=int(p["reflectivity"]), tag=int(p["tag"]), line=int(p["line"]))
            for p in pts
        ],
    )
    ref = serialize(enc, msg, enc.livox_type)
    assert raw == ref

    # lengths: ROS1 19 bytes per point, CDR points 20 bytes apart, no padding after the last one
    if profile == "ros1":
        head = 4 + 8 + 4 + fid_len + 8 + 4 + 1 + 3 + 4
        assert len(raw) == head + 19 * n
    else:
        body = 8 + 4 + fid_len + 1  # stamp, string length, characters + NUL
        body += -body % 8  # uint64 timebase aligned to 8
        body += 8 + 4 + 1 + 3 + 4
        assert len(raw) == 4 + body + max(0, 20 * n - 1)

    back = deserialize(enc, raw, enc.livox_type)
    check_header(enc, back.header, stamp, frame_id, seq)
    assert back.timebase == timebase
    assert back.point_num == n
    assert back.lidar_id == lidar_id
    assert list(back.rsvd) == [0, 0, 0]
    assert len(back.points) == n
    if n:
        for name in CUSTOM_POINT_ROS1.names:
            got = np.array([getattr(p, name) for p in back.points])
            np.testing.assert_array_equal(got.astype(pts[name].dtype), pts[name])
            if name in "xyz":
                np.testing.assert_array_equal(got, pts[name].astype(np.float64))


# -- PointCloud2 -----------------------------------------------------------------------------

POINTFIELD_DTYPES = {7: "<f4", 2: "u1", 8: "<f8"}


def decode_pointcloud2(msg: object) -> np.ndarray:
    assert not msg.is_bigendian
    dtype = np.dtype({
        "names": [f.name for f in msg.fields],
        "formats": [POINTFIELD_DTYPES[f.datatype] for f in msg.fields],
        "offsets": [f.offset for f in msg.fields],
        "itemsize": msg.point_step,
    })
    data = np.asarray(msg.data, dtype=np.uint8).tobytes()
    assert len(data) == msg.row_step * msg.height
    return np.frombuffer(data, dtype=dtype, count=msg.width * msg.height)


@pytest.mark.parametrize("n", [0, 1, 5, 300])
def test_pointcloud2(enc: MessageEncoder, n: int) -> None:
    rng = np.random.default_rng(n)
    cloud = np.zeros(n, dtype=LIVOX_PC2_DTYPE)
    for c in ("x", "y", "z", "intensity"):
        cloud[c] = rng.normal(0, 20, n).astype(np.float32)
    cloud["tag"] = rng.integers(0, 256, n)
    cloud["line"] = rng.integers(0, 256, n)
    cloud["timestamp"] = STAMP + rng.integers(0, 10**8, n).astype(np.float64)

    raw = enc.pointcloud2(STAMP, "livox_frame", 11, cloud)
    msg = deserialize(enc, raw, "sensor_msgs/msg/PointCloud2")
    check_header(enc, msg.header, STAMP, "livox_frame", 11)
    assert msg.height == 1 and msg.width == n
    assert msg.point_step == 26
    assert msg.row_step == 26 * n
    assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity", "tag", "line", "timestamp"]
    assert all(f.count == 1 for f in msg.fields)
    assert [f.datatype for f in msg.fields] == [7, 7, 7, 7, 2, 2, 8]
    assert msg.is_dense
    decoded = decode_pointcloud2(msg)
    for name in LIVOX_PC2_DTYPE.names:
        np.testing.assert_array_equal(decoded[name], cloud[name])


# -- small messages ---------------------------------------------------------------------------

def test_pose_stamped(enc: MessageEncoder) -> None:
    p = np.array([1.5, -2.25, 3.125])
    q = np.array([0.1, -0.2, 0.3, 0.9])
    raw = enc.pose_stamped(STAMP, "world", 42, p, q)
    msg = deserialize(enc, raw, "geometry_msgs/msg/PoseStamped")
    check_header(enc, msg.header, STAMP, "world", 42)
    pos, ori = msg.pose.position, msg.pose.orientation
    assert (pos.x, pos.y, pos.z) == tuple(p)
    assert (ori.x, ori.y, ori.z, ori.w) == tuple(q)


def test_twist_stamped(enc: MessageEncoder) -> None:
    v = np.array([0.5, -0.25, 0.0])
    w = np.array([0.01, 0.02, -0.03])
    msg = deserialize(enc, enc.twist_stamped(STAMP, "base_link", 7, v, w), "geometry_msgs/msg/TwistStamped")
    check_header(enc, msg.header, STAMP, "base_link", 7)
    lin, ang = msg.twist.linear, msg.twist.angular
    assert (lin.x, lin.y, lin.z) == tuple(v)
    assert (ang.x, ang.y, ang.z) == tuple(w)


def test_imu(enc: MessageEncoder) -> None:
    q = np.array([0.0, 0.0, np.sin(0.2), np.cos(0.2)])
    w = np.array([0.1, -0.2, 0.3])
    a = np.array([0.05, -0.1, 9.80665])
    msg = deserialize(enc, enc.imu(STAMP, "imu_link", 3, q, w, a), "sensor_msgs/msg/Imu")
    check_header(enc, msg.header, STAMP, "imu_link", 3)
    o = msg.orientation
    assert (o.x, o.y, o.z, o.w) == tuple(q)
    av, la = msg.angular_velocity, msg.linear_acceleration
    assert (av.x, av.y, av.z) == tuple(w)
    assert (la.x, la.y, la.z) == tuple(a)
    for cov in (msg.orientation_covariance, msg.angular_velocity_covariance, msg.linear_acceleration_covariance):
        cov = np.asarray(cov).reshape(3, 3)
        assert cov.shape == (3, 3)
        # a diagonal, positive covariance (a covariance[0] of -1 would mean "not provided")
        np.testing.assert_array_equal(cov, np.diag(np.diag(cov)))
        assert (np.diag(cov) > 0).all()


@pytest.mark.parametrize("shape", [(4, 6, 4), (3, 5)])
def test_image(enc: MessageEncoder, shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(0)
    pixels = rng.integers(0, 256, shape, dtype=np.uint8)
    encoding = "bgra8" if len(shape) == 3 else "mono8"
    msg = deserialize(enc, enc.image(STAMP, "camera", 9, pixels, encoding), "sensor_msgs/msg/Image")
    check_header(enc, msg.header, STAMP, "camera", 9)
    assert msg.height == shape[0] and msg.width == shape[1]
    assert msg.encoding == encoding
    assert msg.is_bigendian == 0
    channels = shape[2] if len(shape) == 3 else 1
    assert msg.step == channels * shape[1]
    data = np.asarray(msg.data, dtype=np.uint8)
    assert len(data) == msg.step * msg.height
    np.testing.assert_array_equal(data.reshape(shape), pixels)


def test_image_non_contiguous(enc: MessageEncoder) -> None:
    rng = np.random.default_rng(1)
    big = rng.integers(0, 256, (8, 10, 4), dtype=np.uint8)
    view = big[::2, 1:8]
    msg = deserialize(enc, enc.image(STAMP, "camera", 1, view, "bgra8"), "sensor_msgs/msg/Image")
    np.testing.assert_array_equal(np.asarray(msg.data).reshape(view.shape), view)
    assert msg.step == 4 * view.shape[1]


def test_compressed_image(enc: MessageEncoder) -> None:
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (16, 24, 3), dtype=np.uint8)
    ok, jpg = cv2.imencode(".jpg", img)
    assert ok
    data = jpg.tobytes()
    fmt = "bgr8; jpeg compressed bgr8"
    msg = deserialize(enc, enc.compressed_image(STAMP, "camera", 4, data, fmt), "sensor_msgs/msg/CompressedImage")
    check_header(enc, msg.header, STAMP, "camera", 4)
    assert msg.format == fmt
    assert np.asarray(msg.data, dtype=np.uint8).tobytes() == data
    decoded = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == img.shape


def test_camera_info(enc: MessageEncoder) -> None:
    K = np.array([[612.5, 0.0, 320.25], [0.0, 611.75, 240.5], [0.0, 0.0, 1.0]])
    D = np.array([-0.1, 0.02, 0.001, -0.002, 0.0])
    raw = enc.camera_info(STAMP, "camera", 5, 640, 480, K, D, "plumb_bob")
    msg = deserialize(enc, raw, "sensor_msgs/msg/CameraInfo")
    check_header(enc, msg.header, STAMP, "camera", 5)
    names = ("D", "K", "R", "P") if enc.profile == "ros1" else ("d", "k", "r", "p")
    fields = set(type(msg).__dataclass_fields__)
    assert set(names) <= fields
    other = {n.swapcase() for n in names}
    assert not (other & fields)
    d_, k_, r_, p_ = (np.asarray(getattr(msg, n)) for n in names)
    assert msg.width == 640 and msg.height == 480
    assert msg.distortion_model == "plumb_bob"
    np.testing.assert_array_equal(d_, D)
    np.testing.assert_array_equal(k_.reshape(3, 3), K)
    np.testing.assert_array_equal(r_.reshape(3, 3), np.eye(3))
    P = p_.reshape(3, 4)
    np.testing.assert_array_equal(P[:, :3], K)
    np.testing.assert_array_equal(P[:, 3], 0.0)
    assert msg.binning_x == 0 and msg.binning_y == 0
    assert msg.roi.width == 0 and msg.roi.height == 0 and not msg.roi.do_rectify


def test_tf_message(enc: MessageEncoder) -> None:
    transforms = [
        ("world", "base_link", np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.0, 1.0])),
        ("base_link", "livox_frame", np.array([0.1, 0.0, -0.05]), np.array([0.5, -0.5, 0.5, -0.5])),
    ]
    msg = deserialize(enc, enc.tf_message(STAMP, transforms), "tf2_msgs/msg/TFMessage")
    assert len(msg.transforms) == 2
    for ts, (parent, child, tr, q) in zip(msg.transforms, transforms, strict=True):
        check_header(enc, ts.header, STAMP, parent, 0)
        assert ts.child_frame_id == child
        t, r = ts.transform.translation, ts.transform.rotation
        assert (t.x, t.y, t.z) == tuple(tr)
        assert (r.x, r.y, r.z, r.w) == tuple(q)


def test_tf_message_empty(enc: MessageEncoder) -> None:
    msg = deserialize(enc, enc.tf_message(STAMP, []), "tf2_msgs/msg/TFMessage")
    assert msg.transforms == []


# -- header stamps ---------------------------------------------------------------------------------

@pytest.mark.parametrize("stamp", [STAMP, 0, 999_999_999, 1_000_000_000, 1_717_243_200_999_999_999,
                                   np.int64(STAMP), np.uint64(STAMP)])
def test_header_stamp_split(enc: MessageEncoder, stamp: int) -> None:
    expected = (int(stamp) // 1_000_000_000, int(stamp) % 1_000_000_000)
    h = enc.header(stamp, "x", 1)
    assert (h.stamp.sec, h.stamp.nanosec) == expected
    msg = deserialize(enc, enc.pose_stamped(stamp, "x", 1, np.zeros(3), np.array([0, 0, 0, 1.0])),
                      "geometry_msgs/msg/PoseStamped")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == expected
    raw = enc.livox_custom(stamp, "x", 1, 0, np.zeros(0, CUSTOM_POINT_ROS1))
    back = deserialize(enc, raw, enc.livox_type)
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == expected
