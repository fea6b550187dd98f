"""The observation function h of the paper (Algorithm 1, eq. 10-13): a detection box and the LiDAR cloud give
the target's 3D position and its covariance.

Given the accumulated cloud ``L I(k)^j`` (the LiDAR frame of the newest scan j, as
:class:`fusion_data.preprocess.accumulate.Accumulated` holds it) and a Gaussian YOLO detection:

1. *Projection_Filter*: the points whose projection (eq. 3, through ``CameraModel`` with its lens) falls in
   the box and in front of the camera. The cloud is first culled without a division (the box's rays bound a
   pyramid in the camera frame), then only the survivors are projected exactly (with a lens; without one
   the cull is that test): 0.2-0.25 ms for 40,000 points where projecting them all takes 0.55 ms. A
   projection the caller already made for the frame (the XYZ image projects the same cloud) may be passed
   instead.
2. *VoxelGrid_Filter*: the box's points fall into cubic voxels of ``voxel_size_m`` in the camera frame: Col
   along x (image right), Row along y (image down), Dep along z (the optical axis). The Row x Col x Dep grid
   ``VG`` is held sparsely (the occupied voxels, sorted by depth, row, column), because the frustum of a box
   seen against a far background spans millions of voxels and only a few hundred hold points.
3. For each depth slice d = 1 .. Dep, nearest first: DBSCAN on that slice's Row x Col plane with one voxel
   as the unit (:func:`grid_dbscan`).
4. The first *isolated* cluster with more than ``epsilon`` points is the target ``L I_obj``, its average
   the position ``S p_o^j`` (S = L: the position is in the cloud's LiDAR frame; ``T_cam_lidar`` moves it
   into the camera).
5. Step 12, the detection delay: ``(S p_o, 1) = T_S_Sj (S p_o^j, 1)`` with ``T_S_Sj = (W_S T)^-1 W_S T^j``,
   the sensor's motion from the cloud's time j to the time of the detection (:func:`delay_correction`).

Gaps in the paper, and how they are filled (each a documented choice, not the authors' code):

- *isolated* is not defined. Here a cluster is grown through the occupied voxels of the neighbouring depth
  slices (one slice deeper or shallower, within ``dbscan_eps`` on the plane; a 3D flood fill), and it is
  isolated when the grown object fits in ``max_object_size_m`` along each axis. The ground in the lower part
  of a box and a wall behind the target run on over many slices or across the whole frustum and are not
  isolated; a hovering UAV with free space around it is. The grown object is the target's point set (the
  average and the count of step 4 are over it), so a target whose returns straddle two slices is not cut
  in half: averaging one slice would bias the position towards the sensor.
- Algorithm 1's loop has no ``break``, so read literally it keeps the *last* qualifying cluster; the text
  says "the first", which is what this does (nearest slice first; within one slice, the cluster with the
  most points).
- *Average-Position*: the mean of the object's points (``weighting="points"``) or of its voxels' centroids
  (``"voxels"``, each voxel counting once, as averaging a PCL voxel-grid-filtered cloud would).
- eq. 11-13: ``Sigma_1 = diag(sigma_u^2, sigma_v^2)`` from the Gaussian YOLO sigmas of the box centre (in
  image pixels: :func:`pixel_sigmas` converts the network's grid-cell units). h has no derivative in
  (u, v) as written (it averages points); J (eq. 12) is taken as the Jacobian of the back-projection of the
  box centre at the estimate's depth: the 3x2 matrix that moves a point sideways at a fixed camera depth
  by one pixel of image motion, through the camera's own projection (lens included, differentiated
  numerically). ``Sigma_2`` is the covariance of the object's points plus ``cloud_sigma_floor_m^2`` I: the
  LiDAR sees the target's front surface, so the centroid of its returns is off the target's centre by up
  to the spread of those returns (the range spread); the floor is the Mid-40's 2 cm range noise. The w, h
  sigmas of the box do not enter (eq. 11 has none).
- The paper gives no values for the voxel size, epsilon or DBSCAN's parameters; the defaults of
  :class:`ObservationConfig` say why each was chosen.

DBSCAN: scikit-learn's DBSCAN takes 1.3 ms per fit of a depth slice of 23 voxels and 1.9 ms for 270
(``benchmarks/tracking_speed.py``, one core of the 2-core reference CPU; 2.3-4.1 ms unpinned for 20-500
cells), and Algorithm 1 fits once per depth slice: 10 to 86 slices in the benchmark's boxes, 13-130 ms,
against a budget of 1 ms for the whole update. :func:`grid_dbscan` is an exact DBSCAN on integer voxel
coordinates (numba, neighbours by binary search in the sorted voxel keys): steps 2-4 together take
0.1-0.3 ms for boxes of 1,700-6,700 points. The tests check it against scikit-learn's, which is a test-only
dependency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from pydantic import Field

from fusion_data.compiled import kernel
from fusion_data.config import StrictModel
from fusion_data.errors import InputError
from fusion_data.preprocess.camera import CameraModel, Projection

#: Status codes of the clustering kernel, and the reasons they stand for.
_FOUND, _NO_CLUSTER, _TOO_FEW, _NOT_ISOLATED = 0, 1, 2, 3
_REASONS = {
    _NO_CLUSTER: "no DBSCAN cluster in any depth slice of the box",
    _TOO_FEW: "no isolated cluster with more than epsilon points",
    _NOT_ISOLATED: "every cluster with more than epsilon points runs on beyond max_object_size_m",
}
NO_POINTS = "no LiDAR points in the box"


class ObservationConfig(StrictModel):
    """Parameters of Algorithm 1. The paper gives none of their values; the defaults are for a small UAV
    (0.3-0.6 m) at 2-30 m seen by a Mid-40 accumulating k = 40 scans (0.4 s)."""

    voxel_size_m: float = Field(
        0.1, gt=0, description="edge of the cubic voxels (m): a small UAV spans 3-6 voxels, and 40 Mid-40 scans "
        "still put a point in neighbouring voxels of a surface at 30 m")
    epsilon: int = Field(
        10, ge=0, description="the paper's ε: the target cluster must hold more than this many points "
        "(a 0.4 m UAV at 20 m gets about 40 points from 40 Mid-40 scans)")
    dbscan_eps: float = Field(
        1.5, ge=1.0, le=4.0, description="DBSCAN radius in voxels on the Row x Col plane (1: the four side "
        "neighbours, 1.5: the eight around); also the reach of the growth between depth slices")
    dbscan_min_samples: int = Field(
        3, ge=1, description="occupied voxels within dbscan_eps (the voxel itself included) that make a voxel a "
        "core voxel, as scikit-learn's min_samples")
    max_object_size_m: float = Field(
        1.5, gt=0, description="an isolated object fits in this along each axis (a UAV with margin); the ground "
        "and walls do not")
    weighting: Literal["points", "voxels"] = Field(
        "points", description="Average-Position over the object's points, or over its voxels' centroids")
    cloud_sigma_floor_m: float = Field(
        0.02, ge=0, description="standard deviation added on each axis of Sigma_2 (the LiDAR's range noise)")


@dataclass(frozen=True)
class Detection:
    """A detection box in image pixels, OpenCV's convention (integer coordinates are pixel centres, the image
    spans -0.5 .. W - 0.5), and the Gaussian YOLO standard deviations of its centre in pixels (eq. 11).

    ``fusion_train.predict`` gives boxes in edge coordinates (the left image edge at x = 0): build from
    those with :meth:`from_edge_box`.

    Raises:
        InputError: non-finite values, x1 < x0 or y1 < y0, or a negative sigma.
    """

    x0: float
    y0: float
    x1: float
    y1: float
    sigma_u: float
    sigma_v: float

    def __post_init__(self) -> None:
        values = (self.x0, self.y0, self.x1, self.y1, self.sigma_u, self.sigma_v)
        if not all(math.isfinite(v) for v in values):
            raise InputError(f"detection has a non-finite value: {values}")
        if self.x1 < self.x0 or self.y1 < self.y0:
            raise InputError(f"detection box ({self.x0}, {self.y0}, {self.x1}, {self.y1}) has x1 < x0 or y1 < y0")
        if self.sigma_u < 0 or self.sigma_v < 0:
            raise InputError(f"detection sigmas must be >= 0, got ({self.sigma_u}, {self.sigma_v})")

    @classmethod
    def from_edge_box(cls, x0: float, y0: float, x1: float, y1: float, sigma_u: float,
                      sigma_v: float) -> Detection:
        """From a box in edge coordinates (``fusion_train.predict``, COCO): half a pixel less on each axis."""
        return cls(x0 - 0.5, y0 - 0.5, x1 - 0.5, y1 - 0.5, sigma_u, sigma_v)

    @property
    def centre(self) -> tuple[float, float]:
        """(u, v) of the box centre, the paper's (u_yolo, v_yolo)."""
        return 0.5 * (self.x0 + self.x1), 0.5 * (self.y0 + self.y1)


