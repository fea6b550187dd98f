"""fusion_data.preprocess.camera (CameraModel, the projection) against pycolmap, OpenCV and closed forms.

References: pycolmap.Camera.img_from_cam / cam_from_img (COLMAP's own lens
models), cv2.projectPoints and cv2.fisheye.projectPoints (with the model's
K and OpenCV coefficient vector), the turning points of the radial
polynomials in closed form, and a real LiDAR/camera pair with its published
calibration (../shared/data/real/lidar_camera_pair).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from readback import load_lidar_camera_pair

from fusion_data.errors import ConfigError, InputError
from fusion_data.preprocess.camera import CameraModel, Projection
from fusion_data.rig import load_rig

W, H = 640, 480

#: Realistic parameters (COLMAP order) for every model; cx, cy off-centre on purpose.
MODELS: dict[str, list[float]] = {
    "SIMPLE_PINHOLE": [500.0, 322.5, 238.0],
    "PINHOLE": [520.0, 508.0, 331.0, 244.5],
    "SIMPLE_RADIAL": [500.0, 322.5, 238.0, -0.12],
    "RADIAL": [500.0, 322.5, 238.0, -0.18, 0.035],
    "OPENCV": [520.0, 508.0, 331.0, 244.5, -0.28, 0.074, 0.0012, -0.0007],
    # a rational model as a wide-angle calibration gives it (k1 k2 p1 p2 k3 k4 k5 k6)
    "FULL_OPENCV": [520.0, 508.0, 331.0, 244.5, 2.1, 0.9, 0.0008, -0.0005, 0.03, 2.4, 1.6, 0.2],
    "OPENCV_FISHEYE": [290.0, 289.0, 321.0, 241.5, 0.05, -0.012, 0.003, -0.0008],
}


def colmap_camera(model: str, params: list[float], width: int = W, height: int = H) -> pycolmap.Camera:
    return pycolmap.Camera(model=model, width=width, height=height, params=params)


def opencv_project(cam: CameraModel, p_cam: np.ndarray) -> np.ndarray:
    """OpenCV's projection of points given in the camera frame, with the model's K and coefficients."""
    zero = np.zeros(3)
    if cam.model == "OPENCV_FISHEYE":
        uv, _ = cv2.fisheye.projectPoints(p_cam.reshape(1, -1, 3).astype(np.float64), zero, zero, cam.K,
                                          cam.opencv_distortion)
    else:
        uv, _ = cv2.projectPoints(p_cam.astype(np.float64), zero, zero, cam.K, cam.opencv_distortion)
    return uv.reshape(-1, 2)


def points_within(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    """Points in front of the camera whose normalised radius is below ``radius``, at 0.3-80 m."""
    r = radius * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0.3, 80.0, n)
    return np.column_stack([r * np.cos(phi) * z, r * np.sin(phi) * z, z])


def useful_radius(cam: CameraModel) -> float:
    """Normalised radius of the image corners (a little beyond), capped inside the monotonic range."""
    corners = np.array([[0, 0], [W, 0], [0, H], [W, H]], float)
    r = np.hypot((corners[:, 0] - cam.cx) / cam.fx, (corners[:, 1] - cam.cy) / cam.fy).max() * 1.3
    return min(r, 0.97 * cam.max_radius)


# -- every model against pycolmap and OpenCV ---------------------------------------------------------

@pytest.mark.parametrize("model", list(MODELS))
def test_project_matches_pycolmap_and_opencv(model: str) -> None:
    params = MODELS[model]
    cam = CameraModel(model, W, H, params)
    rng = np.random.default_rng(len(model))
    p = points_within(rng, 2000, useful_radius(cam))
    proj = cam.project(p)
    assert isinstance(proj, Projection)
    assert proj.uv.shape == (2000, 2) and proj.depth.shape == (2000,) and proj.valid.dtype == np.bool_
    assert proj.valid.all()
    np.testing.assert_allclose(proj.depth, p[:, 2], rtol=1e-15)
    ref = colmap_camera(model, params).img_from_cam(p)
    np.testing.assert_allclose(proj.uv, ref, atol=1e-6, rtol=0)
    np.testing.assert_allclose(proj.uv, opencv_project(cam, p), atol=1e-6, rtol=0)
    # K and the OpenCV vector are the model's numbers
    np.testing.assert_allclose(cam.K, colmap_camera(model, params).calibration_matrix(), atol=1e-12)


@pytest.mark.parametrize("model", list(MODELS))
def test_pixels_back_through_pycolmap_unprojection(model: str) -> None:
    params = MODELS[model]
    cam = CameraModel(model, W, H, params)
    rng = np.random.default_rng(7 + len(model))
    pix = np.column_stack([rng.uniform(-0.5, W - 0.5, 1000), rng.uniform(-0.5, H - 0.5, 1000)])
    xy = colmap_camera(model, params).cam_from_img(pix)  # normalised (x/z, y/z)
    inside = np.hypot(xy[:, 0], xy[:, 1]) < cam.max_radius * 0.999
    assert inside.mean() > 0.9
    depth = rng.uniform(0.5, 60.0, len(pix))
    p = np.column_stack([xy * depth[:, None], depth])[inside]
    proj = cam.project(p)
    assert proj.valid.all()
    np.testing.assert_allclose(proj.uv, pix[inside], atol=1e-6, rtol=0)


def test_points_behind_the_camera_are_invalid() -> None:
    for model, params in MODELS.items():
        cam = CameraModel(model, W, H, params)
        p = np.array([[0.1, 0.2, -1.0], [0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, -1e-9], [0.1, 0.1, 2.0]])
        proj = cam.project(p)
        np.testing.assert_array_equal(proj.valid, [False, False, False, False, True])
        assert np.isnan(proj.uv[:4]).all() and np.isfinite(proj.uv[4]).all()
        np.testing.assert_allclose(proj.depth, p[:, 2])


# -- the monotonic radius -----------------------------------------------------------------------------

def check_radius_edge(cam: CameraModel, r_star: float) -> None:
    assert cam.max_radius == pytest.approx(r_star, abs=1e-6)
    phi = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    for r, ok in ((r_star - 3e-6, True), (r_star + 3e-6, False), (0.5 * r_star, True), (3 * r_star, False)):
        z = 4.0
        p = np.column_stack([r * np.cos(phi) * z, r * np.sin(phi) * z, np.full(8, z)])
        proj = cam.project(p)
        assert (proj.valid == ok).all(), (cam.model, r, ok)
        assert np.isnan(proj.uv[~proj.valid]).all()


@pytest.mark.parametrize("k1", [-0.3, -0.12, -1.5])
def test_strong_negative_k1_turns_over_at_the_closed_form_radius(k1: float) -> None:
    # r (1 + k1 r^2) has its maximum where 1 + 3 k1 r^2 = 0
    r_star = 1.0 / np.sqrt(3 * abs(k1))
    check_radius_edge(CameraModel("SIMPLE_RADIAL", W, H, [400.0, 320.0, 240.0, k1]), r_star)
    check_radius_edge(CameraModel("OPENCV", W, H, [400.0, 410.0, 320.0, 240.0, k1, 0.0, 0.001, 0.002]), r_star)


def test_radial_k1_k2_turning_point() -> None:
    k1, k2 = -0.4, 0.02  # 1 + 3 k1 r^2 + 5 k2 r^4 = 0: the smaller root in r^2
    r2 = (-3 * k1 - np.sqrt(9 * k1**2 - 20 * k2)) / (10 * k2)
    check_radius_edge(CameraModel("RADIAL", W, H, [400.0, 320.0, 240.0, k1, k2]), float(np.sqrt(r2)))


def test_fisheye_turning_point() -> None:
    # theta (1 + k1 theta^2) turns over at theta* = 1 / sqrt(3 |k1|), i.e. r* = tan(theta*)
    k1 = -0.35
    theta = 1 / np.sqrt(3 * abs(k1))
    check_radius_edge(CameraModel("OPENCV_FISHEYE", W, H, [300.0, 300.0, 320.0, 240.0, k1, 0, 0, 0]),
                      float(np.tan(theta)))


def test_models_without_distortion_have_no_radius_limit() -> None:
    for model, params in (("SIMPLE_PINHOLE", MODELS["SIMPLE_PINHOLE"]), ("PINHOLE", MODELS["PINHOLE"]),
                          ("OPENCV", MODELS["PINHOLE"] + [0.0] * 4),
                          ("SIMPLE_RADIAL", MODELS["SIMPLE_PINHOLE"] + [0.0])):
        cam = CameraModel(model, W, H, params)
        assert cam.max_radius == np.inf
        proj = cam.project(np.array([[1e4, -3e4, 1.0]]))  # 88 degrees off axis: still a valid pinhole point
        assert proj.valid.all()
        np.testing.assert_allclose(proj.uv[0], [cam.fx * 1e4 + cam.cx, cam.fy * -3e4 + cam.cy])
    # positive k1 keeps increasing for ever
    assert CameraModel("SIMPLE_RADIAL", W, H, [500.0, 320, 240, 0.1]).max_radius == np.inf


def test_far_off_axis_points_of_a_realistic_lens_are_invalid() -> None:
    params = [520.0, 508.0, 331.0, 244.5, -0.5, 0.02, 0.0012, -0.0007]  # strong barrel distortion
    cam = CameraModel("OPENCV", W, H, params)
    k1, k2 = params[4:6]
    assert cam.max_radius == pytest.approx(np.sqrt((-3 * k1 - np.sqrt(9 * k1**2 - 20 * k2)) / (10 * k2)), abs=1e-6)
    p = np.array([[16.0, 0.0, 10.0]])  # normalised radius 1.6, about twice the monotonic range
    colmap_uv = colmap_camera("OPENCV", params).img_from_cam(p)
    assert 0 <= colmap_uv[0, 0] < W  # the polynomial folds it back into the image ...
    assert not cam.project(p).valid[0]  # ... which the model refuses


def test_project_with_a_transform_equals_projecting_moved_points() -> None:
    rng = np.random.default_rng(5)
    cam = CameraModel("OPENCV", W, H, MODELS["OPENCV"])
    R = cv2.Rodrigues(np.array([0.3, -0.2, 0.9]))[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.4, -1.2, 2.5]
    p = rng.normal(size=(500, 3)) * 5
    moved = p @ R.T + T[:3, 3]
    a, b = cam.project(p, T), cam.project(moved)
    np.testing.assert_array_equal(a.valid, b.valid)
    assert a.valid.sum() > 50
    np.testing.assert_allclose(a.uv[a.valid], b.uv[b.valid], atol=1e-9)
    np.testing.assert_allclose(a.depth, b.depth, atol=1e-12)
    # and against OpenCV with rvec / tvec
    uv, _ = cv2.projectPoints(p[a.valid], cv2.Rodrigues(R)[0], T[:3, 3], cam.K, cam.opencv_distortion)
    np.testing.assert_allclose(a.uv[a.valid], uv.reshape(-1, 2), atol=1e-6)


def test_in_image() -> None:
    cam = CameraModel("PINHOLE", 4, 3, [1.0, 1.0, 0.0, 0.0])
    uv = np.array([[-0.5, -0.5], [-0.51, 0], [3.49, 2.49], [3.5, 0], [0, 2.5], [np.nan, 1.0]])
    np.testing.assert_array_equal(cam.in_image(uv), [True, False, True, False, False, False])


def test_constructor_rejects_unknown_model_and_wrong_counts() -> None:
    with pytest.raises(ConfigError, match="KANNALA"):
        CameraModel("KANNALA", W, H, [1.0, 2, 3, 4])
    with pytest.raises(ConfigError, match="OPENCV"):
        CameraModel("OPENCV", W, H, [1.0, 2, 3, 4])


# -- CameraInfo ----------------------------------------------------------------------------------

K_ROS = np.array([[615.3, 0.0, 322.1], [0.0, 614.8, 241.7], [0.0, 0.0, 1.0]])


def check_against_opencv(cam: CameraModel, D: np.ndarray, fisheye: bool = False) -> None:
    """The CameraInfo's own K and D through OpenCV give the same pixels as the model."""
    p = points_within(np.random.default_rng(11), 300, 0.6)
    proj = cam.project(p)
    assert proj.valid.all()
    zero = np.zeros(3)
    if fisheye:
        ref, _ = cv2.fisheye.projectPoints(p.reshape(1, -1, 3), zero, zero, K_ROS, D)
    else:
        ref, _ = cv2.projectPoints(p, zero, zero, K_ROS, D)
    np.testing.assert_allclose(proj.uv, ref.reshape(-1, 2), atol=1e-6)


