"""Algorithm 1 (fusion_data.tracking.observation): the target's position from a box and the LiDAR cloud.

Synthetic clouds in the LiDAR frame of the paper's rig (x forward, z up): a small ball of points (the
target) at a few metres, with ground, a wall, a second object and noise in and around the box; the exact
voxel DBSCAN against scikit-learn's; the delay correction; and one frame of the project's simulated Mid-40
seeing the simulated target UAV.
"""

from __future__ import annotations

import numpy as np
import pytest

from fusion_data.errors import InputError
from fusion_data.preprocess.camera import CameraModel
from fusion_data.preprocess.geometry import invert, make_T, rot_z
from fusion_data.rig import load_rig
from fusion_data.tracking.observation import (
    NO_POINTS,
    Detection,
    Miss,
    Observation,
    ObservationConfig,
    back_projection_jacobian,
    box_indices,
    correct,
    delay_correction,
    grid_dbscan,
    observe,
    pixel_sigmas,
)

RIG = load_rig("bit-mid40-zed2")
CAMERA = CameraModel.from_rig(RIG.camera)
T_CAM_LIDAR = RIG.extrinsics.T_cam_lidar.matrix()


def ball(rng: np.random.Generator, centre: tuple[float, float, float], n: int, radius: float) -> np.ndarray:
    """``n`` points uniform in a ball (a small UAV's returns, symmetric about its centre)."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(centre) + d * radius * rng.random((n, 1)) ** (1 / 3)


def scene(rng: np.random.Generator, centre: tuple[float, float, float] = (4.0, 0.3, 0.2),
          ground_z: float = -1.8) -> tuple[np.ndarray, np.ndarray]:
    """(cloud, target mask): a target ball, ground (z = ``ground_z``) from 1 to 25 m, a wall at 10 m."""
    target = ball(rng, centre, 300, 0.2)
    ground = np.stack([rng.uniform(1, 25, 20000), rng.uniform(-6, 6, 20000), np.full(20000, ground_z)], 1)
    wall = np.stack([np.full(8000, 10.0), rng.uniform(-5, 5, 8000), rng.uniform(ground_z, 4, 8000)], 1)
    cloud = np.concatenate([target, ground, wall]).astype(np.float32)
    return cloud, np.arange(len(cloud)) < len(target)


def box_around(points: np.ndarray, pad: float | tuple[float, float, float, float],
               sigma: float = 2.0) -> Detection:
    """The box of the points' projections, widened by ``pad`` pixels (left, top, right, bottom)."""
    pads = (pad,) * 4 if isinstance(pad, int | float) else pad
    uv = CAMERA.project(points, T_CAM_LIDAR).uv
    (x0, y0), (x1, y1) = uv.min(axis=0), uv.max(axis=0)
    return Detection(x0 - pads[0], y0 - pads[1], x1 + pads[2], y1 + pads[3], sigma, sigma)


def in_box(points: np.ndarray, det: Detection, camera: CameraModel = CAMERA) -> np.ndarray:
    """Brute force: project everything, keep what lands in the box."""
    pr = camera.project(points, T_CAM_LIDAR)
    u, v = pr.uv[:, 0], pr.uv[:, 1]
    return np.flatnonzero(pr.valid & (u >= det.x0) & (u <= det.x1) & (v >= det.y0) & (v <= det.y1))


def test_target_before_ground_and_wall_within_5_cm() -> None:
    rng = np.random.default_rng(1)
    cloud, target = scene(rng)
    det = box_around(cloud[target], 30)
    kept = in_box(cloud, det)
    assert (~target[kept]).sum() > 200  # the box holds ground and wall points as well as the target
    obs = observe(cloud, det, CAMERA, T_CAM_LIDAR)
    assert isinstance(obs, Observation)
    assert np.linalg.norm(obs.position - (4.0, 0.3, 0.2)) < 0.05
    assert set(obs.indices) == set(np.flatnonzero(target))
    assert obs.box_points == len(kept)
    assert obs.depth_m == pytest.approx(np.mean(cloud[target].astype(float) @ T_CAM_LIDAR[2, :3]) + T_CAM_LIDAR[2, 3])


def test_ground_nearer_than_the_target_is_not_isolated() -> None:
    """Looking down at a low target, the box's lower part sees ground from 3 m on: the nearest cluster, which
    runs on in depth, is skipped."""
    rng = np.random.default_rng(2)
    cloud, target = scene(rng, centre=(6.0, 0.0, -1.2), ground_z=-1.8)
    det = box_around(cloud[target], (10, 10, 10, 80))
    kept = in_box(cloud, det)
    ground_in_box = cloud[kept][~target[kept]]
    assert (ground_in_box[:, 0] < 5.0).sum() > 50  # ground nearer than the target is in the box
    obs = observe(cloud, det, CAMERA, T_CAM_LIDAR)
    assert isinstance(obs, Observation)
    assert np.linalg.norm(obs.position - (6.0, 0.0, -1.2)) < 0.05
    unbounded = observe(cloud, det, CAMERA, T_CAM_LIDAR, ObservationConfig(max_object_size_m=100.0))
    assert isinstance(unbounded, Observation)  # without the isolation test the ground wins
    assert unbounded.position[2] == pytest.approx(-1.8, abs=1e-3) and unbounded.position[0] < 5.0


