"""Message decoders: raw recording messages to arrays.

Point clouds are decoded on the raw bytes: the small header is read field by
field (``wire.Cursor``) and the points are a numpy view of the data block, so
a 24,000-point Livox scan costs microseconds instead of the tens of
milliseconds a generic deserialiser spends building one object per point
(the tests check both agree exactly). Small messages (poses, images, camera
info) go through rosbags' deserialiser with the recording's own definition.

Point times are returned as offsets (ns) from the message's header stamp:
Livox ``offset_time`` (from ``timebase``), and PointCloud2 time fields in the
common forms: float64 or float32 seconds relative to the stamp (``time``,
``t``), absolute float64 seconds or nanoseconds (``timestamp``; livox_ros_driver2
writes nanoseconds), uint32 nanosecond offsets (``t``, ``offset_time``), and
uint32 (``time_sec``, ``time_nsec``) pairs of absolute time.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np

from fusion_data.errors import InputError
from fusion_data.ingest.wire import Cursor, WireError

#: Message types per sensor role.
CAMERA_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
LIDAR_TYPES = ("sensor_msgs/msg/PointCloud2", "livox_ros_driver/msg/CustomMsg", "livox_ros_driver2/msg/CustomMsg")
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped", "nav_msgs/msg/Odometry",
              "geometry_msgs/msg/TransformStamped", "tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
CAMERA_INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
VELOCITY_TYPES = ("geometry_msgs/msg/TwistStamped", "nav_msgs/msg/Odometry")
IMU_TYPES = ("sensor_msgs/msg/Imu",)

#: One Livox CustomPoint as ROS1 packs it (19 bytes); in CDR the points sit 20 bytes apart.
CUSTOM_POINT = np.dtype(
    [("offset_time", "<u4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
     ("reflectivity", "u1"), ("tag", "u1"), ("line", "u1")]
)
#: sensor_msgs/PointField datatypes.
POINT_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


@dataclass
class Cloud:
    """A decoded scan: header stamp, frame, points (N, 3) float32, point offsets from the stamp (N,) ns or None."""

    stamp_ns: int
    frame_id: str
    xyz: np.ndarray
    offsets_ns: np.ndarray | None


@dataclass
class PointCloudLayout:
    """What a PointCloud2 says about its data: fields (name -> (offset, numpy type, count)), sizes, byte order."""

    stamp_ns: int
    frame_id: str
    height: int
    width: int
    fields: dict[str, tuple[int, str, int]]
    big_endian: bool
    point_step: int
    row_step: int
    data: memoryview


def read_pointcloud2(data: bytes | memoryview, cdr: bool) -> PointCloudLayout:
    """Parse a PointCloud2's header and field table; ``data`` of the result views the point bytes."""
    c = Cursor(data, cdr)
    stamp, frame = c.header()
    height, width = c.u32(), c.u32()
    fields = {}
    for _ in range(c.u32()):
        name = c.string()
        offset, dtype, count = c.u32(), c.u8(), c.u32()
        if dtype not in POINT_FIELD_TYPES:
            raise WireError(f"PointField {name!r} has unknown datatype {dtype}")
        fields[name] = (offset, POINT_FIELD_TYPES[dtype], count)
    big = bool(c.u8())
    point_step, row_step = c.u32(), c.u32()
    n = c.u32()
    block = c.block(n)
    if height * row_step > n or width * point_step > row_step:
        raise WireError(f"PointCloud2 data has {n} bytes; {height} rows of {row_step} with {width} points of "
                        f"{point_step} bytes do not fit")
    return PointCloudLayout(stamp, frame, height, width, fields, big, point_step, row_step, block)