@pytest.mark.parametrize("as_matrix", [False, True])
def test_from_camera_info(as_matrix: bool) -> None:
    K = K_ROS if as_matrix else K_ROS.ravel().tolist()
    f = [615.3, 614.8, 322.1, 241.7]

    cam = CameraModel.from_camera_info(640, 480, "plumb_bob", [0.0] * 5, K)
    assert cam.model == "PINHOLE" and (cam.width, cam.height) == (640, 480)
    np.testing.assert_allclose(cam.params, f)

    D = [-0.21, 0.045, 0.0011, -0.0006, 0.0]
    cam = CameraModel.from_camera_info(640, 480, "plumb_bob", D, K)
    assert cam.model == "OPENCV"
    np.testing.assert_allclose(cam.params, f + D[:4])
    check_against_opencv(cam, np.array(D))

    D = [-0.21, 0.045, 0.0011, -0.0006, 0.013]
    cam = CameraModel.from_camera_info(640, 480, "plumb_bob", D, K)
    assert cam.model == "FULL_OPENCV"
    np.testing.assert_allclose(cam.params, f + D + [0.0, 0.0, 0.0])
    check_against_opencv(cam, np.array(D))

    D = [1.8, 0.7, 0.0009, -0.0004, 0.02, 2.1, 1.3, 0.15]
    cam = CameraModel.from_camera_info(640, 480, "rational_polynomial", D, K)
    assert cam.model == "FULL_OPENCV"
    np.testing.assert_allclose(cam.params, f + D)
    check_against_opencv(cam, np.array(D))

    D = [0.04, -0.01, 0.002, -0.0005]
    cam = CameraModel.from_camera_info(640, 480, "equidistant", D, K)
    assert cam.model == "OPENCV_FISHEYE"
    np.testing.assert_allclose(cam.params, f + D)
    check_against_opencv(cam, np.array(D), fisheye=True)


