"""A pose trajectory: timestamped T_world_body samples, looked up at many times at once.

The paper syncs each LiDAR scan to its *closest* pose sample (mode
``closest``); ``interpolate`` blends the two samples around each time
(linear translation, slerp rotation), which removes the error of up to half a
pose period times the speed. A time outside the recorded samples, or one
whose nearest sample is further than ``tolerance_ns`` away (a gap in the pose
stream), is an error that names the time and the samples around it.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from fusion_data.errors import InputError
from fusion_data.preprocess.geometry import make_T, quat_to_rot, rot_to_quat, slerp

Mode = Literal["closest", "interpolate"]


class PoseLookupError(InputError):
    """A time has no pose: outside the trajectory, or too far from any sample."""


class PoseTrajectory:
    """Poses ``T_world_body`` at increasing integer-nanosecond ``stamps``.

    Args:
        stamps_ns: (N,) sample times; sorted here if they are not.
        T: (N, 4, 4) poses.
        tolerance_ns: largest distance from a requested time to its nearest
            sample (the default, 0.1 s, passes a 10 Hz pose stream).
        source: what the poses came from (a topic), for error messages.

    Raises:
        InputError: fewer than one sample, or shapes that do not match.
    """

    def __init__(self, stamps_ns: np.ndarray, T: np.ndarray, tolerance_ns: int = 100_000_000,
                 source: str = "poses") -> None:
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        T = np.asarray(T, dtype=np.float64)
        if stamps.ndim != 1 or T.shape != (len(stamps), 4, 4):
            raise InputError(f"{source}: expected N stamps and N 4x4 poses, got {stamps.shape} and {T.shape}")
        if len(stamps) == 0:
            raise InputError(f"{source}: no poses")
        order = np.argsort(stamps, kind="stable")
        self.stamps = stamps[order]
        self.T = T[order]
        self._q = rot_to_quat(self.T[:, :3, :3])  # for interpolation, converted once
        self.tolerance_ns = int(tolerance_ns)
        self.source = source

    @classmethod
    def from_pose_arrays(cls, stamps_ns: np.ndarray, positions: np.ndarray, quaternions_xyzw: np.ndarray,
                         **kwargs: object) -> PoseTrajectory:
        """From positions (N, 3) and ROS quaternions (N, 4) in (x, y, z, w) order."""
        return cls(stamps_ns, make_T(quat_to_rot(quaternions_xyzw), positions), **kwargs)  # type: ignore[arg-type]

    def __len__(self) -> int:
        return len(self.stamps)

    @property
    def span_ns(self) -> tuple[int, int]:
        """First and last sample time."""
        return int(self.stamps[0]), int(self.stamps[-1])

    def at(self, t_ns: np.ndarray | int, mode: Mode = "closest") -> np.ndarray:
        """Poses (M, 4, 4) at times ``t_ns`` (M,) (a scalar gives (1, 4, 4)).

        Raises:
            PoseLookupError: a time lies outside the samples or further than the
                tolerance from the nearest one.
        """
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        if mode not in ("closest", "interpolate"):
            raise ValueError(f"unknown mode {mode!r}")
        n = len(self.stamps)
        hi = np.clip(np.searchsorted(self.stamps, t, side="left"), 0, n - 1)  # first sample >= t
        lo = np.clip(hi - 1, 0, n - 1)
        d_lo = np.abs(t - self.stamps[lo])
        d_hi = np.abs(self.stamps[hi] - t)
        nearest = np.where(d_lo <= d_hi, lo, hi)
        gap = np.minimum(d_lo, d_hi)
        outside = (t < self.stamps[0]) | (t > self.stamps[-1])
        bad = gap > self.tolerance_ns
        if mode != "closest":
            bad |= outside
        if bad.any():
            self._raise(t[np.argmax(bad)], mode)
        if mode == "closest":
            return self.T[nearest]
        exact = self.stamps[hi] == t
        span = np.where(exact, 1, self.stamps[hi] - self.stamps[lo])
        a = np.where(exact, 1.0, (t - self.stamps[lo]) / span)
        q = slerp(self._q[lo], self._q[hi], a)
        p = self.T[lo, :3, 3] + a[:, None] * (self.T[hi, :3, 3] - self.T[lo, :3, 3])
        return make_T(quat_to_rot(q), p)

    def _raise(self, t: int, mode: str) -> None:
        first, last = self.span_ns
        i = int(np.clip(np.searchsorted(self.stamps, t), 0, len(self.stamps) - 1))
        around = self.stamps[max(i - 1, 0) : i + 1]
        near = ", ".join(f"{int(s)} ({(int(s) - t) / 1e9:+.3f} s)" for s in around)
        if t < first or t > last:
            where = "before the first" if t < first else "after the last"
            raise PoseLookupError(
                f"{self.source}: no pose at t={t} ns ({mode}): {where} sample (poses span {first}..{last} ns; "
                f"nearest: {near})"
            )
        raise PoseLookupError(
            f"{self.source}: no pose at t={t} ns ({mode}): the nearest samples are further than "
            f"{self.tolerance_ns / 1e6:g} ms (nearest: {near})"
        )


class FixedPose(PoseTrajectory):
    """The pose of a rig that stands still: the identity at every time (a build without a pose topic).

    Scans accumulated with it are not motion-compensated, which is right for
    a fixed rig and for k = 1, and wrong for a moving one.
    """

    def __init__(self) -> None:
        super().__init__(np.zeros(1, np.int64), np.eye(4)[None], source="fixed rig")

    def at(self, t_ns: np.ndarray | int, mode: Mode = "closest") -> np.ndarray:
        """The identity (M, 4, 4) for each of the times (M,)."""
        n = np.atleast_1d(np.asarray(t_ns)).shape[0]
        return np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