def field_view(layout: PointCloudLayout, name: str) -> np.ndarray:
    """One field of every point as a strided view (height * width,)."""
    offset, kind, count = layout.fields[name]
    dt = np.dtype(kind).newbyteorder(">" if layout.big_endian else "<")
    itemsize = dt.itemsize
    if offset + itemsize * count > layout.point_step:
        raise WireError(f"field {name!r} ({kind} x{count} at {offset}) does not fit a {layout.point_step}-byte point")
    if layout.height * layout.width == 0:  # an empty cloud (drivers publish them): numpy refuses the offset view
        return np.zeros(0, dt)
    arr = np.ndarray(shape=(layout.height, layout.width), dtype=dt, buffer=layout.data, offset=offset,
                     strides=(layout.row_step, layout.point_step))
    return arr.reshape(-1)


def _point_offsets(layout: PointCloudLayout) -> np.ndarray | None:
    """Per-point time as ns relative to the header stamp, from whichever time field the cloud has."""
    f = layout.fields
    stamp = layout.stamp_ns
    if "time_sec" in f and "time_nsec" in f:
        sec = field_view(layout, "time_sec").astype(np.int64)
        nsec = field_view(layout, "time_nsec").astype(np.int64)
        return sec * 1_000_000_000 + nsec - stamp
    for name in ("timestamp", "time", "t", "offset_time", "time_offset"):
        if name not in f:
            continue
        v = field_view(layout, name)
        if v.dtype.kind == "f":
            v64 = v.astype(np.float64)
            top = float(np.nanmax(np.abs(v64))) if v64.size else 0.0
            if top > 1e17:  # absolute nanoseconds (livox_ros_driver2 "timestamp")
                return np.round(v64).astype(np.int64) - stamp
            if top > 1e8:  # absolute seconds
                return np.round((v64 - stamp / 1e9) * 1e9).astype(np.int64)
            return np.round(v64 * 1e9).astype(np.int64)  # seconds from the stamp
        return v.astype(np.int64)  # integer nanoseconds from the stamp
    return None


def decode_pointcloud2(data: bytes | memoryview, cdr: bool) -> Cloud:
    """A PointCloud2 of any field layout (x, y, z as float32 or float64), with point times if it has them."""
    layout = read_pointcloud2(data, cdr)
    for axis in "xyz":
        if axis not in layout.fields:
            raise WireError(f"PointCloud2 has no {axis!r} field (fields: {', '.join(layout.fields)})")
    xyz = np.stack([field_view(layout, a) for a in "xyz"], axis=1).astype(np.float32)
    return Cloud(layout.stamp_ns, layout.frame_id, xyz, _point_offsets(layout))


_F4 = {o: np.dtype(o + "f4") for o in "<>"}
_U4 = {o: np.dtype(o + "u4") for o in "<>"}
_ROS1_HEADER = struct.Struct("<4I")  # seq, stamp sec, stamp nsec, frame_id length
_ROS1_LIVOX = struct.Struct("<QIB3xI")  # timebase, point_num, lidar_id, rsvd[3], points length


def _livox_ros1_head(data: bytes | memoryview) -> tuple[int, str, int, int, int]:
    """(stamp ns, frame, timebase, points, offset of the first point) of a ROS1 CustomMsg in two struct reads.

    The scan rate makes the per-message cost count: this is the reading
    path's hot spot, a third of the cost of the field-by-field Cursor.
    """
    try:
        _, sec, nsec, flen = _ROS1_HEADER.unpack_from(data, 0)
        start = 16 + flen
        timebase, _, _, n = _ROS1_LIVOX.unpack_from(data, start)
    except struct.error as err:
        raise WireError(f"CustomMsg of {len(data)} bytes ends inside its header") from err
    frame = bytes(data[16:start]).decode("utf-8", "replace")
    return sec * 1_000_000_000 + nsec, frame, timebase, n, start + _ROS1_LIVOX.size


