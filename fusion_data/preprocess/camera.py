"""Projection through a calibrated camera (the paper's eq. 3, with lens distortion).

z [u v 1]^T = K (R_cam_lidar P + t_cam_lidar), then the lens model. Models
and their parameters are COLMAP's (:mod:`fusion_data.camera_models`); the
pixel convention is OpenCV's (the centre of the top-left pixel is (0, 0); a
camera calibrated in COLMAP has its cx, cy half a pixel larger).

A projection is valid only in front of the camera (z > 0) and within the
radius where the radial distortion function is still increasing: beyond it
the polynomial folds far-off-axis points back into the image, which a wide
LiDAR would otherwise paint all over the picture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fusion_data import camera_models
from fusion_data.compiled import kernel
from fusion_data.errors import ConfigError
from fusion_data.rig import Camera as CameraConfig

#: The monotonic range is searched up to this normalised radius (about 89.4 degrees off axis).
_SEARCH_RADIUS = 100.0


@dataclass(frozen=True)
class Projection:
    """Pixel coordinates (N, 2), depth z (N,) and validity (N,) of projected points."""

    uv: np.ndarray
    depth: np.ndarray
    valid: np.ndarray


class CameraModel:
    """A calibrated camera: image size, COLMAP model and parameters.

    Raises:
        ConfigError: an unknown model or the wrong number of parameters.
    """

    def __init__(self, model: str, width: int, height: int, params: np.ndarray | list[float]) -> None:
        params = np.asarray(params, dtype=np.float64)
        problem = camera_models.model_problem(model, len(params))
        if problem:
            raise ConfigError(problem)
        self.model, self.width, self.height, self.params = model, int(width), int(height), params
        self.fx, self.fy, self.cx, self.cy = camera_models.pinhole(model, params)
        d = camera_models.opencv_distortion(model, params)
        if model == camera_models.FISHEYE:
            self.radial = np.concatenate([d, np.zeros(2)])  # theta polynomial k1..k4
            self.tangential = np.zeros(2)
        else:
            self.radial = d[[0, 1, 4, 5, 6, 7]]  # k1..k3 over 1 + k4..k6
            self.tangential = d[2:4].copy()
        self.max_radius = self._monotonic_radius()

    # -- constructors -----------------------------------------------------------------------
    @classmethod
    def from_rig(cls, cam: CameraConfig) -> CameraModel:
        """The camera of a rig config."""
        return cls(cam.model, cam.width, cam.height, cam.params)

    @classmethod
    def from_camera_info(cls, width: int, height: int, distortion_model: str, D: np.ndarray | list[float],
                         K: np.ndarray | list[float], source: str = "CameraInfo") -> CameraModel:
        """From a sensor_msgs/CameraInfo's fields (ROS1 D/K or ROS2 d/k; K row-major 3x3 or 9 values).

        ``plumb_bob`` (k1, k2, p1, p2[, k3]), ``rational_polynomial`` (k1, k2,
        p1, p2, k3, k4, k5, k6) and ``equidistant`` (k1..k4) map to OPENCV /
        FULL_OPENCV and OPENCV_FISHEYE.

        Raises:
            InputError: an unknown distortion model or coefficient count.
        """
        model, params = camera_models.from_camera_info(distortion_model, D, K, source)
        return cls(model, width, height, params)

    # -- properties ---------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return camera_models.intrinsic_matrix(self.model, self.params)

    @property
    def opencv_distortion(self) -> np.ndarray:
        """OpenCV's coefficient vector (cv2.projectPoints, or cv2.fisheye for OPENCV_FISHEYE)."""
        return camera_models.opencv_distortion(self.model, self.params)

    # -- distortion -----------------------------------------------------------------------------
    def _radial_factor(self, r2: np.ndarray) -> np.ndarray:
        """Radial scale of the pinhole models at squared normalised radius ``r2``."""
        k = self.radial
        num = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[2]))
        den = 1.0 + r2 * (k[3] + r2 * (k[4] + r2 * k[5]))
        return num / den

    def _distorted_radius(self, r: np.ndarray) -> np.ndarray:
        """Image-side radius as a function of the normalised undistorted radius (radial part only)."""
        if self.model == camera_models.FISHEYE:
            th = np.arctan(r)
            t2 = th * th
            k = self.radial
            return th * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
        return r * self._radial_factor(r * r)

    def _monotonic_radius(self) -> float:
        """Largest normalised radius up to which the distorted radius keeps increasing."""
        if not (self.radial.any()):
            return np.inf
        r = np.concatenate([np.linspace(0, 1, 20001)[1:], np.geomspace(1.0, _SEARCH_RADIUS, 20001)[1:]])
        rd = self._distorted_radius(r)
        falling = np.nonzero(np.diff(rd) <= 0)[0]
        if not len(falling):
            return np.inf
        lo, hi = r[max(falling[0] - 1, 0)], r[falling[0] + 1]
        for _ in range(60):  # bisect on the sign of the derivative
            mid = 0.5 * (lo + hi)
            h = 1e-7 * mid
            if self._distorted_radius(np.array([mid + h]))[0] > self._distorted_radius(np.array([mid - h]))[0]:
                lo = mid
            else:
                hi = mid
        return float(lo)

    def project(self, points: np.ndarray, T_cam_from: np.ndarray | None = None) -> Projection:
        """Project points (N, 3), given in the camera frame or moved into it by ``T_cam_from`` (4x4).

        Invalid points (behind the camera, z <= 0, or beyond the monotonic
        radius) get NaN pixel coordinates.
        """
        p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        T = np.eye(4) if T_cam_from is None else np.asarray(T_cam_from, dtype=np.float64)
        uv = np.empty((len(p), 2))
        depth = np.empty(len(p))
        valid = np.empty(len(p), np.bool_)
        fisheye = self.model == camera_models.FISHEYE
        _project(p, T, self.fx, self.fy, self.cx, self.cy, self.radial, self.tangential, fisheye, self.max_radius,
                 uv, depth, valid)
        return Projection(uv, depth, valid)

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """Pixel coordinates inside the image (its pixels span -0.5 .. size - 0.5)."""
        return (uv[:, 0] >= -0.5) & (uv[:, 0] < self.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < self.height - 0.5)


