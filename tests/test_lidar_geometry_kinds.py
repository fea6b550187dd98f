"""The XYZ image's geometry on every kind of LiDAR, for every up-sampling method.

A few scans of the synthetic world (``synthetic_input`` with the default rig,
its LiDAR replaced by one preset of each kind) go through the project's
pc_pre (``FramePreprocessor``). The checks do not depend on the method and
do not use the project's projection: the test moves the scans into the newest
scan's LiDAR frame with the simulator's own poses and projects them with
``cv2.projectPoints``, then asks of the image

(a) that each valid pixel's x, y and z lie within the [min, max] of the
    points whose up-sampling windows reach it (a valid pixel no window
    reaches is an error too), and
(b) that every pixel a point surely reaches is valid: the pixel the point
    falls in, for a point in front of the camera, inside the image and not
    dropped.

The window rules are ``upsample.py``'s: a point at image position (u, v)
reaches the l x l pixels around the pixel it falls in, floor(u + 0.5),
floor(v + 0.5); ``discretized`` first rounds (u, v) to ``gamma`` pixels, so its
window may sit one pixel off for a point within gamma / 2 of a pixel border.
Every weight (K_d, K_r) is positive and the signs are kept (``sign: signed``),
so each pixel is a weighted mean of its points, channel by channel: (a) holds
for every method. A geometry bug (a transposed extrinsic, here) breaks both.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fusion_data.lidar_models import Lidar
from fusion_data.preprocess.benchmark import synthetic_input
from fusion_data.preprocess.camera import CameraModel
from fusion_data.preprocess.pipeline import FramePreprocessor, FrameXYZ
from fusion_data.preprocess.upsample import UpsampleParams
from fusion_data.rig import Rig, load_rig
from fusion_data.synth.world import build_world
from fusion_data.upsampling import METHODS

RIG = load_rig("bit-mid40-zed2")
#: preset -> scans accumulated (about 0.1 s of the Mid-40 at 100 Hz, 0.2-0.3 s of the 10 Hz sensors)
KINDS = {"livox-mid40": 10, "livox-avia": 2, "livox-mid360": 3, "velodyne-vlp32c": 2}
SEED = 0
KERNEL = 5
GAMMA = 0.2
#: float rounding: our projection and the project's agree to far better than this (pixels)
UV_SLACK = 1e-6


def _params(method: str) -> UpsampleParams:
    return UpsampleParams(method=method, kernel=KERNEL, gamma=GAMMA)  # type: ignore[arg-type]


def _rig(name: str) -> Rig:
    return RIG.model_copy(update={"lidar": Lidar.model_validate(name)})


@pytest.fixture(scope="module", params=list(KINDS))
def frame_input(request: pytest.FixtureRequest):
    """(rig, scans, trajectory, frame time, our own accumulated cloud (M, 3) float64) for one kind."""
    name = request.param
    k = KINDS[name]
    scans, trajectory, t_frame, rig = synthetic_input(k, SEED, _rig(name))
    assert rig.lidar.model == name
    # the newest k scans at the frame time are all of them: accumulate them with the simulator's true poses
    detector = build_world("GL", "line", SEED, "field").detector  # the world synthetic_input scans
    T_bl = rig.extrinsics.T_body_lidar.matrix()
    T_wl = [detector.matrix(np.array([s.stamp_ns * 1e-9]))[0] @ T_bl for s in scans]
    T_ref = np.linalg.inv(T_wl[-1])
    own = []
    for s, T in zip(scans, T_wl, strict=True):
        p = np.asarray(s.points, np.float64)
        p = p[np.any(p != 0, axis=1)]  # no return: (0, 0, 0), dropped
        M = T_ref @ T
        own.append(p @ M[:3, :3].T + M[:3, 3])
    return rig, scans, trajectory, t_frame, np.concatenate(own)


def _project(points: np.ndarray, rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions (N, 2) with cv2.projectPoints from K alone (the rig's camera has no distortion),
    and whether each point is in front of the camera."""
    T = rig.extrinsics.T_cam_lidar.matrix()
    cam = rig.camera
    assert cam.model == "PINHOLE"
    fx, fy, cx, cy = cam.params
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    uv, _ = cv2.projectPoints(points.reshape(-1, 1, 3), rvec, T[:3, 3].copy(), K, np.zeros(5))
    front = points @ T[2, :3] + T[2, 3] > 0
    return uv.reshape(-1, 2), front