@pytest.mark.parametrize("weighting", ["points", "voxels"])
def test_clutter_farther_object_and_noise(weighting: str) -> None:
    """A bigger object farther away and sparse noise in the box: the nearest isolated cluster is still the target."""
    rng = np.random.default_rng(3)
    cloud, target = scene(rng)
    other = ball(rng, (7.0, 0.45, 0.3), 600, 0.3)  # farther, behind the target's box, more points
    det = box_around(cloud[target], 30)
    noise = rng.uniform([1.0, -3.0, -2.0], [12.0, 3.0, 3.0], (40000, 3))
    noise = noise[in_box(noise, det)][:60]
    assert len(noise) == 60
    full = np.concatenate([cloud, other, noise]).astype(np.float32)
    assert len(in_box(other, det)) > 400
    obs = observe(full, det, CAMERA, T_CAM_LIDAR, ObservationConfig(weighting=weighting))
    assert isinstance(obs, Observation)
    assert np.linalg.norm(obs.position - (4.0, 0.3, 0.2)) < 0.05
    assert np.isin(np.flatnonzero(target), obs.indices).mean() > 0.98


def test_no_points_in_the_box_and_noise_only() -> None:
    rng = np.random.default_rng(4)
    cloud, _ = scene(rng)
    sky = Detection(600.0, 0.0, 660.0, 20.0, 1.0, 1.0)  # top right corner: above the wall's top
    assert len(in_box(cloud, sky)) == 0
    assert observe(cloud, sky, CAMERA, T_CAM_LIDAR) == Miss(NO_POINTS, 0)
    noise = rng.uniform([2.0, -3.0, -1.0], [12.0, 3.0, 3.0], (300, 3))
    miss = observe(noise, Detection(250.0, 100.0, 450.0, 250.0, 1.0, 1.0), CAMERA, T_CAM_LIDAR)
    assert isinstance(miss, Miss) and miss.box_points > 0
    empty = observe(np.zeros((0, 3)), sky, CAMERA, T_CAM_LIDAR)
    assert empty == Miss(NO_POINTS, 0)


def test_too_few_points_is_a_miss() -> None:
    rng = np.random.default_rng(5)
    target = ball(rng, (4.0, 0.3, 0.2), 8, 0.1)
    miss = observe(target, box_around(target, 5), CAMERA, T_CAM_LIDAR, ObservationConfig(epsilon=10))
    assert isinstance(miss, Miss) and "epsilon" in miss.reason
    found = observe(target, box_around(target, 5), CAMERA, T_CAM_LIDAR, ObservationConfig(epsilon=7))
    assert isinstance(found, Observation) and found.cluster_points == 8