def pixel_sigmas(sigma_x: float, sigma_y: float, stride: float, scale: float = 1.0) -> tuple[float, float]:
    """The box centre's sigmas in image pixels from Gaussian YOLO's (``fusion_train.decode``).

    The network's ``sigma_x, sigma_y`` are standard deviations of the centre's offset in grid cells of the
    head that made the box (``stride`` input pixels per cell: 32, 16 or 8); ``scale`` is the letterbox's
    input pixels per image pixel.
    """
    return sigma_x * stride / scale, sigma_y * stride / scale


@dataclass(frozen=True)
class Observation:
    """Algorithm 1's estimate, in the LiDAR frame of the cloud moved by the delay correction.

    Attributes:
        position: (3,) ``S p_o`` (m).
        covariance: (3, 3) ``Sigma_0`` of eq. 13.
        indices: the target's points, as indices into the cloud given.
        box_points: how many points the Projection_Filter kept.
        depth_m: the target's mean depth along the camera axis.
    """

    position: np.ndarray
    covariance: np.ndarray
    indices: np.ndarray
    box_points: int
    depth_m: float

    @property
    def cluster_points(self) -> int:
        """Points of the target cluster."""
        return len(self.indices)


@dataclass(frozen=True)
class Miss:
    """No estimate: why (``reason``) and how many points the box held."""

    reason: str
    box_points: int


