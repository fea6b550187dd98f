"""Synchronising a recording's streams: scans, poses and camera frames in, frames ready to build out. No I/O.

A recording is read once in log-time order. LiDAR scans and poses go into
small stamp-sorted buffers; a camera frame waits ``hold_ns`` of log time for
late scans and poses, then is handed out. After each message the buffers are
trimmed to the newest scans a waiting frame can still need (k, plus those
that arrive while it waits) and the poses those scans need, so memory stays
bounded whatever the recording's length.
"""

from __future__ import annotations

import bisect
from collections import deque
from typing import Generic, TypeVar

import numpy as np

from fusion_data.preprocess.accumulate import Scan
from fusion_data.preprocess.trajectory import PoseTrajectory

NS = 1_000_000_000
#: scans kept beyond k: those arriving while the oldest frame waits (a 500 ms window at 100 Hz is 50)
SCAN_MARGIN = 400

T = TypeVar("T")
F = TypeVar("F")


class Stamped(Generic[T]):
    """Items kept sorted by stamp, with the stamps in a parallel list for bisection; duplicates refused."""

    def __init__(self) -> None:
        self.stamps: list[int] = []
        self.items: list[T] = []

    def __len__(self) -> int:
        return len(self.stamps)

    def insert(self, stamp: int, item: T) -> bool:
        """Add ``item`` at ``stamp``; False (and nothing added) when that stamp is taken."""
        i = bisect.bisect_left(self.stamps, stamp)
        if i < len(self.stamps) and self.stamps[i] == stamp:
            return False
        self.stamps.insert(i, stamp)
        self.items.insert(i, item)
        return True

    def count_until(self, t: int) -> int:
        """How many items have stamp <= t."""
        return bisect.bisect_right(self.stamps, t)

    def keep_last(self, n: int) -> None:
        """Drop all but the newest ``n`` items."""
        if len(self.stamps) > n:
            del self.stamps[: len(self.stamps) - n], self.items[: len(self.items) - n]

    def drop_before(self, t: int) -> None:
        """Drop items older than t, keeping the last one before it (a pose lookup may need it)."""
        i = bisect.bisect_left(self.stamps, t) - 1
        if i > 0:
            del self.stamps[:i], self.items[:i]


def trajectory(poses: Stamped[np.ndarray], tolerance_ns: int, source: str) -> PoseTrajectory | None:
    """The buffered poses as a trajectory; None when there are none yet."""
    if not poses:
        return None
    return PoseTrajectory(np.array(poses.stamps, np.int64), np.array(poses.items), tolerance_ns, source=source)


class FrameSync(Generic[F]):
    """The scan and pose buffers of one recording and the camera frames waiting for them.

    ``F`` is whatever the caller keeps for a waiting frame (its raw message):
    frames come out of :meth:`ready` and :meth:`drain` in arrival order.
    """

    def __init__(self, k: int, hold_ns: int, tolerance_ns: int) -> None:
        self.k, self.hold_ns, self.tolerance_ns = k, hold_ns, tolerance_ns
        self.scans: Stamped[Scan] = Stamped()
        self.poses: Stamped[np.ndarray] = Stamped()
        self.targets: Stamped[np.ndarray] = Stamped()
        self.waiting: deque[tuple[int, F]] = deque()

    def add_scan(self, scan: Scan) -> bool:
        """Buffer a scan at its (offset-corrected) stamp; False for a second scan of the same stamp."""
        return self.scans.insert(scan.stamp_ns, scan)

    def add_pose(self, stamp: int, T: np.ndarray) -> None:
        """Buffer a detector pose T_world_body (a repeated stamp keeps the first)."""
        self.poses.insert(stamp, T)

    def add_target(self, stamp: int, T: np.ndarray) -> None:
        """Buffer a target pose T_world_target (automatic labels)."""
        self.targets.insert(stamp, T)

    def add_frame(self, log_ns: int, frame: F) -> None:
        """A camera frame logged at ``log_ns``, to wait for its scans and poses."""
        self.waiting.append((log_ns, frame))

    def ready(self, log_ns: int) -> list[F]:
        """The waiting frames whose wait is over at log time ``log_ns``, oldest first (call :meth:`trim` after
        building them)."""
        out = []
        while self.waiting and log_ns >= self.waiting[0][0] + self.hold_ns:
            out.append(self.waiting.popleft()[1])
        return out

    def drain(self) -> list[F]:
        """Every frame still waiting (the recording has ended)."""
        out = [frame for _, frame in self.waiting]
        self.waiting.clear()
        return out

    def trim(self) -> None:
        """Keep k scans for the oldest waiting frame plus those arriving while it waits, and the poses they need."""
        self.scans.keep_last(self.k + SCAN_MARGIN)
        if len(self.scans):
            for store in (self.poses, self.targets):
                store.drop_before(self.scans.stamps[0] - self.tolerance_ns - NS)

    def scans_before(self, t: int) -> list[Scan]:
        """The newest k scans stamped at or before ``t`` (fewer when fewer have arrived)."""
        n = self.scans.count_until(t)
        return self.scans.items[max(n - self.k, 0) : n]

    def pose_track(self, source: str) -> PoseTrajectory | None:
        """The detector's buffered poses (None before the first)."""
        return trajectory(self.poses, self.tolerance_ns, source)

    def target_track(self, source: str) -> PoseTrajectory | None:
        """The target's buffered poses (automatic labels; None before the first)."""
        return trajectory(self.targets, self.tolerance_ns, source)
