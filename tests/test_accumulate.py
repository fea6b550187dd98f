"""preprocess.accumulate (Scan, select_scans, accumulate) on worlds whose answer is known.

A static set of world points is seen from a moving sensor whose poses the
test makes; every scan holds the world points in that scan's LiDAR frame
(computed here with plain numpy), so the accumulated cloud must be the world
points in the newest scan's LiDAR frame. The synthetic Mid-40 world checks
the same end to end: its ground plane is z = 0.
"""

from __future__ import annotations

import numpy as np
import pytest

import fusion_data.synth.lidar as synth_lidar
from fusion_data.errors import InputError
from fusion_data.preprocess.accumulate import Accumulated, Scan, accumulate, select_scans
from fusion_data.preprocess.trajectory import PoseLookupError, PoseTrajectory

MM = 1e-3


# -- helpers written for the test (independent of the library's geometry module) ---------------------

def rot(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def T_of(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def to_frame(T_world_frame: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    """World points expressed in a frame with pose T_world_frame (uses np.linalg.inv on purpose)."""
    Ti = np.linalg.inv(T_world_frame)
    return p_world @ Ti[:3, :3].T + Ti[:3, 3]


def world_points(rng: np.random.Generator) -> np.ndarray:
    """A few hundred static points: a ground plane, a wall and a box, 10-40 m in front of the sensor."""
    ground = np.column_stack([rng.uniform(10, 40, 200), rng.uniform(-10, 10, 200), np.zeros(200)])
    wall = np.column_stack([np.full(120, 35.0), rng.uniform(-8, 8, 120), rng.uniform(0, 6, 120)])
    u = rng.uniform(-1, 1, (90, 3))
    face = rng.integers(0, 3, 90)
    u[np.arange(90), face] = np.sign(u[np.arange(90), face])
    box = np.array([20.0, 3.0, 1.5]) + u * np.array([1.5, 1.0, 1.5])
    return np.concatenate([ground, wall, box])


#: LiDAR on the body: 12 cm forward, 5 cm up, pitched down 8 degrees and yawed 3 degrees.
T_BODY_LIDAR = T_of(rot([0, 0, 1], np.radians(3)) @ rot([0, 1, 0], np.radians(8)), [0.12, -0.02, 0.05])


def body_pose(t_s: float | np.ndarray) -> np.ndarray:
    """Non-trivial motion: 4 m/s along x with some climb, yawing, with a roll/pitch wobble."""
    t = np.atleast_1d(np.asarray(t_s, float))
    out = np.empty((len(t), 4, 4))
    for i, ti in enumerate(t):
        R = rot([0, 0, 1], 0.5 * ti) @ rot([1, 0, 0], 0.1 * np.sin(3 * ti)) @ rot([0, 1, 0], 0.05 * ti)
        out[i] = T_of(R, [-5 + 4.0 * ti, 0.5 * ti, 10 + 0.3 * ti])
    return out


def linear_body_pose(t_s: np.ndarray) -> np.ndarray:
    """Constant velocity and constant yaw rate: what slerp + linear interpolation reproduces exactly."""
    t = np.atleast_1d(np.asarray(t_s, float))
    out = np.empty((len(t), 4, 4))
    for i, ti in enumerate(t):
        out[i] = T_of(rot([0, 0, 1], 0.2 + 0.6 * ti), [2.0 + 5.0 * ti, -1.0 + 1.0 * ti, 8.0 - 0.5 * ti])
    return out


# -- a static world from a moving sensor ---------------------------------------------------------------

def static_world_scans(k: int = 6, seed: int = 0):
    rng = np.random.default_rng(seed)
    pw = world_points(rng)
    stamps = 1_000_000_000 + 50_000_000 * np.arange(k)  # 20 Hz scans
    T_wb = body_pose(stamps / 1e9)
    scans = []
    for j in range(k):
        T_wl = T_wb[j] @ T_BODY_LIDAR
        pick = rng.random(len(pw)) < 0.7  # each scan sees a different subset
        scans.append((Scan(to_frame(T_wl, pw[pick]), int(stamps[j])), pw[pick]))
    # poses at the scan stamps and between them
    t_pose = np.arange(stamps[0] - 100_000_000, stamps[-1] + 100_000_001, 25_000_000)
    traj = PoseTrajectory(t_pose, body_pose(t_pose / 1e9), tolerance_ns=20_000_000)
    return scans, traj, T_wb


def test_static_world_from_moving_sensor() -> None:
    pairs, traj, T_wb = static_world_scans()
    scans = [s for s, _ in pairs]
    acc = accumulate(scans, traj, T_BODY_LIDAR)
    assert isinstance(acc, Accumulated)
    assert acc.points.dtype == np.float32
    assert acc.scans == len(scans) and acc.stamp_ns == scans[-1].stamp_ns
    assert acc.dropped == {"nonfinite": 0, "zero": 0}
    T_wl_ref = T_wb[-1] @ T_BODY_LIDAR
    np.testing.assert_allclose(acc.T_world_lidar, T_wl_ref, atol=1e-12)
    expected = np.concatenate([to_frame(T_wl_ref, pw) for _, pw in pairs])  # in scan order
    assert acc.points.shape == expected.shape
    err = np.linalg.norm(acc.points - expected, axis=1)
    assert err.max() < MM, err.max()
    # interpolation gives the same (the poses are sampled at the scan stamps)
    acc_i = accumulate(scans, traj, T_BODY_LIDAR, mode="interpolate")
    assert np.linalg.norm(acc_i.points - expected, axis=1).max() < MM


def test_static_world_with_the_wrong_extrinsic_does_not_line_up() -> None:
    pairs, traj, T_wb = static_world_scans()
    scans = [s for s, _ in pairs]
    T_wl_ref = T_wb[-1] @ T_BODY_LIDAR
    expected = np.concatenate([to_frame(T_wl_ref, pw) for _, pw in pairs])
    older = np.arange(len(expected)) < len(expected) - len(pairs[-1][1])  # points of the scans before the newest
    # 3 degrees of rotation: centimetres to decimetres at 10-40 m; 7 cm of translation: only the
    # rotation between scans (up to 0.14 rad here) turns it into an error, millimetres
    for dR, dt, at_least in ((rot([1, 1, 0], np.radians(3)), np.zeros(3), 0.02),
                             (np.eye(3), np.array([0.05, -0.03, 0.04]), 3 * MM)):
        wrong = T_BODY_LIDAR @ T_of(dR, dt)
        acc = accumulate(scans, traj, wrong)
        err = np.linalg.norm(acc.points - expected, axis=1)
        # the newest scan is its own frame either way; the older ones are moved wrongly
        assert err[~older].max() < MM
        assert np.median(err[older]) > at_least, np.median(err[older])


def test_single_scan_is_returned_as_is() -> None:
    pairs, traj, _ = static_world_scans(k=3)
    scan = pairs[1][0]
    acc = accumulate([scan], traj, T_BODY_LIDAR)
    np.testing.assert_allclose(acc.points, scan.points.astype(np.float32), atol=1e-5)
    assert acc.scans == 1


# -- deskew ----------------------------------------------------------------------------------------

def skewed_scans(k: int = 4, seed: int = 1):
    """Each point measured at its own time inside a 10 ms scan from a sensor moving at ~5 m/s."""
    rng = np.random.default_rng(seed)
    pw = world_points(rng)
    stamps = 2_000_000_000 + 10_000_000 * np.arange(k)
    scans, expected = [], []
    for j in range(k):
        pick = rng.random(len(pw)) < 0.8
        p = pw[pick]
        offsets = np.sort(rng.integers(0, 10_000_000, len(p)))
        T_wl = linear_body_pose((stamps[j] + offsets) / 1e9) @ T_BODY_LIDAR
        local = np.einsum("nji,nj->ni", T_wl[:, :3, :3], p - T_wl[:, :3, 3])  # R^T (p - t)
        scans.append(Scan(local, int(stamps[j]), offsets.astype(np.uint32)))
        expected.append(p)
    t_pose = np.arange(stamps[0] - 5_000_000, stamps[-1] + 20_000_001, 1_000_000)  # 1 kHz
    traj = PoseTrajectory(t_pose, linear_body_pose(t_pose / 1e9), tolerance_ns=2_000_000)
    T_ref = linear_body_pose(stamps[-1] / 1e9)[0] @ T_BODY_LIDAR
    return scans, traj, to_frame(T_ref, np.concatenate(expected))


def test_deskew_with_interpolated_poses_is_exact() -> None:
    scans, traj, expected = skewed_scans()
    acc = accumulate(scans, traj, T_BODY_LIDAR, deskew=True, mode="interpolate")
    err = np.linalg.norm(acc.points - expected, axis=1)
    assert err.max() < MM, err.max()
    # without deskew the motion inside each scan (up to 10 ms at ~5 m/s) stays in the cloud
    plain = accumulate(scans, traj, T_BODY_LIDAR, deskew=False, mode="interpolate")
    err_plain = np.linalg.norm(plain.points - expected, axis=1)
    assert np.median(err_plain) > 0.01, np.median(err_plain)
    assert err_plain.max() > 0.04, err_plain.max()
    # closest poses at 1 kHz: off by at most half a millisecond of motion, speed plus yaw rate times range
    closest = accumulate(scans, traj, T_BODY_LIDAR, deskew=True, mode="closest")
    err_c = np.linalg.norm(closest.points - expected, axis=1)
    bound = 0.5e-3 * (np.hypot(5.0, 1.0) + 0.5 + 0.6 * np.linalg.norm(expected, axis=1).max())
    assert err_c.max() < bound, (err_c.max(), bound)
    assert np.median(err_c) < np.median(err_plain) / 3


def test_deskew_skips_invalid_points_and_keeps_counts() -> None:
    scans, traj, expected = skewed_scans(k=2)
    s = scans[0]
    pts = s.points.copy()
    pts[[0, 5]] = np.nan
    pts[7] = 0.0
    scans[0] = Scan(pts, s.stamp_ns, s.offsets_ns)
    acc = accumulate(scans, traj, T_BODY_LIDAR, deskew=True, mode="interpolate")
    assert acc.dropped == {"nonfinite": 2, "zero": 1}
    keep = np.ones(len(expected), bool)
    keep[[0, 5, 7]] = False
    assert np.linalg.norm(acc.points - expected[keep], axis=1).max() < MM


def test_deskew_without_offsets_raises() -> None:
    scans, traj, _ = skewed_scans(k=3)
    scans[1] = Scan(scans[1].points, scans[1].stamp_ns, None)
    with pytest.raises(InputError, match=str(scans[1].stamp_ns)):
        accumulate(scans, traj, T_BODY_LIDAR, deskew=True)
    accumulate(scans, traj, T_BODY_LIDAR, deskew=False)  # fine without deskew


def test_deskew_offsets_of_the_wrong_length_raise() -> None:
    scans, traj, _ = skewed_scans(k=2)
    a, b = scans
    # one offset too few in the first scan, one too many in the second: the totals still match
    scans = [Scan(a.points, a.stamp_ns, a.offsets_ns[:-1]),
             Scan(b.points, b.stamp_ns, np.concatenate([b.offsets_ns, b.offsets_ns[-1:]]))]
    with pytest.raises(InputError, match=str(a.stamp_ns)):
        accumulate(scans, traj, T_BODY_LIDAR, deskew=True, mode="interpolate")


def test_point_time_without_a_pose_raises() -> None:
    scans, traj, _ = skewed_scans(k=2)
    s = scans[-1]
    offsets = s.offsets_ns.astype(np.int64)
    offsets[-1] = 500_000_000  # far after the last pose
    scans[-1] = Scan(s.points, s.stamp_ns, offsets)
    with pytest.raises(PoseLookupError):
        accumulate(scans, traj, T_BODY_LIDAR, deskew=True, mode="interpolate")


# -- invalid points ------------------------------------------------------------------------------------

def test_nonfinite_and_zero_points_are_dropped_and_counted() -> None:
    pairs, traj, T_wb = static_world_scans(k=3)
    scans, expected = [], []
    bad = np.array([[np.nan, 1, 2], [np.inf, 0, 0], [1, -np.inf, 3], [0, 0, 0], [0, 0, 0], [0, 0, np.nan]])
    T_ref = T_wb[2] @ T_BODY_LIDAR
    for j, (s, pw) in enumerate(pairs):
        pts = np.concatenate([bad[: 2 * j + 1], s.points, bad[3:4]])  # j-dependent number of bad rows
        scans.append(Scan(pts, s.stamp_ns))
        expected.append(to_frame(T_ref, pw))
    acc = accumulate(scans, traj, T_BODY_LIDAR)
    # scan 0: 1 NaN + 1 zero; scan 1: NaN, inf, -inf + 1 zero; scan 2: those three + 2 zeros + 1 zero
    n_nonfinite = sum(np.sum(~np.isfinite(s.points).all(axis=1)) for s in scans)
    n_zero = sum(np.sum((s.points == 0).all(axis=1)) for s in scans)
    assert (n_nonfinite, n_zero) == (1 + 3 + 3, 1 + 1 + 3)
    assert acc.dropped == {"nonfinite": n_nonfinite, "zero": n_zero}
    np.testing.assert_allclose(acc.points, np.concatenate(expected), atol=MM)
    # a point with one zero coordinate is a real point
    one_zero = Scan(np.array([[0.0, 0.0, 5.0], [3.0, 0.0, 0.0]]), pairs[0][0].stamp_ns)
    assert len(accumulate([one_zero], traj, T_BODY_LIDAR).points) == 2


def test_no_scans_raises() -> None:
    _, traj, _ = static_world_scans(k=2)
    with pytest.raises(InputError):
        accumulate([], traj, T_BODY_LIDAR)


def test_scan_time_outside_the_trajectory_raises() -> None:
    pairs, traj, _ = static_world_scans(k=2)
    far = Scan(pairs[0][0].points, traj.span_ns[1] + 10**9)
    with pytest.raises(PoseLookupError):
        accumulate([pairs[0][0], far], traj, T_BODY_LIDAR)


# -- select_scans ----------------------------------------------------------------------------------

def test_select_scans() -> None:
    stamps = np.array([100, 200, 300, 400, 500, 600])
    np.testing.assert_array_equal(select_scans(stamps, 450, 3), [1, 2, 3])  # newest 3 with stamp <= t
    np.testing.assert_array_equal(select_scans(stamps, 400, 3), [1, 2, 3])  # a stamp equal to t counts
    np.testing.assert_array_equal(select_scans(stamps, 399, 3), [0, 1, 2])
    np.testing.assert_array_equal(select_scans(stamps, 250, 4), [0, 1])  # fewer at the start
    np.testing.assert_array_equal(select_scans(stamps, 10_000, 2), [4, 5])
    np.testing.assert_array_equal(select_scans(stamps, 10_000, 40), np.arange(6))
    np.testing.assert_array_equal(select_scans(stamps, 100, 1), [0])
    assert len(select_scans(stamps, 99, 3)) == 0  # none before the first
    assert len(select_scans(np.zeros(0, np.int64), 1000, 3)) == 0


# -- the synthetic Mid-40 world, end to end --------------------------------------------------------------

def test_synthetic_mid40_ground_lies_on_z0(monkeypatch: pytest.MonkeyPatch) -> None:
    from fusion_data.preprocess.benchmark import synthetic_input

    hit_shapes: list[np.ndarray] = []
    measure = synth_lidar.Mid40.measure

    def recording_measure(self, t0, n):  # keep the ground truth of what each beam hit
        out = measure(self, t0, n)
        hit_shapes.append(out.shape)
        return out

    monkeypatch.setattr(synth_lidar.Mid40, "measure", recording_measure)
    scans, traj, t_frame, rig = synthetic_input(k=10)
    assert len(hit_shapes) == 10
    T_body_lidar = rig.extrinsics.T_body_lidar.matrix()
    chosen = [scans[i] for i in select_scans(np.array([s.stamp_ns for s in scans]), t_frame, 10)]
    assert len(chosen) == 10
    raw = np.concatenate([s.points for s in chosen]).astype(np.float64)
    shape = np.concatenate(hit_shapes)
    usable = np.isfinite(raw).all(axis=1) & (raw != 0).any(axis=1)
    ground = shape[usable] == 0  # scene shape 0 is the ground plane z = 0
    assert ground.sum() > 1000

    def world_z(acc: Accumulated) -> np.ndarray:
        T = acc.T_world_lidar
        return (acc.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3])[:, 2]

    acc = accumulate(chosen, traj, T_body_lidar)
    assert len(acc.points) == usable.sum()
    assert acc.dropped["zero"] == (~usable).sum() and acc.dropped["nonfinite"] == 0
    z = np.abs(world_z(acc)[ground])
    # without motion compensation: every scan taken as if measured from the newest pose
    T = acc.T_world_lidar
    z_none = np.abs((raw[usable] @ T[:3, :3].T + T[:3, 3])[ground, 2])
    acc_d = accumulate(chosen, traj, T_body_lidar, deskew=True, mode="interpolate")
    z_deskew = np.abs(world_z(acc_d)[ground])
    print(f"median |z| of ground points: compensated {np.median(z) * 100:.2f} cm, deskewed "
          f"{np.median(z_deskew) * 100:.2f} cm, uncompensated {np.median(z_none) * 100:.2f} cm")
    assert np.median(z) < 0.05
    assert np.median(z_deskew) < 0.05
    assert np.median(z) < 0.5 * np.median(z_none)  # the compensation is what puts them on the plane
    assert np.median(z_deskew) <= np.median(z) * 1.05