def observe(points: np.ndarray, detection: Detection, camera: CameraModel, T_cam_lidar: np.ndarray,
            config: ObservationConfig | None = None, *, T_S_Sj: np.ndarray | None = None,
            projection: Projection | None = None) -> Observation | Miss:
    """Algorithm 1: the target's position and covariance (eq. 10-13) from the cloud and one detection.

    Args:
        points: (N, 3) the accumulated cloud in the LiDAR frame (``Accumulated.points``, float32 or 64).
        detection: the box and its centre's sigmas.
        camera: the camera the box is in; ``T_cam_lidar`` (4x4) the LiDAR -> camera extrinsic.
        config: parameters (defaults: :class:`ObservationConfig`).
        T_S_Sj: step 12, the 4x4 pose of the sensor frame at the cloud's time j in the sensor frame at the
            detection's time (maps points from Sj into S; :func:`delay_correction`); identity when None.
        projection: ``camera.project(points, T_cam_lidar)`` if the caller has it already.

    Raises:
        InputError: points not of shape (N, 3), or a transform not 4x4.
    """
    cfg = config or ObservationConfig()
    pts = _cloud(points)
    T = _transform(T_cam_lidar, "T_cam_lidar")
    idx = box_indices(pts, detection, camera, T, projection)
    if len(idx) == 0:
        return Miss(NO_POINTS, 0)
    status, member, mean_c, cov_c = _find_target(pts, idx, T, cfg)
    if status != _FOUND:
        return Miss(_REASONS[status], len(idx))
    R = T[:3, :3]
    position = R.T @ (mean_c - T[:3, 3])
    sigma2 = R.T @ cov_c @ R + cfg.cloud_sigma_floor_m ** 2 * np.eye(3)
    J = back_projection_jacobian(camera, T, position)
    covariance = J @ np.diag([detection.sigma_u ** 2, detection.sigma_v ** 2]) @ J.T + sigma2  # eq. 11-13
    obs = Observation(position, covariance, idx[member], len(idx), float(mean_c[2]))
    return obs if T_S_Sj is None else correct(obs, T_S_Sj)


