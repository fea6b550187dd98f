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

from fusion_data.synth.shapes import INTERSECT, NORMAL, Shape, ground_t, ray_sphere_candidates
from fusion_data.synth.world import World

GROUND = 0
NO_HIT = -1
#: Livox reflectivity of the ground (grass, soil, asphalt are all dark to a 905 nm laser).
GROUND_REFLECTIVITY = 12.0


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
        self.reflectivity = np.array(
            [GROUND_REFLECTIVITY] + [s.material.reflectivity for s in self.shapes[1:]], dtype=np.float64  # type: ignore[union-attr]
        )

    def body_pose(self, name: str, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R_world_body, p_world_body) of body ``name`` at ``times`` (s)."""
        return self.world.bodies[name][1].pose(times)

    def cast(self, o: np.ndarray, d: np.ndarray, times: np.ndarray) -> Hits:
        """First hits of rays with origins ``o`` (N, 3), unit directions ``d`` (N, 3) at ``times`` (N,)."""
        n = len(d)
        best = ground_t(o, d)
        idx = np.where(np.isfinite(best), GROUND, NO_HIT).astype(np.int32)
        cos_inc = np.abs(d[:, 2]).copy()
        if n == 0:
            return Hits(best, idx, cos_inc)
        # Cone culling: the batch's rays leave from near one point within a narrow
        # cone (the LiDAR's field of view), so most shapes can be dropped with one
        # test each before any per-ray work.
        o_mean = o.mean(axis=0)
        spread = float(np.linalg.norm(o - o_mean, axis=1).max())
        axis = d.mean(axis=0)
        axis /= np.linalg.norm(axis)
        cone = float(np.arccos(np.clip((d @ axis).min(), -1.0, 1.0)))
        for k, shape in enumerate(self.shapes):
            if self.owner[k] != "world":
                continue
            to_c = shape.t - o_mean
            dist = float(np.linalg.norm(to_c))
            reach = shape.radius + spread
            if dist > reach:
                off_axis = float(np.arccos(np.clip(to_c @ axis / dist, -1.0, 1.0)))
                if off_axis > cone + np.arcsin(reach / dist) + 1e-6:
                    continue
            cand = np.nonzero(ray_sphere_candidates(o, d, shape.t, shape.radius))[0]
            if len(cand):
                self._test(shape, k, o[cand] - shape.t, d[cand], cand, best, idx, cos_inc)
        for name, rng in self.body_range.items():
            # cull with the body's bounding sphere at the middle time, padded for motion
            mid = np.array([times[n // 2]]) if n else np.zeros(1)
            _, p_mid = self.body_pose(name, mid)
            cand = np.nonzero(ray_sphere_candidates(o, d, p_mid[0], self.body_radius[name] + 0.3))[0]
            if not len(cand):
                continue
            R_b, p_b = self.body_pose(name, times[cand])
            o_b = np.einsum("nji,nj->ni", R_b, o[cand] - p_b)  # R^T (o - p)
            d_b = np.einsum("nji,nj->ni", R_b, d[cand])
            for k in rng:
                shape = self.shapes[k]
                sub = np.nonzero(ray_sphere_candidates(o_b, d_b, shape.t, shape.radius))[0]
                if len(sub):
                    self._test(shape, k, o_b[sub] - shape.t, d_b[sub], cand[sub], best, idx, cos_inc)
        return Hits(best, idx, cos_inc)

    @staticmethod
    def _test(shape: Shape, k: int, o_rel: np.ndarray, d_par: np.ndarray, rays: np.ndarray,
              best: np.ndarray, idx: np.ndarray, cos_inc: np.ndarray) -> None:
        """Intersect one shape (rays given relative to its centre, in its parent frame); keep closer hits."""
        o_l = o_rel @ shape.R  # R^T o for row vectors
        d_l = d_par @ shape.R
        t = INTERSECT[shape.kind](o_l, d_l, shape.size)
        closer = t < best[rays]
        if not closer.any():
            return
        win = rays[closer]
        best[win] = t[closer]
        idx[win] = k
        p_l = o_l[closer] + t[closer, None] * d_l[closer]
        nrm = NORMAL[shape.kind](p_l, shape.size)
        cos_inc[win] = np.abs(np.einsum("ij,ij->i", nrm, d_l[closer]))
