"""Reading test inputs back: recordings (with type stores built here from the driver's .msg texts)
and the real LiDAR-camera pair of ../shared/data/real.

The project's own type store (fusion_data.ingest.typestore) is what the
recorder writes with; the tests build theirs independently with rosbags, so a
mistake in one does not hide in the other.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from fusion_data.ingest.typestore import (
    LIVOX_CUSTOM_MSG_ROS1,
    LIVOX_CUSTOM_MSG_ROS2,
    LIVOX_CUSTOM_POINT_MSG,
)
from fusion_data.preprocess.camera import CameraModel


def reader_store(ros1: bool = True) -> Typestore:
    """A rosbags type store that knows the Livox messages (and tf2_msgs for ROS1)."""
    if ros1:
        store = get_typestore(Stores.ROS1_NOETIC)
        types = get_types_from_msg(LIVOX_CUSTOM_POINT_MSG, "livox_ros_driver/msg/CustomPoint")
        types.update(get_types_from_msg(LIVOX_CUSTOM_MSG_ROS1, "livox_ros_driver/msg/CustomMsg"))
        types.update(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    else:
        store = get_typestore(Stores.ROS2_HUMBLE)
        types = get_types_from_msg(LIVOX_CUSTOM_POINT_MSG, "livox_ros_driver2/msg/CustomPoint")
        types.update(get_types_from_msg(LIVOX_CUSTOM_MSG_ROS2, "livox_ros_driver2/msg/CustomMsg"))
    store.register(types)
    return store


def read_messages(path: Path, ros1: bool = True, topics: set[str] | None = None) -> dict[str, list]:
    """topic -> deserialised messages in log-time order."""
    out: dict[str, list] = {}
    with AnyReader([Path(path)], default_typestore=reader_store(ros1)) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, _, raw in reader.messages(connections=conns):
            out.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    return out


def read_ascii_pcd(path: Path) -> tuple[list[str], np.ndarray]:
    """Field names and rows of an ASCII PCD file."""
    lines = Path(path).read_text().splitlines()
    fields: list[str] = []
    for i, line in enumerate(lines):
        if line.startswith("FIELDS"):
            fields = line.split()[1:]
        if line.startswith("DATA"):
            assert line.split()[1] == "ascii"
            return fields, np.loadtxt(lines[i + 1 :], dtype=np.float64, ndmin=2)
    raise AssertionError(f"{path}: no DATA line")


def load_lidar_camera_pair(folder: Path):
    """The real pair: cloud (N, 4: x y z intensity), image, an OPENCV model of the image's size, T_cam_lidar,
    K, D and the intrinsic JSON's parameters. (The JSON says 1920x1080; the image has 1200 rows.)"""
    fields, cloud = read_ascii_pcd(folder / "0.pcd")
    assert fields == ["x", "y", "z", "intensity"]
    image = cv2.imread(str(folder / "0.png"), cv2.IMREAD_COLOR)
    intr = json.loads((folder / "center_camera-intrinsic.json").read_text())["center_camera-intrinsic"]["param"]
    extr = json.loads((folder / "top_center_lidar-to-center_camera-extrinsic.json").read_text())
    T = np.array(extr["top_center_lidar-to-center_camera-extrinsic"]["param"]["sensor_calib"]["data"], float)
    K = np.array(intr["cam_K"]["data"], float)
    D = np.array(intr["cam_dist"]["data"], float).ravel()
    h, w = image.shape[:2]
    cam = CameraModel("OPENCV", w, h, [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *D])
    return cloud, image, cam, T, K, D, intr
