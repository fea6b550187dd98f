"""Rigid-body geometry on numpy arrays, vectorised over many poses: SE(3), quaternions, interpolation.

Conventions: ``T_a_b`` is a 4x4 matrix mapping points from frame b into
frame a; points are (N, 3) rows; quaternions are in ROS's (x, y, z, w) order.
Every function accepts a single pose or a stack (..., 4, 4).
"""

from __future__ import annotations

import numpy as np


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) in (x, y, z, w) order.

    The quaternion is normalised first, so a slightly denormalised one from a
    recording still gives a proper rotation.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    R = np.empty((*q.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (yy + zz)
    R[..., 0, 1] = 2 * (xy - wz)
    R[..., 0, 2] = 2 * (xz + wy)
    R[..., 1, 0] = 2 * (xy + wz)
    R[..., 1, 1] = 1 - 2 * (xx + zz)
    R[..., 1, 2] = 2 * (yz - wx)
    R[..., 2, 0] = 2 * (xz - wy)
    R[..., 2, 1] = 2 * (yz + wx)
    R[..., 2, 2] = 1 - 2 * (xx + yy)
    return R


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) in (x, y, z, w) order with w >= 0 from rotations (..., 3, 3).

    Uses the branch on the largest diagonal term (Shepperd's method), which is
    accurate for every rotation including 180-degree turns.
    """
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((m.shape[0], 4))
    # case w largest
    s = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2
    i = k == 0
    q[i, 3] = 0.25 * s[i]
    q[i, 0] = (m[i, 2, 1] - m[i, 1, 2]) / s[i]
    q[i, 1] = (m[i, 0, 2] - m[i, 2, 0]) / s[i]
    q[i, 2] = (m[i, 1, 0] - m[i, 0, 1]) / s[i]
    # case x largest
    s = np.sqrt(np.maximum(1.0 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2], 1e-300)) * 2
    i = k == 1
    q[i, 3] = (m[i, 2, 1] - m[i, 1, 2]) / s[i]
    q[i, 0] = 0.25 * s[i]
    q[i, 1] = (m[i, 0, 1] + m[i, 1, 0]) / s[i]
    q[i, 2] = (m[i, 0, 2] + m[i, 2, 0]) / s[i]
    # case y largest
    s = np.sqrt(np.maximum(1.0 + m[:, 1, 1] - m[:, 0, 0] - m[:, 2, 2], 1e-300)) * 2
    i = k == 2
    q[i, 3] = (m[i, 0, 2] - m[i, 2, 0]) / s[i]
    q[i, 0] = (m[i, 0, 1] + m[i, 1, 0]) / s[i]
    q[i, 1] = 0.25 * s[i]
    q[i, 2] = (m[i, 1, 2] + m[i, 2, 1]) / s[i]
    # case z largest
    s = np.sqrt(np.maximum(1.0 + m[:, 2, 2] - m[:, 0, 0] - m[:, 1, 1], 1e-300)) * 2
    i = k == 3
    q[i, 3] = (m[i, 1, 0] - m[i, 0, 1]) / s[i]
    q[i, 0] = (m[i, 0, 2] + m[i, 2, 0]) / s[i]
    q[i, 1] = (m[i, 1, 2] + m[i, 2, 1]) / s[i]
    q[i, 2] = 0.25 * s[i]
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape((*R.shape[:-2], 4))


def rot_z(angle: np.ndarray | float) -> np.ndarray:
    """Rotations (..., 3, 3) about z by ``angle`` radians (counter-clockwise seen from +z)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((*a.shape, 3, 3))
    R[..., 0, 0] = c
    R[..., 0, 1] = -s
    R[..., 1, 0] = s
    R[..., 1, 1] = c
    R[..., 2, 2] = 1.0
    return R


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous transforms (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros((*shape, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4): ``T_b_a`` from ``T_a_b``, without a general inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``T_a_b`` (4, 4) to points (N, 3) in frame b; returns (N, 3) in frame a.

    With a stack of transforms (N, 4, 4), point i is moved by transform i.
    """
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    if T.ndim == 2:
        return p @ T[:3, :3].T + T[:3, 3]
    return np.einsum("nij,nj->ni", T[:, :3, :3], p) + T[:, :3, 3]


def compose(*transforms: np.ndarray) -> np.ndarray:
    """Product of transforms left to right: ``compose(T_a_b, T_b_c) = T_a_c`` (stacks broadcast)."""
    out = np.asarray(transforms[0], dtype=np.float64)
    for T in transforms[1:]:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (x, y, z, w), (..., 4), at fractions ``a`` (...).

    Takes the short way round (q and -q are the same rotation) and falls back
    to normalised linear interpolation where the two are nearly equal, where
    slerp's formula loses precision.
    """
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    a = np.asarray(a, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-9
    safe = np.where(near, 1.0, sin)
    w0 = np.where(near, 1.0 - a, np.sin((1.0 - a) * theta) / safe)
    w1 = np.where(near, a, np.sin(a * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate(T0: np.ndarray, T1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Poses between ``T0`` and ``T1`` (..., 4, 4) at fractions ``a``: linear translation, slerp rotation."""
    T0 = np.asarray(T0, dtype=np.float64)
    T1 = np.asarray(T1, dtype=np.float64)
    a = np.asarray(a, dtype=np.float64)
    q = slerp(rot_to_quat(T0[..., :3, :3]), rot_to_quat(T1[..., :3, :3]), a)
    t = T0[..., :3, 3] + a[..., None] * (T1[..., :3, 3] - T0[..., :3, 3])
    return make_T(quat_to_rot(q), t)
