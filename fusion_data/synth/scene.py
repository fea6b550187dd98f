"""Ray casting against the whole world: ground, static shapes and moving UAV bodies.

Shapes are numbered once for the recording: 0 is the ground, then the static
shapes, then each body's shapes. A hit names the shape, so both sensors can
tell what they saw (the camera's object mask, the LiDAR's reflectivity).

The LiDAR casts rays with their own origins and times (each point of a scan
is measured at its own instant, from a moving sensor, at a moving target):
body shapes are tested in the body frame at each ray's time. The camera
renderer (``camera.py``) uses the same shapes with one origin per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion_data.synth import kernels
from fusion_data.synth.shader import TEXTURE
from fusion_data.synth.shapes import Shape, ground_t, ray_sphere_candidates
from fusion_data.synth.world import World

GROUND = 0
NO_HIT = -1
#: Livox reflectivity of the ground (grass, soil, asphalt are all dark to a 905 nm laser).
GROUND_REFLECTIVITY = 12.0


@dataclass
class ShapeTable:
    """The shapes as arrays, the form the compiled kernels take (row k = scene shape k).

    Poses are relative to each shape's parent (the world, or its UAV body).
    ``mat`` columns: r, g, b albedo, texture code, texture scale, specular,
    emission, texture offset (a per-shape seed). Row 0, the ground, is unused.
    """

    kind: np.ndarray  # (S,) int64
    R: np.ndarray  # (S, 3, 3) local -> parent
    t: np.ndarray  # (S, 3) centre in the parent
    size: np.ndarray  # (S, 3)
    radius: np.ndarray  # (S,) bounding sphere around t
    mat: np.ndarray  # (S, 8)

    @classmethod
    def build(cls, shapes: list[Shape | None], seed: int) -> ShapeTable:
        n = len(shapes)
        table = cls(np.zeros(n, np.int64), np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)), np.ones((n, 3)),
                    np.zeros(n), np.zeros((n, 8)))
        for k, s in enumerate(shapes):
            if s is None:
                continue
            m = s.material
            table.kind[k] = kernels.KIND[s.kind]
            table.R[k], table.t[k], table.size[k], table.radius[k] = s.R, s.t, s.size, s.radius
            table.mat[k] = [*m.color, TEXTURE[m.texture], m.scale, m.specular, m.emission, seed + k]
        return table

    def rows(self, ids: np.ndarray) -> ShapeTable:
        """A contiguous copy of some rows."""
        return ShapeTable(self.kind[ids], self.R[ids], self.t[ids], self.size[ids], self.radius[ids], self.mat[ids])


@dataclass
class Hits:
    """Result of a cast: ray parameter, shape index and |cos| of the incidence angle per ray."""

    t: np.ndarray
    shape: np.ndarray
    cos_incidence: np.ndarray


class Scene:
    """The world's shapes in one numbered list, with the owner of each."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.shapes: list[Shape | None] = [None]  # index 0: the ground plane
        self.owner: list[str] = ["ground"]
        self.shapes += world.static
        self.owner += ["world"] * len(world.static)
        self.body_range: dict[str, range] = {}
        for name, (shapes, _) in world.bodies.items():
            start = len(self.shapes)
            self.shapes += shapes
            self.owner += [name] * len(shapes)
            self.body_range[name] = range(start, len(self.shapes))
        self.body_radius = {
            name: max(np.linalg.norm(s.t) + s.radius for s in world.bodies[name][0]) for name in world.bodies
        }
        self.table = ShapeTable.build(self.shapes, world.seed)
        self.static_ids = np.array([k for k, o in enumerate(self.owner) if o == "world"], np.int32)
        self.reflectivity = np.array(
            [GROUND_REFLECTIVITY] + [s.material.reflectivity for s in self.shapes[1:]], dtype=np.float64  # type: ignore[union-attr]
        )

    def body_pose(self, name: str, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R_world_body, p_world_body) of body ``name`` at ``times`` (s)."""
        return self.world.bodies[name][1].pose(times)

    def body_pose_dense(self, name: str, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The same at many close times (interpolated, see :meth:`Motion.pose_dense`)."""
        return self.world.bodies[name][1].pose_dense(times)

    def cast(self, o: np.ndarray, d: np.ndarray, times: np.ndarray) -> Hits:
        """First hits of rays with origins ``o`` (N, 3), unit directions ``d`` (N, 3) at ``times`` (N,)."""
        n = len(d)
        best = ground_t(o, d)
        idx = np.where(np.isfinite(best), GROUND, NO_HIT).astype(np.int32)
        cos_inc = np.abs(d[:, 2]).copy()
        if n == 0:
            return Hits(best, idx, cos_inc)
        o = np.ascontiguousarray(o, dtype=np.float64)
        d = np.ascontiguousarray(d, dtype=np.float64)
        # Cone culling: the batch's rays leave from near one point within a narrow
        # cone (the LiDAR's field of view), so most shapes are dropped with one
        # test each before the per-ray kernel runs.
        o_mean = o.mean(axis=0)
        spread = float(np.sqrt(((o - o_mean) ** 2).sum(axis=1).max()))
        axis = d.mean(axis=0)
        norm = float(np.linalg.norm(axis))
        # rays all round (a 360-degree sensor) may average to no direction: then the cone is the whole sphere
        axis = axis / norm if norm > 1e-9 else np.array([1.0, 0.0, 0.0])
        cone = float(np.arccos(np.clip((d @ axis).min(), -1.0, 1.0))) if norm > 1e-9 else np.pi
        ids = self.static_ids
        tab = self.table
        to_c = tab.t[ids] - o_mean
        dist = np.linalg.norm(to_c, axis=1)
        reach = tab.radius[ids] + spread
        with np.errstate(invalid="ignore", divide="ignore"):
            off_axis = np.arccos(np.clip((to_c @ axis) / dist, -1.0, 1.0))
            limit = cone + np.arcsin(np.clip(reach / dist, 0.0, 1.0)) + 1e-6
        self._cast(o, d, ids[(dist <= reach) | (off_axis <= limit)], best, idx, cos_inc)
        for name, shape_ids in self.body_range.items():
            # cull with the body's bounding sphere at the middle time, padded for motion
            _, p_mid = self.body_pose(name, np.array([times[n // 2]]))
            cand = np.nonzero(ray_sphere_candidates(o, d, p_mid[0], self.body_radius[name] + 0.3))[0]
            if not len(cand):
                continue
            R_b, p_b = self.body_pose_dense(name, times[cand])
            o_b = np.ascontiguousarray(np.einsum("nji,nj->ni", R_b, o[cand] - p_b))  # R^T (o - p)
            d_b = np.ascontiguousarray(np.einsum("nji,nj->ni", R_b, d[cand]))
            b_best, b_idx, b_cos = best[cand], idx[cand], cos_inc[cand]
            self._cast(o_b, d_b, np.array(shape_ids, np.int32), b_best, b_idx, b_cos)
            best[cand], idx[cand], cos_inc[cand] = b_best, b_idx, b_cos
        return Hits(best, idx, cos_inc)

    def _cast(self, o: np.ndarray, d: np.ndarray, ids: np.ndarray, best: np.ndarray, idx: np.ndarray,
              cos_inc: np.ndarray) -> None:
        """Run the compiled cast against shapes ``ids`` (rays in those shapes' parent frame)."""
        if len(ids):
            t = self.table.rows(ids)
            kernels.cast(o, d, t.kind, t.R, t.t, t.size, t.radius, ids, best, idx, cos_inc)
