"""Ray intersections of the analytic shapes, checked against independent constructions.

Conventions under test (fusion_data.synth.shapes): every ``*_t`` function
returns the ray parameter of the FIRST ENTRY into the closed shape, and
``inf`` for a miss or when the origin is inside the shape (a ray that starts
inside never "enters"; the LiDAR / camera never start inside a solid).

References used here, all written in this file:
  * surface points built from the shape's parametrisation, with a ray that
    enters through that point (for a convex shape, a ray that crosses the
    surface going inwards at p enters at p: the line meets the solid in one
    segment, and just before p the ray is outside);
  * a brute-force march along the ray with implicit inside tests;
  * distance-from-centre-to-ray for the sphere broad phase.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fusion_data.synth.shapes import (
    T_MIN,
    box_normal,
    box_t,
    cylinder_normal,
    cylinder_t,
    ellipsoid_normal,
    ellipsoid_t,
    ground_t,
    ray_sphere_candidates,
)

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
seeds = st.integers(0, 2**32 - 1)

KINDS = ("box", "cylinder", "ellipsoid")
T_FN = {"box": box_t, "cylinder": cylinder_t, "ellipsoid": ellipsoid_t}
N_FN = {"box": box_normal, "cylinder": cylinder_normal, "ellipsoid": ellipsoid_normal}


# -- independent helpers ---------------------------------------------------------------

def random_size(rng: np.random.Generator, kind: str) -> np.ndarray:
    s = rng.uniform(0.2, 5.0, 3)
    if kind == "cylinder":
        s[1] = s[0]  # (r, r, h)
    return s


def bounding_radius(kind: str, size: np.ndarray) -> float:
    if kind == "box":
        return float(np.linalg.norm(size))
    if kind == "cylinder":
        return float(np.hypot(size[0], size[2]))
    return float(size.max())


def level(kind: str, p: np.ndarray, size: np.ndarray) -> np.ndarray:
    """A gauge function g with the solid = {g <= 1}, written from the definitions."""
    if kind == "box":
        return np.max(np.abs(p) / size, axis=-1)
    if kind == "cylinder":
        r, h = size[0], size[2]
        return np.maximum(np.hypot(p[..., 0], p[..., 1]) / r, np.abs(p[..., 2]) / h)
    return np.sqrt(np.sum((p / size) ** 2, axis=-1))


def inside(kind: str, p: np.ndarray, size: np.ndarray) -> np.ndarray:
    if kind == "box":
        return np.all(np.abs(p) <= size, axis=-1)
    if kind == "cylinder":
        r, h = size[0], size[2]
        return (p[..., 0] ** 2 + p[..., 1] ** 2 <= r * r) & (np.abs(p[..., 2]) <= h)
    return np.sum((p / size) ** 2, axis=-1) <= 1.0


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def surface_points(rng: np.random.Generator, kind: str, size: np.ndarray, n: int):
    """n points on the surface (away from edges) and their outward unit normals."""
    p = np.empty((n, 3))
    nrm = np.zeros((n, 3))
    if kind == "box":
        axis = rng.integers(0, 3, n)
        sign = rng.choice([-1.0, 1.0], n)
        p[:] = rng.uniform(-0.97, 0.97, (n, 3)) * size
        p[np.arange(n), axis] = sign * size[axis]
        nrm[np.arange(n), axis] = sign
    elif kind == "cylinder":
        r, h = size[0], size[2]
        on_cap = rng.random(n) < 0.4
        phi = rng.uniform(-np.pi, np.pi, n)
        rho = np.where(on_cap, r * 0.97 * np.sqrt(rng.random(n)), r)
        z_side = rng.uniform(-0.97, 0.97, n) * h
        zsign = rng.choice([-1.0, 1.0], n)
        p[:, 0] = rho * np.cos(phi)
        p[:, 1] = rho * np.sin(phi)
        p[:, 2] = np.where(on_cap, zsign * h, z_side)
        nrm[:, 0] = np.where(on_cap, 0.0, np.cos(phi))
        nrm[:, 1] = np.where(on_cap, 0.0, np.sin(phi))
        nrm[:, 2] = np.where(on_cap, zsign, 0.0)
    else:
        u = unit(rng.normal(size=(n, 3)))
        p[:] = u * size
        # gradient of sum (x/a)^2, computed from the parametrisation: u / size
        nrm[:] = unit(u / size)
    return p, nrm


def entering_directions(rng: np.random.Generator, nrm: np.ndarray, min_cos: float = 0.15) -> np.ndarray:
    """Unit directions with d . n <= -min_cos (pointing into the solid at the surface point)."""
    n = len(nrm)
    tangent = rng.normal(size=(n, 3))
    tangent -= np.sum(tangent * nrm, axis=1, keepdims=True) * nrm
    tilt = rng.uniform(0.0, np.arccos(min_cos), n)
    tangent = unit(tangent)
    return unit(-np.cos(tilt)[:, None] * nrm + np.sin(tilt)[:, None] * tangent)


def entry_rays(rng, kind, size, n, min_cos=0.15):
    p, nrm = surface_points(rng, kind, size, n)
    d = entering_directions(rng, nrm, min_cos)
    dist = rng.uniform(0.05, 30.0, n)
    o = p - dist[:, None] * d
    return o, d, p, nrm, dist


# -- first entry through a known surface point ----------------------------------------------

@pytest.mark.parametrize("kind", KINDS)
@SETTINGS
@given(seed=seeds)
def test_entry_through_surface_point(kind: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    size = random_size(rng, kind)
    o, d, p, nrm, dist = entry_rays(rng, kind, size, 64)

    # the construction really gives a first entry at p: dense samples before p are outside
    s = np.linspace(0.0, 1.0, 400, endpoint=False)[None, :, None] * dist[:, None, None]
    before = o[:, None, :] + s * d[:, None, :]
    assert not inside(kind, before, size).any()

    t = T_FN[kind](o, d, size)
    np.testing.assert_allclose(t, dist, rtol=0, atol=1e-9)
    n_code = N_FN[kind](p, size)
    np.testing.assert_allclose(n_code, nrm, rtol=0, atol=1e-9)


@pytest.mark.parametrize("kind", KINDS)
def test_head_on_axis_aligned_rays(kind: str) -> None:
    """Rays along -n exactly (zero direction components, also signed -0.0) hit at the right t."""
    size = np.array([1.5, 1.5, 0.7]) if kind == "cylinder" else np.array([1.5, 0.8, 0.7])
    dirs, pts, nrms = [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = np.zeros(3)
            n[axis] = sign
            for d in (-n + 0.0, np.where(n == 0, -0.0, -n)):  # +0.0 and -0.0 components
                dirs.append(d)
                pts.append(n * size)  # centre of the face / cap, or a side point
                nrms.append(n)
    d, p, nrm = np.array(dirs), np.array(pts), np.array(nrms)
    assert np.signbit(d[1::2][d[1::2] == 0]).all()
    o = p - 3.0 * d
    t = T_FN[kind](o, d, size)
    np.testing.assert_allclose(t, 3.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(N_FN[kind](p, size), nrm, atol=1e-12)


def test_box_ray_in_face_plane_no_nan() -> None:
    """A ray parallel to a face gives no NaN: beside the box it misses, through it it hits."""
    size = np.array([1.0, 2.0, 3.0])
    d = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    o = np.array([[-5.0, 0.0, 0.0], [-5.0, 2.5, 0.0], [-5.0, 0.0, -3.5]])
    t = box_t(o, d, size)
    assert not np.isnan(t).any()
    np.testing.assert_allclose(t, [4.0, np.inf, np.inf])


# -- misses -------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", KINDS)
@SETTINGS
@given(seed=seeds)
def test_misses(kind: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    size = random_size(rng, kind)
    R = bounding_radius(kind, size)
    n = 64

    # origins outside the bounding sphere, directions pointing away from the centre:
    # |o + t d|^2 grows with t, so the ray never comes back into the sphere
    o = unit(rng.normal(size=(n, 3))) * R * rng.uniform(1.01, 5.0, (n, 1))
    d = unit(rng.normal(size=(n, 3)))
    d = np.where(np.sum(d * o, axis=1, keepdims=True) < 0, -d, d)
    assert np.isinf(T_FN[kind](o, d, size)).all()

    # rays passing beside: perpendicular distance from the centre > R
    d = unit(rng.normal(size=(n, 3)))
    perp = rng.normal(size=(n, 3))
    perp = unit(perp - np.sum(perp * d, axis=1, keepdims=True) * d)
    o = perp * R * rng.uniform(1.01, 3.0, (n, 1)) - d * rng.uniform(-20, 20, (n, 1))
    assert np.isinf(T_FN[kind](o, d, size)).all()


@pytest.mark.parametrize("kind", KINDS)
@SETTINGS
@given(seed=seeds)
def test_inside_origin_gives_inf(kind: str, seed: int) -> None:
    """Documented convention: a ray starting inside the solid returns inf (it never enters)."""
    rng = np.random.default_rng(seed)
    size = random_size(rng, kind)
    p, _ = surface_points(rng, kind, size, 64)
    o = p * rng.uniform(0.0, 0.95, (64, 1))  # every shape is star-shaped about its centre
    assert inside(kind, o, size).all()
    d = unit(rng.normal(size=(64, 3)))
    assert np.isinf(T_FN[kind](o, d, size)).all()


# -- brute-force march ------------------------------------------------------------------------

@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=25, deadline=None)
@given(seed=seeds)
def test_against_brute_force_march(kind: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    size = random_size(rng, kind)
    R = bounding_radius(kind, size)
    n, m = 150, 3000
    # origins in a cube around the shape (some inside), aimed roughly at the shape
    o = rng.uniform(-2.5 * R, 2.5 * R, (n, 3))
    aim = rng.uniform(-1.2, 1.2, (n, 3)) * size
    d = unit(aim - o)

    # march over the part of the ray within the bounding sphere (plus the origin itself)
    along = -np.sum(o * d, axis=1)
    t0 = np.maximum(along - R, 0.0)
    t1 = np.maximum(along + R, 0.0)
    step = 2 * R / m
    ts = t0[:, None] + step * np.arange(m + 1)[None, :]
    ts = np.minimum(ts, t1[:, None])
    pts = o[:, None, :] + ts[..., None] * d[:, None, :]
    g = level(kind, pts, size)
    g0 = level(kind, o, size)

    t = T_FN[kind](o, d, size)
    # the gauge is Lipschitz along a unit ray with constant 1 / min(size)
    delta = 2 * step / size.min()
    start_inside = g0 <= 1.0
    first = np.argmax(g <= 1.0, axis=1)
    t_first = ts[np.arange(n), first]
    definite_hit = ~start_inside & (g.min(axis=1) < 1.0 - delta) & (g0 > 1.0 + delta)
    definite_miss = ~start_inside & (g.min(axis=1) > 1.0 + delta)

    assert np.isinf(t[start_inside]).all()
    assert np.isinf(t[definite_miss]).all()
    assert np.isfinite(t[definite_hit]).all()
    # the true entry lies in (t_first - step, t_first]
    assert (t[definite_hit] <= t_first[definite_hit] + 1e-9).all()
    assert (t[definite_hit] >= t_first[definite_hit] - step - 1e-9).all()
    # and the hit point is on the surface
    hp = o[definite_hit] + t[definite_hit, None] * d[definite_hit]
    np.testing.assert_allclose(level(kind, hp, size), 1.0, atol=1e-9)
    # the test exercised both outcomes overall (not per example: some examples may be all one kind)
    assert definite_hit.sum() + definite_miss.sum() + start_inside.sum() > 0.8 * n


# -- float32 -------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", KINDS)
@SETTINGS
@given(seed=seeds)
def test_float32_matches_float64(kind: str, seed: int) -> None:
    """The camera casts float32 rays against float32 sizes: same hits, t close to float64."""
    rng = np.random.default_rng(seed)
    size = random_size(rng, kind)
    o, d, p, nrm, _ = entry_rays(rng, kind, size, 64, min_cos=0.3)
    # plus clear misses
    R = bounding_radius(kind, size)
    om = unit(rng.normal(size=(16, 3))) * R * 2.0
    dm = unit(om)
    o = np.concatenate([o, om])
    d = np.concatenate([d, dm])

    t64 = T_FN[kind](o, d, size)
    o32, d32, s32 = o.astype(np.float32), d.astype(np.float32), size.astype(np.float32)
    t32 = T_FN[kind](o32, d32, s32)
    assert t32.dtype == np.float32
    assert (np.isfinite(t32) == np.isfinite(t64)).all()
    fin = np.isfinite(t64)
    np.testing.assert_allclose(t32[fin], t64[fin], rtol=2e-4, atol=2e-4)

    n32 = N_FN[kind](p.astype(np.float32), s32)
    assert n32.dtype == np.float32
    np.testing.assert_allclose(n32, nrm, atol=1e-4)


# -- ground ----------------------------------------------------------------------------------------

@SETTINGS
@given(seed=seeds)
def test_ground(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 64
    o = np.column_stack([rng.uniform(-50, 50, (n, 2)), rng.uniform(0.01, 100, n)])
    d = unit(rng.normal(size=(n, 3)))
    down = d.copy()
    down[:, 2] = -np.abs(down[:, 2]) - 1e-3
    down = unit(down)
    t = ground_t(o, down)
    np.testing.assert_allclose(t, o[:, 2] / -down[:, 2], rtol=1e-12)
    np.testing.assert_allclose((o + t[:, None] * down)[:, 2], 0.0, atol=1e-9)

    up = down * np.array([1.0, 1.0, -1.0])
    assert np.isinf(ground_t(o, up)).all()
    horizontal = down * np.array([1.0, 1.0, 0.0])
    assert np.isinf(ground_t(o, horizontal)).all()
    below = o * np.array([1.0, 1.0, -1.0])
    assert np.isinf(ground_t(below, down)).all()
    assert np.isinf(ground_t(below, up)).all()

    # a single (3,) origin broadcasts against many directions
    t1 = ground_t(o[0], down)
    np.testing.assert_allclose(t1, o[0, 2] / -down[:, 2], rtol=1e-12)


# -- sphere broad phase ------------------------------------------------------------------------------

def halfline_distance(o: np.ndarray, d: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Distance from c to the half-line {o + s d, s >= 0}, by dense sampling plus the exact foot point."""
    s_foot = np.maximum(np.sum((c - o) * d, axis=1), 0.0)
    foot = o + s_foot[:, None] * d
    return np.linalg.norm(foot - c, axis=1)


