"""Analytic shapes of the synthetic world and their ray intersections.

The camera and the LiDAR cast rays against the same shapes, so both sensors
see exactly the same scene: boxes (buildings, walls, UAV bodies and arms),
cylinders (tree trunks, poles, rotor disks) and ellipsoids (tree crowns,
domes), each in its own local frame, plus the ground plane z = 0.

The functions here are the vectorised numpy reference: every intersection
works on many rays at once, origins (N, 3) or (3,) and directions (N, 3)
already in the shape's local frame, and returns the ray parameter t of the
first entry into the shape (``inf`` for a miss or when the origin is inside
the shape). The sensors' hot loops run the same arithmetic compiled
(``kernels.py``, checked against these in the tests); the ground truth uses
these directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

#: Hits closer than this (metres along the ray) are ignored (self-intersection guard).
T_MIN = 1e-6


@dataclass(frozen=True)
class Material:
    """Surface appearance for the camera and the LiDAR.

    Attributes:
        color: linear RGB albedo in [0, 1].
        reflectivity: Livox reflectivity (0-255) of the surface.
        texture: procedural texture evaluated in local coordinates
            (``none``, ``noise``, ``windows``, ``bark``, ``leaves``, ``stripes``).
        scale: texture feature size in metres.
        emission: light emitted (lamp heads), added to the shaded colour.
        specular: strength of a glossy highlight (lights reflecting on the target's shell).
    """

    color: tuple[float, float, float]
    reflectivity: float
    texture: str = "none"
    scale: float = 1.0
    emission: float = 0.0
    specular: float = 0.0


@dataclass(init=False)
class Shape:
    """One analytic shape placed in its parent (world or a UAV body) by ``R``, ``t``.

    ``size`` is (hx, hy, hz) half extents for a box, (r, r, h) radius and
    half height for a z-axis cylinder, (a, b, c) radii for an ellipsoid.
    """

    kind: str
    size: np.ndarray
    material: Material
    R: np.ndarray
    t: np.ndarray

    def __init__(self, kind: str, size: ArrayLike, material: Material, R: ArrayLike | None = None,
                 t: ArrayLike | None = None) -> None:
        if kind not in INTERSECT:
            raise ValueError(f"unknown shape kind {kind!r}")
        self.kind, self.material = kind, material
        self.size = np.asarray(size, dtype=np.float64)
        self.R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
        self.t = np.zeros(3) if t is None else np.asarray(t, dtype=np.float64)

    @property
    def radius(self) -> float:
        """Radius of a sphere around ``t`` that contains the shape."""
        if self.kind == "box":
            return float(np.linalg.norm(self.size))
        if self.kind == "cylinder":
            return float(np.hypot(self.size[0], self.size[2]))
        return float(self.size.max())


def box_t(o: np.ndarray, d: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Slab test against the box |x| <= hx, |y| <= hy, |z| <= hz."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-size - o) * inv
        t2 = (size - o) * inv
    lo = np.minimum(t1, t2)
    hi = np.maximum(t1, t2)
    # fmax / fmin skip the NaN of 0 * inf (a ray parallel to a slab, on its plane)
    tmin = np.fmax(np.fmax(lo[..., 0], lo[..., 1]), lo[..., 2])
    tmax = np.fmin(np.fmin(hi[..., 0], hi[..., 1]), hi[..., 2])
    hit = (tmax >= tmin) & (tmin > T_MIN)
    return np.where(hit, tmin, np.inf)


def box_normal(p: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Outward normal at surface points of a box: the face whose slab the point is closest to leaving."""
    ratio = np.abs(p) / size
    axis = np.argmax(ratio, axis=-1)
    n = np.zeros_like(p)
    idx = np.arange(len(p))
    n[idx, axis] = np.sign(p[idx, axis])
    return n


def cylinder_t(o: np.ndarray, d: np.ndarray, size: np.ndarray) -> np.ndarray:
    """First entry into the closed cylinder x^2 + y^2 <= r^2, |z| <= h."""
    r, h = size[0], size[2]
    o = np.broadcast_to(o, d.shape)
    ox, oy, oz = o[..., 0], o[..., 1], o[..., 2]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - r * r
    disc = b * b - a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-b - np.sqrt(disc)) / a
        z_side = oz + t_side * dz
        side_ok = (disc >= 0) & (a > 0) & (t_side > T_MIN) & (np.abs(z_side) <= h)
        # The cap a ray can enter through faces it: z = -h for rays going up, +h going down.
        zc = np.where(dz > 0, -h, h)
        t_cap = (zc - oz) / dz
        xc = ox + t_cap * dx
        yc = oy + t_cap * dy
        cap_ok = (dz != 0) & (t_cap > T_MIN) & (xc * xc + yc * yc <= r * r)
    t = np.where(side_ok, t_side, np.inf)
    return np.where(cap_ok & (t_cap < t), t_cap, t)


def cylinder_normal(p: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Outward normal: a cap where the point is nearer a cap than the side, else radial."""
    r, h = size[0], size[2]
    radial = np.hypot(p[:, 0], p[:, 1]) / r
    on_cap = np.abs(p[:, 2]) / h >= radial
    n = np.zeros_like(p)
    n[:, 0] = np.where(on_cap, 0.0, p[:, 0])
    n[:, 1] = np.where(on_cap, 0.0, p[:, 1])
    n[:, 2] = np.where(on_cap, np.sign(p[:, 2]), 0.0)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def ellipsoid_t(o: np.ndarray, d: np.ndarray, size: np.ndarray) -> np.ndarray:
    """First entry into the ellipsoid (x/a)^2 + (y/b)^2 + (z/c)^2 <= 1."""
    os_ = o / size
    ds = d / size
    a = np.einsum("...i,...i->...", ds, ds)
    b = np.einsum("...i,...i->...", np.broadcast_to(os_, ds.shape), ds)
    c = np.einsum("...i,...i->...", os_, os_) - 1.0
    disc = b * b - a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (t > T_MIN), t, np.inf)


def ellipsoid_normal(p: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Outward normal: the gradient of (x/a)^2 + (y/b)^2 + (z/c)^2."""
    n = p / (size * size)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


INTERSECT = {"box": box_t, "cylinder": cylinder_t, "ellipsoid": ellipsoid_t}
NORMAL = {"box": box_normal, "cylinder": cylinder_normal, "ellipsoid": ellipsoid_normal}


def ground_t(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Ray parameter of the ground plane z = 0, for rays going down from above it."""
    o = np.broadcast_to(o, d.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[..., 2] / d[..., 2]
    return np.where((d[..., 2] < 0) & (o[..., 2] > 0) & (t > T_MIN), t, np.inf)


def ray_sphere_candidates(o: np.ndarray, d: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """Mask of rays (unit directions) that pass within ``radius`` of ``center`` ahead of their origin."""
    oc = center - o
    along = np.einsum("...i,...i->...", oc, d)
    dist2 = np.einsum("...i,...i->...", oc, oc) - along * along
    return (dist2 <= radius * radius) & (along > -radius)