def _cloud(points: np.ndarray) -> np.ndarray:
    """The cloud as a C-contiguous float32/float64 (N, 3) array (no copy when it already is one)."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3), got {pts.shape}")
    if pts.dtype not in (np.float32, np.float64):
        pts = pts.astype(np.float64)
    return np.ascontiguousarray(pts)


def _transform(T: np.ndarray, name: str) -> np.ndarray:
    """A 4x4 float64 transform, or InputError."""
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4) or not np.isfinite(M).all():
        raise InputError(f"{name} must be a finite 4x4 matrix, got shape {M.shape}")
    return M


def delay_correction(T_world_sensor: np.ndarray, T_world_sensor_j: np.ndarray) -> np.ndarray:
    """``T_S_Sj = (W_S T)^-1 W_S T^j`` of step 12: the sensor's pose at the cloud's time j (``Accumulated``'s
    ``T_world_lidar``) in its frame at the detection's time."""
    Tn = _transform(T_world_sensor, "T_world_sensor")
    Tj = _transform(T_world_sensor_j, "T_world_sensor_j")
    R = Tn[:3, :3].T
    out = np.eye(4)
    out[:3, :3] = R @ Tj[:3, :3]
    out[:3, 3] = R @ (Tj[:3, 3] - Tn[:3, 3])
    return out


def correct(obs: Observation, T_S_Sj: np.ndarray) -> Observation:
    """Step 12: the observation moved from the sensor frame at time j into the frame ``T_S_Sj`` maps into
    (the position is moved, the covariance rotated)."""
    T = _transform(T_S_Sj, "T_S_Sj")
    R = T[:3, :3]
    return Observation(R @ obs.position + T[:3, 3], R @ obs.covariance @ R.T, obs.indices, obs.box_points,
                       obs.depth_m)


# -- step 1: Projection_Filter ----------------------------------------------------------------------------


def box_indices(points: np.ndarray, detection: Detection, camera: CameraModel, T_cam_lidar: np.ndarray,
                projection: Projection | None = None) -> np.ndarray:
    """Indices (ascending) of the points in front of the camera whose projection falls in the box."""
    box = np.array([detection.x0, detection.y0, detection.x1, detection.y1])
    if projection is not None:
        if len(projection.uv) != len(points):
            raise InputError(f"projection has {len(projection.uv)} points, the cloud {len(points)}")
        out = np.empty(len(points), np.int64)
        return out[:_in_box(projection.uv, projection.valid, box, out)]
    bounds = _normalised_bounds(camera, box)
    cand = np.empty(len(points), np.int64)
    cand = cand[:_cull(points, np.asarray(T_cam_lidar, np.float64), bounds, cand)]
    if len(cand) == 0 or _lensless(camera):  # without a lens the cull is the projection's test (to rounding)
        return cand
    proj = camera.project(points[cand], T_cam_lidar)
    keep = np.empty(len(cand), np.int64)
    return cand[keep[:_in_box(proj.uv, proj.valid, box, keep)]]


def _lensless(camera: CameraModel) -> bool:
    """A pinhole camera without distortion (a rectified image, as the paper's)."""
    return camera.model != "OPENCV_FISHEYE" and not camera.radial.any() and not camera.tangential.any()