def test_delay_correction_moves_the_estimate_exactly() -> None:
    rng = np.random.default_rng(6)
    cloud, target = scene(rng)
    det = box_around(cloud[target], 20)
    plain = observe(cloud, det, CAMERA, T_CAM_LIDAR)
    T = make_T(rot_z(np.radians(12.0)) @ np.array([[1, 0, 0], [0, np.cos(0.1), -np.sin(0.1)],
                                                    [0, np.sin(0.1), np.cos(0.1)]]), np.array([-0.3, 0.2, 0.05]))
    moved = observe(cloud, det, CAMERA, T_CAM_LIDAR, T_S_Sj=T)
    assert isinstance(plain, Observation) and isinstance(moved, Observation)
    np.testing.assert_allclose(moved.position, T[:3, :3] @ plain.position + T[:3, 3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(moved.covariance, T[:3, :3] @ plain.covariance @ T[:3, :3].T, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(moved.indices, plain.indices)
    assert correct(plain, np.eye(4)).position.tolist() == plain.position.tolist()


def test_delay_correction_is_the_relative_pose() -> None:
    Tj = make_T(rot_z(0.3), np.array([1.0, 2.0, 0.5]))
    Tn = make_T(rot_z(0.5), np.array([1.4, 2.1, 0.4]))
    np.testing.assert_allclose(delay_correction(Tn, Tj), invert(Tn) @ Tj, atol=1e-15)
    p_world = np.array([5.0, -1.0, 2.0])
    p_j = (invert(Tj) @ np.r_[p_world, 1])[:3]
    np.testing.assert_allclose((delay_correction(Tn, Tj) @ np.r_[p_j, 1])[:3], (invert(Tn) @ np.r_[p_world, 1])[:3])


def test_projection_given_or_culled_gives_the_same_points() -> None:
    rng = np.random.default_rng(7)
    cloud, target = scene(rng)
    det = box_around(cloud[target], 25)
    proj = CAMERA.project(cloud, T_CAM_LIDAR)
    np.testing.assert_array_equal(box_indices(cloud, det, CAMERA, T_CAM_LIDAR), in_box(cloud, det))
    np.testing.assert_array_equal(box_indices(cloud, det, CAMERA, T_CAM_LIDAR, proj), in_box(cloud, det))
    a = observe(cloud, det, CAMERA, T_CAM_LIDAR)
    b = observe(cloud, det, CAMERA, T_CAM_LIDAR, projection=proj)
    assert isinstance(a, Observation) and isinstance(b, Observation)
    np.testing.assert_array_equal(a.position, b.position)


@pytest.mark.parametrize("model,params", [
    ("OPENCV", [264.0, 263.7, 343.76, 183.88, -0.3, 0.09, 0.001, -0.002]),
    ("FULL_OPENCV", [264.0, 263.7, 343.76, 183.88, 0.2, -0.05, 0.0005, 0.001, 0.01, 0.1, 0.0, 0.005]),
    ("OPENCV_FISHEYE", [264.0, 263.7, 343.76, 183.88, 0.05, -0.01, 0.002, -0.001]),
])
def test_cull_keeps_every_point_of_a_distorted_box(model: str, params: list[float]) -> None:
    """The division-free cull bounds the box of a camera with a lens; the exact test then trims it."""
    rng = np.random.default_rng(8)
    camera = CameraModel(model, 672, 376, params)
    cloud = rng.uniform([0.5, -6.0, -4.0], [12.0, 6.0, 4.0], (60000, 3))
    for box in ([10.0, 10.0, 120.0, 90.0], [300.0, 150.0, 380.0, 220.0], [560.0, 280.0, 671.0, 375.0]):
        det = Detection(box[0], box[1], box[2], box[3], 1.0, 1.0)
        expected = in_box(cloud, det, camera)
        assert len(expected) > 50
        np.testing.assert_array_equal(box_indices(cloud, det, camera, T_CAM_LIDAR), expected)


def test_grid_dbscan_matches_scikit_learn() -> None:
    sklearn_cluster = pytest.importorskip("sklearn.cluster")
    rng = np.random.default_rng(9)
    for density in (0.08, 0.25, 0.5):
        cells = np.argwhere(rng.random((30, 40)) < density) + np.array([-7, 3])
        cells = cells[rng.permutation(len(cells))]
        for eps in (1.0, 1.5, 2.0, 2.9):
            for min_samples in (1, 3, 5):
                ours = grid_dbscan(cells, eps, min_samples)
                ref = sklearn_cluster.DBSCAN(eps=eps, min_samples=min_samples).fit(cells).labels_
                assert_same_dbscan(cells, eps, min_samples, ours, ref)


def assert_same_dbscan(cells: np.ndarray, eps: float, min_samples: int, ours: np.ndarray, ref: np.ndarray) -> None:
    """Same noise, same partition of the core cells; a border cell may join any cluster one of its cores is in."""
    dist = np.linalg.norm(cells[:, None] - cells[None], axis=2)
    near = dist <= eps + 1e-9
    core = near.sum(axis=1) >= min_samples
    np.testing.assert_array_equal(ours == -1, ref == -1)
    pairs = {(a, b) for a, b in zip(ours[core], ref[core], strict=True)}
    assert len(pairs) == len({a for a, _ in pairs}) == len({b for _, b in pairs})  # a bijection of labels
    for i in np.flatnonzero(~core & (ours != -1)):
        assert ours[i] in set(ours[near[i] & core])


def test_grid_dbscan_rejects_bad_cells() -> None:
    with pytest.raises(InputError):
        grid_dbscan(np.array([[0.5, 1.0]]), 1.5, 3)
    with pytest.raises(InputError):
        grid_dbscan(np.array([[0, 1], [0, 1]]), 1.5, 3)
    assert grid_dbscan(np.zeros((0, 2), np.int64), 1.5, 3).shape == (0,)


def test_jacobian_and_covariance_of_eq_11_to_13() -> None:
    """J moves the point at constant depth by z/f per pixel (pinhole); Sigma_0 = J Sigma_1 J^T + Sigma_2."""
    p_lidar = np.array([5.0, 0.4, -0.2])
    p_cam = T_CAM_LIDAR[:3, :3] @ p_lidar + T_CAM_LIDAR[:3, 3]
    J_cam = np.array([[p_cam[2] / CAMERA.fx, 0.0], [0.0, p_cam[2] / CAMERA.fy], [0.0, 0.0]])
    np.testing.assert_allclose(back_projection_jacobian(CAMERA, T_CAM_LIDAR, p_lidar),
                               T_CAM_LIDAR[:3, :3].T @ J_cam, rtol=1e-6, atol=1e-9)
    rng = np.random.default_rng(10)
    target = ball(rng, (5.0, 0.4, -0.2), 200, 0.2)
    det0 = box_around(target, 5, sigma=0.0)
    cfg = ObservationConfig(cloud_sigma_floor_m=0.03)
    obs0 = observe(target, det0, CAMERA, T_CAM_LIDAR, cfg)
    assert isinstance(obs0, Observation)
    centred = target - target.mean(axis=0)
    np.testing.assert_allclose(obs0.covariance, centred.T @ centred / len(target) + 0.03 ** 2 * np.eye(3), atol=1e-12)
    det = Detection(det0.x0, det0.y0, det0.x1, det0.y1, 3.0, 4.0)
    obs = observe(target, det, CAMERA, T_CAM_LIDAR, cfg)
    assert isinstance(obs, Observation)
    J = back_projection_jacobian(CAMERA, T_CAM_LIDAR, obs.position)
    np.testing.assert_allclose(obs.covariance - obs0.covariance, J @ np.diag([9.0, 16.0]) @ J.T, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(obs.covariance) > 0)


def test_detection_checks_and_conventions() -> None:
    d = Detection.from_edge_box(10.0, 20.0, 30.0, 40.0, 1.0, 2.0)
    assert (d.x0, d.y0, d.x1, d.y1) == (9.5, 19.5, 29.5, 39.5)
    assert d.centre == (19.5, 29.5)
    assert pixel_sigmas(0.1, 0.2, 16, 0.5) == pytest.approx((3.2, 6.4))
    for bad in ((5.0, 0.0, 4.0, 1.0, 1.0, 1.0), (0.0, 0.0, 1.0, 1.0, -1.0, 1.0), (0.0, np.nan, 1.0, 1.0, 1.0, 1.0)):
        with pytest.raises(InputError):
            Detection(*bad)
    with pytest.raises(InputError):
        observe(np.zeros((5, 2)), d, CAMERA, T_CAM_LIDAR)
    with pytest.raises(InputError):
        observe(np.zeros((5, 3)), d, CAMERA, np.eye(3))


def test_simulated_mid40_frame() -> None:
    """40 scans of the simulated Mid-40 (deskewed, accumulated) and the box of the simulated target UAV:
    the estimate is the centroid of the target's returns, and within 0.3 m of the UAV's centre."""
    from fusion_data.preprocess.accumulate import Scan, accumulate
    from fusion_data.preprocess.trajectory import PoseTrajectory
    from fusion_data.synth.lidar import sim_lidar
    from fusion_data.synth.scene import Scene
    from fusion_data.synth.world import build_world

    world = build_world("GL", "circle", 3, "field", look_away_fraction=0.0)
    scene_ = Scene(world)
    T_bl = RIG.extrinsics.T_body_lidar.matrix()
    lidar = sim_lidar(scene_, world.detector, T_bl, RIG.lidar, np.random.default_rng(0))
    measured = [lidar.measure(2.0 + 0.01 * k, 1000) for k in range(40)]
    grid = np.arange(1.9, 2.5, 0.001)
    trajectory = PoseTrajectory(np.round(grid * 1e9).astype(np.int64), world.detector.matrix(grid), 2_000_000)
    scans = [Scan(m.xyz, round((2.0 + 0.01 * k) * 1e9), m.offset_ns.astype(np.int64)) for k, m in enumerate(measured)]
    cloud = accumulate(scans, trajectory, T_bl, deskew=True, mode="interpolate")
    hit = np.concatenate([m.shape for m in measured])[np.concatenate([np.any(m.xyz != 0, axis=1) for m in measured])]
    target = np.isin(hit, np.asarray(scene_.body_range["target"]))
    assert target.sum() > 100
    obs = observe(cloud.points, box_around(cloud.points[target], 4, sigma=1.5), CAMERA, T_CAM_LIDAR)
    assert isinstance(obs, Observation)
    assert obs.box_points > 3 * target.sum()
    assert np.linalg.norm(obs.position - cloud.points[target].mean(axis=0)) < 0.05
    _, p_world = world.bodies["target"][1].pose(np.array([2.39]))
    centre = (invert(cloud.T_world_lidar) @ np.r_[p_world[0], 1.0])[:3]
    assert np.linalg.norm(obs.position - centre) < 0.3
