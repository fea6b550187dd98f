"""fusion_data.preprocess.geometry against pycolmap, OpenCV and analytic facts.

References: pycolmap.Rotation3d (Eigen quaternions, constructed from x, y, z, w
or from a 3x3 matrix), cv2.Rodrigues (axis-angle to matrix), the closed form
q = (axis sin(theta/2), cos(theta/2)), and np.linalg.inv for rigid inverses.
"""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion_data.preprocess.geometry import (
    invert,
    make_T,
    quat_to_rot,
    rot_to_quat,
    rot_z,
    transform_points,
)

SETTINGS = settings(max_examples=80, deadline=None)
seeds = st.integers(0, 2**32 - 1)


def random_unit_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def axis_angle_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])


def rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return cv2.Rodrigues((axis * angle).reshape(3, 1))[0]


def assert_same_quat(q: np.ndarray, ref: np.ndarray, atol: float = 1e-9) -> None:
    """q equals ref up to the sign ambiguity q ~ -q."""
    q, ref = np.atleast_2d(q), np.atleast_2d(ref)
    err = np.minimum(np.abs(q - ref).max(axis=1), np.abs(q + ref).max(axis=1))
    assert (err <= atol).all(), err.max()


def assert_rotation(R: np.ndarray, atol: float = 1e-12) -> None:
    eye = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, eye, atol=atol)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=atol)


# -- quaternions <-> matrices --------------------------------------------------------------

@SETTINGS
@given(seed=seeds)
def test_quat_to_rot_matches_pycolmap(seed: int) -> None:
    rng = np.random.default_rng(seed)
    q = random_unit_quats(rng, 16)
    R = quat_to_rot(q)
    assert R.shape == (16, 3, 3)
    for qi, Ri in zip(q, R, strict=True):
        ref = pycolmap.Rotation3d(qi).matrix()
        np.testing.assert_allclose(Ri, ref, atol=1e-12)
    assert_rotation(R)


@SETTINGS
@given(seed=seeds)
def test_rot_to_quat_matches_pycolmap(seed: int) -> None:
    rng = np.random.default_rng(seed)
    R = np.array([pycolmap.Rotation3d(qi).matrix() for qi in random_unit_quats(rng, 16)])
    q = rot_to_quat(R)
    assert q.shape == (16, 4)
    assert (q[:, 3] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)
    ref = np.array([pycolmap.Rotation3d(Ri).quat for Ri in R])
    assert_same_quat(q, ref, atol=1e-12)


ANGLES = [0.0, 1e-12, 1e-8, 1e-4, 0.3, np.pi / 2, 2.0, 3.0, np.pi - 1e-4, np.pi - 1e-8, np.pi - 1e-12, np.pi]


