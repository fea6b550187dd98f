"""fusion_data.camera_models: parameter counts, K and distortion vectors against pycolmap and OpenCV,
and the split of a projection matrix against its construction and cv2.decomposeProjectionMatrix."""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap
import pytest

from fusion_data.camera_models import (
    CAMERA_MODEL_PARAMS,
    CAMERA_MODELS,
    camera_info_distortion,
    decompose_projection,
    from_camera_info,
    intrinsic_matrix,
    model_problem,
    opencv_distortion,
)
from fusion_data.errors import ConfigError
from fusion_data.rig import load_rig

# (model, COLMAP params, expected CameraInfo distortion model, expected OpenCV / ROS D vector)
DISTORTION_CASES = [
    ("SIMPLE_PINHOLE", [500.0, 320.0, 240.0], "plumb_bob", [0, 0, 0, 0, 0]),
    ("PINHOLE", [500.0, 510.0, 320.0, 240.0], "plumb_bob", [0, 0, 0, 0, 0]),
    ("SIMPLE_RADIAL", [500.0, 320.0, 240.0, 0.11], "plumb_bob", [0.11, 0, 0, 0, 0]),
    ("RADIAL", [500.0, 320.0, 240.0, 0.11, -0.05], "plumb_bob", [0.11, -0.05, 0, 0, 0]),
    ("OPENCV", [500.0, 510.0, 320.0, 240.0, 0.11, -0.05, 0.001, 0.002], "plumb_bob", [0.11, -0.05, 0.001, 0.002, 0]),
    (
        "FULL_OPENCV",
        [500.0, 510.0, 320.0, 240.0, 0.11, -0.05, 0.001, 0.002, 0.01, 0.02, -0.01, 0.005],
        "rational_polynomial",
        [0.11, -0.05, 0.001, 0.002, 0.01, 0.02, -0.01, 0.005],
    ),
    ("OPENCV_FISHEYE", [500.0, 510.0, 320.0, 240.0, 0.11, -0.05, 0.01, -0.002], "equidistant",
     [0.11, -0.05, 0.01, -0.002]),
]
IDS = [c[0] for c in DISTORTION_CASES]

# normalised camera points, some well off axis
POINTS = np.array([[0.0, 0.0, 1.0], [0.1, 0.2, 1.0], [-0.3, 0.1, 1.0], [0.25, -0.2, 1.0], [-0.4, -0.3, 2.0]])


def opencv_pixels(model: str, params: list[float], points: np.ndarray) -> np.ndarray:
    """cv2 (or cv2.fisheye) projecting with the module's K and OpenCV coefficients."""
    K, dist, zero = intrinsic_matrix(model, params), opencv_distortion(model, params), np.zeros(3)
    if model == "OPENCV_FISHEYE":
        got, _ = cv2.fisheye.projectPoints(points.reshape(-1, 1, 3), zero, zero, K, dist)
    else:
        got, _ = cv2.projectPoints(points, zero, zero, K, dist)
    return got.reshape(-1, 2)


def test_distortion_cases_cover_every_model() -> None:
    assert sorted(IDS) == sorted(CAMERA_MODELS) == sorted(CAMERA_MODEL_PARAMS)


@pytest.mark.parametrize("model", CAMERA_MODELS)
def test_parameter_counts_follow_colmap(model: str) -> None:
    n = len(pycolmap.Camera.create_from_model_name(0, model, 300.0, 640, 480).params)
    assert CAMERA_MODEL_PARAMS[model] == n
    assert model_problem(model, n) is None
    for wrong in (n - 1, n + 1):
        problem = model_problem(model, wrong)
        assert problem is not None and model in problem and str(n) in problem and str(wrong) in problem


def test_unknown_model_lists_the_known_ones() -> None:
    problem = model_problem("KANNALA", 8)
    assert problem is not None and "KANNALA" in problem
    assert all(m in problem for m in CAMERA_MODELS)


@pytest.mark.parametrize("model, params, name, D", DISTORTION_CASES, ids=IDS)
def test_distortion_vector_and_K(model: str, params: list[float], name: str, D: list[float]) -> None:
    got_name, got_D = camera_info_distortion(model, params)
    assert got_name == name
    assert got_D.shape == (len(D),)
    np.testing.assert_array_equal(got_D, D)
    fx, fy = (params[0], params[0]) if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else params[:2]
    cx, cy = (params[1], params[2]) if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else params[2:4]
    np.testing.assert_array_equal(intrinsic_matrix(model, params), [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])


