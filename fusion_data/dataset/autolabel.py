"""Automatic labels: the target's box from its recorded pose (motion capture or GPS) and the detector's.

The target's shape (``TargetModel``) is sampled as surface points in its
body frame, moved into the camera with T_cam_lidar T_lidar_body
T_body_world(t) T_world_target(t), projected with the camera model, and
boxed; the box is clipped to the image and dropped when the target is
behind the camera or outside the image. Occlusion by the scene is not
modelled: a target hidden behind a tree still gets its box.
"""

from __future__ import annotations

import numpy as np

from fusion_data.dataset.config import TargetModel
from fusion_data.dataset.labels import Box, clip_box
from fusion_data.preprocess.camera import CameraModel


def target_points(model: TargetModel) -> np.ndarray:
    """Points (N, 3) on the target's outline in its body frame."""
    if model.kind == "box":
        half = np.asarray(model.size) / 2
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        return corners * half + np.asarray(model.center)
    a = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    rim = np.stack([np.cos(a), np.sin(a)], axis=1) * model.rotor_radius
    pts = []
    for heading in np.pi / 4 + np.arange(4) * np.pi / 2:
        centre = model.motor_radius * np.array([np.cos(heading), np.sin(heading)])
        pts.append(np.c_[centre + rim, np.full(len(a), model.rotor_z)])
    bx, by = model.body_half
    pts.append(np.array([[x * bx, y * by, z] for x in (-1, 1) for y in (-1, 1) for z in (model.bottom_z, model.top_z)]))
    return np.concatenate(pts)


def project_target(points_target: np.ndarray, T_cam_target: np.ndarray, camera: CameraModel,
                   cls: int = 0, min_box_px: float = 2.0) -> Box | None:
    """The target's box in the image, or None when it is not in view."""
    proj = camera.project(points_target, T_cam_target)
    if not proj.valid.all():
        return None  # part of the target behind the camera or off the lens: no trustworthy box
    uv = proj.uv
    box = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    clipped = clip_box(box, camera.width, camera.height)
    if clipped[2] - clipped[0] < min_box_px or clipped[3] - clipped[1] < min_box_px:
        return None
    return Box(cls, *(float(v) for v in clipped))
