"""Motions of the UAVs as smooth analytic functions of time.

A motion is a position p(t) and a yaw psi(t), vectorised over times in
seconds. The attitude follows the way a quadrotor flies (differential
flatness): the thrust axis points along a(t) + g, and the heading is the yaw,
so roll and pitch come from the acceleration and the IMU sees exactly what the
poses imply. Velocities, angular rates and specific forces are central
differences of these functions (h = 1 ms, errors far below sensor noise).

Detector flights (the paper's experiments): ``hover`` with drift, ``line``
back and forth, ``square`` (corner to corner, stopping at each corner as a
waypoint mission does) and ``circle`` around the target. The detector yaws
to face the target with a slow oscillation, and in look-away windows turns
far enough that the target leaves the image, which gives the
background-only negatives each subset needs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

GRAVITY = 9.80665
_H = 1e-3

PositionFn = Callable[[np.ndarray], np.ndarray]
YawFn = Callable[[np.ndarray], np.ndarray]


@dataclass
class Motion:
    """A rigid body's motion: ``position(t)`` (N, 3) in the world (ENU) and ``yaw(t)`` (N,) in radians."""

    position: PositionFn
    yaw: YawFn

    def rotation(self, t: np.ndarray) -> np.ndarray:
        """R_world_body (N, 3, 3): thrust axis along acceleration + gravity, heading from the yaw."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        acc = self.acceleration(t)
        zb = acc + np.array([0.0, 0.0, GRAVITY])
        zb /= np.linalg.norm(zb, axis=1, keepdims=True)
        psi = self.yaw(t)
        xc = np.stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)], axis=1)
        yb = np.cross(zb, xc)
        yb /= np.linalg.norm(yb, axis=1, keepdims=True)
        xb = np.cross(yb, zb)
        return np.stack([xb, yb, zb], axis=2)

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R_world_body (N, 3, 3), p_world_body (N, 3)) at times ``t``."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return self.rotation(t), self.position(t)

    def pose_dense(self, t: np.ndarray, step: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
        """Poses at many close times (the points of LiDAR scans), interpolated between exact poses ``step`` apart.

        Linear interpolation of position and rotation matrix over 1 ms is exact
        to well under a micrometre and a microradian for these smooth motions,
        and costs a small fraction of evaluating the flight at every point.
        """
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        k0 = np.floor(t.min() / step)
        grid = (k0 + np.arange(int(np.ceil(t.max() / step) - k0) + 2)) * step
        R, p = self.pose(grid)
        f = t / step - k0
        i = np.clip(np.floor(f).astype(np.int64), 0, len(grid) - 2)
        a = (f - i)[:, None]
        return R[i] * (1 - a)[:, :, None] + R[i + 1] * a[:, :, None], p[i] * (1 - a) + p[i + 1] * a

    def matrix(self, t: np.ndarray) -> np.ndarray:
        """T_world_body (N, 4, 4) at times ``t``."""
        R, p = self.pose(t)
        T = np.zeros((len(p), 4, 4))
        T[:, :3, :3] = R
        T[:, :3, 3] = p
        T[:, 3, 3] = 1.0
        return T

    def velocity(self, t: np.ndarray) -> np.ndarray:
        """World-frame velocity (N, 3)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return (self.position(t + _H) - self.position(t - _H)) / (2 * _H)

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        """World-frame acceleration (N, 3)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return (self.position(t + _H) - 2 * self.position(t) + self.position(t - _H)) / (_H * _H)

    def angular_velocity_body(self, t: np.ndarray) -> np.ndarray:
        """Body-frame angular velocity (N, 3): vee(R^T dR/dt)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        R = self.rotation(t)
        dR = (self.rotation(t + _H) - self.rotation(t - _H)) / (2 * _H)
        W = np.einsum("nji,njk->nik", R, dR)
        return np.stack([(W[:, 2, 1] - W[:, 1, 2]) / 2, (W[:, 0, 2] - W[:, 2, 0]) / 2,
                         (W[:, 1, 0] - W[:, 0, 1]) / 2], axis=1)

    def specific_force_body(self, t: np.ndarray) -> np.ndarray:
        """What an accelerometer on the body reads (N, 3): R^T (a + g e_z)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        R = self.rotation(t)
        f = self.acceleration(t) + np.array([0.0, 0.0, GRAVITY])
        return np.einsum("nji,nj->ni", R, f)


def _drift(rng: np.random.Generator, amplitude: float) -> PositionFn:
    """Hover drift: three slow sinusoids per axis (vertical drift half as large)."""
    amps = amplitude * rng.uniform(0.3, 1.0, (3, 3)) * np.array([1.0, 1.0, 0.5])[:, None]
    freqs = rng.uniform(0.05, 0.35, (3, 3))
    phases = rng.uniform(0, 2 * np.pi, (3, 3))

    def f(t: np.ndarray) -> np.ndarray:
        arg = 2 * np.pi * freqs[None] * t[:, None, None] + phases[None]
        return (amps[None] * np.sin(arg)).sum(axis=2)

    return f


def _square_waypoints(half_side: float, speed: float, phase: float) -> PositionFn:
    """A square flown corner to corner as a waypoint mission: stop at each corner, accelerate, brake.

    Each side follows the smootherstep profile s(x) = L (6x^5 - 15x^4 + 10x^3),
    x = time / side time: speed and acceleration are zero at the corners and
    continuous everywhere, so the attitude (which follows the acceleration)
    turns smoothly and the gyro sees finite rates. ``speed`` is the mean speed
    along a side (the peak is 15/8 of it).
    """
    side_len = 2 * half_side
    side_time = side_len / speed
    corners = half_side * np.array([[1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0]])

    def f(t: np.ndarray) -> np.ndarray:
        tau = np.mod(phase * 4 * side_time + t, 4 * side_time)
        side = np.minimum(np.floor(tau / side_time).astype(int), 3)
        x = tau / side_time - side
        frac = x * x * x * (10 + x * (6 * x - 15))
        start, end = corners[side], corners[(side + 1) % 4]
        xy = start + frac[:, None] * (end - start)
        return np.concatenate([xy, np.zeros((len(t), 1))], axis=1)

    return f


@dataclass(frozen=True)
class FlightParams:
    """Numbers of a detector flight, drawn from the seed (see :func:`detector_flight`)."""

    distance: float  # detector-target distance (hover, line) or orbit radius / half side (m)
    bearing: float  # direction from the target to the detector's start (rad)
    altitude: float  # detector altitude (m)
    speed: float  # path speed of line / square / circle (m/s)


def look_away(rng: np.random.Generator, fraction: float, period: float = 20.0) -> YawFn:
    """Yaw offset (rad): in each ``period`` one smooth turn of 100-140 degrees lasting ``fraction`` of it."""
    if fraction <= 0:
        return lambda t: np.zeros_like(t)
    length = fraction * period
    start = rng.uniform(0.2, 0.8) * period
    amp = np.radians(rng.uniform(100, 140))

    def f(t: np.ndarray) -> np.ndarray:
        k = np.floor((t - start) / period)
        u = (t - start - k * period) / length
        sign = np.where(np.mod(k, 2) == 0, 1.0, -1.0)
        return np.where(u < 1.0, sign * amp * 0.5 * (1 - np.cos(2 * np.pi * np.clip(u, 0, 1))), 0.0)

    return f


def detector_flight(kind: str, rng: np.random.Generator, target_home: np.ndarray,
                    look_away_fraction: float, drift: float = 0.12) -> tuple[Motion, FlightParams]:
    """The detector's motion for flight ``kind`` around a target hovering near ``target_home``.

    Hover and line keep 2.5-5 m from the target; square and circle orbit it at
    2-3.5 m, as in the paper's experiments (radii 2-3 m, target at the centre,
    2-4.5 m between the UAVs).
    """
    orbit = kind in ("square", "circle")
    params = FlightParams(
        distance=float(rng.uniform(2.0, 3.5) if orbit else rng.uniform(2.5, 5.0)),
        bearing=float(rng.uniform(-np.pi, np.pi)),
        altitude=float(target_home[2] + rng.uniform(-0.4, 0.2)),
        speed=float(rng.uniform(0.4, 0.8)),
    )
    d = params.distance
    u = np.array([np.cos(params.bearing), np.sin(params.bearing), 0.0])
    side = np.array([-u[1], u[0], 0.0])
    start = target_home + d * u
    start[2] = params.altitude
    wobble = _drift(rng, drift)

    if kind == "hover":
        def path(t: np.ndarray) -> np.ndarray:
            return start + np.zeros((len(t), 3))
    elif kind == "line":
        half = rng.uniform(1.5, 2.5)
        period = 2 * np.pi * half / params.speed

        def path(t: np.ndarray) -> np.ndarray:
            return start + np.sin(2 * np.pi * t / period)[:, None] * half * side
    elif kind == "square":
        square = _square_waypoints(d, params.speed, rng.uniform())
        centre = np.array([target_home[0], target_home[1], params.altitude])

        def path(t: np.ndarray) -> np.ndarray:
            return centre + square(t)
    elif kind == "circle":
        omega = params.speed / d
        phase = params.bearing

        def path(t: np.ndarray) -> np.ndarray:
            ang = phase + omega * t
            return np.stack([target_home[0] + d * np.cos(ang), target_home[1] + d * np.sin(ang),
                             np.full_like(t, params.altitude)], axis=1)
    else:
        raise ValueError(f"unknown flight {kind!r}")

    def position(t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return path(t) + wobble(t)

    osc_amp = np.radians(rng.uniform(4, 10))
    osc_f = rng.uniform(0.08, 0.2)
    osc_phase = rng.uniform(0, 2 * np.pi)
    away = look_away(rng, look_away_fraction)

    def yaw(t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        to_target = target_home[None, :2] - position(t)[:, :2]
        bearing = np.arctan2(to_target[:, 1], to_target[:, 0])
        return bearing + osc_amp * np.sin(2 * np.pi * osc_f * t + osc_phase) + away(t)

    return Motion(position, yaw), params


def hovering_uav(rng: np.random.Generator, home: np.ndarray, drift: float = 0.15,
                 wander: float = 0.5) -> Motion:
    """A hovering UAV (target or distractor): drift, a slow wander (< 0.3 m/s) and a slow yaw turn."""
    wobble = _drift(rng, drift)
    direction = rng.normal(size=3) * np.array([1.0, 1.0, 0.2])
    direction /= np.linalg.norm(direction)
    period = rng.uniform(15, 30)
    yaw0 = rng.uniform(-np.pi, np.pi)
    yaw_rate = np.radians(rng.uniform(-12, 12))

    def position(t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return home + wobble(t) + wander * np.sin(2 * np.pi * t / period)[:, None] * direction

    def yaw(t: np.ndarray) -> np.ndarray:
        return yaw0 + yaw_rate * np.atleast_1d(np.asarray(t, dtype=np.float64))

    return Motion(position, yaw)
