"""The vEKF (fusion_data.tracking.vekf): one step against hand computations, then a static target seen from
the project's simulated detector flight (prediction alone, noisy updates with NEES consistency), and a
moving target that the constant-velocity option tracks and the static model lags behind."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion_data.errors import InputError, StateError
from fusion_data.preprocess.geometry import invert, make_T
from fusion_data.rig import Transform
from fusion_data.synth.motion import Motion
from fusion_data.synth.world import build_world
from fusion_data.tracking.vekf import VEKF, VEKFConfig

S = 1_000_000_000  # ns per second


def started(z: tuple[float, float, float], P: np.ndarray, **config: object) -> VEKF:
    """A filter whose first update put it at ``z`` with covariance ``P``."""
    f = VEKF(VEKFConfig(**config))
    assert f.update(0, np.array(z), P)
    return f


def test_predict_by_hand() -> None:
    """p0 = (2, 0, 0); the sensor flies 1 m/s forward while yawing 90 degrees left in 1 s.

    In the starting frame the sensor ends at (∫cos, ∫sin) of the heading = (2/π, 2/π) facing +y, so the
    target, at (2 - 2/π, -2/π) from it, is at (-2/π, -2 + 2/π, 0) in its new frame. F = Rz(-90°) swaps the
    variances of x and y; Q = dt σ_v² I = 0.25 I (no rate noise)."""
    f = started((2.0, 0.0, 0.0), np.diag([1.0, 4.0, 9.0]), velocity_noise=0.5, rate_noise=0.0)
    f.predict(S, np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, math.pi / 2]))
    np.testing.assert_allclose(f.state, [-2 / math.pi, -2 + 2 / math.pi, 0.0], atol=1e-14)
    np.testing.assert_allclose(f.covariance, np.diag([4.25, 1.25, 9.25]), atol=1e-14)
    assert f.t_ns == S


def test_predict_rate_noise_by_hand() -> None:
    """No rotation: p' = p - v dt = (3, 0, 4) - (0.5, 0, 0); Q = dt σ_ω² (|p'|² I - p' p'^T) with
    |p'|² = 22.25: dt σ_ω² = 0.005 times [[16, 0, -10], [0, 22.25, 0], [-10, 0, 6.25]]."""
    f = started((3.0, 0.0, 4.0), np.eye(3), velocity_noise=0.0, rate_noise=0.1)
    f.predict(S // 2, np.array([1.0, 0.0, 0.0]), np.zeros(3))
    np.testing.assert_allclose(f.state, [2.5, 0.0, 4.0], atol=1e-15)
    expected = np.eye(3) + np.array([[0.08, 0.0, -0.05], [0.0, 0.11125, 0.0], [-0.05, 0.0, 0.03125]])
    np.testing.assert_allclose(f.covariance, expected, atol=1e-15)


def test_update_by_hand() -> None:
    """Prior (1, 2, 3) with P = 4 I, z = (2, 2, 3) with R = diag(4, 1, 4): S = diag(8, 5, 8),
    K = diag(1/2, 4/5, 1/2), x = (1.5, 2, 3), P = (I - K) P = diag(2, 0.8, 2), y^T S^-1 y = 1/8."""
    f = started((1.0, 2.0, 3.0), 4 * np.eye(3))
    assert f.update(0, np.array([2.0, 2.0, 3.0]), np.diag([4.0, 1.0, 4.0]))
    np.testing.assert_allclose(f.state, [1.5, 2.0, 3.0], atol=1e-15)
    np.testing.assert_allclose(f.covariance, np.diag([2.0, 0.8, 2.0]), atol=1e-15)
    assert f.last_nis == pytest.approx(0.125, abs=1e-15)


def test_constant_velocity_predict_by_hand() -> None:
    """No sensor motion: p' = p + dt u, u' = u; P' = F P F^T + Q with F = [[I, dt I], [0, I]] and
    Q = q [[dt³/3, dt²/2], [dt²/2, dt]] per axis."""
    f = VEKF(VEKFConfig(motion="constant_velocity", velocity_noise=0.0, rate_noise=0.0, accel_noise=2.0,
                        initial_velocity_sigma=0.5))
    f.update(0, np.array([1.0, 2.0, 3.0]), np.eye(3))
    f._x[3:] = [0.2, 0.0, -0.4]  # a velocity, as a few updates would have estimated it
    f.predict(2 * S, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(f.state, [1.4, 2.0, 2.2, 0.2, 0.0, -0.4], atol=1e-15)
    # per axis: P = [[1, 0], [0, 0.25]] -> [[1 + 4 * 0.25, 2 * 0.25], [., 0.25]] + 4 [[8/3, 2], [2, 2]]
    block = np.array([[2.0 + 32 / 3, 0.5 + 8.0], [0.5 + 8.0, 0.25 + 8.0]])
    np.testing.assert_allclose(f.covariance, np.kron(block, np.eye(3)), atol=1e-13)


def expm(A: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (independent of the filter's closed form)."""
    s = max(0, int(np.ceil(np.log2(max(np.abs(A).sum(axis=1).max(), 1e-300)))) + 4)
    B = A / 2 ** s
    out, term = np.eye(len(A)), np.eye(len(A))
    for k in range(1, 20):
        term = term @ B / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def test_sensor_offset_one_step_is_exact() -> None:
    """A sensor pitched and offset on a body that turns and moves with a constant twist: the predicted
    position equals the static point seen from the body's exact pose (the twist's matrix exponential)."""
    c, s = math.cos(0.2), math.sin(0.2)
    T_bs = make_T(np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), np.array([0.3, -0.1, 0.08]))
    cfg = dict(T_body_sensor=Transform(R=T_bs[:3, :3].tolist(), t=T_bs[:3, 3].tolist()))
    v_b, w_b = np.array([0.7, -0.2, 0.1]), np.array([0.3, -0.5, 1.1])
    p0 = np.array([3.0, 1.0, -0.5])
    f = started(tuple(p0), np.eye(3), **cfg)
    f.predict(S * 3 // 4, v_b, w_b)
    twist = np.zeros((4, 4))
    twist[:3, :3] = [[0, -w_b[2], w_b[1]], [w_b[2], 0, -w_b[0]], [-w_b[1], w_b[0], 0]]
    twist[:3, 3] = v_b
    T_wb = expm(twist * 0.75)  # the body starts at the world origin
    p_world = (T_bs @ np.r_[p0, 1.0])[:3]
    np.testing.assert_allclose(f.state, (invert(T_wb @ T_bs) @ np.r_[p_world, 1.0])[:3], atol=1e-12)


def test_gate_rejects_and_restarts() -> None:
    f = started((1.0, 2.0, 3.0), 0.01 * np.eye(3), reset_after=3)
    far = np.array([5.0, 2.0, 3.0])
    assert not f.update(0, far, 0.01 * np.eye(3))
    assert f.last_nis == pytest.approx(16 / 0.02)
    np.testing.assert_array_equal(f.state, [1.0, 2.0, 3.0])
    assert not f.update(0, far, 0.01 * np.eye(3))
    assert f.update(0, far, 0.01 * np.eye(3))  # the third in a row: restart there
    np.testing.assert_array_equal(f.state, far)
    assert f.rejected_in_row == 0
    ungated = started((1.0, 2.0, 3.0), 0.01 * np.eye(3), gate_chi2=None)
    assert ungated.update(0, far, 0.01 * np.eye(3))
    np.testing.assert_allclose(ungated.state, [3.0, 2.0, 3.0])


def test_times_and_bad_input() -> None:
    f = VEKF(VEKFConfig(rate_noise=0.0))
    with pytest.raises(StateError):
        _ = f.state
    f.predict(S, np.ones(3), np.zeros(3))  # before the first fix: keeps time only
    assert not f.initialized and f.t_ns == S
    twin = VEKF(VEKFConfig(rate_noise=0.0))
    for filt in (f, twin):
        filt.update(S, np.array([4.0, 0.0, 0.0]), 0.01 * np.eye(3))
    v = np.array([1.0, 0.5, 0.0])
    f.predict(2 * S, v, np.zeros(3))
    with pytest.raises(StateError):
        f.predict(S, v, np.zeros(3))
    z = np.array([3.05, -0.45, 0.02])  # near the prediction (3, -0.5, 0)
    assert f.update(2 * S - S // 50, z, 0.01 * np.eye(3))  # 20 ms late: applied at the filter's time
    with pytest.raises(StateError):
        f.update(S, z, 0.01 * np.eye(3))
    twin.predict(S + S // 2, v, np.zeros(3))
    twin.update(2 * S, z, 0.01 * np.eye(3))  # a later update first predicts with the last twist
    assert twin.t_ns == f.t_ns == 2 * S
    np.testing.assert_allclose(twin.state, f.state, atol=1e-12)
    np.testing.assert_allclose(twin.covariance, f.covariance, atol=1e-12)
    for v_bad, w_bad in (([1.0, 2.0], np.zeros(3)), (np.ones(3), [0.0, np.inf, 0.0])):
        with pytest.raises(InputError):
            f.predict(3 * S, np.array(v_bad), np.array(w_bad))
    assert f.t_ns == 2 * S
    for zz, R in (([1.0, 2.0], np.eye(3)), ([1.0, 2.0, np.nan], np.eye(3)), ([1.0, 2.0, 3.0], np.diag([1.0, -1, 1])),
                  ([1.0, 2.0, 3.0], np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]))):
        with pytest.raises(InputError):
            f.update(2 * S, np.array(zz), R)


def test_world_position_is_eq_6() -> None:
    f = started((2.0, -1.0, 0.5), np.diag([0.1, 0.2, 0.3]))
    c, s = math.cos(0.4), math.sin(0.4)
    T = make_T(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), np.array([10.0, 5.0, 2.0]))
    np.testing.assert_allclose(f.world_position(T), T[:3, :3] @ [2.0, -1.0, 0.5] + T[:3, 3])
    np.testing.assert_allclose(f.world_covariance(T), T[:3, :3] @ np.diag([0.1, 0.2, 0.3]) @ T[:3, :3].T)
    np.testing.assert_array_equal(f.world_velocity(T), np.zeros(3))


# -- the simulated flight ----------------------------------------------------------------------------------

T_BS = make_T(np.array([[math.cos(0.15), 0, math.sin(0.15)], [0, 1, 0], [-math.sin(0.15), 0, math.cos(0.15)]]),
              np.array([0.12, 0.0, 0.06]))
SENSOR = Transform(R=T_BS[:3, :3].tolist(), t=T_BS[:3, 3].tolist())


@pytest.fixture(scope="module")
def detector() -> Motion:
    """The detector of a circle flight around the target (2-3.5 m radius, yawing to face it)."""
    return build_world("GL", "circle", 5, "field", look_away_fraction=0.0).detector


def flight(motion: Motion, duration: float, rate: float = 100.0) -> dict[str, np.ndarray]:
    """Step times, the body twist at each step's middle, and the sensor poses T_world_sensor at the steps."""
    t = np.arange(int(duration * rate) + 1) / rate
    mid = t[1:] - 0.5 / rate
    R_mid = motion.rotation(mid)
    v_body = np.einsum("nji,nj->ni", R_mid, motion.velocity(mid))
    return {"t": t, "v": v_body, "w": motion.angular_velocity_body(mid), "T_ws": motion.matrix(t) @ T_BS}


def in_sensor(T_ws: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    """World points (N, 3) (or one, broadcast) in the sensor frames T_ws (N, 4, 4)."""
    R = T_ws[:, :3, :3]
    return np.einsum("nji,nj->ni", R, np.broadcast_to(p_world, (len(T_ws), 3)) - T_ws[:, :3, 3])


TARGET = np.array([0.0, 0.0, 2.0])  # near the target's hover point (the flight circles (0, 0))


@pytest.mark.parametrize("kind", ["circle", "line"])
def test_prediction_alone_tracks_a_static_target(kind: str, detector: Motion) -> None:
    """10 s of twists at 100 Hz and no update: the circle flight turns around the target, the line flight
    slides past it; the error stays at the integration error of holding each step's midpoint twist."""
    motion = detector if kind == "circle" else build_world("GL", "line", 5, "field", look_away_fraction=0.0).detector
    fl = flight(motion, 10.0)
    truth = in_sensor(fl["T_ws"], TARGET)
    f = VEKF(VEKFConfig(T_body_sensor=SENSOR))
    f.update(0, truth[0], 1e-6 * np.eye(3))
    err = np.empty(len(truth) - 1)
    for k in range(1, len(truth)):
        f.predict(round(fl["t"][k] * S), fl["v"][k - 1], fl["w"][k - 1])
        err[k - 1] = np.linalg.norm(f.state - truth[k])
    assert np.abs(truth[:, 1]).max() > 0.2 and np.ptp(truth[:, 0]) > 0.2  # the target moves in the sensor frame
    assert err.max() < 1e-4  # midpoint-rule integration error over 10 s (1000 steps): micrometres
    np.testing.assert_allclose(f.world_position(fl["T_ws"][-1]), TARGET, atol=1e-4)


def run_noisy(fl: dict[str, np.ndarray], truth: np.ndarray, rng: np.random.Generator, cfg: VEKFConfig,
              R: np.ndarray, every: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predict with white-noise twists of the configured densities, update every ``every`` steps with
    z ~ N(truth, R); returns per update the filter's error, NEES and the measurement's error."""
    dt = fl["t"][1] - fl["t"][0]
    sv, sw = cfg.velocity_noise / math.sqrt(dt), cfg.rate_noise / math.sqrt(dt)
    f = VEKF(cfg)
    chol = np.linalg.cholesky(R)
    errors, nees, raw = [], [], []
    for k in range(len(truth)):
        if k:
            f.predict(round(fl["t"][k] * S), fl["v"][k - 1] + sv * rng.normal(size=3),
                      fl["w"][k - 1] + sw * rng.normal(size=3))
        if k % every == 0:
            z = truth[k] + chol @ rng.normal(size=3)
            f.update(round(fl["t"][k] * S), z, R)
            e = f.state[:3] - truth[k]
            errors.append(e)
            nees.append(e @ np.linalg.solve(f.covariance[:3, :3], e))
            raw.append(z - truth[k])
    return np.array(errors), np.array(nees), np.array(raw)


def test_noisy_updates_shrink_the_error_with_consistent_covariance(detector: Motion) -> None:
    """40 seeded runs of 6 s: the filter's error is well below the measurements', and its NEES averaged over
    the runs stays in the two-sided 99.9 % band of χ²(3 · 40) / 40 at every update after the first second."""
    fl = flight(detector, 6.0)
    truth = in_sensor(fl["T_ws"], TARGET)
    cfg = VEKFConfig(T_body_sensor=SENSOR, velocity_noise=0.1, rate_noise=0.01)
    R = np.diag([0.1, 0.1, 0.05]) ** 2
    rng = np.random.default_rng(11)
    runs = [run_noisy(fl, truth, rng, cfg, R) for _ in range(40)]
    errors = np.stack([r[0] for r in runs])
    nees = np.stack([r[1] for r in runs])[:, 10:]
    raw = np.stack([r[2] for r in runs])
    filtered_rms = np.sqrt((errors[:, 10:] ** 2).sum(axis=2).mean())
    assert filtered_rms < 0.6 * np.sqrt((raw[:, 10:] ** 2).sum(axis=2).mean())
    assert filtered_rms < np.sqrt((errors[:, 0] ** 2).sum(axis=1).mean())  # smaller than at the first fix
    mean_nees = nees.mean(axis=0)
    assert np.all((mean_nees > 1.887) & (mean_nees < 4.440)), mean_nees  # scipy.stats.chi2.ppf(.0005/.9995, 120)/40
    assert 2.7 < nees.mean() < 3.3


def test_constant_velocity_tracks_a_moving_target(detector: Motion) -> None:
    """A target crossing at 0.5 m/s: the static model lags behind it, the constant-velocity one does not."""
    fl = flight(detector, 8.0)
    v_target = np.array([0.4, -0.3, 0.0])
    truth = in_sensor(fl["T_ws"], TARGET + fl["t"][:, None] * v_target)
    R = 0.05 ** 2 * np.eye(3)
    rms, last = {}, {}
    for motion in ("static", "constant_velocity"):
        cfg = VEKFConfig(T_body_sensor=SENSOR, motion=motion, velocity_noise=0.03,  # the twist is exact here
                         rate_noise=0.0, accel_noise=0.2)
        f = VEKF(cfg)
        rng = np.random.default_rng(12)
        errors = []
        for k in range(len(truth)):
            if k:
                f.predict(round(fl["t"][k] * S), fl["v"][k - 1], fl["w"][k - 1])
            if k % 10 == 0:
                f.update(round(fl["t"][k] * S), truth[k] + 0.05 * rng.normal(size=3), R)
            if k % 10 == 9:  # just before the next update: what the predictions in between give
                errors.append(np.linalg.norm(f.state[:3] - truth[k]))
        rms[motion] = float(np.sqrt(np.mean(np.square(errors[30:]))))
        last[motion] = f
    assert rms["constant_velocity"] < 0.5 * rms["static"], rms
    assert rms["constant_velocity"] < 0.8 * 0.05 * math.sqrt(3), rms  # below the measurements' own error
    np.testing.assert_allclose(last["constant_velocity"].world_velocity(fl["T_ws"][-1]), v_target, atol=0.15)