def _normalised_bounds(camera: CameraModel, box: np.ndarray) -> np.ndarray:
    """(x_min, x_max, y_min, y_max) in normalised camera coordinates (x/z, y/z) that contain the box.

    Without distortion they are exact; with a lens the box's outline (32 points a side) is undistorted by
    OpenCV and its bounds widened by 5 %, half a pixel and twice the worst reprojection error of the
    undistortion (OpenCV iterates a fixed number of times); the exact test after projection trims them again.
    """
    x0, y0, x1, y1 = box
    if _lensless(camera):
        return np.array([(x0 - camera.cx) / camera.fx, (x1 - camera.cx) / camera.fx,
                         (y0 - camera.cy) / camera.fy, (y1 - camera.cy) / camera.fy])
    s = np.linspace(0.0, 1.0, 32)
    u = np.concatenate([x0 + s * (x1 - x0), np.full(32, x1), x1 - s * (x1 - x0), np.full(32, x0)])
    v = np.concatenate([np.full(32, y0), y0 + s * (y1 - y0), np.full(32, y1), y1 - s * (y1 - y0)])
    outline = np.stack([u, v], axis=-1)
    undistort = cv2.fisheye.undistortPoints if camera.model == "OPENCV_FISHEYE" else cv2.undistortPoints
    xy = undistort(outline.reshape(-1, 1, 2), camera.K, camera.opencv_distortion).reshape(-1, 2)
    back = camera.project(np.concatenate([xy, np.ones((len(xy), 1))], axis=1))
    error = np.where(back.valid, np.linalg.norm(back.uv - outline, axis=1), np.inf).max()
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    pad = 0.05 * (hi - lo) + (0.5 + 2.0 * min(error, 1e3)) / np.array([camera.fx, camera.fy])
    return np.array([lo[0] - pad[0], hi[0] + pad[0], lo[1] - pad[1], hi[1] + pad[1]])


@kernel(nogil=True)
def _cull(points, T, bounds, out):
    """Points in front of the camera (z > 0) inside the pyramid x_min z <= x <= x_max z, y likewise; writes
    their indices to ``out`` and returns how many. No division, no branch (three times faster on random
    clouds than the same test with early exits)."""
    xmin, xmax, ymin, ymax = bounds[0], bounds[1], bounds[2], bounds[3]
    t00, t01, t02, t03 = T[0, 0], T[0, 1], T[0, 2], T[0, 3]
    t10, t11, t12, t13 = T[1, 0], T[1, 1], T[1, 2], T[1, 3]
    t20, t21, t22, t23 = T[2, 0], T[2, 1], T[2, 2], T[2, 3]
    n = 0
    for i in range(points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        x = t00 * px + t01 * py + t02 * pz + t03
        y = t10 * px + t11 * py + t12 * pz + t13
        z = t20 * px + t21 * py + t22 * pz + t23
        out[n] = i
        n += (z > 0.0) & (x >= xmin * z) & (x <= xmax * z) & (y >= ymin * z) & (y <= ymax * z)
    return n


@kernel(nogil=True)
def _in_box(uv, valid, box, out):
    """Indices of valid projections inside the box (edges included) into ``out``; returns how many."""
    x0, y0, x1, y1 = box[0], box[1], box[2], box[3]
    n = 0
    for i in range(uv.shape[0]):
        u, v = uv[i, 0], uv[i, 1]
        out[n] = i
        n += valid[i] & (u >= x0) & (u <= x1) & (v >= y0) & (v <= y1)
    return n


# -- steps 2-4: VoxelGrid_Filter, DBSCAN per depth slice, the first isolated cluster ------------------------


def _find_target(points: np.ndarray, idx: np.ndarray, T_cam_lidar: np.ndarray,
                 cfg: ObservationConfig) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Steps 2-4 on the box's points ``points[idx]``: (status, member mask over idx, the target's weighted mean
    and covariance in the camera frame)."""
    offsets = _plane_offsets(cfg.dbscan_eps)
    box_cam = _camera_points(points, idx, T_cam_lidar)
    keys, counts, inverse, dims = _voxelise(box_cam, cfg.voxel_size_m, offsets[-1, 0])
    comp = np.full(len(keys), -1, np.int64)
    max_cells = math.floor(cfg.max_object_size_m / cfg.voxel_size_m + 1e-9)
    status, chosen = _first_isolated(keys, counts, dims, offsets, comp, cfg.dbscan_min_samples, cfg.epsilon,
                                     max_cells)
    member = comp[inverse] == chosen
    mean, cov = _weighted_stats(box_cam, member, counts, inverse, cfg.weighting == "voxels")
    return status, member, mean, cov


@kernel(nogil=True)
def _camera_points(points, idx, T):
    """``points[idx]`` moved into the camera frame, float64 (M, 3)."""
    out = np.empty((idx.shape[0], 3))
    for n in range(idx.shape[0]):
        i = idx[n]
        for a in range(3):
            out[n, a] = T[a, 0] * points[i, 0] + T[a, 1] * points[i, 1] + T[a, 2] * points[i, 2] + T[a, 3]
    return out


@kernel(nogil=True)
def _weighted_stats(p, member, counts, inverse, per_voxel):
    """Mean and covariance (normalised by the weights) of the member points, each weighing 1, or 1 over its
    voxel's count (``per_voxel``: the mean of the voxel centroids)."""
    mean = np.zeros(3)
    cov = np.zeros((3, 3))
    total = 0.0
    for i in range(p.shape[0]):
        if member[i]:
            w = 1.0 / counts[inverse[i]] if per_voxel else 1.0
            total += w
            for a in range(3):
                mean[a] += w * p[i, a]
    if total == 0.0:
        return mean, cov
    mean /= total
    for i in range(p.shape[0]):
        if member[i]:
            w = 1.0 / counts[inverse[i]] if per_voxel else 1.0
            for a in range(3):
                for b in range(3):
                    cov[a, b] += w * (p[i, a] - mean[a]) * (p[i, b] - mean[b])
    return mean, cov / total


