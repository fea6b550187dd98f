"""Synchronising scans, poses and camera frames (no I/O): buffers, waiting frames, trimming."""

from __future__ import annotations

import numpy as np

from fusion_data.dataset.sync import NS, SCAN_MARGIN, FrameSync, Stamped
from fusion_data.preprocess.accumulate import Scan

MS = 1_000_000


def _scan(stamp: int) -> Scan:
    return Scan(np.zeros((1, 3), np.float32), stamp)


def test_stamped_items_stay_sorted_and_refuse_a_repeated_stamp():
    s: Stamped[str] = Stamped()
    for stamp, item in ((30, "c"), (10, "a"), (20, "b")):
        assert s.insert(stamp, item)
    assert not s.insert(20, "again")
    assert s.stamps == [10, 20, 30] and s.items == ["a", "b", "c"]
    assert s.count_until(20) == 2 and s.count_until(5) == 0
    s.drop_before(25)  # keeps the last one before 25 (a lookup may need it)
    assert s.items == ["b", "c"]
    s.keep_last(1)
    assert s.items == ["c"]


def test_a_frame_waits_for_the_window_then_comes_out_in_order():
    sync: FrameSync[str] = FrameSync(k=2, hold_ns=500 * MS, tolerance_ns=100 * MS)
    sync.add_frame(0, "first")
    sync.add_frame(100 * MS, "second")
    assert sync.ready(499 * MS) == []
    assert sync.ready(500 * MS) == ["first"]
    assert sync.drain() == ["second"] and sync.drain() == []


def test_scans_before_a_frame_are_the_newest_k():
    sync: FrameSync[str] = FrameSync(k=3, hold_ns=0, tolerance_ns=0)
    for t in (40, 10, 30, 20, 50):
        assert sync.add_scan(_scan(t))
    assert not sync.add_scan(_scan(30))
    assert [s.stamp_ns for s in sync.scans_before(45)] == [20, 30, 40]
    assert [s.stamp_ns for s in sync.scans_before(15)] == [10]


def test_tracks_exist_once_poses_arrive():
    sync: FrameSync[str] = FrameSync(k=1, hold_ns=0, tolerance_ns=100 * MS)
    assert sync.pose_track("p") is None and sync.target_track("t") is None
    sync.add_pose(0, np.eye(4))
    sync.add_pose(10 * MS, np.eye(4))
    sync.add_target(5 * MS, np.eye(4))
    track = sync.pose_track("p")
    assert track is not None and track.at(5 * MS)[0].shape == (4, 4)
    assert sync.target_track("t") is not None


def test_trimming_bounds_the_buffers():
    sync: FrameSync[str] = FrameSync(k=2, hold_ns=0, tolerance_ns=100 * MS)
    for i in range(2 * SCAN_MARGIN):
        sync.add_scan(_scan(i * 10 * MS))
        sync.add_pose(i * 10 * MS, np.eye(4))
        sync.trim()
    assert len(sync.scans) == 2 + SCAN_MARGIN
    oldest = sync.scans.stamps[0]
    # poses reach back to the tolerance and one second before the oldest scan, plus the one pose before that
    assert sync.poses.stamps[1] >= oldest - 100 * MS - NS > sync.poses.stamps[0]
