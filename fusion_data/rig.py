"""The rig config: which topics carry which sensor, and how the sensors sit on the drone.

A rig YAML (``configs/rig/*.yaml``) names the topics by role, the camera model
(COLMAP's model names and parameter order, OpenCV's pixel convention), the LiDAR, the extrinsics ``T_cam_lidar``
and ``T_body_lidar`` (``T_a_b`` maps points from frame b into frame a) and
per-sensor time offsets. ``load_rig("bit-mid40-zed2")`` loads the preset of
the paper's drone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import Field, field_validator, model_validator

from fusion_data.camera_models import (
    IMAGE_ENCODINGS,
    CameraModelName,
    camera_info_distortion,
    decompose_projection,
    focal_lengths,
    intrinsic_matrix,
    model_problem,
)
from fusion_data.config import StrictModel, load_model, resolve_preset
from fusion_data.errors import ConfigError
from fusion_data.lidar_models import Lidar

#: How far a configured rotation may be from orthonormal before it is taken for a typo.
ROTATION_TOLERANCE = 1e-3


class Topics(StrictModel):
    """Topic of each sensor role. Optional roles may be left out."""

    camera: str = Field(description="sensor_msgs/Image or CompressedImage of the camera")
    camera_info: str | None = Field(None, description="sensor_msgs/CameraInfo of the camera")
    lidar: str = Field(description="livox_ros_driver(2)/CustomMsg or sensor_msgs/PointCloud2")
    pose: str | None = Field(None, description="pose of the body in the world: PoseStamped, Odometry, TF ...; null for "
                             "a rig that stands still (scans accumulated without motion compensation)")
    velocity: str | None = Field(None, description="geometry_msgs/TwistStamped in the body frame")
    imu: str | None = Field(None, description="sensor_msgs/Imu")
    target_pose: str | None = Field(None, description="ground-truth pose of the target (motion capture)")
    distractor_pose: str | None = Field(None, description="ground-truth pose of the distractor")


class Frames(StrictModel):
    """ROS frame ids of the rig (used in headers and TF)."""

    world: str = "map"
    body: str = "base_link"
    lidar: str = "livox_frame"
    camera: str = "camera_optical_frame"


class Camera(StrictModel):
    """Camera model by COLMAP's model names and parameter order, in OpenCV's pixel convention (the centre of
    the top-left pixel at (0, 0), so cx, cy are COLMAP's minus half a pixel); see
    :mod:`fusion_data.camera_models` for the models and their parameters."""

    model: CameraModelName = "PINHOLE"
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    params: list[float]
    rate_hz: float = Field(10.0, gt=0)
    encoding: str = Field("bgra8", description="sensor_msgs/Image encoding (compressed images say their own)")

    @field_validator("encoding")
    @classmethod
    def _known_encoding(cls, v: str) -> str:
        if v not in IMAGE_ENCODINGS:
            raise ValueError(f"unknown image encoding {v!r}; the decoder reads {', '.join(IMAGE_ENCODINGS)}")
        return v

    @model_validator(mode="after")
    def _check_params(self) -> Camera:
        problem = model_problem(self.model, len(self.params))
        if problem:
            raise ValueError(problem)
        if not np.isfinite(self.params).all():
            raise ValueError(f"camera params must be finite numbers, got {self.params}")
        focal = focal_lengths(self.model, self.params)
        if min(focal) <= 0:
            raise ValueError(f"focal lengths must be positive, got {focal}")
        return self

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return intrinsic_matrix(self.model, self.params)

    @property
    def distortion(self) -> tuple[str, np.ndarray]:
        """The distortion as CameraInfo states it: (distortion_model, D).

        ``plumb_bob`` (k1, k2, p1, p2, k3), ``rational_polynomial``
        (k1, k2, p1, p2, k3, k4, k5, k6) or ``equidistant`` (k1..k4, OpenCV's
        fisheye model); the coefficient vectors are OpenCV's too.
        """
        return camera_info_distortion(self.model, self.params)


class Transform(StrictModel):
    """A rigid transform ``T_a_b`` as rotation ``R`` (3x3, rows) and translation ``t`` (metres).

    ``T_cam_lidar`` may instead be given as ``P``, the 3x4 LiDAR-to-image
    projection matrix K [R | t] the authors' code stores; R and t are then
    taken from its decomposition (and its K must match the camera's).
    """

    R: list[list[float]] = Field(default_factory=lambda: np.eye(3).tolist())
    t: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    P: list[list[float]] | None = None

    @model_validator(mode="before")
    @classmethod
    def _one_form(cls, data: object) -> object:
        if isinstance(data, dict) and data.get("P") is not None:
            # a dumped config carries the defaults of R and t beside P: those do not count
            R, t = data.get("R"), data.get("t")
            if (R is not None and not np.array_equal(np.asarray(R, float), np.eye(3))) or \
                    (t is not None and np.any(np.asarray(t, float))):
                raise ValueError("give either R and t, or P, not both")
        return data

    @field_validator("P")
    @classmethod
    def _check_projection(cls, P: list[list[float]] | None) -> list[list[float]] | None:
        if P is not None:
            _decompose(P)  # raises on a bad matrix
        return P

    @field_validator("R")
    @classmethod
    def _check_rotation(cls, R: list[list[float]]) -> list[list[float]]:
        a = np.asarray(R, dtype=float)
        if a.shape != (3, 3):
            raise ValueError(f"R must be 3x3, got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError("R must hold finite numbers")
        err = np.abs(a @ a.T - np.eye(3)).max()
        if not (err <= ROTATION_TOLERANCE and np.linalg.det(a) > 0):
            raise ValueError(f"R is not a rotation (|R R^T - I| = {err:.2g}, det = {np.linalg.det(a):.4f})")
        return R

    @field_validator("t")
    @classmethod
    def _check_translation(cls, t: list[float]) -> list[float]:
        if len(t) != 3:
            raise ValueError(f"t must have 3 values, got {len(t)}")
        if not np.isfinite(t).all():
            raise ValueError("t must hold finite numbers")
        return t

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix; R is projected onto the nearest rotation (SVD)."""
        if self.P is not None:
            return _decompose(self.P)[1]
        u, _, vt = np.linalg.svd(np.asarray(self.R, dtype=float))
        T = np.eye(4)
        T[:3, :3] = u @ vt
        T[:3, 3] = self.t
        return T


class Extrinsics(StrictModel):
    """Sensor poses: ``T_cam_lidar`` maps LiDAR points into the camera, ``T_body_lidar`` into the body."""

    T_cam_lidar: Transform
    T_body_lidar: Transform = Field(default_factory=Transform)


class TimeOffsets(StrictModel):
    """Nanoseconds added to each sensor's stamps to bring it onto the common clock."""

    camera_ns: int = 0
    lidar_ns: int = 0
    pose_ns: int = 0


class Rig(StrictModel):
    """A complete rig description (see ``configs/rig/bit-mid40-zed2.yaml``)."""

    name: str
    description: str = ""
    topics: Topics
    frames: Frames = Field(default_factory=Frames)
    camera: Camera
    lidar: Lidar = Field(default_factory=lambda: Lidar.model_validate("livox-mid40"),
                         description="a preset name or the sensor's kind and angles (default: the paper's Mid-40)")
    extrinsics: Extrinsics
    time_offsets: TimeOffsets = Field(default_factory=TimeOffsets)

    @model_validator(mode="after")
    def _projection_matches_camera(self) -> Rig:
        P = self.extrinsics.T_cam_lidar.P
        if P is not None:
            K = _decompose(P)[0]
            if np.abs(K - self.camera.K).max() > 1e-3 * max(1.0, float(np.abs(self.camera.K).max())):
                raise ValueError(f"extrinsics.T_cam_lidar.P implies K = {np.round(K, 3).tolist()}, "
                                 f"but the camera has K = {np.round(self.camera.K, 3).tolist()}")
        return self


def _decompose(P: list[list[float]]) -> tuple[np.ndarray, np.ndarray]:
    """K and T of a configured projection matrix; a bad matrix is a ValueError, which pydantic reports
    with the file and the key."""
    try:
        return decompose_projection(P)
    except ConfigError as err:
        raise ValueError(str(err)) from err


def load_rig(name_or_path: str | Path) -> Rig:
    """Load a rig from a YAML path or a preset name such as ``bit-mid40-zed2``."""
    return load_model(Rig, resolve_preset("rig", name_or_path))