@SETTINGS
@given(seed=seeds)
def test_ray_sphere_candidates(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 200
    c = rng.uniform(-5, 5, 3)
    radius = float(rng.uniform(0.2, 3.0))
    o = c + rng.uniform(-4 * radius, 4 * radius, (n, 3))
    d = unit(rng.normal(size=(n, 3)))
    mask = ray_sphere_candidates(o, d, c, radius)

    # brute force: sample the half-line densely
    s = np.linspace(0, 10 * radius, 2001)
    samples = o[:, None, :] + s[None, :, None] * d[:, None, :]
    dmin = np.linalg.norm(samples - c, axis=2).min(axis=1)
    exact = halfline_distance(o, d, c)
    assert (exact <= dmin + 1e-9).all() and (dmin - exact <= 10 * radius / 2000).all()

    ahead = np.sum((c - o) * d, axis=1) >= 0
    clear = np.abs(exact - radius) > 1e-9
    # no false negatives: every ray that passes within radius ahead of its origin is a candidate
    assert mask[(exact <= radius) & clear].all()
    # where the centre is ahead of the origin, the mask is exactly the brute-force test
    np.testing.assert_array_equal(mask[ahead & clear], (exact <= radius)[ahead & clear])
    # extra candidates (centre behind the origin) only come from origins within sqrt(2) radius
    extra = mask & (exact > radius)
    assert (np.linalg.norm(o[extra] - c, axis=1) <= np.sqrt(2) * radius + 1e-9).all()
    # rays whose origin is far from the sphere and that point away are never candidates
    far_away = (np.linalg.norm(o - c, axis=1) > np.sqrt(2) * radius) & ~ahead
    assert not mask[far_away].any()


def test_t_min_guard() -> None:
    """A ray starting on the surface and pointing in does not report t ~ 0 (self-intersection guard)."""
    size = np.array([1.0, 1.0, 1.0])
    o = np.array([[1.0 + 0.5 * T_MIN, 0.0, 0.0]])
    d = np.array([[-1.0, 0.0, 0.0]])
    for fn in (box_t, cylinder_t, ellipsoid_t):
        assert np.isinf(fn(o, d, size)).all()
    o = np.array([[1.0 + 10 * T_MIN, 0.0, 0.0]])
    for fn in (box_t, cylinder_t, ellipsoid_t):
        np.testing.assert_allclose(fn(o, d, size), 10 * T_MIN, rtol=1e-6)
