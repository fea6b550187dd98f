"""Compiled ray-shape kernels (numba) for the two hot loops of the synthetic world.

The camera tests every pixel of a shape's screen box against the shape, and
the LiDAR tests every beam of a scan against the shapes near it. In numpy both
are a chain of whole-array passes with temporaries; as one compiled loop they
run several times faster (see BENCHMARKS.md). The arithmetic is the same as
the numpy reference in ``shapes.py``, which the tests compare against.

Shape kinds are integers here: :data:`KIND`.
"""

from __future__ import annotations

import math

import numpy as np

from fusion_data.compiled import kernel
from fusion_data.synth.shapes import T_MIN

KIND = {"box": 0, "cylinder": 1, "ellipsoid": 2}
_INF = np.inf


@kernel(inline="always")
def _box(ox: float, oy: float, oz: float, dx: float, dy: float, dz: float,
         hx: float, hy: float, hz: float) -> float:
    tmin = -_INF
    tmax = _INF
    for o, d, h in ((ox, dx, hx), (oy, dy, hy), (oz, dz, hz)):
        if d == 0.0:
            if o < -h or o > h:
                return _INF
            continue
        t1 = (-h - o) / d
        t2 = (h - o) / d
        if t1 > t2:
            t1, t2 = t2, t1
        tmin = max(tmin, t1)
        tmax = min(tmax, t2)
    if tmax >= tmin > T_MIN:
        return tmin
    return _INF


@kernel(inline="always")
def _cylinder(ox: float, oy: float, oz: float, dx: float, dy: float, dz: float, r: float, h: float) -> float:
    best = _INF
    a = dx * dx + dy * dy
    if a > 0.0:
        b = ox * dx + oy * dy
        c = ox * ox + oy * oy - r * r
        disc = b * b - a * c
        if disc >= 0.0:
            t = (-b - math.sqrt(disc)) / a
            if t > T_MIN and abs(oz + t * dz) <= h:
                best = t
    if dz != 0.0:
        zc = -h if dz > 0.0 else h
        t = (zc - oz) / dz
        if T_MIN < t < best:
            x = ox + t * dx
            y = oy + t * dy
            if x * x + y * y <= r * r:
                best = t
    return best


@kernel(inline="always")
def _ellipsoid(ox: float, oy: float, oz: float, dx: float, dy: float, dz: float,
               a: float, b: float, c: float) -> float:
    px, py, pz = ox / a, oy / b, oz / c
    qx, qy, qz = dx / a, dy / b, dz / c
    qa = qx * qx + qy * qy + qz * qz
    qb = px * qx + py * qy + pz * qz
    qc = px * px + py * py + pz * pz - 1.0
    disc = qb * qb - qa * qc
    if disc < 0.0:
        return _INF
    t = (-qb - math.sqrt(disc)) / qa
    return t if t > T_MIN else _INF


@kernel(inline="always")
def _hit(kind: int, ox: float, oy: float, oz: float, dx: float, dy: float, dz: float,
         s0: float, s1: float, s2: float) -> float:
    if kind == 0:
        return _box(ox, oy, oz, dx, dy, dz, s0, s1, s2)
    if kind == 1:
        return _cylinder(ox, oy, oz, dx, dy, dz, s0, s2)
    return _ellipsoid(ox, oy, oz, dx, dy, dz, s0, s1, s2)


@kernel(inline="always")
def normal(kind: int, px: float, py: float, pz: float, s0: float, s1: float, s2: float):
    """Outward unit normal at a local surface point: box face, cylinder side or cap, ellipsoid gradient
    (the same choices as ``shapes.NORMAL``)."""
    if kind == 0:
        ax, ay, az = abs(px) / s0, abs(py) / s1, abs(pz) / s2
        if ax >= ay and ax >= az:
            return math.copysign(1.0, px), 0.0, 0.0
        if ay >= az:
            return 0.0, math.copysign(1.0, py), 0.0
        return 0.0, 0.0, math.copysign(1.0, pz)
    if kind == 1:
        radial = math.sqrt(px * px + py * py)
        if abs(pz) / s2 >= radial / s0 or radial == 0.0:
            return 0.0, 0.0, math.copysign(1.0, pz)
        return px / radial, py / radial, 0.0
    nx, ny, nz = px / (s0 * s0), py / (s1 * s1), pz / (s2 * s2)
    n = math.sqrt(nx * nx + ny * ny + nz * nz)
    return nx / n, ny / n, nz / n


