"""Why a camera frame did not become a sample: the reasons a build counts, and one skip as a record."""

from __future__ import annotations

from typing import NamedTuple

#: Why a camera frame (or a LiDAR scan) did not become part of a sample; counted per job in build_report.json.
SKIP_REASONS = {
    "few_scans": "fewer than k LiDAR scans before the frame",
    "no_pose": "no detector pose within tolerance of a scan",
    "no_target_pose": "no target pose within tolerance (automatic labels)",
    "image_decode": "the image could not be decoded",
    "image_size": "the image size differs from the rig's camera",
    "duplicate_stamp": "a second frame with the same stamp",
    "no_truth": "no ground-truth entry for the frame (synthetic sidecar)",
    "no_label": "no label for the sample in the imported labels (left for --resume)",
    "lidar_decode": "a LiDAR scan could not be decoded",
    "duplicate_scan": "a second LiDAR scan with the same stamp",
}


class Skip(NamedTuple):
    """A frame left out: its reason (a key of SKIP_REASONS) and a message naming the frame."""

    reason: str
    example: str
