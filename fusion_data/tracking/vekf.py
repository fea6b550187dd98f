"""The velocity-based EKF of the paper (vEKF, eq. 6-9): the target's position in the sensor frame, predicted
from the detector's own velocity and angular rate, corrected by Algorithm 1.

State: ``x = S p_o``, the target's position in the sensor frame S (the frame of the observations:
:func:`fusion_data.tracking.observation.observe` gives them in the LiDAR frame, so S = L there).

Prediction (eq. 8). The target is static in the world, ``W p_o = W_S R S p_o + W_S p`` (eq. 6), so
differentiating (eq. 7) gives ``d/dt S p_o = -Λ(ω_S) S p_o - v_S``: ω_S and v_S are the sensor frame's
angular and linear velocity with respect to the world, expressed in S. The rig measures the body's
(``velocity``: geometry_msgs/TwistStamped in the body frame; ``imu``: the gyro), and the sensor sits at
``T_body_sensor`` (R_BS, p_BS) on the body, so (rigid-body velocity transport; the paper writes v_S, ω_S
directly and leaves this step out):

    ω_S = R_BS^T ω_B,    v_S = R_BS^T (v_B + ω_B × p_BS).

Eq. 8 is linear in the state, so its "linearisation" is exact: with the twist held over a step dt, the
solution is ``p' = exp(-Λ(ω_S) dt) p - Γ v_S`` with ``Γ = ∫_0^dt exp(-Λ(ω_S) s) ds`` (both closed form,
Rodrigues), and the covariance goes through the same Jacobian ``F = exp(-Λ(ω_S) dt)``. A first-order (Euler)
step ``F = I - Λ(ω_S) dt`` is no rotation: at 1 rad/s of yaw and 100 Hz it stretches the target's range by
0.5 % a second.

Process noise (the paper gives none): the twist's errors as white noise of density ``velocity_noise``
(m/s/√Hz) on v_S and ``rate_noise`` (rad/s/√Hz) on ω_S. The rate error moves the target by ``p × n_ω``, so
``Q = dt (σ_v² I + σ_ω² (|p|² I - p p^T))`` at the propagated p. ``velocity_noise`` also covers a hovering
target's drift.

Update (eq. 9-10): ``z = S p̂_o + n``, n ~ N(0, Σ_0), h the identity on the position, with Algorithm 1's
estimate and Σ_0. The paper fuses every measurement ("rather than blindly trusting them"); here a
Mahalanobis gate rejects an innovation whose ``y^T S^-1 y`` exceeds ``gate_chi2`` (default 16.27, the 99.9 %
point of χ² with 3 degrees of freedom), and ``reset_after`` rejections in a row restart the filter at the
measurement (the target moved, or the first fix was wrong). The covariance update is Joseph's form.

World output (eq. 6): :meth:`VEKF.world_position` with the sensor's pose ``T_world_sensor``
(``T_world_body @ T_body_sensor``).

Beyond the paper, ``motion="constant_velocity"`` adds the target's velocity (the paper names moving targets
as its limitation). It is stored as the world velocity expressed in the current sensor frame,
``u = R_SW W v_o``, so no world attitude is needed: ``d/dt p = -Λ(ω_S) p - v_S + u`` and ``d/dt u = -Λ(ω_S) u``
(``W v_o`` constant), solved exactly as ``u' = R u``, ``p' = R p - Γ v_S + dt R u`` with R = exp(-Λ(ω_S) dt).
The target's acceleration is white noise of density ``accel_noise`` (m/s²/√Hz), the usual
``q [[dt³/3, dt²/2], [dt²/2, dt]]`` (rotation within a step neglected). :meth:`VEKF.world_velocity` gives
``W v_o``.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import Field

from fusion_data.compiled import kernel
from fusion_data.config import StrictModel
from fusion_data.errors import InputError, StateError
from fusion_data.rig import Transform

#: χ² with 3 degrees of freedom at 99.9 %.
CHI2_3_999 = 16.266


class VEKFConfig(StrictModel):
    """Parameters of the vEKF. The paper gives no noise values; the defaults suit a PX4/mavros body
    velocity (errors of about 0.1 m/s) and a MEMS gyro, with a hovering target that drifts."""

    motion: Literal["static", "constant_velocity"] = Field(
        "static", description="the paper's static target, or a target of constant world velocity")
    T_body_sensor: Transform = Field(
        default_factory=Transform, description="the sensor frame S on the body (the rig's T_body_lidar when the "
        "observations are in the LiDAR frame)")
    velocity_noise: float = Field(
        0.2, ge=0, description="white-noise density of the sensor velocity's error, and of a static target's "
        "drift (m/s/√Hz)")
    rate_noise: float = Field(0.01, ge=0, description="white-noise density of the angular rate's error (rad/s/√Hz)")
    accel_noise: float = Field(
        0.5, ge=0, description="constant_velocity: white-noise density of the target's acceleration (m/s²/√Hz)")
    initial_velocity_sigma: float = Field(
        1.0, gt=0, description="constant_velocity: standard deviation of the target velocity at the first fix (m/s)")
    gate_chi2: float | None = Field(
        CHI2_3_999, gt=0, description="reject an update whose squared Mahalanobis distance exceeds this; None "
        "fuses every update, as the paper")
    reset_after: int = Field(5, ge=1, description="rejections in a row after which the filter restarts at the "
                             "measurement")
    max_lag_s: float = Field(
        0.05, ge=0, description="an update up to this much older than the filter's time is applied at the "
        "filter's time; an older one is an error (correct it to the current frame first, step 12)")


class VEKF:
    """The vEKF: :meth:`predict` at the rate of the twist, :meth:`update` with each Algorithm 1 estimate.

    Before the first update the filter holds no state (``initialized`` is False; :meth:`predict` only keeps
    the time). Times are integer nanoseconds; everything is float64.
    """

    def __init__(self, config: VEKFConfig | None = None) -> None:
        self.config = config or VEKFConfig()
        T = self.config.T_body_sensor.matrix()
        self._R_sb = np.ascontiguousarray(T[:3, :3].T)
        self._p_bs = np.ascontiguousarray(T[:3, 3])
        self.n = 3 if self.config.motion == "static" else 6
        self._x = np.zeros(self.n)
        self._P = np.zeros((self.n, self.n))
        self._scratch = np.zeros((3, self.n, self.n))
        self._noise = np.array([self.config.velocity_noise ** 2, self.config.rate_noise ** 2,
                                self.config.accel_noise ** 2])
        self._v = np.zeros(3)
        self._w = np.zeros(3)
        self.t_ns: int | None = None
        self.initialized = False
        self.rejected_in_row = 0
        self.last_nis = math.nan

    # -- state ---------------------------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        """A copy of the state: position in S (3,), and for constant_velocity ``u = R_SW W v_o`` after it."""
        self._require_state()
        return self._x.copy()

    @property
    def covariance(self) -> np.ndarray:
        """A copy of the state's covariance (n, n)."""
        self._require_state()
        return self._P.copy()

    def world_position(self, T_world_sensor: np.ndarray) -> np.ndarray:
        """Eq. 6: ``W p_o = W_S R S p_o + W_S p`` (3,)."""
        self._require_state()
        T = np.asarray(T_world_sensor, dtype=np.float64)
        return T[:3, :3] @ self._x[:3] + T[:3, 3]

    def world_covariance(self, T_world_sensor: np.ndarray) -> np.ndarray:
        """The position's covariance in the world frame (3, 3)."""
        self._require_state()
        R = np.asarray(T_world_sensor, dtype=np.float64)[:3, :3]
        return R @ self._P[:3, :3] @ R.T

    def world_velocity(self, T_world_sensor: np.ndarray) -> np.ndarray:
        """The target's world velocity ``W v_o`` (constant_velocity; zeros for the static model)."""
        self._require_state()
        if self.n == 3:
            return np.zeros(3)
        return np.asarray(T_world_sensor, dtype=np.float64)[:3, :3] @ self._x[3:]

    def _require_state(self) -> None:
        if not self.initialized:
            raise StateError("the vEKF has no state before its first update")

    # -- prediction (eq. 8) --------------------------------------------------------------------------------
    def predict(self, t_ns: int, v_body: np.ndarray, w_body: np.ndarray) -> None:
        """Propagate to ``t_ns`` holding the body velocity ``v_body`` (m/s) and angular rate ``w_body``
        (rad/s), both in the body frame, since the filter's time (pass the twist at the middle of the step,
        or the newest one). The twist is kept for :meth:`update` at a later time.

        Raises:
            InputError: a twist that is not 3 finite numbers each.
            StateError: ``t_ns`` is before the filter's time.
        """
        try:
            self._v[:] = v_body
            self._w[:] = w_body
        except ValueError:
            raise InputError(f"vEKF predict needs v and w of 3 values, got {v_body!r} and {w_body!r}") from None
        if not math.isfinite(float(self._v @ self._v + self._w @ self._w)):
            raise InputError(f"vEKF predict: the twist must be finite, got v = {self._v}, w = {self._w}")
        self._advance(t_ns)

    def _advance(self, t_ns: int) -> None:
        """Propagate with the held twist to ``t_ns`` (no-op before the first update, which only keeps time)."""
        if self.t_ns is not None and t_ns < self.t_ns:
            raise StateError(f"vEKF predict at {t_ns} ns, before the filter's time {self.t_ns} ns")
        if self.initialized and self.t_ns is not None and t_ns > self.t_ns:
            _predict(self._x, self._P, (t_ns - self.t_ns) * 1e-9, self._v, self._w, self._R_sb, self._p_bs,
                     self._noise, self._scratch)
        self.t_ns = int(t_ns)

    # -- update (eq. 9-10) ---------------------------------------------------------------------------------
    def update(self, t_ns: int, z: np.ndarray, R: np.ndarray) -> bool:
        """Fuse the position ``z`` (3,) with covariance ``R`` (3, 3), both in the sensor frame at ``t_ns``.

        A later ``t_ns`` first predicts to it with the last twist; one up to ``max_lag_s`` earlier is applied
        at the filter's time. Returns whether the measurement was used (False: gated out; the
        ``reset_after``-th rejection in a row restarts the filter at ``z`` and returns True). ``last_nis``
        holds the squared Mahalanobis distance of the innovation.

        Raises:
            InputError: z or R of the wrong shape, not finite, or R not symmetric positive definite.
            StateError: ``t_ns`` more than ``max_lag_s`` before the filter's time.
        """
        zz, RR = np.asarray(z, dtype=np.float64).reshape(-1), np.asarray(R, dtype=np.float64)
        if zz.shape != (3,) or RR.shape != (3, 3):
            raise InputError(f"vEKF update needs z of shape (3,) and R (3, 3), got {zz.shape} and {RR.shape}")
        self._catch_up(t_ns)
        gate = math.inf if self.config.gate_chi2 is None or not self.initialized else self.config.gate_chi2
        code, nis = _update(self._x, self._P, zz, RR, gate, self.initialized, self._scratch)
        if code == _BAD_INPUT:
            raise InputError("vEKF update: z and R must be finite and R symmetric positive definite, got "
                             f"z = {zz.tolist()}, R = {RR.tolist()}")
        if not self.initialized:
            self._start(zz, RR)
            return True
        self.last_nis = nis
        if code == _ACCEPTED:
            self.rejected_in_row = 0
            return True
        self.rejected_in_row += 1
        if self.rejected_in_row >= self.config.reset_after:
            self._start(zz, RR)
            return True
        return False

    def _catch_up(self, t_ns: int) -> None:
        """Bring the filter to an update's time: predict forward, accept a small lag, refuse a larger one."""
        if self.t_ns is None or t_ns >= self.t_ns:
            self._advance(t_ns)
            return
        lag = (self.t_ns - t_ns) * 1e-9
        if lag > self.config.max_lag_s:
            raise StateError(f"vEKF update at {t_ns} ns is {lag:.3f} s behind the filter (at most "
                             f"{self.config.max_lag_s} s): move it to the current sensor frame first")

    def _start(self, z: np.ndarray, R: np.ndarray) -> None:
        """(Re)start at the measurement: its covariance, and for constant_velocity zero velocity."""
        self._x[:] = 0.0
        self._x[:3] = z
        self._P[:] = 0.0
        self._P[:3, :3] = R
        if self.n == 6:
            self._P[3:, 3:] = np.eye(3) * self.config.initial_velocity_sigma ** 2
        self.initialized = True
        self.rejected_in_row = 0
        self.last_nis = math.nan

    def reset(self) -> None:
        """Forget the state (the target was lost); the time is kept."""
        self.initialized = False
        self.rejected_in_row = 0


