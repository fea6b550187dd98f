"""Frames of another camera size fitted to the dataset's: intrinsics against OpenCV, XYZ still aligned, and a
build mixing two camera sizes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from fusion_data.camera_models import intrinsic_matrix, opencv_distortion, refit_params
from fusion_data.config import dump_yaml, validate
from fusion_data.dataset.build import build_dataset
from fusion_data.dataset.camera_fit import fit_camera
from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.manifest import Entry, read_manifest
from fusion_data.dataset.reader import Dataset
from fusion_data.errors import ConfigError
from fusion_data.preprocess.accumulate import accumulate
from fusion_data.preprocess.benchmark import synthetic_input
from fusion_data.preprocess.camera import CameraModel
from fusion_data.preprocess.pipeline import FramePreprocessor
from fusion_data.preprocess.upsample import UpsampleParams
from fusion_data.rig import Rig, load_rig
from fusion_data.upsampling import METHODS

RIG = load_rig("bit-mid40-zed2")


def _opencv(model: str, params: list[float], points: np.ndarray) -> np.ndarray:
    """Pixel coordinates of camera-frame points by OpenCV itself."""
    K, d = intrinsic_matrix(model, params), opencv_distortion(model, params)
    if model == "OPENCV_FISHEYE":
        return cv2.fisheye.projectPoints(points[:, None], np.zeros(3), np.zeros(3), K, d)[0][:, 0]
    return cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, d)[0][:, 0]


CAMERAS = [
    ("PINHOLE", [500.0, 480.0, 330.2, 190.7]),
    ("SIMPLE_PINHOLE", [500.0, 330.2, 190.7]),
    ("SIMPLE_RADIAL", [500.0, 330.2, 190.7, -0.12]),
    ("RADIAL", [500.0, 330.2, 190.7, -0.12, 0.03]),
    ("OPENCV", [500.0, 480.0, 330.2, 190.7, -0.1, 0.02, 0.001, -0.002]),
    ("FULL_OPENCV", [500.0, 480.0, 330.2, 190.7, -0.1, 0.02, 0.001, -0.002, 0.003, 0.01, 0.002, 0.001]),
    ("OPENCV_FISHEYE", [300.0, 310.0, 330.2, 190.7, 0.05, -0.01, 0.002, -0.001]),
]


@pytest.mark.parametrize("model, params", CAMERAS)
@pytest.mark.parametrize("sx, sy, x0, y0", [(0.5, 0.5, 0, 0), (1.0147, 1.0133, 0, 0), (1.0, 1.0, 16, 9),
                                              (0.75, 0.8, 3, 2)])
def test_refitted_intrinsics_project_where_the_resize_moves_each_pixel(model, params, sx, sy, x0, y0):
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-1.5, 1.5, 200), rng.uniform(-0.8, 0.8, 200), rng.uniform(2, 20, 200)])
    uv = _opencv(model, params, points)
    moved = np.column_stack([(uv[:, 0] + 0.5) * sx - 0.5 - x0, (uv[:, 1] + 0.5) * sy - 0.5 - y0])
    new_model, new_params = refit_params(model, params, sx, sy, x0, y0)
    np.testing.assert_allclose(_opencv(new_model, new_params, points), moved, atol=1e-6)


def test_cv2_resize_moves_pixel_centres_as_the_refit_assumes():
    img = np.zeros((376, 672), np.float32)
    yy, xx = np.mgrid[:376, :672]
    u, v = 301.3, 187.6
    img[:] = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 6.0**2))
    small = cv2.resize(img, (448, 250), interpolation=cv2.INTER_AREA)
    sx, sy = 448 / 672, 250 / 376
    ys, xs = np.mgrid[:250, :448]
    centroid = (float((small * xs).sum() / small.sum()), float((small * ys).sum() / small.sum()))
    assert centroid == pytest.approx(((u + 0.5) * sx - 0.5, (v + 0.5) * sy - 0.5), abs=0.02)


def test_a_crop_needs_a_larger_frame():
    with pytest.raises(ConfigError, match=r"cannot be cropped.*use camera_fit: resize"):
        fit_camera(RIG.camera, 700, 376, "crop", "a.bag")
    fit = fit_camera(RIG.camera, 640, 360, "crop")
    assert (fit.x0, fit.y0, fit.camera.width, fit.camera.height) == (16, 8, 640, 360)
    assert fit.image(np.zeros((376, 672, 3), np.uint8)).shape == (360, 640, 3)
    assert fit_camera(RIG.camera, 672, 376).identity


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("width, height, mode", [(448, 250, "resize"), (700, 400, "resize"), (600, 340, "crop")])
def test_xyz_through_a_fitted_camera_lines_up_with_the_fitted_image(method, width, height, mode):
    """Each valid XYZ pixel lies within the points whose projections (by OpenCV through the recording's
    camera, moved as the image is) fall in its window, and the pixel of every such point is valid."""
    scans, trajectory, _, rig = synthetic_input(k=10)
    fit = fit_camera(rig.camera, width, height, mode)
    T_cam_lidar = rig.extrinsics.T_cam_lidar.matrix()
    params = UpsampleParams(method, 5, 0.1)
    pre = FramePreprocessor(CameraModel.from_rig(fit.camera), T_cam_lidar, rig.extrinsics.T_body_lidar.matrix(),
                            10, params)
    cloud = accumulate(scans, trajectory, rig.extrinsics.T_body_lidar.matrix())
    out = pre.from_cloud(cloud)
    P = (cloud.points.astype(np.float64) @ T_cam_lidar[:3, :3].T) + T_cam_lidar[:3, 3]
    front = P[:, 2] > 0.5
    uv = _opencv(rig.camera.model, rig.camera.params, P[front])
    u = (uv[:, 0] + 0.5) * fit.sx - 0.5 - fit.x0
    v = (uv[:, 1] + 0.5) * fit.sy - 0.5 - fit.y0
    pts = cloud.points[front]
    reach = 2 + 0.5 + 0.1  # (l - 1) / 2 pixels beyond the pixel a point is in, and its rounding to gamma
    rows, cols = np.nonzero(out.valid)
    assert len(rows) > 500
    for r, c in zip(rows[::37], cols[::37], strict=True):
        near = (np.abs(u - c) <= reach) & (np.abs(v - r) <= reach)
        assert near.any(), (r, c)
        lo, hi = pts[near].min(axis=0), pts[near].max(axis=0)
        assert np.all(out.xyz[r, c] >= lo - 1e-4) and np.all(out.xyz[r, c] <= hi + 1e-4), (r, c)
    inside = (u > 1) & (u < width - 2) & (v > 1) & (v < height - 2)
    assert inside.sum() > 100
    assert out.valid[np.round(v[inside]).astype(int), np.round(u[inside]).astype(int)].all()


def _scaled_rig(width: int, height: int) -> Rig:
    doc = yaml.safe_load(dump_yaml(RIG))
    doc["name"] = f"{RIG.name}-{width}x{height}"
    doc["camera"].update(width=width, height=height,
                         params=refit_params(RIG.camera.model, RIG.camera.params, width / 672, height / 376)[1])
    return validate(Rig, doc, "scaled rig")


def test_a_dataset_of_two_camera_sizes(recording, tmp_path):
    """Two recordings, one of the dataset's camera and one of a larger one (its own rig in the manifest): every
    image has the dataset's size, and the larger one's boxes and XYZ match those of the same flight recorded
    with the dataset's camera."""
    small = _scaled_rig(448, 250)  # the dataset's camera: the synthetic one at two thirds
    rec = recording(format="bag").path  # a 672x376 recording
    rig_file = tmp_path / "zed2.yaml"
    rig_file.write_text(dump_yaml(RIG))
    manifest = tmp_path / "flights.yaml"
    manifest.write_text(yaml.safe_dump([{"path": str(rec), "subset": "GL", "split": "train", "name": "big",
                                         "rig": "zed2.yaml"}]))
    entries = read_manifest(manifest)
    assert isinstance(entries[0].rig, Rig) and entries[0].rig.camera.width == 672
    fitted = build_dataset(entries, small, BuildConfig(k=10), tmp_path / "fitted")
    native = build_dataset([Entry([rec], "GL", "train", name="big")], RIG, BuildConfig(k=10), tmp_path / "native")
    a, b = Dataset(fitted.out), Dataset(native.out)
    assert len(a.rows) == len(b.rows) > 5
    doc = yaml.safe_load((fitted.out / "dataset.yaml").read_text())
    assert doc["image_size"] == [448, 250] and doc["recordings"][0]["rig"]["camera"]["width"] == 672
    sx, sy = 448 / 672, 250 / 376
    boxes = 0
    for ra, rb in zip(a.rows, b.rows, strict=True):
        sa, sb = a.load(ra), b.load(rb)
        assert sa.bgr.shape[:2] == (250, 448)
        np.testing.assert_array_equal(sa.bgr, cv2.resize(sb.bgr, (448, 250), interpolation=cv2.INTER_AREA))
        # the sidecar's boxes, moved as the image was (those the resize leaves under 2 px are dropped)
        moved = [((x1 + 0.5) * sx - 0.5, (y1 + 0.5) * sy - 0.5, (x2 + 0.5) * sx - 0.5, (y2 + 0.5) * sy - 0.5)
                 for x1, y1, x2, y2 in ((bx.x0, bx.y0, bx.x1, bx.y1) for bx in sb.boxes)]
        moved = [m for m in moved if m[2] - m[0] >= 2 and m[3] - m[1] >= 2]
        got = [(bx.x0, bx.y0, bx.x1, bx.y1) for bx in sa.boxes]
        assert len(got) == len(moved)
        if got:
            np.testing.assert_allclose(got, moved, atol=0.01)
        boxes += len(got)
        # XYZ: where both images have it, the same coordinates at the same place (to the window's smoothing)
        near = cv2.resize(sb.xyz, (448, 250), interpolation=cv2.INTER_NEAREST)
        both = sa.valid & (cv2.resize(sb.valid.astype(np.uint8), (448, 250), interpolation=cv2.INTER_NEAREST) > 0)
        assert both.sum() > 0.5 * sa.valid.sum()
        err = np.linalg.norm(sa.xyz[both] - near[both], axis=1) / np.linalg.norm(near[both], axis=1)
        assert np.median(err) < 0.01, np.median(err)
    assert boxes > 3