@pytest.mark.parametrize("angle", ANGLES)
@settings(max_examples=30, deadline=None)
@given(seed=seeds)
def test_axis_angle_against_rodrigues(angle: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    R_cv = rodrigues(axis, angle)
    q_ref = axis_angle_quat(axis, angle)  # w = cos(angle / 2) >= 0 for angle in [0, pi]

    np.testing.assert_allclose(quat_to_rot(q_ref), R_cv, atol=1e-12)
    q = rot_to_quat(R_cv)
    assert q[3] >= 0
    assert_same_quat(q, q_ref, atol=1e-9)
    if angle < np.pi - 1e-6:
        # away from 180 degrees the sign is fixed by w > 0
        np.testing.assert_allclose(q, q_ref, atol=1e-9)
    np.testing.assert_allclose(quat_to_rot(q), R_cv, atol=1e-12)
    # pycolmap agrees on the matrix too
    np.testing.assert_allclose(pycolmap.Rotation3d(q_ref).matrix(), R_cv, atol=1e-12)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("angle", [np.pi / 2, -np.pi / 2, np.pi, -np.pi, 0.1, -2.5])
def test_coordinate_axes(axis: int, angle: float) -> None:
    e = np.zeros(3)
    e[axis] = 1.0
    R_cv = rodrigues(e, angle)
    # the closed form with the opposite axis for negative angles keeps w >= 0
    q_ref = axis_angle_quat(e * np.sign(angle), abs(angle))
    np.testing.assert_allclose(quat_to_rot(q_ref), R_cv, atol=1e-12)
    q = rot_to_quat(R_cv)
    assert q[3] >= 0
    assert_same_quat(q, q_ref, atol=1e-12)
    # exact 180-degree turns about an axis: the quaternion is +-e
    if abs(abs(angle) - np.pi) < 1e-15:
        expected = np.zeros(4)
        expected[axis] = 1.0
        assert_same_quat(q, expected, atol=1e-12)


def test_rot_z_about_axis_matches_rot_to_quat() -> None:
    for a in np.linspace(-np.pi, np.pi, 37):
        np.testing.assert_allclose(rot_z(a), rodrigues([0, 0, 1], a), atol=1e-12)
        q = rot_to_quat(rot_z(a))
        assert_same_quat(q, [0, 0, np.sin(a / 2), np.cos(a / 2)], atol=1e-12)


@SETTINGS
@given(seed=seeds, scale=st.floats(1e-3, 1e3))
def test_quat_to_rot_normalises(seed: int, scale: float) -> None:
    rng = np.random.default_rng(seed)
    q = random_unit_quats(rng, 8)
    scales = scale * rng.uniform(0.5, 2.0, (8, 1))
    R = quat_to_rot(q * scales)
    assert_rotation(R, atol=1e-12)
    np.testing.assert_allclose(R, quat_to_rot(q), atol=1e-12)
    for qi, Ri in zip(q, R, strict=True):
        np.testing.assert_allclose(Ri, pycolmap.Rotation3d(qi).matrix(), atol=1e-12)
    # -q is the same rotation
    np.testing.assert_allclose(quat_to_rot(-q), R, atol=1e-12)


@SETTINGS
@given(seed=seeds)
def test_round_trips(seed: int) -> None:
    rng = np.random.default_rng(seed)
    q = random_unit_quats(rng, 32)
    q_canon = np.where(q[:, 3:4] < 0, -q, q)
    np.testing.assert_allclose(rot_to_quat(quat_to_rot(q)), q_canon, atol=1e-12)
    R = quat_to_rot(q)
    np.testing.assert_allclose(quat_to_rot(rot_to_quat(R)), R, atol=1e-12)


def test_vectorised_shapes() -> None:
    rng = np.random.default_rng(0)
    q = random_unit_quats(rng, 24).reshape(2, 3, 4, 4)
    R = quat_to_rot(q)
    assert R.shape == (2, 3, 4, 3, 3)
    for idx in np.ndindex(2, 3, 4):
        np.testing.assert_allclose(R[idx], pycolmap.Rotation3d(q[idx]).matrix(), atol=1e-12)
        np.testing.assert_allclose(R[idx], quat_to_rot(q[idx]), atol=0)
    qq = rot_to_quat(R)
    assert qq.shape == (2, 3, 4, 4)
    assert_same_quat(qq.reshape(-1, 4), q.reshape(-1, 4), atol=1e-12)
    assert quat_to_rot(q[0, 0, 0]).shape == (3, 3)
    assert rot_to_quat(R[0, 0, 0]).shape == (4,)
    assert quat_to_rot(q[0, 0, :1]).shape == (1, 3, 3)
    assert rot_to_quat(R[0, 0, :1]).shape == (1, 4)
    # list input
    np.testing.assert_allclose(quat_to_rot([0.0, 0.0, 0.0, 1.0]), np.eye(3))
    np.testing.assert_allclose(rot_to_quat(np.eye(3).tolist()), [0, 0, 0, 1])


# -- transforms ------------------------------------------------------------------------------

def random_rigid(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    n = int(np.prod(shape)) if shape else 1
    R = np.array([pycolmap.Rotation3d(qi).matrix() for qi in random_unit_quats(rng, n)])
    t = rng.uniform(-10, 10, (n, 3))
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1
    return T.reshape((*shape, 4, 4))


def test_rot_z() -> None:
    a = np.linspace(-4, 4, 9)
    R = rot_z(a)
    assert R.shape == (9, 3, 3)
    for ai, Ri in zip(a, R, strict=True):
        np.testing.assert_allclose(Ri, rodrigues([0, 0, 1], ai), atol=1e-12)
    # counter-clockwise seen from +z: x goes to +y after a quarter turn
    np.testing.assert_allclose(rot_z(np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    assert rot_z(0.3).shape == (3, 3)
    assert rot_z(np.zeros((2, 5))).shape == (2, 5, 3, 3)


def test_make_T() -> None:
    rng = np.random.default_rng(1)
    R = quat_to_rot(random_unit_quats(rng, 5))
    t = rng.normal(size=(5, 3))
    T = make_T(R, t)
    assert T.shape == (5, 4, 4)
    for i in range(5):
        ref = np.eye(4)
        ref[:3, :3] = R[i]
        ref[:3, 3] = t[i]
        np.testing.assert_array_equal(T[i], ref)
    # broadcasting: one rotation, many translations, and a single pose
    T2 = make_T(R[0], t)
    assert T2.shape == (5, 4, 4)
    np.testing.assert_array_equal(T2[:, :3, :3], np.broadcast_to(R[0], (5, 3, 3)))
    assert make_T(np.eye(3), [1.0, 2.0, 3.0]).shape == (4, 4)
    np.testing.assert_array_equal(make_T(np.eye(3), [1.0, 2.0, 3.0])[3], [0, 0, 0, 1])


@pytest.mark.parametrize("shape", [(), (7,), (2, 3)])
def test_invert(shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(2)
    T = random_rigid(rng, shape)
    Ti = invert(T)
    assert Ti.shape == T.shape
    eye = np.broadcast_to(np.eye(4), T.shape)
    np.testing.assert_allclose(T @ Ti, eye, atol=1e-12)
    np.testing.assert_allclose(Ti @ T, eye, atol=1e-12)
    np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=1e-12)


def test_transform_points() -> None:
    rng = np.random.default_rng(3)
    T = random_rigid(rng, ())
    p = rng.normal(size=(11, 3))
    homo = np.column_stack([p, np.ones(11)]) @ T.T
    np.testing.assert_allclose(transform_points(T, p), homo[:, :3], atol=1e-12)
    # pycolmap applies the rotation part the same way
    rot = pycolmap.Rotation3d(T[:3, :3])
    np.testing.assert_allclose(transform_points(T, p) - T[:3, 3], rot * p, atol=1e-12)
    # stacked: point i moved by transform i
    Ts = random_rigid(rng, (11,))
    out = transform_points(Ts, p)
    for i in range(11):
        np.testing.assert_allclose(out[i], (Ts[i] @ np.append(p[i], 1.0))[:3], atol=1e-12)
    # invert undoes the transform
    np.testing.assert_allclose(transform_points(invert(T), transform_points(T, p)), p, atol=1e-12)
    np.testing.assert_allclose(transform_points(invert(Ts), out), p, atol=1e-12)
