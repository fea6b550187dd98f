"""UAV motions (fusion_data.synth.motion) and the Mid-40 rosette (lidar.rosette_directions).

References: finite differences written here with other steps than the
module's, relative rotations turned into axis-angle through pycolmap's
quaternions, trapezoid integration, and the analytic shapes of the flights
(square flown corner to corner, circle) with the bounds that follow from the
drift's parameter ranges.
"""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from fusion_data.synth.lidar import PRISM_OMEGA, rosette_directions
from fusion_data.synth.motion import GRAVITY, detector_flight, hovering_uav, look_away
from fusion_data.synth.world import FLIGHTS

HOME = np.array([0.0, 0.0, 2.0])
MOTIONS = [(k, s) for k in (*FLIGHTS, "uav") for s in (0, 1, 2)]
G = np.array([0.0, 0.0, GRAVITY])


def make(kind: str, seed: int, **kw):
    if kind == "uav":
        return hovering_uav(np.random.default_rng(seed), HOME, **kw)
    return detector_flight(kind, np.random.default_rng(seed), HOME.copy(), 0.15, **kw)[0]


def accel(m, t: np.ndarray, h: float) -> np.ndarray:
    return (m.position(t + h) - 2 * m.position(t) + m.position(t - h)) / (h * h)


def smooth_mask(m, t: np.ndarray) -> np.ndarray:
    """Times at which the path is C2 over +-5 ms: two second differences (1 ms, 5 ms steps) agree.

    Every flight is smooth to second order now; the mask stays as a guard
    that finite-difference estimates are compared only where they are valid
    (test_square_corner_rates checks the corners of the square directly).
    """
    return np.abs(accel(m, t, 1e-3) - accel(m, t, 5e-3)).max(axis=1) < 1e-3


def log_rot(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of rotation matrices, through pycolmap's quaternion (accurate for tiny angles)."""
    out = np.empty((len(R), 3))
    for i, Ri in enumerate(R):
        q = pycolmap.Rotation3d(Ri).quat
        v, w = q[:3], q[3]
        if w < 0:
            v, w = -v, -w
        nv = np.linalg.norm(v)
        out[i] = 2 * np.arctan2(nv, w) * v / nv if nv > 0 else 0.0
    return out


def sample_times(seed: int, n: int = 300, span: float = 60.0) -> np.ndarray:
    return np.sort(np.random.default_rng(seed + 100).uniform(0.0, span, n))


# -- attitude ------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind,seed", MOTIONS)
def test_rotation_follows_thrust_and_yaw(kind: str, seed: int) -> None:
    m = make(kind, seed)
    t = sample_times(seed)
    R = m.rotation(t)
    assert R.shape == (len(t), 3, 3)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)

    ok = smooth_mask(m, t)
    if kind != "square":
        assert ok.all()
    else:
        assert ok.mean() > 0.9
    # body z along a + g, with the acceleration estimated here with a 2 ms step
    thrust = accel(m, t, 2e-3) + G
    thrust /= np.linalg.norm(thrust, axis=1, keepdims=True)
    zb = R[:, :, 2]
    np.testing.assert_allclose(zb[ok], thrust[ok], atol=1e-6)

    # heading: the body y axis is perpendicular to the yaw direction (the flatness construction),
    # so the body y axis seen from above points at yaw + 90 degrees exactly
    psi = m.yaw(t)
    xc = np.stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)], axis=1)
    yb = R[:, :, 1]
    np.testing.assert_allclose(np.sum(yb * xc, axis=1), 0.0, atol=1e-12)
    y_head = np.arctan2(yb[:, 1], yb[:, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (y_head - psi - np.pi / 2))), 0.0, atol=1e-9)
    # body x projected on the horizontal plane points along the yaw, up to a second-order term in the
    # tilt: |heading - yaw| <= atan(tan(tilt)^2 / 2) (0 for a level body)
    xb = R[:, :, 0]
    dev = np.abs(np.angle(np.exp(1j * (np.arctan2(xb[:, 1], xb[:, 0]) - psi))))
    tilt = np.arccos(np.clip(zb[:, 2], -1, 1))
    assert (dev <= np.arctan(np.tan(tilt) ** 2 / 2) + 1e-9).all()
    assert np.degrees(dev.max()) < 1.0


def test_level_hover_heading_is_yaw() -> None:
    """A drift-free hover is level: body z = e_z and body x points exactly along the yaw."""
    m = make("hover", 4, drift=0.0)
    t = sample_times(4)
    R = m.rotation(t)
    np.testing.assert_allclose(R[:, :, 2], np.broadcast_to([0, 0, 1.0], (len(t), 3)), atol=1e-12)
    psi = m.yaw(t)
    np.testing.assert_allclose(R[:, :2, 0], np.stack([np.cos(psi), np.sin(psi)], axis=1), atol=1e-12)


