"""Motion-compensated accumulation of LiDAR scans (the paper's eq. 2).

For a camera frame at time t, take the newest scan j at or before t and the
k - 1 scans before it. Scan m was measured from the LiDAR pose
T_world_lidar(m) = T_world_body(t_m) T_body_lidar; the cloud is the union over
m of T_world_lidar(j)^-1 T_world_lidar(m) P_m, in the LiDAR frame of scan j.

The paper compensates only between scans (one pose per scan, its stamp's
closest pose). With ``deskew``, each point is moved with the pose of its own
measurement time (Livox ``offset_time``, PointCloud2 time fields), which
removes the motion inside a scan too.

Invalid points are dropped and counted: NaN or infinite coordinates, and the
(0, 0, 0) points a Livox driver publishes for beams without a return.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fusion_data.compiled import kernel
from fusion_data.errors import InputError
from fusion_data.preprocess.geometry import invert
from fusion_data.preprocess.trajectory import Mode, PoseTrajectory


@dataclass
class Scan:
    """One LiDAR scan: points (N, 3) in the LiDAR frame, its stamp, optional per-point offsets (ns)."""

    points: np.ndarray
    stamp_ns: int
    offsets_ns: np.ndarray | None = None


@dataclass
class Accumulated:
    """An accumulated cloud in the LiDAR frame of its newest scan.

    Attributes:
        points: (M, 3) float32.
        stamp_ns: stamp of the newest scan (the frame the points are in).
        T_world_lidar: pose of that frame.
        scans: how many scans went in.
        dropped: counts of dropped points by reason (``nonfinite``, ``zero``).
    """

    points: np.ndarray
    stamp_ns: int
    T_world_lidar: np.ndarray
    scans: int
    dropped: dict[str, int] = field(default_factory=dict)


def select_scans(stamps_ns: np.ndarray, t_ns: int, k: int) -> np.ndarray:
    """Indices of the k newest scans with stamp <= ``t_ns``, oldest first (fewer at the start)."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    newest = int(np.searchsorted(stamps, t_ns, side="right"))
    return np.arange(max(newest - k, 0), newest)


def accumulate(scans: Sequence[Scan], trajectory: PoseTrajectory, T_body_lidar: np.ndarray, *,
               deskew: bool = False, mode: Mode = "closest") -> Accumulated:
    """Accumulate ``scans`` (oldest first; the last one is the reference) into its LiDAR frame.

    Args:
        scans: the scans to merge, e.g. ``[scans[i] for i in select_scans(...)]``.
        trajectory: T_world_body samples.
        T_body_lidar: 4x4 extrinsic of the LiDAR on the body.
        deskew: move each point with the pose at its own time (needs ``offsets_ns``).
        mode: pose lookup, ``closest`` (the paper) or ``interpolate``.

    Raises:
        InputError: no scans, or ``deskew`` without per-point offsets.
        PoseLookupError: a scan (or point) time has no pose.
    """
    if not scans:
        raise InputError("no LiDAR scans to accumulate")
    T_body_lidar = np.asarray(T_body_lidar, dtype=np.float64)
    stamps = np.array([s.stamp_ns for s in scans], np.int64)
    T_wl = trajectory.at(stamps, mode) @ T_body_lidar  # each scan's LiDAR pose
    T_ref_world = invert(T_wl[-1])
    points = np.concatenate([np.asarray(s.points, dtype=np.float32).reshape(-1, 3) for s in scans])
    sizes = np.array([len(np.asarray(s.points).reshape(-1, 3)) for s in scans], np.int64)
    owner = np.repeat(np.arange(len(scans)), sizes)
    if deskew:
        missing = [s.stamp_ns for s in scans if s.offsets_ns is None]
        if missing:
            raise InputError(f"scan at {missing[0]} ns has no per-point times: cannot deskew")
        for scan, n in zip(scans, sizes, strict=True):
            if len(scan.offsets_ns) != n:  # type: ignore[arg-type]
                raise InputError(f"scan at {scan.stamp_ns} ns: {len(scan.offsets_ns)} per-point times "  # type: ignore[arg-type]
                                 f"for {n} points")
        times = np.repeat(stamps, sizes) + np.concatenate([np.asarray(s.offsets_ns, np.int64) for s in scans])
        usable = np.isfinite(points).all(axis=1) & np.any(points != 0, axis=1)
        T = np.zeros((len(points), 4, 4))
        T[usable] = T_ref_world @ trajectory.at(times[usable], mode) @ T_body_lidar  # each point's own pose
        owner = np.arange(len(points))
    else:
        T = T_ref_world @ T_wl  # scan m -> reference LiDAR frame
    out = np.empty_like(points)
    kept, nonfinite, zero = _transform(points, owner, T, out)
    return Accumulated(out[:kept], int(stamps[-1]), T_wl[-1], len(scans), {"nonfinite": nonfinite, "zero": zero})


@kernel(nogil=True)
def _transform(points, owner, T, out):
    """Move each valid point by the transform of its owner; returns (kept, non-finite, zero) counts."""
    kept = nonfinite = zero = 0
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            nonfinite += 1
            continue
        if x == 0.0 and y == 0.0 and z == 0.0:
            zero += 1
            continue
        M = T[owner[i]]
        out[kept, 0] = M[0, 0] * x + M[0, 1] * y + M[0, 2] * z + M[0, 3]
        out[kept, 1] = M[1, 0] * x + M[1, 1] * y + M[1, 2] * z + M[1, 3]
        out[kept, 2] = M[2, 0] * x + M[2, 1] * y + M[2, 2] * z + M[2, 3]
        kept += 1
    return kept, nonfinite, zero
