"""preprocess.upsample against a brute-force numpy version written here, analytic values and real clouds.

The reference (:func:`brute_force`) follows the module docstring's formula
literally: D = sum_i K_d K_r P_i / sum_i K_d K_r over the l x l window of
each point (centre pixel floor(p + 0.5)), K_d = 1 / max(|q - p_i|, kd_cap),
K_r = (max(d, 1 mm) / d_max)^(-1/2) per channel (paper) or with the range
(range); ``discretized`` first rounds the positions to gamma pixels and takes
the window centre from the rounded position.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from readback import load_lidar_camera_pair

from fusion_data.preprocess.accumulate import accumulate, select_scans
from fusion_data.preprocess.camera import CameraModel
from fusion_data.preprocess.upsample import (
    KR_FLOOR_M,
    METHODS,
    UpsampleParams,
    kd_table,
    point_weights,
    upsample,
)
from fusion_data.rig import load_rig

ROOT = Path(__file__).resolve().parents[1]
KERNELS = (1, 3, 5, 9)
KR_MODES = ("paper", "range")
SIGNS = ("signed", "abs")


# -- the reference -----------------------------------------------------------------------------------

def kept_points(uv: np.ndarray, xyz: np.ndarray, width: int, height: int) -> np.ndarray:
    """Points in the image (-0.5 .. size - 0.5) with finite coordinates."""
    with np.errstate(invalid="ignore"):
        return (np.isfinite(xyz).all(axis=1) & (uv[:, 0] >= -0.5) & (uv[:, 0] < width - 0.5)
                & (uv[:, 1] >= -0.5) & (uv[:, 1] < height - 0.5))


def window_positions(uv: np.ndarray, gamma: float | None) -> np.ndarray:
    """The positions the kernels use: exact, or rounded to 1/n pixel (n = 1/gamma)."""
    if gamma is None:
        return uv
    n = round(1 / gamma)
    return np.floor(uv * n + 0.5) / n  # k / n: exact for the half-pixel values that decide the centre


def brute_force(uv: np.ndarray, xyz: np.ndarray, width: int, height: int, kernel: int, kd_cap: float = 0.05,
                kr_mode: str = "paper", sign: str = "signed", gamma: float | None = None):
    uv = np.asarray(uv, float).reshape(-1, 2)
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    keep = kept_points(uv, xyz, width, height)
    pos, P = window_positions(uv[keep], gamma), xyz[keep]
    d = np.abs(P) if kr_mode == "paper" else np.repeat(np.linalg.norm(P, axis=1, keepdims=True), 3, axis=1)
    d_max = np.maximum(d.max(axis=0), KR_FLOOR_M) if len(P) else np.ones(3)
    kr = (np.maximum(d, KR_FLOOR_M) / d_max) ** -0.5
    value = np.abs(P) if sign == "abs" else P
    centre = np.floor(pos + 0.5).astype(np.int64)
    num = np.zeros((height, width, 3))
    den = np.zeros((height, width, 3))
    h = kernel // 2
    for dy in range(-h, h + 1):
        for dx in range(-h, h + 1):
            qx, qy = centre[:, 0] + dx, centre[:, 1] + dy
            on = (qx >= 0) & (qx < width) & (qy >= 0) & (qy < height)
            kd = 1.0 / np.maximum(np.hypot(qx - pos[:, 0], qy - pos[:, 1]), kd_cap)
            w = (kd[:, None] * kr)[on]
            np.add.at(num, (qy[on], qx[on]), w * value[on])
            np.add.at(den, (qy[on], qx[on]), w)
    valid = den[..., 0] > 0
    out = np.zeros((height, width, 3), np.float32)
    out[valid] = num[valid] / den[valid]
    return out, valid


def window_stats(uv: np.ndarray, xyz: np.ndarray, width: int, height: int, kernel: int, sign: str,
                 gamma: float | None):
    """Per pixel: whether any window covers it, and the per-channel min / max of the covering points."""
    keep = kept_points(uv, xyz, width, height)
    pos = window_positions(uv[keep], gamma)
    P = np.abs(xyz[keep]) if sign == "abs" else xyz[keep]
    centre = np.floor(pos + 0.5).astype(np.int64)
    lo = np.full((height * width, 3), np.inf)
    hi = np.full((height * width, 3), -np.inf)
    h = kernel // 2
    for dy in range(-h, h + 1):
        for dx in range(-h, h + 1):
            qx, qy = centre[:, 0] + dx, centre[:, 1] + dy
            on = (qx >= 0) & (qx < width) & (qy >= 0) & (qy < height)
            flat = qy[on] * width + qx[on]
            np.minimum.at(lo, flat, P[on])
            np.maximum.at(hi, flat, P[on])
    covered = np.isfinite(lo[:, 0]).reshape(height, width)
    return covered, lo.reshape(height, width, 3), hi.reshape(height, width, 3)


def gamma_of(method: str, gamma: float) -> float | None:
    return gamma if method == "discretized" else None


def assert_close_images(a, b, rtol: float = 1e-6) -> None:
    (img_a, valid_a), (img_b, valid_b) = a, b
    np.testing.assert_array_equal(valid_a, valid_b)
    scale = np.abs(img_b[valid_b]).max() if valid_b.any() else 1.0
    np.testing.assert_allclose(img_a[valid_a], img_b[valid_b], rtol=rtol, atol=rtol * scale * 1e-3)
    assert not img_a[~valid_a].any() and not img_b[~valid_b].any()


def random_cloud(rng: np.random.Generator, n: int, width: int, height: int, margin: float = 2.0):
    uv = np.column_stack([rng.uniform(-margin, width + margin, n), rng.uniform(-margin, height + margin, n)])
    xyz = rng.normal(size=(n, 3)) * [5.0, 2.0, 20.0] + [0.0, 0.0, 10.0]
    return uv, xyz


# -- the synthetic frame (the benchmark's input) ---------------------------------------------------------

@pytest.fixture(scope="module")
def synthetic_frame():
    """Projected points of 40 accumulated synthetic Mid-40 scans in the preset's 672x376 camera."""
    from fusion_data.preprocess.benchmark import synthetic_input

    scans, traj, t_frame, rig = synthetic_input(k=40)
    chosen = [scans[i] for i in select_scans(np.array([s.stamp_ns for s in scans]), t_frame, 40)]
    cloud = accumulate(chosen, traj, rig.extrinsics.T_body_lidar.matrix())
    cam = CameraModel.from_rig(rig.camera)
    proj = cam.project(cloud.points, rig.extrinsics.T_cam_lidar.matrix())
    assert (proj.valid & cam.in_image(proj.uv)).sum() > 10_000
    return proj.uv, cloud.points.astype(np.float64), cam.width, cam.height


