"""How fast the runtime chain from a detection to the target's 3D position runs (fusion_data.tracking).

Goal on the 2-core reference CPU: vEKF prediction <= 0.05 ms (it runs at the twist's rate, 100-200 Hz) and
the update per camera frame, Algorithm 1 included, <= 1 ms, for a realistic accumulated cloud: k = 40 scans
of the simulated Mid-40 (1000 points each; the ``hangar`` layout returns almost every beam, about 39,900
points) seeing the simulated target UAV, with the target's box as a detector would draw it (4 pixels
around the target's returns), 15 pixels wider (a few thousand points of the walls and floor in it too) and,
as a stress case, 40 pixels wider (some 17,000 points).

Prints the median over ``--repeats`` calls (after one untimed call, which also loads the compiled kernels)
of each step, and for reference the cost of projecting the whole cloud and of one scikit-learn DBSCAN fit
(Algorithm 1 runs one per depth slice), where scikit-learn is installed.

    OMP_NUM_THREADS=1 taskset -c 1 python benchmarks/tracking_speed.py --repeats 200
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from fusion_data.preprocess.accumulate import Accumulated, Scan, accumulate
from fusion_data.preprocess.camera import CameraModel
from fusion_data.preprocess.trajectory import PoseTrajectory
from fusion_data.rig import load_rig
from fusion_data.synth.lidar import sim_lidar
from fusion_data.synth.scene import Scene
from fusion_data.synth.world import build_world
from fusion_data.tracking import observation
from fusion_data.tracking.observation import Detection, Observation, ObservationConfig, observe
from fusion_data.tracking.vekf import VEKF, VEKFConfig

RIG = load_rig("bit-mid40-zed2")
CAMERA = CameraModel.from_rig(RIG.camera)
T_CAM_LIDAR = RIG.extrinsics.T_cam_lidar.matrix()
T_BODY_LIDAR = RIG.extrinsics.T_body_lidar.matrix()


@dataclass
class Frame:
    """One camera frame's accumulated cloud and the target's returns in it."""

    name: str
    cloud: Accumulated
    target: np.ndarray


def simulated_frame(flight: str, seed: int = 3, t0: float = 2.0, k: int = 40) -> Frame:
    """k Mid-40 scans from ``t0`` of a hangar world, deskewed and accumulated; the target's points marked."""
    world = build_world("GL", flight, seed, "hangar", look_away_fraction=0.0)
    scene = Scene(world)
    lidar = sim_lidar(scene, world.detector, T_BODY_LIDAR, RIG.lidar, np.random.default_rng(seed))
    measured = [lidar.measure(t0 + 0.01 * i, 1000) for i in range(k)]
    grid = np.arange(t0 - 0.1, t0 + 0.01 * k + 0.1, 0.001)
    trajectory = PoseTrajectory(np.round(grid * 1e9).astype(np.int64), world.detector.matrix(grid), 2_000_000)
    scans = [Scan(m.xyz, round((t0 + 0.01 * i) * 1e9), m.offset_ns.astype(np.int64)) for i, m in enumerate(measured)]
    cloud = accumulate(scans, trajectory, T_BODY_LIDAR, deskew=True, mode="interpolate")
    hit = np.concatenate([m.shape for m in measured])[np.concatenate([np.any(m.xyz != 0, axis=1) for m in measured])]
    return Frame(f"hangar {flight}", cloud, np.isin(hit, np.asarray(scene.body_range["target"])))


def box_of(frame: Frame, pad: float) -> Detection:
    """The box of the target's projected returns widened by ``pad`` pixels, centre sigmas of 1.5 pixels."""
    uv = CAMERA.project(frame.cloud.points[frame.target], T_CAM_LIDAR).uv
    (x0, y0), (x1, y1) = uv.min(axis=0), uv.max(axis=0)
    return Detection(x0 - pad, y0 - pad, x1 + pad, y1 + pad, 1.5, 1.5)