@kernel(nogil=True)
def _project(p, T, fx, fy, cx, cy, k, tang, fisheye, max_radius, uv, depth, valid):
    """Move points by T, divide by depth, apply the lens (radial k1..k3 over 1 + k4..k6 and tangential p1, p2,
    or the fisheye theta polynomial k1..k4), scale to pixels."""
    p1, p2 = tang[0], tang[1]
    for i in range(p.shape[0]):
        x = T[0, 0] * p[i, 0] + T[0, 1] * p[i, 1] + T[0, 2] * p[i, 2] + T[0, 3]
        y = T[1, 0] * p[i, 0] + T[1, 1] * p[i, 1] + T[1, 2] * p[i, 2] + T[1, 3]
        z = T[2, 0] * p[i, 0] + T[2, 1] * p[i, 1] + T[2, 2] * p[i, 2] + T[2, 3]
        depth[i] = z
        if not z > 0.0:
            valid[i] = False
            uv[i, 0] = uv[i, 1] = np.nan
            continue
        x /= z
        y /= z
        r2 = x * x + y * y
        if not math.sqrt(r2) < max_radius:
            valid[i] = False
            uv[i, 0] = uv[i, 1] = np.nan
            continue
        valid[i] = True
        if fisheye:
            r = math.sqrt(r2)
            if r > 1e-12:
                th = math.atan(r)
                t2 = th * th
                s = th * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))) / r
                x *= s
                y *= s
        else:
            radial = (1 + r2 * (k[0] + r2 * (k[1] + r2 * k[2]))) / (1 + r2 * (k[3] + r2 * (k[4] + r2 * k[5])))
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            y = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x = xd
        uv[i, 0] = fx * x + cx
        uv[i, 1] = fy * y + cy