@kernel(nogil=True)
def depth_test(D: np.ndarray, r0: int, r1: int, c0: int, c1: int, o_l: np.ndarray, R: np.ndarray,
               size: np.ndarray, kind: int, depth: np.ndarray, index: np.ndarray, k: int,
               silhouette: np.ndarray, mark: bool) -> bool:
    """Test rows r0..r1, columns c0..c1 of the world rays ``D`` against one shape; keep closer hits.

    ``o_l`` is the camera centre in the shape's frame, ``R`` the shape's
    rotation (local -> world). Writes ``depth`` and ``index`` where the shape
    is the closest so far; with ``mark``, flags every hit in ``silhouette``.
    Returns whether the shape won any sample.
    """
    won = False
    ox, oy, oz = o_l[0], o_l[1], o_l[2]
    s0, s1, s2 = size[0], size[1], size[2]
    for r in range(r0, r1):
        for c in range(c0, c1):
            wx, wy, wz = D[r, c, 0], D[r, c, 1], D[r, c, 2]
            dx = R[0, 0] * wx + R[1, 0] * wy + R[2, 0] * wz  # R^T d
            dy = R[0, 1] * wx + R[1, 1] * wy + R[2, 1] * wz
            dz = R[0, 2] * wx + R[1, 2] * wy + R[2, 2] * wz
            t = _hit(kind, ox, oy, oz, dx, dy, dz, s0, s1, s2)
            if t == _INF:
                continue
            if mark:
                silhouette[r, c] = True
            if t < depth[r, c]:
                depth[r, c] = t
                index[r, c] = k
                won = True
    return won


@kernel(nogil=True)
def cast(o: np.ndarray, d: np.ndarray, kinds: np.ndarray, R: np.ndarray, t: np.ndarray, size: np.ndarray,
         radius: np.ndarray, ids: np.ndarray, best: np.ndarray, index: np.ndarray, cos_inc: np.ndarray) -> None:
    """First hits of rays (origins ``o``, unit directions ``d``, both (N, 3)) against shapes.

    Shapes are given as arrays: ``kinds`` (S,), rotations ``R`` (S, 3, 3)
    local -> parent, centres ``t`` (S, 3), ``size`` (S, 3), bounding radius
    (S,) and their scene index ``ids``. Where a shape is closer than ``best``,
    writes ``best``, ``index`` and the |cos| of the incidence angle.
    """
    n = o.shape[0]
    for i in range(n):
        for s in range(kinds.shape[0]):
            rx = o[i, 0] - t[s, 0]
            ry = o[i, 1] - t[s, 1]
            rz = o[i, 2] - t[s, 2]
            along = -(rx * d[i, 0] + ry * d[i, 1] + rz * d[i, 2])
            rad = radius[s]
            if along < -rad or rx * rx + ry * ry + rz * rz - along * along > rad * rad:
                continue
            Rs = R[s]
            ox = Rs[0, 0] * rx + Rs[1, 0] * ry + Rs[2, 0] * rz
            oy = Rs[0, 1] * rx + Rs[1, 1] * ry + Rs[2, 1] * rz
            oz = Rs[0, 2] * rx + Rs[1, 2] * ry + Rs[2, 2] * rz
            dx = Rs[0, 0] * d[i, 0] + Rs[1, 0] * d[i, 1] + Rs[2, 0] * d[i, 2]
            dy = Rs[0, 1] * d[i, 0] + Rs[1, 1] * d[i, 1] + Rs[2, 1] * d[i, 2]
            dz = Rs[0, 2] * d[i, 0] + Rs[1, 2] * d[i, 1] + Rs[2, 2] * d[i, 2]
            tt = _hit(kinds[s], ox, oy, oz, dx, dy, dz, size[s, 0], size[s, 1], size[s, 2])
            if tt < best[i]:
                best[i] = tt
                index[i] = ids[s]
                nx, ny, nz = normal(kinds[s], ox + tt * dx, oy + tt * dy, oz + tt * dz,
                                    size[s, 0], size[s, 1], size[s, 2])
                cos_inc[i] = abs(nx * dx + ny * dy + nz * dz)