def median_ms(call: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``call`` in milliseconds (after one untimed call)."""
    call()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def time_vekf(repeats: int) -> None:
    """Prediction (static and constant-velocity) and update of the filter alone."""
    v, w = np.array([0.5, 0.1, 0.0]), np.array([0.0, 0.02, 0.3])
    for motion in ("static", "constant_velocity"):
        f = VEKF(VEKFConfig(motion=motion))
        f.update(0, np.array([3.0, 0.2, 0.1]), 0.01 * np.eye(3))
        clock = iter(range(10_000_000, 10_000_000 * (repeats + 5), 10_000_000))

        def step(f: VEKF = f, clock: Iterator[int] = clock) -> None:
            f.predict(next(clock), v, w)

        print(f"vEKF predict ({motion}): {median_ms(step, repeats):.4f} ms")
    f = VEKF()
    f.update(0, np.array([3.0, 0.2, 0.1]), 0.01 * np.eye(3))
    z, R = np.array([3.01, 0.2, 0.1]), 0.01 * np.eye(3)
    print(f"vEKF update (static): {median_ms(lambda: f.update(0, z, R), repeats):.4f} ms")


def time_frame(frame: Frame, pad: float, repeats: int) -> None:
    """Algorithm 1 on one frame and box, step by step, and the whole per-frame update."""
    det, cfg, pts = box_of(frame, pad), ObservationConfig(), frame.cloud.points
    obs = observe(pts, det, CAMERA, T_CAM_LIDAR, cfg)
    assert isinstance(obs, Observation), obs
    error = np.linalg.norm(obs.position - pts[frame.target].mean(axis=0))
    print(f"\n{frame.name}, box +{pad:g} px: {len(pts)} points, {obs.box_points} in the box, {obs.cluster_points} "
          f"in the target cluster ({frame.target.sum()} target returns; error to their centroid {100 * error:.1f} cm)")
    proj = CAMERA.project(pts, T_CAM_LIDAR)
    idx = observation.box_indices(pts, det, CAMERA, T_CAM_LIDAR)
    box_c = pts[idx].astype(np.float64) @ T_CAM_LIDAR[:3, :3].T + T_CAM_LIDAR[:3, 3]
    f = VEKF()
    f.update(frame.cloud.stamp_ns, obs.position, obs.covariance)

    def per_frame() -> None:
        o = observe(pts, det, CAMERA, T_CAM_LIDAR, cfg)
        assert isinstance(o, Observation)
        f.update(frame.cloud.stamp_ns, o.position, o.covariance)

    rows = {
        "Projection_Filter": lambda: observation.box_indices(pts, det, CAMERA, T_CAM_LIDAR),
        "VoxelGrid + DBSCAN per slice + mean": lambda: observation._find_target(pts, idx, T_CAM_LIDAR, cfg),
        "Algorithm 1 (observe)": lambda: observe(pts, det, CAMERA, T_CAM_LIDAR, cfg),
        "Algorithm 1, projection given": lambda: observe(pts, det, CAMERA, T_CAM_LIDAR, cfg, projection=proj),
        "update = Algorithm 1 + vEKF update": per_frame,
        "(reference) project the whole cloud": lambda: CAMERA.project(pts, T_CAM_LIDAR),
    }
    for name, call in rows.items():
        print(f"  {name:38s} {median_ms(call, repeats):.3f} ms")
    time_sklearn(box_c, cfg, repeats)


def time_sklearn(box_c: np.ndarray, cfg: ObservationConfig, repeats: int) -> None:
    """One scikit-learn DBSCAN fit of the most populated depth slice (where scikit-learn is installed)."""
    try:
        from sklearn.cluster import DBSCAN
    except ImportError:
        print("  (scikit-learn not installed: no reference DBSCAN timing)")
        return
    cells = np.floor(box_c / cfg.voxel_size_m).astype(np.int64)
    depths, counts = np.unique(cells[:, 2], return_counts=True)
    plane = np.unique(cells[cells[:, 2] == depths[np.argmax(counts)]][:, :2], axis=0)
    db = DBSCAN(eps=cfg.dbscan_eps, min_samples=cfg.dbscan_min_samples)
    ms = median_ms(lambda: db.fit(plane), max(5, repeats // 10))
    print(f"  (reference) scikit-learn DBSCAN, one slice of {len(plane)} voxels: {ms:.3f} ms "
          f"x {len(depths)} slices in this box")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    time_vekf(args.repeats * 10)
    for flight in ("circle", "hover"):
        frame = simulated_frame(flight)
        for pad in (4.0, 15.0, 40.0):
            time_frame(frame, pad, args.repeats)


if __name__ == "__main__":
    main()