def _plane_offsets(eps: float) -> np.ndarray:
    """(d_row, half_width) of each row of the in-plane neighbourhood of radius ``eps`` (Euclidean, in cells)."""
    reach = math.floor(eps + 1e-9)
    return np.array([[dr, math.floor(math.sqrt(eps * eps - dr * dr) + 1e-9)]
                     for dr in range(-reach, reach + 1)], np.int64)


@kernel(nogil=True)
def _voxelise(box_cam, voxel, reach):
    """VoxelGrid_Filter: the occupied voxels of camera-frame points as sorted keys of (dep, row, col) with
    dep along z, row along y, col along x; their point counts; each point's voxel; the key's dimensions.
    Depth is padded by one and rows and columns by ``reach`` + 1, so neighbour keys never alias."""
    m = box_cam.shape[0]
    cells = np.empty((m, 3), np.int64)
    for i in range(m):
        for a in range(3):
            cells[i, 2 - a] = np.int64(math.floor(box_cam[i, a] / voxel))
    dims = np.empty(3, np.int64)
    for a in range(3):
        pad = 1 if a == 0 else reach + 1
        lo = cells[:, a].min() - pad
        cells[:, a] -= lo
        dims[a] = cells[:, a].max() + pad + 1
    order = _radix_order(cells, dims)
    keys = np.empty(m, np.int64)
    counts = np.zeros(m, np.int64)
    inverse = np.empty(m, np.int64)
    n = -1
    for i in order:
        key = (cells[i, 0] * dims[1] + cells[i, 1]) * dims[2] + cells[i, 2]
        if n < 0 or key != keys[n]:
            n += 1
            keys[n] = key
        counts[n] += 1
        inverse[i] = n
    return keys[:n + 1], counts[:n + 1], inverse, dims