def _window_bounds(uv: np.ndarray, xyz: np.ndarray, width: int, height: int,
                   method: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel: how many points' windows may reach it, and the min and max of their x, y, z (H, W, 3).

    A window reaches pixel q when |q - floor(u + 0.5)| <= l // 2 on each axis, i.e. for u in
    (q - h - 0.5, q + h + 0.5]; ``discretized`` may move u by gamma / 2 first. Taking the widened range
    for every point gives a superset of the points that reach q, so the bounds hold whichever reach it.
    """
    h = KERNEL // 2
    m = (GAMMA / 2 if method == "discretized" else 0.0) + UV_SLACK
    lo_c = np.ceil(uv - h - 0.5 - m).astype(np.int64)  # first column / row a window may reach
    hi_c = np.floor(uv + h + 0.5 + m).astype(np.int64)
    span = 2 * h + 2  # a range of length < 2h + 2 holds at most 2h + 2 integers
    d = np.arange(span)
    cols = lo_c[:, 0, None, None] + d[None, None, :]
    rows = lo_c[:, 1, None, None] + d[None, :, None]
    ok = (cols <= hi_c[:, 0, None, None]) & (rows <= hi_c[:, 1, None, None]) & \
        (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    owner = np.broadcast_to(np.arange(len(uv))[:, None, None], ok.shape)[ok]
    pixel = (rows * width + cols)[ok]
    order = np.argsort(pixel, kind="stable")
    pixel, owner = pixel[order], owner[order]
    first = np.flatnonzero(np.r_[True, pixel[1:] != pixel[:-1]])
    count = np.zeros(width * height, np.int64)
    count[pixel[first]] = np.diff(np.r_[first, len(pixel)])
    lo = np.full((width * height, 3), np.inf)
    hi = np.full((width * height, 3), -np.inf)
    lo[pixel[first]] = np.minimum.reduceat(xyz[owner], first)
    hi[pixel[first]] = np.maximum.reduceat(xyz[owner], first)
    return count.reshape(height, width), lo.reshape(height, width, 3), hi.reshape(height, width, 3)


def _violations(frame: FrameXYZ, own: np.ndarray, rig: Rig, method: str) -> dict[str, int]:
    """The pixels that break (a) or (b), counted (all zero for a right image)."""
    W, H = rig.camera.width, rig.camera.height
    uv, front = _project(own, rig)
    inside = front & np.isfinite(uv).all(axis=1) & (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & \
        (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
    count, lo, hi = _window_bounds(uv[inside], own[inside], W, H, method)
    valid, img = frame.valid, frame.xyz.astype(np.float64)
    tol = 1e-4 + 1e-5 * np.abs(img)
    outside = ((img < lo - tol) | (img > hi + tol)).any(axis=2) & valid & (count > 0)
    # (b): the pixel a point falls in. Rounding moves a window's centre by a pixel at most, which a window
    # of l >= 3 still covers; a 1 x 1 window is sure only for points away from the pixel borders.
    q = uv[inside]
    if KERNEL >= 3:
        sure = np.ones(len(q), bool)
    else:
        m = (GAMMA / 2 if method == "discretized" else 0.0) + UV_SLACK
        frac = q + 0.5 - np.floor(q + 0.5)
        sure = ((frac > m) & (frac < 1 - m)).all(axis=1)
    col, row = np.floor(q[sure] + 0.5).astype(np.int64).T
    return {"valid_unreached": int((valid & (count == 0)).sum()), "out_of_bounds": int(outside.sum()),
            "reached_invalid": int((~valid[row, col]).sum()), "surely_reached": len(col),
            "inside": int(inside.sum())}


@pytest.mark.parametrize("method", METHODS)
def test_xyz_image_geometry(frame_input, method: str) -> None:
    rig, scans, trajectory, t_frame, own = frame_input
    k = len(scans)
    camera = CameraModel.from_rig(rig.camera)
    pre = FramePreprocessor(camera, rig.extrinsics.T_cam_lidar.matrix(), rig.extrinsics.T_body_lidar.matrix(), k,
                            _params(method))
    frame = pre(scans, trajectory, t_frame)
    # the project's accumulation is the same cloud as ours (the trajectory samples every scan's stamp)
    assert frame.cloud.scans == k
    np.testing.assert_allclose(frame.cloud.points, own, atol=1e-3)
    bad = _violations(frame, own, rig, method)
    assert bad["surely_reached"] > 1000, bad
    assert frame.valid.sum() > 5000
    assert abs(frame.projected - bad["inside"]) <= 2  # the project's projection counts what ours does
    assert (bad["valid_unreached"], bad["out_of_bounds"], bad["reached_invalid"]) == (0, 0, 0), bad
    assert not frame.xyz[~frame.valid].any()  # invalid pixels are 0


def test_a_transposed_extrinsic_breaks_the_checks(frame_input) -> None:
    """The checks have teeth: pc_pre with R_cam_lidar transposed fails (a) and (b) by far."""
    rig, scans, trajectory, t_frame, own = frame_input
    T = rig.extrinsics.T_cam_lidar.matrix()
    wrong = T.copy()
    wrong[:3, :3] = T[:3, :3].T
    pre = FramePreprocessor(CameraModel.from_rig(rig.camera), wrong, rig.extrinsics.T_body_lidar.matrix(),
                            len(scans), _params("reordered"))
    frame = pre(scans, trajectory, t_frame)
    bad = _violations(frame, own, rig, "reordered")
    assert bad["reached_invalid"] > 0.2 * bad["surely_reached"], bad
    if frame.valid.any():
        assert bad["valid_unreached"] + bad["out_of_bounds"] > 0.2 * frame.valid.sum(), bad