def test_plumb_bob_with_eight_coefficients_is_not_silently_truncated() -> None:
    D = [-0.21, 0.045, 0.0011, -0.0006, 0.013, 0.3, 0.1, 0.02]
    try:
        cam = CameraModel.from_camera_info(640, 480, "plumb_bob", D, K_ROS, source="cam_info")
    except InputError as e:  # refusing is fine ...
        assert "cam_info" in str(e)
        return
    check_against_opencv(cam, np.array(D))  # ... and so is using all eight


def test_from_camera_info_errors_name_the_source() -> None:
    K = K_ROS.ravel()
    src = "/zed2/zed_node/left/camera_info"
    cases = [("kannala_brandt", [0.1] * 4), ("plumb_bob", [0.1] * 3), ("plumb_bob", [0.1] * 6),
             ("rational_polynomial", [0.1] * 5), ("equidistant", [0.1] * 5), ("equidistant", [0.1] * 3)]
    for model, D in cases:
        with pytest.raises(InputError) as info:
            CameraModel.from_camera_info(640, 480, model, D, K, source=src)
        assert src in str(info.value), (model, len(D), str(info.value))


def test_from_rig_preset() -> None:
    rig = load_rig("bit-mid40-zed2")
    cam = CameraModel.from_rig(rig.camera)
    assert cam.model == "PINHOLE" and (cam.width, cam.height) == (672, 376)
    np.testing.assert_allclose(cam.K, [[264.0, 0, 343.76], [0, 263.7, 183.88], [0, 0, 1]])
    assert cam.max_radius == np.inf
    p = np.array([[1.0, -0.5, 10.0]])
    np.testing.assert_allclose(cam.project(p).uv, colmap_camera("PINHOLE", rig.camera.params, 672, 376).img_from_cam(p),
                               atol=1e-9)