@pytest.mark.parametrize("model, params, name, D", DISTORTION_CASES, ids=IDS)
def test_distortion_projects_like_pycolmap(model: str, params: list[float], name: str, D: list[float]) -> None:
    """cv2 projecting with the module's (K, D) lands where pycolmap projects with the COLMAP params."""
    expected = np.asarray(pycolmap.Camera(model=model, width=640, height=480, params=params).img_from_cam(POINTS))
    np.testing.assert_allclose(opencv_pixels(model, params, POINTS), expected, atol=1e-6)
    # the CameraInfo vector projects the same as the full OpenCV one
    dist_model, dist = camera_info_distortion(model, params)
    K = intrinsic_matrix(model, params)
    if dist_model != "equidistant":
        got, _ = cv2.projectPoints(POINTS, np.zeros(3), np.zeros(3), K, dist)
        np.testing.assert_allclose(got.reshape(-1, 2), expected, atol=1e-6)
    # the points are far enough off axis that dropping the distortion would be seen
    if any(D):
        assert np.abs(expected - (POINTS[:, :2] / POINTS[:, 2:]) @ K[:2, :2].T - K[:2, 2]).max() > 0.5


def test_opencv_model_with_the_preset_intrinsics_matches_pycolmap() -> None:
    """An OPENCV camera with the preset's K and some distortion, at points up to 45 degrees off axis."""
    cam = load_rig("bit-mid40-zed2").camera
    params = [*cam.params, -0.17, 0.027, 0.0004, -0.0008]
    ref = pycolmap.Camera(model="OPENCV", width=cam.width, height=cam.height, params=params)
    pts = np.array([[0.05, -0.02, 1.0], [0.6, 0.4, 1.0], [-0.9, 0.5, 1.0], [0.3, -0.6, 1.0]])
    np.testing.assert_allclose(opencv_pixels("OPENCV", params, pts), np.asarray(ref.img_from_cam(pts)), atol=1e-6)


@pytest.mark.parametrize("model, params, name, D", DISTORTION_CASES, ids=IDS)
def test_camera_info_round_trip(model: str, params: list[float], name: str, D: list[float]) -> None:
    """What camera_info_distortion states maps back to a model that projects the same."""
    got_model, got_params = from_camera_info(name, D, intrinsic_matrix(model, params))
    np.testing.assert_allclose(opencv_pixels(got_model, got_params, POINTS), opencv_pixels(model, params, POINTS),
                               atol=1e-9)


@pytest.mark.parametrize("seed", range(12))
def test_decompose_projection_recovers_K_R_t(seed: int) -> None:
    rng = np.random.default_rng(seed)
    K = np.array([[rng.uniform(150, 3000), 0, rng.uniform(100, 1000)],
                  [0, rng.uniform(150, 3000), rng.uniform(100, 800)], [0, 0, 1]])
    q = rng.normal(size=4)
    R = pycolmap.Rotation3d(q / np.linalg.norm(q)).matrix()
    t = rng.normal(size=3) * 2
    for s in (rng.uniform(0.01, 100), -rng.uniform(0.01, 100), 1.0, -1.0):
        P = s * K @ np.column_stack([R, t])
        K_out, T = decompose_projection(P)
        np.testing.assert_allclose(K_out, K, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(T[:3, :3], R, atol=1e-9)
        np.testing.assert_allclose(T[:3, 3], t, atol=1e-9)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_decompose_projection_of_the_preset_extrinsic() -> None:
    rig = load_rig("bit-mid40-zed2")
    T_ref = rig.extrinsics.T_cam_lidar.matrix()
    K = rig.camera.K
    K_out, T = decompose_projection(K @ T_ref[:3])
    np.testing.assert_allclose(K_out, K, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(T, T_ref, atol=1e-9)


def test_decompose_projection_rejects_bad_matrices() -> None:
    P = np.hstack([np.diag([500.0, 500.0, 1.0]), np.zeros((3, 1))])
    bad = [P[:, :3], np.vstack([P, [0, 0, 0, 1]]), P * np.nan]
    rank2 = P.copy()
    rank2[2, :3] = rank2[0, :3] + rank2[1, :3]
    inf = P.copy()
    inf[0, 3] = np.inf
    for M in [*bad, rank2, inf, np.zeros((3, 4))]:
        with pytest.raises(ConfigError):
            decompose_projection(M)


@pytest.mark.parametrize("seed", range(4))
def test_decompose_projection_matches_opencv(seed: int) -> None:
    """The same split as cv2.decomposeProjectionMatrix (its K normalised and its signs moved into R)."""
    rng = np.random.default_rng(100 + seed)
    P = rng.normal(size=(3, 4)) * [[800], [800], [1]]
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    K_cv, R_cv, c, *_ = cv2.decomposeProjectionMatrix(P)
    S = np.diag(np.sign(np.diag(K_cv)))
    K_cv, R_cv = K_cv @ S, S @ R_cv
    K, T = decompose_projection(P)
    np.testing.assert_allclose(K, K_cv / K_cv[2, 2], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(T[:3, :3], R_cv, atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], -R_cv @ (c[:3, 0] / c[3, 0]), atol=1e-9)