# -- original == reordered ----------------------------------------------------------------------------

@pytest.mark.parametrize("kernel", KERNELS)
def test_reordered_equals_original_on_random_clouds(kernel: int) -> None:
    rng = np.random.default_rng(kernel)
    W, H = 60, 45
    for kr_mode in KR_MODES:
        for sign in SIGNS:
            uv, xyz = random_cloud(rng, 400, W, H)
            xyz[:7] = 0.0  # coordinates at the K_r floor
            xyz[7:12, 1] = 0.0
            uv[12:14] = np.round(uv[12:14])  # on a pixel centre: the K_d cap
            orig = upsample(uv, xyz, W, H, UpsampleParams("original", kernel, kr_mode=kr_mode, sign=sign))
            reord = upsample(uv, xyz, W, H, UpsampleParams("reordered", kernel, kr_mode=kr_mode, sign=sign))
            assert_close_images(reord, orig)
            assert_close_images(reord, brute_force(uv, xyz, W, H, kernel, kr_mode=kr_mode, sign=sign))


@pytest.mark.parametrize("kernel", KERNELS)
def test_reordered_equals_original_on_the_synthetic_frame(synthetic_frame, kernel: int) -> None:
    uv, xyz, W, H = synthetic_frame
    for kr_mode in KR_MODES:
        for sign in SIGNS:
            orig = upsample(uv, xyz, W, H, UpsampleParams("original", kernel, kr_mode=kr_mode, sign=sign))
            reord = upsample(uv, xyz, W, H, UpsampleParams("reordered", kernel, kr_mode=kr_mode, sign=sign))
            assert_close_images(reord, orig)
            assert orig[1].sum() > 5000
    # and the paper's defaults against the reference
    assert_close_images(upsample(uv, xyz, W, H, UpsampleParams("reordered", kernel)),
                        brute_force(uv, xyz, W, H, kernel))


