"""Reading recordings back for the tests, with type stores built here from the driver's .msg texts.

The project's own type store (fusion_data.ingest.typestore) is what the
recorder writes with; the tests build theirs independently with rosbags, so a
mistake in one does not hide in the other.
"""

from __future__ import annotations

from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from fusion_data.ingest.typestore import (
    LIVOX_CUSTOM_MSG_ROS1,
    LIVOX_CUSTOM_MSG_ROS2,
    LIVOX_CUSTOM_POINT_MSG,
)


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