_ACCEPTED, _GATED, _BAD_INPUT = 0, 1, 2


@kernel(nogil=True)
def _update(x, P, z, R, gate, apply, scratch):
    """Check z and R (finite, R symmetric positive definite) and, when ``apply``, fuse them unless the squared
    Mahalanobis distance of the innovation exceeds ``gate``: K = P H^T S^-1, x += K y, Joseph's
    P = (I - K H) P (I - K H)^T + K R K^T. Returns (code, squared distance)."""
    if not _valid_measurement(z, R):
        return _BAD_INPUT, math.nan
    if not apply:
        return _ACCEPTED, math.nan
    n = x.shape[0]
    S = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            S[i, j] = P[i, j] + R[i, j]
    S_inv = _inverse3(S)
    y = np.array([z[0] - x[0], z[1] - x[1], z[2] - x[2]])
    nis = 0.0
    for i in range(3):
        for j in range(3):
            nis += y[i] * S_inv[i, j] * y[j]
    if not nis <= gate:
        return _GATED, nis
    K = np.zeros((n, 3))
    for i in range(n):
        for j in range(3):
            for k in range(3):
                K[i, j] += P[i, k] * S_inv[k, j]
        for j in range(3):
            x[i] += K[i, j] * y[j]
    _joseph(P, K, R, scratch)
    return _ACCEPTED, nis