@pytest.mark.parametrize("kind,seed", MOTIONS)
def test_angular_velocity(kind: str, seed: int) -> None:
    m = make(kind, seed)
    t = sample_times(seed, n=200)
    t = t[smooth_mask(m, t)]
    dt = 1e-4
    rel = np.einsum("nji,njk->nik", m.rotation(t - dt), m.rotation(t + dt))  # R(t-dt)^T R(t+dt)
    w_ref = log_rot(rel) / (2 * dt)
    w = m.angular_velocity_body(t)
    assert w.shape == (len(t), 3)
    np.testing.assert_allclose(w, w_ref, atol=1e-4)


def test_angular_velocity_pure_yaw() -> None:
    """A level hover turning at a constant rate has w = (0, 0, rate)."""
    m = make("uav", 3, drift=0.0, wander=0.0)
    t = sample_times(3)
    w = m.angular_velocity_body(t)
    rate = (m.yaw(np.array([1.0])) - m.yaw(np.array([0.0])))[0]
    np.testing.assert_allclose(w, np.broadcast_to([0, 0, rate], w.shape), atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_square_corner_rates(seed: int) -> None:
    """A square flight (no drift, no look-away) never needs more than a few rad/s, corners included."""
    m, p = detector_flight("square", np.random.default_rng(seed), HOME.copy(), 0.0, drift=0.0)
    lap = 4 * 2 * p.distance / p.speed
    t = np.arange(0.0, lap, 2e-4)
    w = np.linalg.norm(m.angular_velocity_body(t), axis=1)
    assert w.max() < 3.0


# -- specific force and velocity -----------------------------------------------------------------

def test_specific_force_hovering() -> None:
    m = make("hover", 0, drift=0.0)
    t = sample_times(0)
    np.testing.assert_allclose(m.specific_force_body(t), np.broadcast_to([0, 0, GRAVITY], (len(t), 3)), atol=1e-9)
    m = make("uav", 0, drift=0.0, wander=0.0)
    np.testing.assert_allclose(m.specific_force_body(t), np.broadcast_to([0, 0, GRAVITY], (len(t), 3)), atol=1e-9)


@pytest.mark.parametrize("kind,seed", MOTIONS)
def test_specific_force(kind: str, seed: int) -> None:
    """The accelerometer reads (0, 0, |a + g|) in the body frame: the thrust axis is body z."""
    m = make(kind, seed)
    t = sample_times(seed)
    t = t[smooth_mask(m, t)]
    f = m.specific_force_body(t)
    mag = np.linalg.norm(accel(m, t, 2e-3) + G, axis=1)
    np.testing.assert_allclose(f[:, :2], 0.0, atol=1e-5)
    np.testing.assert_allclose(f[:, 2], mag, atol=1e-5)
    if kind in ("hover", "uav"):
        # drift: 3 sinusoids per axis, amplitude <= 0.12 (0.15 for the UAV) each, at most 0.35 Hz,
        # vertical half as large; the UAV's wander adds < 0.1 m/s^2
        amp = 0.15 if kind == "uav" else 0.12
        w2 = (2 * np.pi * 0.35) ** 2
        vert = 3 * amp * 0.5 * w2 + 0.1
        horiz = np.sqrt(2) * (3 * amp * w2 + 0.1)
        assert (f[:, 2] >= GRAVITY - vert).all()
        assert (f[:, 2] <= np.hypot(horiz, GRAVITY + vert)).all()


@pytest.mark.parametrize("kind,seed", MOTIONS)
def test_velocity_integrates_to_position(kind: str, seed: int) -> None:
    m = make(kind, seed)
    for t0 in (0.0, 7.3, 33.1):
        t = t0 + np.arange(1001) * 1e-3
        v = m.velocity(t)
        disp = np.sum((v[1:] + v[:-1]) / 2, axis=0) * 1e-3
        p = m.position(np.array([t0, t0 + 1.0]))
        np.testing.assert_allclose(disp, p[1] - p[0], atol=1e-4)


# -- flight shapes -----------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_square_flight_path(seed: int) -> None:
    """Corner to corner around the square at mean speed ``speed``, stopping at each corner."""
    m, p = detector_flight("square", np.random.default_rng(seed), HOME.copy(), 0.15, drift=0.0)
    side_time = 2 * p.distance / p.speed
    t = np.arange(0.0, 4 * side_time, 1e-3)
    xyz = m.position(t)
    rel = xyz[:, :2] - HOME[:2]
    np.testing.assert_allclose(np.abs(rel).max(axis=1), p.distance, atol=1e-9)  # on the square's edge
    np.testing.assert_allclose(xyz[:, 2], p.altitude, atol=1e-12)
    # all four sides are visited in a lap
    ang = np.arctan2(rel[:, 1], rel[:, 0])
    assert np.histogram(ang, bins=8, range=(-np.pi, np.pi))[0].min() > 0
    # own central difference with a 0.1 ms step: never faster than the smootherstep peak (15/8 of the
    # mean), mean speed along a side as configured, and standing still at the corners
    h = 1e-4
    speed = np.linalg.norm(m.position(t + h) - m.position(t - h), axis=1) / (2 * h)
    assert speed.max() <= 15 / 8 * p.speed + 1e-6
    assert speed.mean() == pytest.approx(p.speed, rel=1e-3)
    nearest_corner = np.argmax(np.abs(rel).min(axis=1))  # the sample closest to a corner
    assert np.abs(rel[nearest_corner]).min() > p.distance - 1e-3
    assert speed[nearest_corner] < 0.01
    np.testing.assert_allclose(np.linalg.norm(m.velocity(t), axis=1), speed, atol=1e-4)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_circle_flight_path(seed: int) -> None:
    # without drift: exactly on the circle of radius params.distance around the target home
    m, p = detector_flight("circle", np.random.default_rng(seed), HOME.copy(), 0.15, drift=0.0)
    t = np.arange(0.0, 2 * np.pi * p.distance / p.speed, 1e-2)
    xyz = m.position(t)
    np.testing.assert_allclose(np.linalg.norm(xyz[:, :2] - HOME[:2], axis=1), p.distance, atol=1e-9)
    np.testing.assert_allclose(xyz[:, 2], p.altitude, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(m.velocity(t), axis=1), p.speed, rtol=1e-5)
    # starts at the bearing
    np.testing.assert_allclose(xyz[0, :2] - HOME[:2], p.distance * np.array([np.cos(p.bearing), np.sin(p.bearing)]),
                               atol=1e-12)
    assert 2.0 <= p.distance <= 3.5

    # with the default drift (0.12 m, three sinusoids per axis) the horizontal offset from the circle is
    # at most |drift_xy| <= sqrt(2) * 3 * 0.12, and the height stays within 3 * 0.06 of the altitude
    m2, p2 = detector_flight("circle", np.random.default_rng(seed), HOME.copy(), 0.15)
    assert p2 == p
    xyz2 = m2.position(t)
    r = np.linalg.norm(xyz2[:, :2] - HOME[:2], axis=1)
    assert (np.abs(r - p.distance) <= np.sqrt(2) * 0.36 + 1e-9).all()
    assert (np.abs(xyz2[:, 2] - p.altitude) <= 0.18 + 1e-9).all()
    # the drift is the only difference, and it is not zero
    assert np.abs(xyz2 - xyz).max() > 0.01


@pytest.mark.parametrize("kind", ["hover", "line"])
def test_hover_and_line_distance(kind: str) -> None:
    m, p = detector_flight(kind, np.random.default_rng(7), HOME.copy(), 0.15, drift=0.0)
    assert 2.5 <= p.distance <= 5.0
    xyz = m.position(np.arange(0.0, 30.0, 0.01))
    start = HOME[:2] + p.distance * np.array([np.cos(p.bearing), np.sin(p.bearing)])
    off = xyz[:, :2] - start
    if kind == "hover":
        np.testing.assert_allclose(off, 0.0, atol=1e-12)
    else:
        # back and forth perpendicular to the bearing
        u = np.array([np.cos(p.bearing), np.sin(p.bearing)])
        np.testing.assert_allclose(off @ u, 0.0, atol=1e-9)
        assert 1.4 < np.abs(off @ np.array([-u[1], u[0]])).max() <= 2.5


# -- look-away ------------------------------------------------------------------------------------

def check_look_away(t: np.ndarray, off: np.ndarray, length: float, period: float = 20.0) -> None:
    active = off != 0
    edges = np.flatnonzero(np.diff(active.astype(int)))
    starts = t[edges[::2] + 1] if active[0] == 0 else None
    assert starts is not None and len(edges) >= 4
    ends = t[edges[1::2]]
    starts = starts[: len(ends)]
    dt = t[1] - t[0]
    np.testing.assert_allclose(ends - starts, length, atol=2 * dt)
    np.testing.assert_allclose(np.diff(starts), period, atol=2 * dt)
    peaks = []
    for s, e in zip(starts, ends, strict=True):
        win = (t >= s) & (t <= e)
        seg = off[win]
        assert (np.sign(seg) == np.sign(seg[len(seg) // 2])).all()
        peaks.append(seg[np.argmax(np.abs(seg))])
    peaks = np.degrees(np.array(peaks))
    assert ((np.abs(peaks) >= 100 - 1e-6) & (np.abs(peaks) <= 140 + 1e-6)).all()
    np.testing.assert_allclose(np.abs(peaks), np.abs(peaks[0]), atol=1e-3)
    assert (np.sign(peaks[1:]) == -np.sign(peaks[:-1])).all()  # turns alternate left / right
    # smooth at the window edges
    assert np.abs(np.diff(off)).max() < 3.0 * dt


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_look_away_windows(seed: int) -> None:
    t = np.arange(0.0, 100.0, 1e-3)
    off = look_away(np.random.default_rng(seed), 0.15)(t)
    check_look_away(t, off, 0.15 * 20.0)
    np.testing.assert_array_equal(look_away(np.random.default_rng(seed), 0.0)(t), 0.0)


@pytest.mark.parametrize("kind", FLIGHTS)
def test_detector_yaw_look_away(kind: str) -> None:
    """The same flight with and without look-away differs by the look-away offset only."""
    t = np.arange(0.0, 70.0, 1e-3)
    m0, p0 = detector_flight(kind, np.random.default_rng(11), HOME.copy(), 0.0)
    m1, p1 = detector_flight(kind, np.random.default_rng(11), HOME.copy(), 0.15)
    assert p0 == p1
    np.testing.assert_array_equal(m0.position(t[:1000]), m1.position(t[:1000]))
    off = m1.yaw(t) - m0.yaw(t)
    off = np.where(np.abs(off) < 1e-12, 0.0, off)
    check_look_away(t, off, 0.15 * 20.0)
    # outside the windows the detector faces the target within the yaw oscillation (<= 10 degrees)
    quiet = off == 0
    to_target = HOME[:2] - m0.position(t[quiet])[:, :2]
    bearing = np.arctan2(to_target[:, 1], to_target[:, 0])
    err = np.degrees(np.abs(np.angle(np.exp(1j * (m0.yaw(t[quiet]) - bearing)))))
    assert err.max() <= 10.0 + 1e-9


# -- rosette -----------------------------------------------------------------------------------------

FOV = 38.4


def disc_coords_deg(d: np.ndarray) -> np.ndarray:
    """Angle from the x axis and azimuth, as a point in the plane (degrees)."""
    theta = np.degrees(np.arccos(np.clip(d[:, 0], -1, 1)))
    phi = np.arctan2(d[:, 2], d[:, 1])
    return np.stack([theta * np.cos(phi), theta * np.sin(phi)], axis=1)


@pytest.mark.parametrize("phase", [0.0, 1.234])
def test_rosette_directions(phase: float) -> None:
    t = np.arange(100_000) * 1e-5  # 1 s at 100,000 points/s
    d = rosette_directions(t, FOV, phase)
    assert d.shape == (len(t), 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    ang = np.degrees(np.arccos(np.clip(d[:, 0], -1, 1)))
    assert (ang <= FOV / 2 + 1e-9).all()
    assert abs(ang.max() - FOV / 2) < 0.01
    # petals pass through the centre
    assert ang.min() < 0.05
    # coverage of 0.5-degree cells of the disc grows with integration time
    cell = 0.5
    g = np.arange(-FOV / 2, FOV / 2, cell) + cell / 2
    cx, cy = np.meshgrid(g, g, indexing="ij")
    in_disc = np.hypot(cx, cy) <= FOV / 2 - cell
    xy = disc_coords_deg(d)
    idx = np.floor((xy + FOV / 2) / cell).astype(int).clip(0, len(g) - 1)
    fractions = []
    for T in (0.1, 0.4, 1.0):
        k = round(T / 1e-5)
        hit = np.zeros_like(in_disc)
        hit[idx[:k, 0], idx[:k, 1]] = True
        fractions.append((hit & in_disc).sum() / in_disc.sum())
    assert fractions[0] < fractions[1] < fractions[2]
    assert fractions[2] > 0.5


def test_rosette_is_two_counter_rotating_prisms() -> None:
    """Off-axis deflection: the sum of two vectors of length fov/4 turning at the prism speeds."""
    t = np.random.default_rng(0).uniform(0, 1, 1000)
    d = rosette_directions(t, FOV, 0.5)
    half = np.radians(FOV) / 2
    rho = np.arccos(np.clip(d[:, 0], -1, 1))
    # |e^{i a1} + e^{i a2}| = 2 |cos((a1 - a2) / 2)|
    a1 = PRISM_OMEGA[0] * t
    a2 = PRISM_OMEGA[1] * t + 0.5
    np.testing.assert_allclose(rho, half * np.abs(np.cos((a1 - a2) / 2)), atol=1e-9)
    assert PRISM_OMEGA[0] > 0 > PRISM_OMEGA[1]
    # the origin direction at a time when the two prisms cancel
    np.testing.assert_allclose(rosette_directions(np.array([0.0]), FOV, np.pi), [[1.0, 0.0, 0.0]], atol=1e-12)
