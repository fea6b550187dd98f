"""Serialised ROS messages for the synthetic recorder, in ROS1 or ROS2 (CDR) wire format.

Small messages go through rosbags' serialisers. Livox CustomMsg gets a numpy
fast path: rosbags builds one Python object per point and takes about 17 ms
for a 1,000-point scan, which at 100 scans per second would be slower than
real time; packing a structured array takes microseconds. The tests check the
fast path byte for byte against rosbags.

ROS1 packs a CustomPoint in 19 bytes. CDR aligns every point's leading uint32
to 4 bytes, so points sit 20 bytes apart with no padding after the last one.

PointCloud2 messages take any packed structured array: the field table is
read off its dtype. Two layouts are defined here, livox_ros_driver2's
PointXYZRTLT and velodyne_pointcloud's PointXYZIRT (what a spinning LiDAR
publishes).
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from typing import Any

import numpy as np

from fusion_data.ingest.decode import CUSTOM_POINT, POINT_FIELD_TYPES
from fusion_data.ingest.typestore import LIVOX_ROS1, LIVOX_ROS2, Profile, typestore

#: One Livox CustomPoint as ROS1 packs it (19 bytes), the layout the decoder reads.
CUSTOM_POINT_ROS1 = CUSTOM_POINT
#: One Livox CustomPoint in CDR: the same fields, 20 bytes apart.
_NAMES: tuple[str, ...] = CUSTOM_POINT_ROS1.names or ()
_FIELDS: Mapping[str, Any] = CUSTOM_POINT_ROS1.fields or {}
CUSTOM_POINT_CDR = np.dtype(
    {"names": list(_NAMES), "formats": [_FIELDS[n][0] for n in _NAMES], "offsets": [_FIELDS[n][1] for n in _NAMES],
     "itemsize": 20}
)

#: PointCloud2 layout of livox_ros_driver2's PointXYZRTLT (packed, 26 bytes):
#: timestamp is the absolute point time in nanoseconds, as a float64.
LIVOX_PC2_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
     ("tag", "u1"), ("line", "u1"), ("timestamp", "<f8")]
)
#: PointCloud2 layout of velodyne_pointcloud's PointXYZIRT (packed, 22 bytes): ring is the laser
#: (0 the lowest), time the point's time in seconds after the header stamp.
VELODYNE_PC2_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"), ("time", "<f4")]
)
#: sensor_msgs/PointField datatype of each numpy type (``f4`` -> FLOAT32 = 7).
POINT_FIELD_CODES = {kind: code for code, kind in POINT_FIELD_TYPES.items()}

CDR_LE_HEADER = b"\x00\x01\x00\x00"


def _split_ns(stamp_ns: int) -> tuple[int, int]:
    return int(stamp_ns) // 1_000_000_000, int(stamp_ns) % 1_000_000_000


class MessageEncoder:
    """Builds serialised messages of one wire profile (``ros1`` or ``ros2``)."""

    def __init__(self, profile: Profile) -> None:
        self.profile: Profile = profile
        self.store = typestore(profile)
        self.types = self.store.types
        self.livox_type = LIVOX_ROS1 if profile == "ros1" else LIVOX_ROS2

    # -- helpers -----------------------------------------------------------------
    def _serialize(self, msg: object) -> bytes:
        name = msg.__msgtype__  # type: ignore[attr-defined]
        if self.profile == "ros1":
            return bytes(self.store.serialize_ros1(msg, name))
        return bytes(self.store.serialize_cdr(msg, name))

    def header(self, stamp_ns: int, frame_id: str, seq: int = 0) -> Any:
        sec, nsec = _split_ns(stamp_ns)
        stamp = self.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        if self.profile == "ros1":
            return self.types["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame_id)
        return self.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def _vec(self, v: np.ndarray) -> Any:
        return self.types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def _quat(self, q: np.ndarray) -> Any:
        return self.types["geometry_msgs/msg/Quaternion"](
            x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
        )

    # -- geometry ----------------------------------------------------------------
    def pose_stamped(self, stamp_ns: int, frame_id: str, seq: int, p: np.ndarray, q: np.ndarray) -> bytes:
        """geometry_msgs/PoseStamped; ``q`` in (x, y, z, w) order."""
        t = self.types
        pose = t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=self._quat(q),
        )
        header = self.header(stamp_ns, frame_id, seq)
        return self._serialize(t["geometry_msgs/msg/PoseStamped"](header=header, pose=pose))

    def twist_stamped(self, stamp_ns: int, frame_id: str, seq: int, v: np.ndarray, w: np.ndarray) -> bytes:
        """geometry_msgs/TwistStamped: linear ``v`` and angular ``w`` velocity."""
        t = self.types
        twist = t["geometry_msgs/msg/Twist"](linear=self._vec(v), angular=self._vec(w))
        header = self.header(stamp_ns, frame_id, seq)
        return self._serialize(t["geometry_msgs/msg/TwistStamped"](header=header, twist=twist))

    def imu(self, stamp_ns: int, frame_id: str, seq: int, q: np.ndarray, w: np.ndarray, a: np.ndarray) -> bytes:
        """sensor_msgs/Imu with orientation, angular velocity and specific force."""
        t = self.types
        cov = np.zeros(9)
        return self._serialize(
            t["sensor_msgs/msg/Imu"](
                header=self.header(stamp_ns, frame_id, seq),
                orientation=self._quat(q),
                orientation_covariance=cov + np.diag([1e-4, 1e-4, 1e-4]).ravel(),
                angular_velocity=self._vec(w),
                angular_velocity_covariance=cov + np.diag([3e-6, 3e-6, 3e-6]).ravel(),
                linear_acceleration=self._vec(a),
                linear_acceleration_covariance=cov + np.diag([4e-4, 4e-4, 4e-4]).ravel(),
            )
        )

    def tf_message(self, stamp_ns: int, transforms: list[tuple[str, str, np.ndarray, np.ndarray]]) -> bytes:
        """tf2_msgs/TFMessage from (parent, child, translation, quaternion xyzw) tuples."""
        t = self.types
        items = [
            t["geometry_msgs/msg/TransformStamped"](
                header=self.header(stamp_ns, parent, 0),
                child_frame_id=child,
                transform=t["geometry_msgs/msg/Transform"](translation=self._vec(tr), rotation=self._quat(q)),
            )
            for parent, child, tr, q in transforms
        ]
        return self._serialize(t["tf2_msgs/msg/TFMessage"](transforms=items))

    # -- camera --------------------------------------------------------------------
    def image(self, stamp_ns: int, frame_id: str, seq: int, pixels: np.ndarray, encoding: str) -> bytes:
        """sensor_msgs/Image from an (H, W, C) uint8 array already in ``encoding``'s channel order."""
        h, w = pixels.shape[:2]
        channels = pixels.shape[2] if pixels.ndim == 3 else 1
        step = w * channels * pixels.itemsize
        return self._serialize(
            self.types["sensor_msgs/msg/Image"](
                header=self.header(stamp_ns, frame_id, seq), height=h, width=w, encoding=encoding,
                is_bigendian=0, step=step, data=np.ascontiguousarray(pixels).reshape(-1),
            )
        )

    def compressed_image(self, stamp_ns: int, frame_id: str, seq: int, data: bytes, fmt: str) -> bytes:
        """sensor_msgs/CompressedImage; ``fmt`` as image_transport writes it (``bgr8; jpeg compressed bgr8``)."""
        return self._serialize(
            self.types["sensor_msgs/msg/CompressedImage"](
                header=self.header(stamp_ns, frame_id, seq), format=fmt, data=np.frombuffer(data, np.uint8)
            )
        )

    def camera_info(self, stamp_ns: int, frame_id: str, seq: int, width: int, height: int,
                    K: np.ndarray, D: np.ndarray, model: str) -> bytes:
        """sensor_msgs/CameraInfo of a rectified camera (R = I, P = [K | 0])."""
        t = self.types
        P = np.zeros((3, 4))
        P[:, :3] = K
        roi = t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        arrays = {"D": np.asarray(D, float), "K": np.asarray(K, float).ravel(),
                  "R": np.eye(3).ravel(), "P": P.ravel()}
        if self.profile == "ros2":
            arrays = {k.lower(): v for k, v in arrays.items()}
        return self._serialize(
            t["sensor_msgs/msg/CameraInfo"](
                header=self.header(stamp_ns, frame_id, seq), height=height, width=width,
                distortion_model=model, binning_x=0, binning_y=0, roi=roi, **arrays,
            )
        )

    # -- LiDAR -----------------------------------------------------------------------
    def livox_custom(self, stamp_ns: int, frame_id: str, seq: int, timebase_ns: int,
                     points: np.ndarray, lidar_id: int = 0) -> bytes:
        """livox_ros_driver(2)/CustomMsg from a structured array of dtype :data:`CUSTOM_POINT_ROS1`."""
        n = len(points)
        sec, nsec = _split_ns(stamp_ns)
        fid = frame_id.encode()
        if self.profile == "ros1":
            head = struct.pack(f"<III I{len(fid)}s QIB3x I", seq, sec, nsec, len(fid), fid, timebase_ns, n, lidar_id, n)
            return head + np.ascontiguousarray(points, dtype=CUSTOM_POINT_ROS1).tobytes()
        # CDR: offsets are counted from the end of the 4-byte encapsulation header.
        body = bytearray(struct.pack(f"<iI I{len(fid) + 1}s", sec, nsec, len(fid) + 1, fid + b"\0"))
        body += b"\0" * (-len(body) % 8)
        body += struct.pack("<QIB3x", timebase_ns, n, lidar_id)
        body += b"\0" * (-len(body) % 4)
        body += struct.pack("<I", n)
        packed = np.zeros(n, dtype=CUSTOM_POINT_CDR)
        for name in _NAMES:
            packed[name] = points[name]
        raw = packed.tobytes()
        return CDR_LE_HEADER + bytes(body) + raw[: max(0, 20 * n - 1)]

    def pointcloud2(self, stamp_ns: int, frame_id: str, seq: int, cloud: np.ndarray) -> bytes:
        """sensor_msgs/PointCloud2 (height 1, dense) from a little-endian structured array of scalar fields,
        e.g. of dtype :data:`LIVOX_PC2_DTYPE` or :data:`VELODYNE_PC2_DTYPE`; its fields are the dtype's."""
        t = self.types
        layout = cloud.dtype
        fields = []
        for name in layout.names or ():
            kind, offset = layout.fields[name][:2]  # type: ignore[index]
            fields.append(t["sensor_msgs/msg/PointField"](
                name=name, offset=offset, datatype=POINT_FIELD_CODES[f"{kind.kind}{kind.itemsize}"], count=1))
        data = np.frombuffer(np.ascontiguousarray(cloud).tobytes(), np.uint8)
        return self._serialize(
            t["sensor_msgs/msg/PointCloud2"](
                header=self.header(stamp_ns, frame_id, seq), height=1, width=len(cloud), fields=fields,
                is_bigendian=False, point_step=layout.itemsize,
                row_step=layout.itemsize * len(cloud), data=data, is_dense=True,
            )
        )