# -- discretized ---------------------------------------------------------------------------------------

def test_discretized_deviation_on_the_synthetic_frame(synthetic_frame) -> None:
    uv, xyz, W, H = synthetic_frame
    ref, ref_valid = upsample(uv, xyz, W, H, UpsampleParams("original", 5))
    norm = np.linalg.norm(ref[ref_valid], axis=1)
    for gamma, limit in ((0.1, 0.02), (0.2, 0.02), (1.0, 0.06)):
        img, valid = upsample(uv, xyz, W, H, UpsampleParams("discretized", 5, gamma=gamma))
        dev = np.linalg.norm(img[ref_valid] - ref[ref_valid], axis=1) / norm
        print(f"discretized gamma {gamma:g}: mean deviation {100 * dev.mean():.3f} %, median "
              f"{100 * np.median(dev):.3f} %, mask differs on {(valid != ref_valid).sum()} of {ref_valid.sum()} pixels")
        assert dev.mean() < limit
        assert dev.mean() > 0  # it is an approximation
        assert_close_images((img, valid), brute_force(uv, xyz, W, H, 5, gamma=gamma), rtol=1e-6)


@pytest.mark.parametrize("gamma", [0.1, 0.2, 0.25, 0.5, 1.0])
def test_discretized_equals_brute_force_on_a_small_random_cloud(gamma: float) -> None:
    rng = np.random.default_rng(int(gamma * 100))
    W, H = 40, 30
    for kernel in (1, 3, 5, 9):
        for kr_mode, sign in (("paper", "signed"), ("range", "abs")):
            uv, xyz = random_cloud(rng, 150, W, H, margin=3.0)
            out = upsample(uv, xyz, W, H, UpsampleParams("discretized", kernel, gamma=gamma, kr_mode=kr_mode,
                                                         sign=sign))
            assert_close_images(out, brute_force(uv, xyz, W, H, kernel, kr_mode=kr_mode, sign=sign, gamma=gamma))


def test_discretized_window_moved_by_rounding_is_complete() -> None:
    # u = 10.47 rounds to 10.5 at gamma 0.1, whose window centre is pixel 11: columns 9..13
    uv, xyz = np.array([[10.47, 7.0]]), np.array([[1.0, -2.0, 3.0]])
    _, valid = upsample(uv, xyz, 20, 15, UpsampleParams("discretized", 5, gamma=0.1))
    _, ref_valid = brute_force(uv, xyz, 20, 15, 5, gamma=0.1)
    assert ref_valid[7, 9:14].all() and not ref_valid[7, 8]
    np.testing.assert_array_equal(valid, ref_valid)


def test_kd_table() -> None:
    t = kd_table(2, 10, 0.05)
    assert t.shape == (10, 10, 5, 5)
    # offset index j stands for (j - 5) / 10 px; [jy, jx, dy, dx]
    jy, jx, dy, dx = 7, 1, 0, 4
    fy, fx = (jy - 5) / 10, (jx - 5) / 10
    assert t[jy, jx, dy, dx] == pytest.approx(1 / np.hypot((dy - 2) - fy, (dx - 2) - fx), rel=1e-12)
    assert t[5, 5, 2, 2] == pytest.approx(1 / 0.05)  # on the centre: the cap
    assert kd_table(0, 1, 0.05).shape == (1, 1, 1, 1)


# -- analytic values -----------------------------------------------------------------------------------

@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("kernel", [1, 3, 5, 9])
@pytest.mark.parametrize("sign", SIGNS)
def test_single_point_fills_its_window(method: str, kernel: int, sign: str) -> None:
    W, H = 30, 20
    P = np.array([-3.5, 0.25, 12.0])
    for u, v in ((12.3, 8.0), (0.0, 0.2), (29.2, 19.4), (-0.4, 10.0)):  # inside, and at the borders (clipped)
        img, valid = upsample(np.array([[u, v]]), P[None], W, H, UpsampleParams(method, kernel, sign=sign))
        assert img.dtype == np.float32 and valid.dtype == np.bool_
        h = kernel // 2
        cu, cv = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
        want = np.zeros((H, W), bool)
        want[max(cv - h, 0) : cv + h + 1, max(cu - h, 0) : cu + h + 1] = True
        np.testing.assert_array_equal(valid, want)
        expected = np.abs(P) if sign == "abs" else P
        np.testing.assert_allclose(img[valid], np.broadcast_to(expected, (want.sum(), 3)), rtol=1e-6)
        assert not img[~valid].any()


