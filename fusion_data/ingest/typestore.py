"""Message type stores for ROS1 and ROS2, with the types rosbags does not ship.

rosbags' ROS1 (Noetic) store lacks ``tf2_msgs/TFMessage`` and the old
``tf/tfMessage``, and neither store knows the Livox driver messages. They are
registered here from their exact ``.msg`` texts, so the md5 sums written into
ROS1 bags are the ones the real packages produce (CustomMsg
e4d6829bdfe657cb6c21a746c86b21a6, CustomPoint 109a3cc548bb1f96626be89a5008bd6d,
checked in the tests).
"""

from __future__ import annotations

from functools import cache
from typing import Literal

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

#: ``livox_ros_driver/msg/CustomPoint.msg`` (identical in livox_ros_driver2).
LIVOX_CUSTOM_POINT_MSG = """\
# Livox costom pointcloud format.

uint32 offset_time      # offset time relative to the base time
float32 x               # X axis, unit:m
float32 y               # Y axis, unit:m
float32 z               # Z axis, unit:m
uint8 reflectivity      # reflectivity, 0~255
uint8 tag               # livox tag
uint8 line              # laser number in lidar
"""

#: ``livox_ros_driver/msg/CustomMsg.msg`` (ROS1).
LIVOX_CUSTOM_MSG_ROS1 = """\
# Livox publish pointcloud msg format.

Header header             # ROS standard message header
uint64 timebase           # The time of first point
uint32 point_num          # Total number of pointclouds
uint8  lidar_id           # Lidar device id number
uint8[3]  rsvd            # Reserved use
CustomPoint[] points      # Pointcloud data
"""

#: ``livox_ros_driver2/msg/CustomMsg.msg`` (ROS2).
LIVOX_CUSTOM_MSG_ROS2 = """\
# Livox publish pointcloud msg format.

std_msgs/Header header    # ROS standard message header
uint64 timebase           # The time of first point
uint32 point_num          # Total number of pointclouds
uint8  lidar_id           # Lidar device id number
uint8[3]  rsvd            # Reserved use
CustomPoint[] points      # Pointcloud data
"""

TF_MESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"

LIVOX_ROS1 = "livox_ros_driver/msg/CustomMsg"
LIVOX_ROS2 = "livox_ros_driver2/msg/CustomMsg"

Profile = Literal["ros1", "ros2"]


@cache
def typestore(profile: Profile) -> Typestore:
    """The type store for ``ros1`` (Noetic) or ``ros2`` (Humble) recordings, Livox and TF included."""
    if profile == "ros1":
        store = get_typestore(Stores.ROS1_NOETIC)
        types = {}
        types.update(get_types_from_msg(LIVOX_CUSTOM_POINT_MSG, "livox_ros_driver/msg/CustomPoint"))
        types.update(get_types_from_msg(LIVOX_CUSTOM_MSG_ROS1, LIVOX_ROS1))
        types.update(get_types_from_msg(TF_MESSAGE_MSG, "tf2_msgs/msg/TFMessage"))
        types.update(get_types_from_msg(TF_MESSAGE_MSG, "tf/msg/tfMessage"))
    elif profile == "ros2":
        store = get_typestore(Stores.ROS2_HUMBLE)
        types = {}
        types.update(get_types_from_msg(LIVOX_CUSTOM_POINT_MSG, "livox_ros_driver2/msg/CustomPoint"))
        types.update(get_types_from_msg(LIVOX_CUSTOM_MSG_ROS2, LIVOX_ROS2))
    else:
        raise ValueError(f"unknown profile {profile!r}")
    store.register(types)
    return store