# -- real data ---------------------------------------------------------------------------------------

def test_real_lidar_camera_pair(real_data: Path) -> None:
    cloud, image, cam, T, K, D, intr = load_lidar_camera_pair(real_data / "lidar_camera_pair")
    print({k: (v if not isinstance(v, dict) else sorted(v)) for k, v in intr.items()})
    assert cloud.shape == (78238, 4)
    assert image.shape[:2] == (1200, 1920) and (intr["img_dist_w"], intr["img_dist_h"]) == (1920, 1080)
    np.testing.assert_allclose(K, [[2109.75, 0, 949.828], [0, 2071.72, 576.237], [0, 0, 1]])
    np.testing.assert_allclose(D, [-0.10814, 0.13867, -0.0037976, -0.0048413], atol=1e-5)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4)

    xyz = cloud[:, :3]
    proj = cam.project(xyz, T)
    p_cam = xyz @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(proj.depth, p_cam[:, 2], atol=1e-9)
    v = proj.valid
    assert v.sum() > 0.2 * len(xyz)
    # the calibration's rotation is orthonormal only to ~1e-5, so OpenCV gets the points moved by T itself
    # (an rvec would be the nearest rotation instead)
    ref, _ = cv2.projectPoints(p_cam[v], np.zeros(3), np.zeros(3), K, D)
    ref = ref.reshape(-1, 2)
    inside = v & cam.in_image(proj.uv)
    # this lens's radial polynomial never turns over, so points up to 90 degrees off axis are valid and
    # land up to ~1e10 px away: compare those relatively, the ones in the image to 1e-6 px
    np.testing.assert_allclose(proj.uv[v], ref, rtol=1e-12, atol=1e-6)
    np.testing.assert_allclose(proj.uv[inside], ref[inside[v]], atol=1e-6, rtol=0)
    rvec = cv2.Rodrigues(T[:3, :3].copy())[0]
    ref_r, _ = cv2.projectPoints(xyz[inside], rvec, T[:3, 3].copy(), K, D)
    assert np.abs(proj.uv[inside] - ref_r.reshape(-1, 2)).max() < 0.05  # within a small fraction of a pixel
    n = int(inside.sum())
    depth = proj.depth[inside]
    print(f"real pair: {n} points in the 1920x1200 image at {depth.min():.1f}-{depth.max():.1f} m "
          f"(max normalised radius of the lens model {cam.max_radius:.3f})")
    assert 9700 * 0.85 <= n <= 9700 * 1.15
    assert 6.0 <= depth.min() <= 7.5 and 120.0 <= depth.max() <= 130.0