@pytest.mark.parametrize("method", ["original", "reordered"])
def test_two_points_weighted_mean_by_hand(method: str) -> None:
    W, H = 20, 15
    uv = np.array([[10.2, 8.0], [12.0, 8.0]])  # the second on a pixel centre
    P = np.array([[2.0, -1.0, 10.0], [4.0, 0.0, 5.0]])
    cap = 0.05
    # paper mode, per coordinate: d_max = (4, 1, 10); K_r = (max(|P_c|, 1 mm) / d_max)^(-1/2)
    kr1 = np.array([(2 / 4) ** -0.5, (1 / 1) ** -0.5, (10 / 10) ** -0.5])
    kr2 = np.array([(4 / 4) ** -0.5, (0.001 / 1) ** -0.5, (5 / 10) ** -0.5])
    img, valid = upsample(uv, P, W, H, UpsampleParams(method, 5, kd_cap=cap))
    for q in ((11, 8), (12, 8), (10, 9), (9, 7)):
        d1 = np.hypot(q[0] - 10.2, q[1] - 8.0)
        d2 = np.hypot(q[0] - 12.0, q[1] - 8.0)
        k1, k2 = 1 / max(d1, cap), 1 / max(d2, cap)
        in1 = abs(q[0] - 10) <= 2 and abs(q[1] - 8) <= 2
        in2 = abs(q[0] - 12) <= 2 and abs(q[1] - 8) <= 2
        num = in1 * k1 * kr1 * P[0] + in2 * k2 * kr2 * P[1]
        den = in1 * k1 * kr1 + in2 * k2 * kr2
        assert valid[q[1], q[0]]
        np.testing.assert_allclose(img[q[1], q[0]], num / den, rtol=1e-6, err_msg=str(q))
    # (12, 8) sits on point 2: its K_d is the cap, 1 / 0.05 = 20
    k1 = 1 / 1.8
    np.testing.assert_allclose(img[8, 12], (k1 * kr1 * P[0] + 20 * kr2 * P[1]) / (k1 * kr1 + 20 * kr2), rtol=1e-6)
    # range mode: one K_r per point, (|P| / max |P|)^(-1/2)
    r = np.linalg.norm(P, axis=1)
    kr = (r / r.max()) ** -0.5
    img_r, _ = upsample(uv, P, W, H, UpsampleParams(method, 5, kr_mode="range", kd_cap=cap))
    k1, k2 = 1 / 0.8, 1 / 1.0
    np.testing.assert_allclose(img_r[8, 11], (k1 * kr[0] * P[0] + k2 * kr[1] * P[1]) / (k1 * kr[0] + k2 * kr[1]),
                               rtol=1e-6)
    # abs mode averages |P|
    img_a, _ = upsample(uv, P, W, H, UpsampleParams(method, 5, sign="abs", kd_cap=cap))
    np.testing.assert_allclose(img_a[8, 11], (k1 * kr1 * np.abs(P[0]) + k2 * kr2 * np.abs(P[1]))
                               / (k1 * kr1 + k2 * kr2), rtol=1e-6)


def test_point_weights_by_hand() -> None:
    P = np.array([[2.0, -1.0, 10.0], [4.0, 0.0, 5.0]])
    a, b = point_weights(P)
    kr = np.array([[2 ** 0.5, 1.0, 1.0], [1.0, 1000 ** 0.5, 2 ** 0.5]])
    np.testing.assert_allclose(b, kr, rtol=1e-12)
    np.testing.assert_allclose(a, kr * P, rtol=1e-12)
    a, b = point_weights(P, "range", "abs")
    r = np.linalg.norm(P, axis=1)
    np.testing.assert_allclose(b, np.repeat(((r / r.max()) ** -0.5)[:, None], 3, axis=1), rtol=1e-12)
    np.testing.assert_allclose(a, b * np.abs(P), rtol=1e-12)


# -- empty and invalid input --------------------------------------------------------------------------------

