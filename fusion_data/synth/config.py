"""Configuration of one synthetic recording (``fusion synth``).

Every option of the command is a field here, so a recording can be described
by a YAML file (``--config``) and is reproduced exactly by its seed; the
resolved config is stored in the recording's ground-truth sidecar.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from fusion_data.config import StrictModel
from fusion_data.lidar_models import PRESETS
from fusion_data.subsets import Subset

Flight = Literal["hover", "line", "square", "circle"]
"""How the detector flies (see :mod:`fusion_data.synth.motion`)."""
Layout = Literal["field", "street", "forest", "hangar"]
"""The scene around the target (see :mod:`fusion_data.synth.world`)."""
LayoutChoice = Literal["auto", Layout]
"""A layout, or ``auto``: one picked from the seed."""
Format = Literal["bag", "mcap", "db3", "mcap-ros1"]
LidarMessage = Literal["custom", "pointcloud2"]
"""A Livox sensor's messages: Livox CustomMsg or sensor_msgs/PointCloud2 (PointXYZRTLT)."""
ImageEncoding = Literal["raw", "jpeg"]
"""sensor_msgs/Image bgra8 or CompressedImage jpeg."""

#: File name suffix of each format (ROS2 bags are directories).
FORMAT_SUFFIX = {"bag": ".bag", "mcap": "", "db3": "", "mcap-ros1": ".mcap"}


class WorldOptions(StrictModel):
    """What the world looks like and how the detector flies."""

    layout: LayoutChoice = Field(
        "auto", description="scene layout; auto picks one from the seed"
    )
    look_away_fraction: float = Field(
        0.15, ge=0.0, le=0.5, description="share of the time the detector turns away (background-only frames)"
    )


class Rates(StrictModel):
    """Publishing rates of the streams that the rig config does not fix."""

    pose_hz: float = Field(100.0, gt=0, le=1000)
    imu_hz: float = Field(200.0, gt=0, le=2000)
    mocap_hz: float = Field(100.0, gt=0, le=1000)


class SynthConfig(StrictModel):
    """One synthetic recording."""

    scenario: Subset = Field("GL", description="lighting subset: GL, LL, CD, or GL-D (distractor only)")
    flight: Flight = Field("hover", description="detector flight")
    duration_s: float = Field(10.0, gt=0, le=3600)
    seed: int = Field(0, ge=0, lt=2**32)
    format: Format = Field("bag", description="bag: ROS1; mcap / db3: ROS2 bag directory; mcap-ros1: bare MCAP")
    lidar_msg: LidarMessage = Field(
        "custom", description="a Livox LiDAR's messages: Livox CustomMsg or PointCloud2 (PointXYZRTLT); a spinning "
        "LiDAR always publishes PointCloud2 as velodyne_pointcloud does (x, y, z, intensity, ring, time), "
        "CustomMsg being Livox-only"
    )
    image: ImageEncoding = Field("raw", description="sensor_msgs/Image bgra8 or CompressedImage jpeg")
    jpeg_quality: int = Field(90, ge=1, le=100)
    compression: Literal["none", "lz4", "bz2"] = Field("none", description="ROS1 bag chunk compression")
    rig: str = Field("bit-mid40-zed2", description="rig preset name or YAML path")
    lidar: str | None = Field(
        None, description="a LiDAR preset (" + ", ".join(PRESETS) + ") that replaces the rig's LiDAR for this "
        "recording: its scan pattern, rates and points per second; null: the rig's own"
    )
    start_time_ns: int = Field(1_717_243_200_000_000_000, gt=0, description="clock at the first message")
    world: WorldOptions = Field(default_factory=WorldOptions)
    rates: Rates = Field(default_factory=Rates)

    @field_validator("lidar")
    @classmethod
    def _lidar_preset(cls, v: str | None) -> str | None:
        if v is not None and v not in PRESETS:
            raise ValueError(f"unknown LiDAR preset {v!r} (presets: {', '.join(PRESETS)})")
        return v
