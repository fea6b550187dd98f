"""Camera models in COLMAP's terms: names, parameters, K, and the distortion as OpenCV and ROS state it.

The rig config (:mod:`fusion_data.rig`) validates a camera with these, and the
projection (:mod:`fusion_data.preprocess.camera`) is built from them, so each
mapping exists once:

==================  ==========================================  ==========================
model               params (COLMAP's order)                     CameraInfo distortion_model
==================  ==========================================  ==========================
SIMPLE_PINHOLE      f, cx, cy                                   plumb_bob (all zero)
PINHOLE             fx, fy, cx, cy                              plumb_bob (all zero)
SIMPLE_RADIAL       f, cx, cy, k                                plumb_bob
RADIAL              f, cx, cy, k1, k2                           plumb_bob
OPENCV              fx, fy, cx, cy, k1, k2, p1, p2              plumb_bob
FULL_OPENCV         fx, fy, cx, cy, k1, k2, p1, p2, k3..k6      rational_polynomial
OPENCV_FISHEYE      fx, fy, cx, cy, k1, k2, k3, k4              equidistant
==================  ==========================================  ==========================

A leaf: numpy and the error classes only, so that any module may import it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, get_args

import numpy as np

from fusion_data.errors import ConfigError, InputError

CameraModelName = Literal[
    "SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE"
]
"""The COLMAP camera models the project projects with."""

CAMERA_MODELS: tuple[CameraModelName, ...] = get_args(CameraModelName)

Params = Sequence[float] | np.ndarray
"""A model's parameters in COLMAP's order (a list from a config, or an array)."""

#: Number of parameters of each model.
CAMERA_MODEL_PARAMS: dict[str, int] = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
    "FULL_OPENCV": 12,
    "OPENCV_FISHEYE": 8,
}

#: The sensor_msgs/Image encodings the decoder reads (``fusion_data.ingest.decode.image_to_bgr``), which a
#: rig's ``camera.encoding`` may name.
IMAGE_ENCODINGS = ("bgra8", "rgba8", "bgr8", "rgb8", "mono8", "mono16", "bayer_rggb8", "bayer_bggr8",
                   "bayer_gbrg8", "bayer_grbg8")

FISHEYE: CameraModelName = "OPENCV_FISHEYE"
#: The models with one focal length f (fx = fy) followed by cx, cy.
_ONE_FOCAL = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")


def model_problem(model: str, n_params: int) -> str | None:
    """What is wrong with a model name and its parameter count, or None when both are right."""
    if model not in CAMERA_MODEL_PARAMS:
        return f"unknown camera model {model!r} (known: {', '.join(CAMERA_MODELS)})"
    want = CAMERA_MODEL_PARAMS[model]
    if n_params != want:
        return f"camera model {model} takes {want} params, got {n_params}"
    return None


def focal_lengths(model: str, params: Params) -> list[float]:
    """The focal lengths as the model states them: [f] or [fx, fy]."""
    return list(params[:1]) if model in _ONE_FOCAL else list(params[:2])


def pinhole(model: str, params: Params) -> tuple[float, float, float, float]:
    """fx, fy, cx, cy of any model."""
    p = [float(v) for v in params]
    if model in _ONE_FOCAL:
        return p[0], p[0], p[1], p[2]
    return p[0], p[1], p[2], p[3]


def intrinsic_matrix(model: str, params: Params) -> np.ndarray:
    """The 3x3 intrinsic matrix K."""
    fx, fy, cx, cy = pinhole(model, params)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def opencv_distortion(model: str, params: Params) -> np.ndarray:
    """OpenCV's coefficients: (k1, k2, p1, p2, k3, k4, k5, k6) for cv2.projectPoints,
    or (k1, k2, k3, k4) of cv2.fisheye for OPENCV_FISHEYE."""
    p = np.asarray(params, dtype=np.float64)
    if model == FISHEYE:
        return p[4:8].copy()
    d = np.zeros(8)
    if model == "SIMPLE_RADIAL":
        d[0] = p[3]
    elif model == "RADIAL":
        d[:2] = p[3:5]
    elif model in ("OPENCV", "FULL_OPENCV"):
        d[: len(p) - 4] = p[4:]
    return d


def camera_info_distortion(model: str, params: Params) -> tuple[str, np.ndarray]:
    """The distortion as a sensor_msgs/CameraInfo states it: (distortion_model, D).

    ``plumb_bob`` (k1, k2, p1, p2, k3), ``rational_polynomial`` (k1, k2, p1,
    p2, k3, k4, k5, k6) or ``equidistant`` (k1..k4, OpenCV's fisheye model).
    """
    d = opencv_distortion(model, params)
    if model == FISHEYE:
        return "equidistant", d
    if model == "FULL_OPENCV":
        return "rational_polynomial", d
    return "plumb_bob", d[:5]


def from_camera_info(distortion_model: str, D: Sequence[float] | np.ndarray, K: Sequence[float] | np.ndarray,
                     source: str = "CameraInfo") -> tuple[CameraModelName, list[float]]:
    """The COLMAP model and params of a CameraInfo's distortion_model, D and K (row-major 3x3 or 9 values).

    ``plumb_bob`` (k1, k2, p1, p2[, k3]) maps to PINHOLE, OPENCV or
    FULL_OPENCV, ``rational_polynomial`` to FULL_OPENCV and ``equidistant``
    to OPENCV_FISHEYE; an empty model with all-zero D is taken for plumb_bob.

    Raises:
        InputError: an unknown distortion model or coefficient count (named with ``source``).
    """
    k = np.asarray(K, dtype=np.float64).reshape(3, 3)
    d = np.asarray(D, dtype=np.float64).ravel()
    f = [float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])]
    if distortion_model == "plumb_bob" or (distortion_model == "" and not d.any()):
        return _plumb_bob(d, f, source)
    if distortion_model == "rational_polynomial":
        if len(d) not in (8, 12, 14):
            raise InputError(f"{source}: rational_polynomial takes 8 coefficients, got {len(d)}")
        if np.any(d[8:]):
            raise InputError(f"{source}: thin-prism / tilt coefficients (D[8:]) are not supported")
        return "FULL_OPENCV", f + [float(v) for v in d[:8]]
    if distortion_model in ("equidistant", "fisheye"):
        if len(d) != 4:
            raise InputError(f"{source}: equidistant takes 4 coefficients, got {len(d)}")
        return FISHEYE, f + [float(v) for v in d]
    raise InputError(f"{source}: unknown distortion model {distortion_model!r} "
                     "(known: plumb_bob, rational_polynomial, equidistant)")


def refit_params(model: CameraModelName, params: Params, sx: float, sy: float, x0: float = 0.0,
                 y0: float = 0.0) -> tuple[CameraModelName, list[float]]:
    """The model and params of the image resized by (sx, sy), then cropped at (x0, y0) of the resized image.

    In OpenCV's pixel convention a resize maps u to (u + 0.5) sx - 0.5 (what
    cv2.resize does to pixel centres), so fx becomes fx sx and cx becomes
    (cx + 0.5) sx - 0.5 - x0; the distortion acts on normalised coordinates and
    keeps its coefficients. A one-focal model resized unequally becomes the
    two-focal model with the same distortion (SIMPLE_PINHOLE -> PINHOLE,
    SIMPLE_RADIAL and RADIAL -> OPENCV), so the result is exact either way.
    """
    fx, fy, cx, cy = pinhole(model, params)
    rest = [float(v) for v in params[3:]] if model in _ONE_FOCAL else [float(v) for v in params[4:]]
    new = [fx * sx, fy * sy, (cx + 0.5) * sx - 0.5 - x0, (cy + 0.5) * sy - 0.5 - y0]
    if model not in _ONE_FOCAL:
        return model, new + rest
    if sx == sy:
        return model, [new[0], *new[2:], *rest]
    if model == "SIMPLE_PINHOLE":
        return "PINHOLE", new
    return "OPENCV", new + [*rest, 0.0, 0.0, 0.0][:4]  # k1 (, k2), then p1 = p2 = 0


def _plumb_bob(D: np.ndarray, f: list[float], source: str) -> tuple[CameraModelName, list[float]]:
    """PINHOLE, OPENCV or FULL_OPENCV (k3 only) for plumb_bob coefficients."""
    if len(D) not in (0, 4, 5, 8):
        raise InputError(f"{source}: plumb_bob takes 5 coefficients, got {len(D)}")
    if D[5:].any():
        raise InputError(f"{source}: plumb_bob has 5 coefficients, but D[5:] = {D[5:].tolist()} is not zero "
                         "(use rational_polynomial for 8)")
    d = np.zeros(8)
    d[: len(D)] = D
    if d[4:].any():
        return "FULL_OPENCV", f + [float(v) for v in d[:5]] + [0.0, 0.0, 0.0]
    if d.any():
        return "OPENCV", f + [float(v) for v in d[:4]]
    return "PINHOLE", f


def decompose_projection(P: np.ndarray | Sequence[Sequence[float]]) -> tuple[np.ndarray, np.ndarray]:
    """Split a 3x4 projection matrix P = K [R | t] (how the authors store LiDAR-to-image) into K and T.

    P is defined up to scale (a negative one included). An RQ split of its
    left 3x3 block gives K (upper triangular, positive diagonal, K[2, 2] = 1)
    and the rotation; t = K^-1 times the last column.

    Returns:
        K (3, 3), and T_cam_lidar (4, 4).

    Raises:
        ConfigError: P is not a finite 3x4 matrix of rank 3.
    """
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (3, 4) or not np.isfinite(P).all() or np.linalg.matrix_rank(P[:, :3]) < 3:
        raise ConfigError(f"projection matrix must be a finite 3x4 matrix K[R|t] of rank 3, got shape {P.shape}")
    if np.linalg.det(P[:, :3]) < 0:  # the scale's sign: the one with det(K R) > 0
        P = -P
    K, R = _rq(P[:, :3])
    # the split may leave negative focal lengths: move the signs into R (det R stays +1)
    S = np.diag(np.sign(np.diag(K)))
    K, R = K @ S, S @ R
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.linalg.solve(K, P[:, 3])
    return K / K[2, 2], T


def _rq(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """M = U Q with U upper triangular and Q orthonormal (numpy's QR of the row-reversed transpose)."""
    flip = np.eye(3)[::-1]
    q, r = np.linalg.qr((flip @ M).T)
    return flip @ r.T @ flip, flip @ q.T