def decode_livox(data: bytes | memoryview, cdr: bool) -> Cloud:
    """livox_ros_driver(2)/CustomMsg: points viewed in place (19 bytes apart in ROS1, 20 in CDR)."""
    if cdr:
        c = Cursor(data, cdr)
        stamp, frame = c.header()
        timebase = c.u64()
        c.u32()  # point_num (the sequence length below is authoritative)
        c.u8()  # lidar_id
        c.block(3)  # rsvd
        n = c.u32()
        stride, order = 20, c.order
        block: bytes | memoryview = c.block(max(stride * n - 1, 0), align=4)
        first = 0
    else:
        stamp, frame, timebase, n, first = _livox_ros1_head(data)
        stride, order, block = 19, "<", data
        if first + stride * n > len(data):
            raise WireError(f"array of {stride * n} bytes runs past the message end ({len(data)} bytes)")
    if n == 0:
        return Cloud(stamp, frame, np.zeros((0, 3), np.float32), np.zeros(0, np.int64))
    # x, y, z are consecutive float32 after offset_time: one strided (n, 3) view, one copy
    xyz = np.ndarray((n, 3), _F4[order], block, offset=first + 4, strides=(stride, 4)).astype(np.float32)
    offsets = np.ndarray((n,), _U4[order], block, offset=first, strides=(stride,)).astype(np.int64)
    return Cloud(stamp, frame, xyz, offsets + (timebase - stamp))


def decode_cloud(msgtype: str, data: bytes | memoryview, serialization: str) -> Cloud:
    """Any LiDAR message of :data:`LIDAR_TYPES`."""
    cdr = serialization == "cdr"
    if msgtype == "sensor_msgs/msg/PointCloud2":
        return decode_pointcloud2(data, cdr)
    if msgtype in ("livox_ros_driver/msg/CustomMsg", "livox_ros_driver2/msg/CustomMsg"):
        return decode_livox(data, cdr)
    raise InputError(f"not a LiDAR message type: {msgtype}")


def _stamp(msg: object) -> int:
    s = msg.header.stamp  # type: ignore[attr-defined]
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


# OpenCV names Bayer patterns by the second row; these follow cv_bridge.
_BAYER = {"bayer_rggb8": cv2.COLOR_BayerBG2BGR, "bayer_bggr8": cv2.COLOR_BayerRG2BGR,
          "bayer_gbrg8": cv2.COLOR_BayerGR2BGR, "bayer_grbg8": cv2.COLOR_BayerGB2BGR}
_CHANNELS = {"bgra8": 4, "rgba8": 4, "bgr8": 3, "rgb8": 3, "mono8": 1, "mono16": 1, **{k: 1 for k in _BAYER}}