@kernel(nogil=True)
def _valid_measurement(z, R):
    """z and R finite, R symmetric (to 1e-9 relative) and positive definite (Cholesky's pivots > 0)."""
    scale = 0.0
    for i in range(3):
        if not math.isfinite(z[i]):
            return False
        for j in range(3):
            if not math.isfinite(R[i, j]):
                return False
            scale = max(scale, abs(R[i, j]))
    for i in range(3):
        for j in range(i):
            if abs(R[i, j] - R[j, i]) > 1e-9 * scale:
                return False
    d0 = R[0, 0]
    if not d0 > 0:
        return False
    l10, l20 = R[1, 0] / math.sqrt(d0), R[2, 0] / math.sqrt(d0)
    d1 = R[1, 1] - l10 * l10
    if not d1 > 0:
        return False
    l21 = (R[2, 1] - l20 * l10) / math.sqrt(d1)
    return R[2, 2] - l20 * l20 - l21 * l21 > 0


@kernel(nogil=True)
def _inverse3(S):
    """Inverse of a 3x3 matrix by cofactors."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            a, b = (j + 1) % 3, (j + 2) % 3
            c, d = (i + 1) % 3, (i + 2) % 3
            out[i, j] = S[a, c] * S[b, d] - S[a, d] * S[b, c]
    det = S[0, 0] * out[0, 0] + S[0, 1] * out[1, 0] + S[0, 2] * out[2, 0]
    for i in range(3):
        for j in range(3):
            out[i, j] /= det
    return out


@kernel(nogil=True)
def _joseph(P, K, R, scratch):
    """P = (I - K H) P (I - K H)^T + K R K^T in place, H = [I 0] (scratch (3, n, n) for A and A P)."""
    n = P.shape[0]
    A, AP = scratch[0], scratch[1]
    for i in range(n):
        for j in range(n):
            A[i, j] = (1.0 if i == j else 0.0) - (K[i, j] if j < 3 else 0.0)
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += A[i, k] * P[k, j]
            AP[i, j] = acc
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += AP[i, k] * A[j, k]
            for k in range(3):
                for m in range(3):
                    acc += K[i, k] * R[k, m] * K[j, m]
            P[i, j] = acc


@kernel(nogil=True)
def _transition(w, dt, F, G):
    """F = exp(-Λ(ω) dt) in F[:3, :3] (and for n = 6 the constant-velocity blocks), Γ in G (3, 3).

    With Ω = Λ(ω dt) and θ = |ω| dt: exp(-Ω) = I - A Ω + B Ω², Γ = dt (I - B Ω + C Ω²), A = sin θ/θ,
    B = (1 - cos θ)/θ², C = (θ - sin θ)/θ³ (their series below θ = 1e-4)."""
    ax, ay, az = w[0] * dt, w[1] * dt, w[2] * dt
    th2 = ax * ax + ay * ay + az * az
    th = math.sqrt(th2)
    if th < 1e-4:
        A, B, C = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        A, B, C = math.sin(th) / th, (1.0 - math.cos(th)) / th2, (th - math.sin(th)) / (th2 * th)
    a = (ax, ay, az)
    F[:] = 0.0
    for i in range(3):
        for j in range(3):
            omega = 0.0 if i == j else (a[3 - i - j] if (j - i) % 3 == 2 else -a[3 - i - j])
            omega2 = a[i] * a[j] - (th2 if i == j else 0.0)
            eye = 1.0 if i == j else 0.0
            F[i, j] = eye - A * omega + B * omega2
            G[i, j] = dt * (eye - B * omega + C * omega2)
    if F.shape[0] == 6:
        for i in range(3):
            for j in range(3):
                F[i, j + 3] = dt * F[i, j]
                F[i + 3, j + 3] = F[i, j]


@kernel(nogil=True)
def _predict(x, P, dt, v_body, w_body, R_sb, p_bs, noise, scratch):
    """One exact step of eq. 8 (and of the constant-velocity model) in place: x' = F x - Γ v_S, P' = F P F^T + Q.

    ``noise`` holds the densities squared (velocity, rate, acceleration); ``scratch`` (3, n, n) holds F, Q
    and a product. Plain loops: numba's matrix products need SciPy's BLAS, which fusion_data does not."""
    n = x.shape[0]
    F, Q, T = scratch[0], scratch[1], scratch[2]
    w = np.zeros(3)
    v = np.zeros(3)
    u = np.array([v_body[0] + w_body[1] * p_bs[2] - w_body[2] * p_bs[1],
                  v_body[1] + w_body[2] * p_bs[0] - w_body[0] * p_bs[2],
                  v_body[2] + w_body[0] * p_bs[1] - w_body[1] * p_bs[0]])
    for i in range(3):
        for j in range(3):
            w[i] += R_sb[i, j] * w_body[j]
            v[i] += R_sb[i, j] * u[j]
    G = np.empty((3, 3))
    _transition(w, dt, F, G)
    x_new = np.zeros(n)
    for i in range(n):
        for j in range(n):
            x_new[i] += F[i, j] * x[j]
            T[i, j] = 0.0
            for k in range(n):
                T[i, j] += F[i, k] * P[k, j]
    for i in range(3):
        for j in range(3):
            x_new[i] -= G[i, j] * v[j]
    x[:] = x_new
    _process_noise(Q, x, dt, noise)
    for i in range(n):
        for j in range(n):
            acc = Q[i, j]
            for k in range(n):
                acc += T[i, k] * F[j, k]
            P[i, j] = acc


@kernel(nogil=True)
def _process_noise(Q, x, dt, noise):
    """Q of the step (see the module docstring), at the propagated position."""
    Q[:] = 0.0
    p2 = x[0] * x[0] + x[1] * x[1] + x[2] * x[2]
    for i in range(3):
        for j in range(3):
            Q[i, j] = -noise[1] * x[i] * x[j] * dt
        Q[i, i] += (noise[0] + noise[1] * p2) * dt
    if x.shape[0] == 6:
        for i in range(3):
            Q[i, i] += noise[2] * dt ** 3 / 3.0
            Q[i, i + 3] = Q[i + 3, i] = noise[2] * dt * dt / 2.0
            Q[i + 3, i + 3] = noise[2] * dt