@pytest.mark.parametrize("method", METHODS)
def test_empty_outside_and_nan_inputs_give_an_empty_image(method: str) -> None:
    W, H = 32, 24
    cases = [
        (np.zeros((0, 2)), np.zeros((0, 3))),
        (np.array([[-0.51, 3.0], [W - 0.5, 3.0], [5.0, H - 0.5], [5.0, -3.0], [1e9, 1e9]]), np.ones((5, 3))),
        (np.array([[5.0, 5.0], [10.0, 10.0], [3.0, 4.0]]),
         np.array([[np.nan, 1.0, 1.0], [1.0, np.inf, 1.0], [1.0, 1.0, -np.inf]])),
        (np.full((4, 2), np.nan), np.ones((4, 3))),
    ]
    for uv, xyz in cases:
        img, valid = upsample(uv, xyz, W, H, UpsampleParams(method, 5))
        assert img.shape == (H, W, 3) and img.dtype == np.float32
        assert valid.shape == (H, W) and valid.dtype == np.bool_
        assert not valid.any() and not img.any()


def test_nan_points_do_not_change_the_others() -> None:
    rng = np.random.default_rng(4)
    uv, xyz = random_cloud(rng, 200, 40, 30)
    extra_uv = np.array([[10.0, 10.0], [np.nan, 5.0], [20.0, 20.0]])
    extra_xyz = np.array([[np.nan, 0, 0], [1.0, 2.0, 3.0], [1e6, np.nan, 0.0]])
    for method in METHODS:
        p = UpsampleParams(method, 5)
        a = upsample(uv, xyz, 40, 30, p)
        b = upsample(np.vstack([uv, extra_uv]), np.vstack([xyz, extra_xyz]), 40, 30, p)
        assert_close_images(b, a, rtol=1e-7)


# -- properties ----------------------------------------------------------------------------------------

@settings(max_examples=100, deadline=None)
@given(n=st.integers(0, 200), seed=st.integers(0, 2**32 - 1), nan_frac=st.sampled_from([0.0, 0.05, 0.5, 1.0]),
       method=st.sampled_from(METHODS), kernel=st.sampled_from([1, 3, 5, 7, 9]),
       gamma=st.sampled_from([0.1, 0.2, 0.25, 0.5, 1.0]), kr_mode=st.sampled_from(KR_MODES),
       sign=st.sampled_from(SIGNS), zeros=st.booleans())
def test_upsample_properties(n, seed, nan_frac, method, kernel, gamma, kr_mode, sign, zeros) -> None:
    W, H = 40, 30
    rng = np.random.default_rng(seed)
    uv, xyz = random_cloud(rng, n, W, H, margin=4.0)
    xyz[rng.random(n) < nan_frac, rng.integers(0, 3)] = np.nan
    uv[rng.random(n) < nan_frac / 4, rng.integers(0, 2)] = np.nan  # and a few non-finite positions
    if zeros and n:
        xyz[rng.random(n) < 0.2] = 0.0
    params = UpsampleParams(method, kernel, gamma=gamma, kr_mode=kr_mode, sign=sign)
    img, valid = upsample(uv, xyz, W, H, params)
    assert img.shape == (H, W, 3) and img.dtype == np.float32
    assert valid.shape == (H, W) and valid.dtype == np.bool_
    assert np.isfinite(img).all()
    assert not img[~valid].any()
    keep = kept_points(uv, xyz, W, H)
    if not keep.any():
        assert not valid.any()
        return
    P = np.abs(xyz[keep]) if sign == "abs" else xyz[keep]
    lo, hi = P.min(axis=0), P.max(axis=0)
    tol = 1e-5 * max(np.abs(P).max(), 1.0)
    assert (img[valid] >= lo - tol).all() and (img[valid] <= hi + tol).all()
    if sign == "abs":
        assert (img[valid] >= 0).all()
    covered, cov_lo, cov_hi = window_stats(uv, xyz, W, H, kernel, sign, gamma_of(method, gamma))
    assert not (valid & ~covered).any()  # no pixel without a window
    assert (img[valid] >= cov_lo[valid] - tol).all() and (img[valid] <= cov_hi[valid] + tol).all()
    if method != "discretized":
        np.testing.assert_array_equal(valid, covered)
        assert_close_images((img, valid), brute_force(uv, xyz, W, H, kernel, kr_mode=kr_mode, sign=sign), 1e-5)


# -- parameters --------------------------------------------------------------------------------------