def image_to_bgr(msg: object) -> tuple[int, np.ndarray]:
    """(stamp ns, BGR uint8 (H, W, 3)) of a sensor_msgs/Image or CompressedImage object.

    Raises:
        InputError: an unsupported encoding or a data size that does not match.
    """
    stamp = _stamp(msg)
    if hasattr(msg, "format"):  # CompressedImage
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)  # type: ignore[attr-defined]
        if img is None:
            raise InputError(f"compressed image ({msg.format!r}) could not be decoded")
        return stamp, img
    enc = msg.encoding  # type: ignore[attr-defined]
    if enc not in _CHANNELS:
        raise InputError(f"unsupported image encoding {enc!r} (supported: {', '.join(_CHANNELS)})")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)  # type: ignore[attr-defined]
    raw = np.asarray(msg.data, np.uint8)  # type: ignore[attr-defined]
    ch = _CHANNELS[enc]
    depth = 2 if enc == "mono16" else 1
    if raw.size < h * step or step < w * ch * depth:
        raise InputError(f"image data has {raw.size} bytes, {h} rows of step {step} for {w}x{ch} {enc} do not fit")
    rows = raw[: h * step].reshape(h, step)[:, : w * ch * depth]
    if enc == "mono16":
        big = bool(msg.is_bigendian)  # type: ignore[attr-defined]
        px = rows.copy().view(">u2" if big else "<u2").reshape(h, w)
        return stamp, cv2.cvtColor((px >> 8).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    px = np.ascontiguousarray(rows).reshape(h, w, ch) if ch > 1 else np.ascontiguousarray(rows).reshape(h, w)
    if enc == "bgr8":
        return stamp, px.copy()
    conv = {"bgra8": cv2.COLOR_BGRA2BGR, "rgba8": cv2.COLOR_RGBA2BGR, "rgb8": cv2.COLOR_RGB2BGR,
            "mono8": cv2.COLOR_GRAY2BGR, **_BAYER}[enc]
    return stamp, cv2.cvtColor(px, conv)


def _pose_matrix(position: object, orientation: object) -> np.ndarray:
    from fusion_data.preprocess.geometry import make_T, quat_to_rot

    q = np.array([orientation.x, orientation.y, orientation.z, orientation.w])  # type: ignore[attr-defined]
    p = np.array([position.x, position.y, position.z])  # type: ignore[attr-defined]
    return make_T(quat_to_rot(q), p)


def poses_of(msg: object, msgtype: str, parent: str, child: str) -> list[tuple[int, np.ndarray]]:
    """(stamp ns, T_parent_child) pairs a pose-carrying message holds (TF messages may hold none or several).

    For TF, only transforms from ``parent`` to ``child`` count; the other
    types carry the pose of the recording's one body.
    """
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return [(_stamp(msg), _pose_matrix(msg.pose.position, msg.pose.orientation))]  # type: ignore[attr-defined]
    if msgtype in ("geometry_msgs/msg/PoseWithCovarianceStamped", "nav_msgs/msg/Odometry"):
        p = msg.pose.pose  # type: ignore[attr-defined]
        return [(_stamp(msg), _pose_matrix(p.position, p.orientation))]
    if msgtype == "geometry_msgs/msg/TransformStamped":
        tr = msg.transform  # type: ignore[attr-defined]
        return [(_stamp(msg), _pose_matrix(tr.translation, tr.rotation))]
    if msgtype in ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"):
        out = []
        want = (parent.lstrip("/"), child.lstrip("/"))
        for t in msg.transforms:  # type: ignore[attr-defined]
            if (t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/")) == want:
                out.append((_stamp(t), _pose_matrix(t.transform.translation, t.transform.rotation)))
        return out
    raise InputError(f"not a pose message type: {msgtype}")


def velocity_of(msg: object, msgtype: str) -> tuple[int, np.ndarray, np.ndarray]:
    """(stamp ns, linear (3,), angular (3,)) of a TwistStamped or Odometry."""
    tw = msg.twist if msgtype == "geometry_msgs/msg/TwistStamped" else msg.twist.twist  # type: ignore[attr-defined]
    lin = np.array([tw.linear.x, tw.linear.y, tw.linear.z])
    ang = np.array([tw.angular.x, tw.angular.y, tw.angular.z])
    return _stamp(msg), lin, ang


def imu_of(msg: object) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """(stamp ns, orientation xyzw (4,), angular velocity (3,), linear acceleration (3,)) of an Imu."""
    o, w, a = msg.orientation, msg.angular_velocity, msg.linear_acceleration  # type: ignore[attr-defined]
    return (_stamp(msg), np.array([o.x, o.y, o.z, o.w]), np.array([w.x, w.y, w.z]), np.array([a.x, a.y, a.z]))


def camera_info_of(msg: object, source: str = "CameraInfo"):
    """A CameraModel from a CameraInfo object (ROS1 D/K or ROS2 d/k field names)."""
    from fusion_data.preprocess.camera import CameraModel

    D = msg.D if hasattr(msg, "D") else msg.d  # type: ignore[attr-defined]
    K = msg.K if hasattr(msg, "K") else msg.k  # type: ignore[attr-defined]
    return CameraModel.from_camera_info(int(msg.width), int(msg.height), msg.distortion_model, D, K,  # type: ignore[attr-defined]
                                        source=source)
