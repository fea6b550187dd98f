"""The paper's pc_pre for one camera frame: accumulate k scans, project, up-sample.

``FramePreprocessor`` holds what does not change between frames (camera
model, extrinsics, k, up-sampling parameters); calling it with the scans, the
trajectory and the frame time returns the XYZ image. ``fusion build-dataset``
runs it per camera frame; ``fusion bench preprocess`` times it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fusion_data.preprocess.accumulate import Accumulated, Scan, accumulate, select_scans
from fusion_data.preprocess.camera import CameraModel
from fusion_data.preprocess.trajectory import Mode, PoseTrajectory
from fusion_data.preprocess.upsample import UpsampleParams, upsample


@dataclass
class FrameXYZ:
    """The XYZ image of one frame (H, W, 3 float32, metres, LiDAR frame of the newest scan) and its mask."""

    xyz: np.ndarray
    valid: np.ndarray
    cloud: Accumulated
    projected: int  # points that landed validly in the image


@dataclass
class FramePreprocessor:
    """Accumulation + projection + up-sampling with fixed camera, extrinsics and parameters.

    Attributes:
        camera: the camera model.
        T_cam_lidar: LiDAR -> camera optical frame.
        T_body_lidar: LiDAR -> body.
        k: scans per frame (40 in the paper: 0.4 s of a 100 Hz Mid-40).
        params: up-sampling method and options.
        deskew: per-point motion compensation (beyond the paper).
        pose_mode: ``closest`` (the paper) or ``interpolate``.
    """

    camera: CameraModel
    T_cam_lidar: np.ndarray
    T_body_lidar: np.ndarray
    k: int = 40
    params: UpsampleParams = field(default_factory=UpsampleParams)
    deskew: bool = False
    pose_mode: Mode = "closest"

    def __call__(self, scans: Sequence[Scan], trajectory: PoseTrajectory, t_ns: int) -> FrameXYZ:
        """The XYZ image for the camera frame at ``t_ns`` from ``scans`` (sorted by stamp)."""
        stamps = np.fromiter((s.stamp_ns for s in scans), np.int64, len(scans))
        chosen = [scans[i] for i in select_scans(stamps, t_ns, self.k)]
        cloud = accumulate(chosen, trajectory, self.T_body_lidar, deskew=self.deskew, mode=self.pose_mode)
        return self.from_cloud(cloud)

    def from_cloud(self, cloud: Accumulated) -> FrameXYZ:
        """Project and up-sample an accumulated cloud."""
        proj = self.camera.project(cloud.points, self.T_cam_lidar)
        # invalid projections have NaN coordinates, which up-sampling skips with those outside the image
        xyz, valid = upsample(proj.uv, cloud.points, self.camera.width, self.camera.height, self.params)
        return FrameXYZ(xyz, valid, cloud, int((proj.valid & self.camera.in_image(proj.uv)).sum()))