@kernel(nogil=True)
def _radix_order(cells, dims):
    """The order of the rows of ``cells`` (non-negative, below ``dims``) sorted by (dep, row, col): three
    stable counting sorts, last column first: O(M + dep + row + col), half the time of numba's argsort of the
    keys on a box of 6,600 points."""
    m = cells.shape[0]
    order = np.arange(m)
    out = np.empty(m, np.int64)
    for a in range(2, -1, -1):
        start = np.zeros(dims[a] + 1, np.int64)
        for i in range(m):
            start[cells[i, a] + 1] += 1
        for v in range(dims[a]):
            start[v + 1] += start[v]
        for i in range(m):
            v = cells[order[i], a]
            out[start[v]] = order[i]
            start[v] += 1
        order, out = out, order
    return order


def grid_dbscan(cells: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """Exact DBSCAN of distinct integer 2D cells (n, 2) with Euclidean ``eps`` (in cells, neighbours at
    distance <= eps) and ``min_samples`` (the cell itself counted): labels (n,) in the input's order, -1 for
    noise, clusters numbered in order of their first core cell (row-major). Border cells within eps of
    cores of two clusters go to one of them, as in scikit-learn.

    Raises:
        InputError: cells not (n, 2) integers, or repeated.
    """
    c = np.asarray(cells)
    if c.ndim != 2 or c.shape[1] != 2 or not np.issubdtype(c.dtype, np.integer):
        raise InputError(f"cells must be integers of shape (n, 2), got {c.dtype} {c.shape}")
    if len(c) == 0:
        return np.zeros(0, np.int64)
    offsets = _plane_offsets(eps)
    planar = np.concatenate([c[:, ::-1].astype(np.float64), np.zeros((len(c), 1))], axis=1)  # x = col, y = row
    keys, _, inverse, dims = _voxelise(planar + 0.5, 1.0, offsets[-1, 0])
    if len(keys) != len(c):
        raise InputError("cells must be distinct (one entry per occupied cell)")
    labels = np.full(len(c), -1, np.int64)
    _slice_dbscan(keys, 0, len(c), dims, offsets, min_samples, labels, 0)
    return labels[inverse]


@kernel(nogil=True)
def _plane_cells(offsets):
    """How many cells the in-plane neighbourhood holds (the most neighbours one depth offset can give)."""
    n = 0
    for k in range(offsets.shape[0]):
        n += 2 * offsets[k, 1] + 1
    return n


@kernel(nogil=True)
def _neighbours(keys, i, dd, dims, offsets, buf):
    """Indices of occupied voxels at depth offset ``dd`` from voxel i within the in-plane radius; count."""
    plane = dims[1] * dims[2]
    d, rest = keys[i] // plane, keys[i] % plane
    r, c = rest // dims[2], rest % dims[2]
    n = 0
    for k in range(offsets.shape[0]):
        base = ((d + dd) * dims[1] + r + offsets[k, 0]) * dims[2] + c
        j = np.searchsorted(keys, base - offsets[k, 1])
        while j < keys.shape[0] and keys[j] <= base + offsets[k, 1]:
            buf[n] = j
            n += 1
            j += 1
    return n


@kernel(nogil=True)
def _slice_dbscan(keys, a, b, dims, offsets, min_samples, labels, first_label):
    """DBSCAN of the voxels a..b-1 (one depth slice) into ``labels``; returns the next free label."""
    buf = np.empty(_plane_cells(offsets), np.int64)
    core = np.zeros(b - a, np.bool_)
    for i in range(a, b):
        core[i - a] = _neighbours(keys, i, 0, dims, offsets, buf) >= min_samples
    stack = np.empty(b - a, np.int64)
    label = first_label
    for i in range(a, b):
        if labels[i] != -1 or not core[i - a]:
            continue
        labels[i] = label
        top = 1
        stack[0] = i
        while top:
            top -= 1
            n = _neighbours(keys, stack[top], 0, dims, offsets, buf)
            for m in range(n):
                q = buf[m]
                if labels[q] == -1:
                    labels[q] = label
                    if core[q - a]:
                        stack[top] = q
                        top += 1
        label += 1
    return label


@kernel(nogil=True)
def _grow(keys, counts, dims, offsets, seed, comp, cid, extent):
    """3D flood fill from voxel ``seed`` through occupied voxels (depth +-1, in-plane radius), marking
    ``comp`` with ``cid``; returns the points it holds and writes its extent in voxels (dep, row, col)."""
    buf = np.empty(_plane_cells(offsets), np.int64)
    stack = np.empty(keys.shape[0], np.int64)
    plane = dims[1] * dims[2]
    d0 = d1 = keys[seed] // plane
    r0 = r1 = (keys[seed] // dims[2]) % dims[1]
    c0 = c1 = keys[seed] % dims[2]
    comp[seed] = cid
    stack[0] = seed
    top, points = 1, 0
    while top:
        top -= 1
        i = stack[top]
        points += counts[i]
        d, r, c = keys[i] // plane, (keys[i] // dims[2]) % dims[1], keys[i] % dims[2]
        d0, d1, r0, r1, c0, c1 = min(d0, d), max(d1, d), min(r0, r), max(r1, r), min(c0, c), max(c1, c)
        for dd in range(-1, 2):
            for m in range(_neighbours(keys, i, dd, dims, offsets, buf)):
                q = buf[m]
                if comp[q] == -1:
                    comp[q] = cid
                    stack[top] = q
                    top += 1
    extent[0], extent[1], extent[2] = d1 - d0 + 1, r1 - r0 + 1, c1 - c0 + 1
    return points


@kernel(nogil=True)
def _first_isolated(keys, counts, dims, offsets, comp, min_samples, epsilon, max_cells):
    """Steps 3-7: slices nearest first, DBSCAN in each, each new cluster grown in 3D; the first slice with an
    isolated cluster of more than ``epsilon`` points gives its largest. Returns (status, component id)."""
    plane = dims[1] * dims[2]
    labels = np.full(keys.shape[0], -1, np.int64)
    extent = np.zeros(3, np.int64)
    status, label, cid, a = 1, 0, 0, 0
    while a < keys.shape[0]:
        b = a
        while b < keys.shape[0] and keys[b] // plane == keys[a] // plane:
            b += 1
        end = _slice_dbscan(keys, a, b, dims, offsets, min_samples, labels, label)
        best, best_points = -1, -1
        for i in range(a, b):
            if labels[i] < label or comp[i] != -1:  # noise, or a cluster already grown from an earlier slice
                continue
            points = _grow(keys, counts, dims, offsets, i, comp, cid, extent)
            isolated = extent[0] <= max_cells and extent[1] <= max_cells and extent[2] <= max_cells
            if isolated and points > epsilon:
                if points > best_points:
                    best, best_points = cid, points
            else:
                status = 3 if points > epsilon else max(status, 2)
            cid += 1
        if best >= 0:
            return 0, best
        label, a = end, b
    return status, -1


# -- eq. 12: the Jacobian of the back-projection ---------------------------------------------------------


def back_projection_jacobian(camera: CameraModel, T_cam_lidar: np.ndarray, position: np.ndarray) -> np.ndarray:
    """J of eq. 12 (3x2, LiDAR frame, m per pixel): how the point at ``position`` (LiDAR frame) moves when its
    image moves by one pixel in u or v at a constant camera depth. The projection's 2x3 Jacobian P is
    taken by central differences through the camera's lens; J solves P J = I with no change in depth, so
    its camera-frame rows are the inverse of P's first two columns over a zero row."""
    T = np.asarray(T_cam_lidar, dtype=np.float64)
    p = T[:3, :3] @ position + T[:3, 3]
    h = 1e-6 * max(abs(p[2]), 1.0)
    uv = camera.project(p + h * _PROBES).uv
    P = (uv[:2] - uv[2:]) / (2 * h)  # rows: d(u, v)/dx, d(u, v)/dy
    J_cam = np.zeros((3, 2))
    J_cam[:2] = np.linalg.inv(P.T)
    return T[:3, :3].T @ J_cam


#: Central-difference probes along camera x and y (depth stays).
_PROBES = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
