"""Which topics of a recording a build reads: camera, LiDAR, poses and (automatic labels) the target's poses.

Every role's topic is checked by message type before anything is written
(:meth:`Recording.check_topics`: every problem at once, with the recording's
topics, those of a right type, and the damage a cut file showed).
"""

from __future__ import annotations

from typing import NamedTuple

from fusion_data.dataset.config import BuildConfig
from fusion_data.ingest.decode import CAMERA_TYPES, LIDAR_TYPES, POSE_TYPES
from fusion_data.ingest.recording import Recording, TopicInfo
from fusion_data.rig import Rig


class JobTopics(NamedTuple):
    """The topics a build reads from one recording."""

    camera: str
    lidar: TopicInfo
    pose: TopicInfo | None  # None: a rig that stands still (identity poses)
    target: TopicInfo | None  # automatic labels only

    @property
    def names(self) -> set[str]:
        optional = {info.topic for info in (self.pose, self.target) if info is not None}
        return {self.camera, self.lidar.topic} | optional


def camera_topic(rec: Recording, rig: Rig) -> str:
    """The rig's camera topic, or its ``/compressed`` sibling when only that was recorded."""
    topic = rig.topics.camera
    compressed = f"{topic.rstrip('/')}/compressed"
    if topic not in rec.topics and compressed in rec.topics:
        return compressed
    return topic


def require_camera(rec: Recording, rig: Rig) -> str:
    """The camera topic, checked (see :func:`job_topics`)."""
    topic = camera_topic(rec, rig)
    rec.check_topics([("camera", topic, CAMERA_TYPES)])
    return topic


def job_topics(rec: Recording, rig: Rig, cfg: BuildConfig) -> JobTopics:
    """The camera, LiDAR, pose (when the rig has one) and (``labels.source: topic``) target-pose topics, checked
    by type.

    Raises:
        InputError: one or more topics are missing or of a wrong type: all of
            them, the recording's topics, and its damage when it has some.
    """
    roles = [("camera", camera_topic(rec, rig), CAMERA_TYPES), ("lidar", rig.topics.lidar, LIDAR_TYPES)]
    if rig.topics.pose is not None:
        roles.append(("pose", rig.topics.pose, POSE_TYPES))
    if cfg.labels.source == "topic":
        roles.append(("target pose", cfg.labels.topic or "", POSE_TYPES))
    rec.check_topics(roles)
    target = rec.topics[cfg.labels.topic] if cfg.labels.source == "topic" and cfg.labels.topic else None
    pose = rec.topics[rig.topics.pose] if rig.topics.pose is not None else None
    return JobTopics(roles[0][1], rec.topics[rig.topics.lidar], pose, target)
