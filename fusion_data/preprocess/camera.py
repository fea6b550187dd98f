"""Camera models and projection (the paper's eq. 3, with lens distortion).

z [u v 1]^T = K (R_cam_lidar P + t_cam_lidar), then the lens model. Models
follow COLMAP's names and parameter orders; the pixel convention is OpenCV's
(the centre of the top-left pixel is (0, 0); a camera calibrated in COLMAP
has its cx, cy half a pixel larger):

==================  ==========================================  ======================
model               params                                      distortion
==================  ==========================================  ======================
SIMPLE_PINHOLE      f, cx, cy                                   none
PINHOLE             fx, fy, cx, cy                              none
SIMPLE_RADIAL       f, cx, cy, k                                1 + k r^2
RADIAL              f, cx, cy, k1, k2                           1 + k1 r^2 + k2 r^4
OPENCV              fx, fy, cx, cy, k1, k2, p1, p2              radial + tangential
FULL_OPENCV         fx, fy, cx, cy, k1, k2, p1, p2, k3..k6      rational radial + tangential
OPENCV_FISHEYE      fx, fy, cx, cy, k1, k2, k3, k4              equidistant: theta_d(theta)
==================  ==========================================  ======================

A projection is valid only in front of the camera (z > 0) and within the
radius where the radial distortion function is still increasing: beyond it
the polynomial folds far-off-axis points back into the image, which a wide
LiDAR would otherwise paint all over the picture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from fusion_data.errors import ConfigError, InputError
from fusion_data.rig import CAMERA_MODEL_PARAMS
from fusion_data.rig import Camera as CameraConfig

_FISHEYE = "OPENCV_FISHEYE"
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
        if model not in CAMERA_MODEL_PARAMS:
            raise ConfigError(f"unknown camera model {model!r} (known: {', '.join(CAMERA_MODEL_PARAMS)})")
        params = np.asarray(params, dtype=np.float64)
        if len(params) != CAMERA_MODEL_PARAMS[model]:
            raise ConfigError(f"camera model {model} takes {CAMERA_MODEL_PARAMS[model]} params, got {len(params)}")
        self.model, self.width, self.height, self.params = model, int(width), int(height), params
        p = params
        if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            self.fx = self.fy = p[0]
            self.cx, self.cy = p[1], p[2]
            k = list(p[3:]) + [0.0] * (2 - len(p[3:]))
            self.radial = np.array([k[0], k[1], 0.0, 0.0, 0.0, 0.0])  # k1..k3 over 1 + k4..k6
            self.tangential = np.zeros(2)
        else:
            self.fx, self.fy, self.cx, self.cy = p[:4]
            self.radial = np.zeros(6)
            self.tangential = np.zeros(2)
            if model == "OPENCV":
                self.radial[:2] = p[4:6]
                self.tangential = p[6:8].copy()
            elif model == "FULL_OPENCV":
                self.radial[:2] = p[4:6]
                self.tangential = p[6:8].copy()
                self.radial[2:6] = p[8:12]
            elif model == _FISHEYE:
                self.radial[:4] = p[4:8]  # theta polynomial k1..k4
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
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        D = np.asarray(D, dtype=np.float64).ravel()
        f = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
        if distortion_model == "plumb_bob" or (distortion_model == "" and not D.any()):
            if len(D) not in (0, 4, 5, 8):
                raise InputError(f"{source}: plumb_bob takes 5 coefficients, got {len(D)}")
            if D[5:].any():
                raise InputError(f"{source}: plumb_bob has 5 coefficients, but D[5:] = {D[5:].tolist()} is not zero "
                                 "(use rational_polynomial for 8)")
            d = np.zeros(8)
            d[: len(D)] = D
            if not d[4:].any():
                if not d.any():
                    return cls("PINHOLE", width, height, f)
                return cls("OPENCV", width, height, f + list(d[:4]))
            return cls("FULL_OPENCV", width, height, f + list(d[:4]) + [d[4], 0.0, 0.0, 0.0])
        if distortion_model == "rational_polynomial":
            if len(D) not in (8, 12, 14):
                raise InputError(f"{source}: rational_polynomial takes 8 coefficients, got {len(D)}")
            if np.any(D[8:]):
                raise InputError(f"{source}: thin-prism / tilt coefficients (D[8:]) are not supported")
            return cls("FULL_OPENCV", width, height, f + list(D[:8]))
        if distortion_model in ("equidistant", "fisheye"):
            if len(D) != 4:
                raise InputError(f"{source}: equidistant takes 4 coefficients, got {len(D)}")
            return cls(_FISHEYE, width, height, f + list(D))
        raise InputError(f"{source}: unknown distortion model {distortion_model!r} "
                         "(known: plumb_bob, rational_polynomial, equidistant)")

    # -- properties ---------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def opencv_distortion(self) -> np.ndarray:
        """OpenCV's coefficient vector (cv2.projectPoints, or cv2.fisheye for OPENCV_FISHEYE)."""
        if self.model == _FISHEYE:
            return self.radial[:4].copy()
        k, p = self.radial, self.tangential
        return np.array([k[0], k[1], p[0], p[1], k[2], k[3], k[4], k[5]])

    # -- distortion -----------------------------------------------------------------------------
    def _radial_factor(self, r2: np.ndarray) -> np.ndarray:
        """Radial scale of the pinhole models at squared normalised radius ``r2``."""
        k = self.radial
        num = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[2]))
        den = 1.0 + r2 * (k[3] + r2 * (k[4] + r2 * k[5]))
        return num / den

    def _distorted_radius(self, r: np.ndarray) -> np.ndarray:
        """Image-side radius as a function of the normalised undistorted radius (radial part only)."""
        if self.model == _FISHEYE:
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
        _project(p, T, self.fx, self.fy, self.cx, self.cy, self.radial, self.tangential, self.model == _FISHEYE,
                 self.max_radius, uv, depth, valid)
        return Projection(uv, depth, valid)

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """Pixel coordinates inside the image (its pixels span -0.5 .. size - 0.5)."""
        return (uv[:, 0] >= -0.5) & (uv[:, 0] < self.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < self.height - 0.5)


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a 3x4 projection matrix P = K [R | t] (how the authors store LiDAR-to-image) into K and T.

    Returns:
        K (3, 3) with positive diagonal, and T_cam_lidar (4, 4).

    Raises:
        ConfigError: P is not a finite 3x4 matrix of rank 3.
    """
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (3, 4) or not np.isfinite(P).all() or np.linalg.matrix_rank(P[:, :3]) < 3:
        raise ConfigError(f"projection matrix must be a finite 3x4 matrix K[R|t] of rank 3, got shape {P.shape}")
    if np.linalg.det(P[:, :3]) < 0:  # P is defined up to scale: take the sign with det(K R) > 0
        P = -P
    K, R, c, *_ = cv2.decomposeProjectionMatrix(P)
    # the RQ split may leave negative focal lengths: move the signs into R (det stays +1)
    S = np.diag(np.sign(np.diag(K)))
    K, R = K @ S, S @ R
    K = K / K[2, 2]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ (c[:3, 0] / c[3, 0])
    return K, T


@numba.njit(cache=True, nogil=True)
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