def test_params_validation() -> None:
    UpsampleParams()
    for gamma in (0.1, 0.2, 0.25, 0.5, 1.0, 1 / 3, 0.05):
        UpsampleParams("discretized", gamma=gamma)
    bad = [{"kernel": 4}, {"kernel": 0}, {"kernel": -3}, {"gamma": 0.3}, {"gamma": 0.15}, {"gamma": 0.0},
           {"gamma": -0.1}, {"gamma": 2.0}, {"gamma": 0.7}, {"method": "smooth"}, {"kr_mode": "per_channel"},
           {"sign": "positive"}, {"kd_cap": 0.0}, {"kd_cap": -1.0}]
    for kwargs in bad:
        with pytest.raises(ValueError):
            UpsampleParams(**kwargs)  # type: ignore[arg-type]


# -- real clouds -----------------------------------------------------------------------------------------

def real_pair(folder: Path):
    cloud, image, cam, T, *_ = load_lidar_camera_pair(folder)
    return cloud[:, :3], image, cam, T


def check_real_invariants(uv: np.ndarray, xyz: np.ndarray, W: int, H: int,
                          method: str) -> tuple[np.ndarray, np.ndarray]:
    params = UpsampleParams(method, 5, gamma=0.1)
    img, valid = upsample(uv, xyz, W, H, params)
    assert img.shape == (H, W, 3) and np.isfinite(img).all() and not img[~valid].any()
    covered, lo, hi = window_stats(uv, xyz, W, H, 5, "signed", gamma_of(method, 0.1))
    assert not (valid & ~covered).any()
    tol = 1e-5 * np.abs(xyz[kept_points(uv, xyz, W, H)]).max()
    assert (img[valid] >= lo[valid] - tol).all() and (img[valid] <= hi[valid] + tol).all()
    np.testing.assert_array_equal(valid, covered)
    assert_close_images((img, valid), brute_force(uv, xyz, W, H, 5, gamma=gamma_of(method, 0.1)), rtol=1e-5)
    return img, valid


def overlay(image: np.ndarray, img: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The image with the up-sampled range |XYZ| as a log colour map (7 m yellow-green, 130 m blue) where valid."""
    rng_m = np.linalg.norm(img, axis=2)
    scale = np.clip(255 * (1 - np.log(np.maximum(rng_m, 1.0)) / np.log(130.0)), 0, 255).astype(np.uint8)
    colour = cv2.applyColorMap(scale, cv2.COLORMAP_JET)
    out = image.copy()
    out[valid] = (0.35 * image[valid] + 0.65 * colour[valid]).astype(np.uint8)
    return out


def test_real_pair_upsampling(real_data: Path, tmp_path: Path) -> None:
    xyz, image, cam, T = real_pair(real_data / "lidar_camera_pair")
    proj = cam.project(xyz, T)
    inside = proj.valid & cam.in_image(proj.uv)
    assert 8000 < inside.sum() < 11500
    results = {}
    for method in METHODS:
        results[method] = check_real_invariants(proj.uv, xyz, cam.width, cam.height, method)
    assert_close_images(results["reordered"], results["original"])
    print(f"real pair: {inside.sum()} points -> {results['reordered'][1].sum()} valid pixels")
    out_dir = ROOT / "docs" if os.environ.get("FUSION_WRITE_DOCS") == "1" else tmp_path
    path = out_dir / "real-upsampling.jpg"
    assert cv2.imwrite(str(path), overlay(image, *results["reordered"]), [cv2.IMWRITE_JPEG_QUALITY, 85])
    assert path.stat().st_size > 10_000


def test_real_livox_frame_upsampling(real_data: Path) -> None:
    data = np.genfromtxt(real_data / "livox_frame" / "livox_points.csv", delimiter=",", usecols=(0, 1, 2, 3))
    assert data.shape == (20900, 4)
    xyz = data[:, :3]
    rig = load_rig("bit-mid40-zed2")
    cam = CameraModel.from_rig(rig.camera)
    proj = cam.project(xyz, rig.extrinsics.T_cam_lidar.matrix())
    inside = proj.valid & cam.in_image(proj.uv)
    print(f"livox frame: {inside.sum()} of {len(xyz)} points in the preset's 672x376 image")
    assert inside.sum() > 1000
    results = {m: check_real_invariants(proj.uv, xyz, cam.width, cam.height, m) for m in METHODS}
    assert_close_images(results["reordered"], results["original"])
