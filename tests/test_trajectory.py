"""geometry.slerp / interpolate / compose and preprocess.trajectory.PoseTrajectory.

References: pycolmap.Rigid3d.interpolate (Eigen slerp + linear translation),
pycolmap.Rotation3d, closed-form rotations about one axis, and an analytic
trajectory (constant velocity, constant yaw rate) sampled at 10 Hz.
"""

from __future__ import annotations

import re

import cv2
import numpy as np
import pycolmap
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion_data.errors import InputError
from fusion_data.preprocess.geometry import (
    compose,
    interpolate,
    make_T,
    rot_to_quat,
    slerp,
    transform_points,
)
from fusion_data.preprocess.trajectory import PoseLookupError, PoseTrajectory

SETTINGS = settings(max_examples=60, deadline=None)
seeds = st.integers(0, 2**32 - 1)


def axis_angle_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    """(x, y, z, w) of the rotation by ``angle`` about ``axis`` (closed form)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])


def rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return cv2.Rodrigues((axis * angle).reshape(3, 1))[0]


def yaw_matrix(psi: np.ndarray | float) -> np.ndarray:
    psi = np.asarray(psi, float)
    c, s = np.cos(psi), np.sin(psi)
    R = np.zeros((*psi.shape, 3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def same_quat(q: np.ndarray, ref: np.ndarray, atol: float = 1e-12) -> bool:
    q, ref = np.atleast_2d(q), np.atleast_2d(ref)
    err = np.minimum(np.abs(q - ref).max(axis=-1), np.abs(q + ref).max(axis=-1))
    return bool((err <= atol).all())


def random_pose(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return make_T(pycolmap.Rotation3d(q).matrix(), rng.normal(size=3) * 5)


def yaw_angle(R: np.ndarray) -> np.ndarray:
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


# -- slerp ---------------------------------------------------------------------------------------

@SETTINGS
@given(seed=seeds, a=st.floats(0.0, 1.0))
def test_slerp_about_one_axis_is_linear_in_angle(seed: int, a: float) -> None:
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    th0, th1 = rng.uniform(-np.pi, np.pi, 2)
    if abs(th1 - th0) > np.pi - 1e-3:  # keep the short way round unambiguous
        th1 = th0 + np.sign(th1 - th0) * (np.pi - 1e-3) * 0.9
    q = slerp(axis_angle_quat(axis, th0), axis_angle_quat(axis, th1), a)
    ref = axis_angle_quat(axis, th0 + a * (th1 - th0))
    assert same_quat(q, ref, 1e-12)
    np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=1e-15)


def test_slerp_half_angle() -> None:
    axis = np.array([1.0, -2.0, 0.5])
    for angle in (1e-12, 1e-6, 0.3, 1.0, 2.5, 3.1):
        q = slerp(np.array([0.0, 0.0, 0.0, 1.0]), axis_angle_quat(axis, angle), 0.5)
        assert same_quat(q, axis_angle_quat(axis, angle / 2), 1e-12), angle
        np.testing.assert_allclose(slerp(axis_angle_quat(axis, angle), axis_angle_quat(axis, angle), 0.37),
                                   axis_angle_quat(axis, angle), atol=1e-15)


def test_slerp_takes_the_short_way_round() -> None:
    axis = np.array([0.0, 0.0, 1.0])
    q0, q1 = axis_angle_quat(axis, 0.2), axis_angle_quat(axis, 0.8)
    for sign in (1.0, -1.0):  # q and -q are the same rotation
        q = slerp(q0, sign * q1, 0.5)
        assert same_quat(q, axis_angle_quat(axis, 0.5), 1e-12)
    # +170 deg to -170 deg: the short way is through 180 deg, not through 0
    q = slerp(axis_angle_quat(axis, np.radians(170)), axis_angle_quat(axis, np.radians(-170)), 0.5)
    assert same_quat(q, axis_angle_quat(axis, np.pi), 1e-12)


def test_slerp_endpoints_and_stacks() -> None:
    rng = np.random.default_rng(3)
    q0 = rng.normal(size=(7, 4))
    q1 = rng.normal(size=(7, 4))
    q0 /= np.linalg.norm(q0, axis=1, keepdims=True)
    q1 /= np.linalg.norm(q1, axis=1, keepdims=True)
    a = rng.uniform(0, 1, 7)
    out = slerp(q0, q1, a)
    assert out.shape == (7, 4)
    assert same_quat(slerp(q0, q1, np.zeros(7)), q0, 1e-12)
    assert same_quat(slerp(q0, q1, np.ones(7)), q1, 1e-12)
    for i in range(7):  # the stack equals one call per row
        assert same_quat(out[i], slerp(q0[i], q1[i], a[i]), 1e-15)


# -- interpolate, compose ----------------------------------------------------------------------------

def test_interpolate_identity_to_translation_is_linear() -> None:
    t = np.array([3.0, -4.0, 12.0])
    T1 = make_T(np.eye(3), t)
    a = np.linspace(0, 1, 11)
    out = interpolate(np.broadcast_to(np.eye(4), (11, 4, 4)), np.broadcast_to(T1, (11, 4, 4)), a)
    assert out.shape == (11, 4, 4)
    np.testing.assert_allclose(out[:, :3, :3], np.broadcast_to(np.eye(3), (11, 3, 3)), atol=1e-15)
    np.testing.assert_allclose(out[:, :3, 3], a[:, None] * t, atol=1e-14)
    np.testing.assert_array_equal(out[:, 3], np.broadcast_to([0, 0, 0, 1.0], (11, 4)))


@SETTINGS
@given(seed=seeds, a=st.floats(0.0, 1.0))
def test_interpolate_matches_pycolmap(seed: int, a: float) -> None:
    rng = np.random.default_rng(seed)
    T0, T1 = random_pose(rng), random_pose(rng)
    ref = pycolmap.Rigid3d.interpolate(pycolmap.Rigid3d(T0[:3]), pycolmap.Rigid3d(T1[:3]), a).matrix()
    out = interpolate(T0, T1, a)
    np.testing.assert_allclose(out[:3], ref, atol=1e-12)
    np.testing.assert_allclose(interpolate(T0, T1, 0.0), T0, atol=1e-12)
    np.testing.assert_allclose(interpolate(T0, T1, 1.0), T1, atol=1e-12)


def test_interpolate_about_one_axis() -> None:
    axis = np.array([0.3, 0.4, -1.0])
    T0 = make_T(rodrigues(axis, -0.4), [1.0, 2.0, 3.0])
    T1 = make_T(rodrigues(axis, 1.1), [-1.0, 0.0, 5.0])
    out = interpolate(T0, T1, 0.25)
    np.testing.assert_allclose(out[:3, :3], rodrigues(axis, -0.4 + 0.25 * 1.5), atol=1e-12)
    np.testing.assert_allclose(out[:3, 3], [0.5, 1.5, 3.5], atol=1e-14)


@SETTINGS
@given(seed=seeds)
def test_compose_is_associative_and_chains_frames(seed: int) -> None:
    rng = np.random.default_rng(seed)
    A, B, C = (random_pose(rng) for _ in range(3))
    np.testing.assert_allclose(compose(compose(A, B), C), compose(A, compose(B, C)), atol=1e-10)
    np.testing.assert_allclose(compose(A, B, C), compose(A, compose(B, C)), atol=1e-10)
    p = rng.normal(size=(20, 3))
    # compose(T_a_b, T_b_c) maps c -> a: the same as moving c -> b, then b -> a
    np.testing.assert_allclose(transform_points(compose(A, B), p), transform_points(A, transform_points(B, p)),
                               atol=1e-10)
    # against pycolmap's Rigid3d product
    ref = (pycolmap.Rigid3d(A[:3]) * pycolmap.Rigid3d(B[:3])).matrix()
    np.testing.assert_allclose(compose(A, B)[:3], ref, atol=1e-10)
    # stacks broadcast
    stack = np.stack([A, B, C])
    np.testing.assert_allclose(compose(stack, C), np.stack([A @ C, B @ C, C @ C]), atol=1e-12)


# -- PoseTrajectory on an analytic trajectory ----------------------------------------------------------

V = np.array([4.0, -3.0, 0.5])  # m/s, |V| = 5.02
P0 = np.array([10.0, 20.0, 30.0])
YAW0, YAW_RATE = 0.3, 0.8  # rad, rad/s
PERIOD_NS = 100_000_000  # 10 Hz


def analytic_pose(t_ns: np.ndarray) -> np.ndarray:
    t = np.asarray(t_ns, np.float64) / 1e9
    return make_T(yaw_matrix(YAW0 + YAW_RATE * t), P0 + t[..., None] * V)


def analytic_trajectory(n: int = 21, start_ns: int = 1_000_000_000, **kwargs: object) -> PoseTrajectory:
    stamps = start_ns + PERIOD_NS * np.arange(n)
    return PoseTrajectory(stamps, analytic_pose(stamps), **kwargs)  # type: ignore[arg-type]


def test_interpolate_is_exact_on_constant_velocity_and_yaw_rate() -> None:
    traj = analytic_trajectory()
    first, last = traj.span_ns
    t = np.random.default_rng(0).integers(first, last + 1, 500)
    t = np.concatenate([t, [first, last, first + PERIOD_NS, first + PERIOD_NS // 2]])
    T = traj.at(t, "interpolate")
    ref = analytic_pose(t)
    assert T.shape == (len(t), 4, 4)
    np.testing.assert_allclose(T[:, :3, 3], ref[:, :3, 3], atol=1e-9)
    np.testing.assert_allclose(T[:, :3, :3], ref[:, :3, :3], atol=1e-12)
    yaw_err = np.angle(np.exp(1j * (yaw_angle(T[:, :3, :3]) - (YAW0 + YAW_RATE * t / 1e9))))
    assert np.abs(yaw_err).max() < 1e-12


def test_closest_is_off_by_up_to_half_a_period_times_the_speed() -> None:
    traj = analytic_trajectory()
    first, last = traj.span_ns
    t = np.arange(first, last + 1, 1_000_000)  # every ms
    T = traj.at(t, "closest")
    ref = analytic_pose(t)
    # the closest sample is the stamp rounded to the 10 Hz grid
    nearest = first + np.round((t - first) / PERIOD_NS).astype(np.int64) * PERIOD_NS
    off = np.abs(t - nearest)
    assert off.max() == PERIOD_NS // 2
    err = np.linalg.norm(T[:, :3, 3] - ref[:, :3, 3], axis=1)
    speed = np.linalg.norm(V)
    np.testing.assert_allclose(err, off / 1e9 * speed, atol=1e-9)
    assert err.max() == pytest.approx(0.5 * PERIOD_NS / 1e9 * speed, abs=1e-9)  # reached mid-period
    yaw_err = np.abs(np.angle(np.exp(1j * (yaw_angle(T[:, :3, :3]) - (YAW0 + YAW_RATE * t / 1e9)))))
    np.testing.assert_allclose(yaw_err, off / 1e9 * YAW_RATE, atol=1e-9)
    # and on the samples themselves closest is exact
    on = off == 0
    np.testing.assert_allclose(T[on], ref[on], atol=1e-12)


def test_unsorted_input_is_sorted() -> None:
    stamps = 1_000_000_000 + PERIOD_NS * np.arange(15)
    poses = analytic_pose(stamps)
    perm = np.random.default_rng(1).permutation(15)
    traj = PoseTrajectory(stamps[perm], poses[perm])
    np.testing.assert_array_equal(traj.stamps, stamps)
    np.testing.assert_array_equal(traj.T, poses)
    assert traj.span_ns == (int(stamps[0]), int(stamps[-1]))
    assert len(traj) == 15
    t = stamps[3] + 30_000_000
    np.testing.assert_allclose(traj.at(t, "interpolate")[0], analytic_pose(np.array(t)), atol=1e-9)
    np.testing.assert_allclose(traj.at(t, "closest")[0], poses[3])


def test_many_times_at_once_and_scalar_shape() -> None:
    traj = analytic_trajectory()
    t = np.array([1_050_000_000, 1_234_567_890, 2_999_999_999, 1_000_000_000, 1_050_000_000])
    for mode in ("closest", "interpolate"):
        many = traj.at(t, mode)
        assert many.shape == (5, 4, 4)
        for i, ti in enumerate(t):
            one = traj.at(int(ti), mode)
            assert one.shape == (1, 4, 4)
            np.testing.assert_allclose(many[i], one[0], atol=1e-15)
    assert traj.at(np.int64(1_500_000_000)).shape == (1, 4, 4)
    with pytest.raises(ValueError):
        traj.at(t, "nearest")  # type: ignore[arg-type]


def test_closest_picks_the_nearer_sample() -> None:
    traj = analytic_trajectory(n=3)
    s = traj.stamps
    np.testing.assert_array_equal(traj.at(s[0] + PERIOD_NS // 2 - 1)[0], traj.T[0])
    np.testing.assert_array_equal(traj.at(s[0] + PERIOD_NS // 2 + 1)[0], traj.T[1])


def test_from_pose_arrays_uses_ros_quaternion_order() -> None:
    stamps = np.array([0, 100_000_000, 200_000_000])
    yaw = np.array([0.1, 0.9, 2.0])
    pos = np.array([[1.0, 2, 3], [4, 5, 6], [7, 8, 9]])
    q_xyzw = np.stack([np.zeros(3), np.zeros(3), np.sin(yaw / 2), np.cos(yaw / 2)], axis=1)
    traj = PoseTrajectory.from_pose_arrays(stamps, pos, q_xyzw, tolerance_ns=5, source="/mavros/pose")
    np.testing.assert_allclose(traj.T[:, :3, :3], yaw_matrix(yaw), atol=1e-12)
    np.testing.assert_allclose(traj.T[:, :3, 3], pos)
    assert traj.tolerance_ns == 5 and traj.source == "/mavros/pose"
    # a general quaternion: the matrix is pycolmap's for the same (x, y, z, w)
    q = np.array([[0.1, -0.5, 0.3, 0.8]])
    q /= np.linalg.norm(q)
    one = PoseTrajectory.from_pose_arrays(np.array([0]), np.zeros((1, 3)), q)
    np.testing.assert_allclose(one.T[0, :3, :3], pycolmap.Rotation3d(q[0]).matrix(), atol=1e-12)
    assert same_quat(rot_to_quat(one.T[0, :3, :3]), q[0], 1e-12)


# -- errors ------------------------------------------------------------------------------------------

def test_bad_shapes_and_empty_raise_input_error() -> None:
    with pytest.raises(InputError, match="src"):
        PoseTrajectory(np.arange(3), np.zeros((2, 4, 4)), source="src")
    with pytest.raises(InputError, match="no poses"):
        PoseTrajectory(np.zeros(0, np.int64), np.zeros((0, 4, 4)))


@pytest.mark.parametrize("mode", ["closest", "interpolate"])
def test_before_first_and_after_last_beyond_tolerance(mode: str) -> None:
    assert issubclass(PoseLookupError, InputError)
    traj = analytic_trajectory(n=5, tolerance_ns=50_000_000, source="/mavros/local_position/pose")
    first, last = traj.span_ns
    for t, where, near in ((first - 50_000_001, "before the first", [first]),
                           (last + 60_000_000, "after the last", [last - PERIOD_NS, last])):
        with pytest.raises(PoseLookupError) as info:
            traj.at(np.array([first + 1, t, first + 2]), mode)
        msg = str(info.value)
        assert f"t={t}" in msg, msg
        assert where in msg, msg
        assert "/mavros/local_position/pose" in msg
        for s in near:
            assert str(s) in msg, msg
        assert isinstance(info.value, InputError)


def test_closest_accepts_times_just_outside_within_tolerance() -> None:
    traj = analytic_trajectory(n=5, tolerance_ns=50_000_000)
    first, last = traj.span_ns
    T = traj.at(np.array([first - 50_000_000, first - 1, last + 1, last + 50_000_000]), "closest")
    np.testing.assert_array_equal(T[0], traj.T[0])
    np.testing.assert_array_equal(T[1], traj.T[0])
    np.testing.assert_array_equal(T[2], traj.T[-1])
    np.testing.assert_array_equal(T[3], traj.T[-1])


def test_interpolate_rejects_any_time_outside_the_span() -> None:
    traj = analytic_trajectory(n=5, tolerance_ns=50_000_000)
    first, last = traj.span_ns
    traj.at(np.array([first, last]), "interpolate")  # the ends themselves are fine
    for t in (first - 1, last + 1):
        with pytest.raises(PoseLookupError, match=f"t={t} "):
            traj.at(t, "interpolate")


@pytest.mark.parametrize("mode", ["closest", "interpolate"])
def test_gap_in_the_samples_raises(mode: str) -> None:
    # 10 Hz with a 0.5 s hole between 1.2 s and 1.7 s; tolerance 0.1 s
    stamps = np.concatenate([1_000_000_000 + PERIOD_NS * np.arange(3), 1_700_000_000 + PERIOD_NS * np.arange(3)])
    traj = PoseTrajectory(stamps, analytic_pose(stamps), tolerance_ns=100_000_000, source="odom")
    t = 1_450_000_000  # 0.25 s from both neighbours
    with pytest.raises(PoseLookupError) as info:
        traj.at(np.array([1_000_000_000, t]), mode)
    msg = str(info.value)
    assert f"t={t}" in msg and "odom" in msg
    assert "1200000000" in msg and "1700000000" in msg, msg  # the samples around the hole
    assert re.search(r"100 ms", msg), msg
    # inside the hole but within the tolerance of its edges: fine
    traj.at(np.array([1_290_000_000, 1_610_000_000]), mode)
