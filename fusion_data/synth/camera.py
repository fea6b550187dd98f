"""The camera: ray-cast rendering of the world, with lighting and sensor noise.

One ray per pixel through the rig's camera model (lens distortion included,
via OpenCV's undistortion of the pixel grid), against the same shapes the
LiDAR sees. Each shape is only tested inside the image box of its bounding
sphere, which keeps a 672x376 frame well under real time on one core.

Shading is Lambert plus a Blinn-Phong highlight under the scenario's sun, sky
light and street lamp, with aerial haze by day, the lamp's glow at night, and
a sensor model (gain, tone curve, read and shot noise, black level) that makes
low light noisy and darkness nearly black but never zero.

Besides the image, a render returns the index of the shape seen in every
pixel: the exact object masks the ground-truth boxes are made from.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fusion_data.rig import Camera as CameraConfig
from fusion_data.synth.scene import GROUND, NO_HIT, Scene
from fusion_data.synth.shapes import INTERSECT, NORMAL, Shape
from fusion_data.synth.textures import lit_windows, surface_albedo

HAZE_M = 350.0
#: Rays per pixel along each axis in the windows around the UAVs.
SUPERSAMPLE = 4
_UNIT_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)


@dataclass
class Grid:
    """Where a trace casts its rays: image pixels ``x0..x0+w``, ``y0..y0+h``, each split ``scale`` x ``scale``.

    Sample (i, j) looks through image point u = x0 + (j + 0.5) / scale - 0.5,
    v = y0 + (i + 0.5) / scale - 0.5 (pixel centres at integers).
    """

    x0: int
    y0: int
    w: int
    h: int
    scale: int = 1

    @property
    def shape(self) -> tuple[int, int]:
        return self.h * self.scale, self.w * self.scale

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """Image coordinates (u, v) of every sample, each (rows, cols)."""
        s = self.scale
        j = np.arange(self.w * s)
        i = np.arange(self.h * s)
        u = self.x0 + (j + 0.5) / s - 0.5
        v = self.y0 + (i + 0.5) / s - 0.5
        return np.meshgrid(u, v)

    def window(self, box: tuple[int, int, int, int]) -> tuple[int, int, int, int] | None:
        """A pixel box (x0, y0, x1, y1, end exclusive) as sample index ranges of this grid, or None."""
        s = self.scale
        c0, r0 = (max(box[0], self.x0) - self.x0) * s, (max(box[1], self.y0) - self.y0) * s
        c1 = (min(box[2], self.x0 + self.w) - self.x0) * s
        r1 = (min(box[3], self.y0 + self.h) - self.y0) * s
        if c0 >= c1 or r0 >= r1:
            return None
        return c0, r0, c1, r1


@dataclass
class Trace:
    """What the rays of a grid hit: depth, shape index and the surface terms shading needs."""

    grid: Grid
    rays: np.ndarray  # world directions (rows, cols, 3)
    depth: np.ndarray
    index: np.ndarray
    albedo: np.ndarray
    normal: np.ndarray
    specular: np.ndarray
    emission: np.ndarray


@dataclass
class Render:
    """A rendered frame.

    Attributes:
        bgr: the image (H, W, 3) uint8, OpenCV channel order.
        shape: index of the shape seen at each pixel centre (-1 sky, 0 ground).
        depth: distance along each pixel's ray (m).
        fine: per UAV, the supersampled trace of the window around it; the
            ground truth measures boxes and coverage there, to 1/scale pixel.
    """

    bgr: np.ndarray
    shape: np.ndarray
    depth: np.ndarray
    fine: dict[str, Trace]


def pixel_rays(cam: CameraConfig, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unit ray directions (N, 3) in the camera optical frame for pixel coordinates ``u``, ``v``."""
    model, D = cam.distortion
    pts = np.stack([u, v], axis=-1).reshape(-1, 1, 2).astype(np.float64)
    if model == "equidistant":
        xy = cv2.fisheye.undistortPoints(pts, cam.K, D)
    elif np.any(D):
        xy = cv2.undistortPoints(pts, cam.K, D)
    else:
        K = cam.K
        xy = np.stack([(pts[..., 0] - K[0, 2]) / K[0, 0], (pts[..., 1] - K[1, 2]) / K[1, 1]], axis=-1)
    xy = xy.reshape(-1, 2)
    d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def project(cam: CameraConfig, points_cam: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of camera-frame points in front of the camera (OpenCV's projection)."""
    model, D = cam.distortion
    pts = np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 1, 3)
    zero = np.zeros(3)
    if model == "equidistant":
        uv, _ = cv2.fisheye.projectPoints(pts, zero, zero, cam.K, D)
    else:
        uv, _ = cv2.projectPoints(pts, zero, zero, cam.K, D)
    return uv.reshape(-1, 2)


def shape_surface_points(shape: Shape) -> np.ndarray:
    """Points (N, 3) in the shape's parent frame whose projections bound the shape's projection."""
    s = shape.size
    if shape.kind == "box":
        local = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * s
    elif shape.kind == "cylinder":
        a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        rim = np.stack([s[0] * np.cos(a), s[1] * np.sin(a)], axis=1)
        local = np.concatenate([np.c_[rim, np.full(64, -s[2])], np.c_[rim, np.full(64, s[2])]])
    else:
        th, ph = np.meshgrid(np.linspace(0, np.pi, 25), np.linspace(0, 2 * np.pi, 48, endpoint=False))
        local = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3) * s
    return local @ shape.R.T + shape.t


class CameraSim:
    """Renders the world from the detector's camera.

    Args:
        cam: the rig's camera config (model, size).
        scene: the numbered world.
        T_body_cam: 4x4 pose of the camera optical frame on the body.
        seed: texture seed (textures are fixed per shape for the whole recording).
        noise_rng: draws the bank of sensor noise that frames take their noise from.
    """

    def __init__(self, cam: CameraConfig, scene: Scene, T_body_cam: np.ndarray, seed: int,
                 noise_rng: np.random.Generator) -> None:
        self.cam = cam
        self.scene = scene
        self.T_body_cam = T_body_cam
        self.seed = seed
        self.W, self.H = cam.width, cam.height
        v, u = np.mgrid[0 : self.H, 0 : self.W].astype(np.float64)
        self.rays = pixel_rays(cam, u.ravel(), v.ravel()).reshape(self.H, self.W, 3).astype(np.float32)
        self.focal = float(np.sqrt(cam.K[0, 0] * cam.K[1, 1]))
        self.corner_slope = float(np.abs(self.rays[..., :2] / self.rays[..., 2:3]).max())
        self.distorted = bool(np.any(cam.distortion[1]))
        # Gaussian noise for two frames; each frame reads a window at a random offset.
        # Drawing 750k normals per frame would cost a tenth of the frame budget.
        n = self.H * self.W * 3
        self.noise_bank = noise_rng.standard_normal(2 * n, dtype=np.float32)

    def camera_pose(self, t: float) -> np.ndarray:
        """T_world_cam at recording time ``t`` (s)."""
        return self.scene.world.detector.matrix(np.array([t]))[0] @ self.T_body_cam

    def placed_shapes(self, t: float) -> list[tuple[int, Shape, np.ndarray, np.ndarray]]:
        """(index, shape, R_world_shape, t_world_shape) of every shape at time ``t``."""
        poses = {name: self.scene.body_pose(name, np.array([t])) for name in self.scene.body_range}
        out = []
        for k, shape in enumerate(self.scene.shapes):
            owner = self.scene.owner[k]
            if owner == "ground":
                continue
            if owner == "world":
                out.append((k, shape, shape.R, shape.t))
            else:
                R_b, p_b = poses[owner]
                out.append((k, shape, R_b[0] @ shape.R, R_b[0] @ shape.t + p_b[0]))
        return out

    def _screen_box(self, corners_cam: np.ndarray) -> tuple[int, int, int, int] | None:
        """Pixel window (x0, y0, x1, y1), end exclusive, containing the image of a shape.

        ``corners_cam`` are the 8 corners of the shape's local bounding box in
        the camera frame; their projection bounds the shape's projection
        whenever all lie in front of the camera.
        """
        z = corners_cam[:, 2]
        if z.max() <= 0.0:
            return None
        if z.min() <= 0.05:
            return 0, 0, self.W, self.H
        sx = corners_cam[:, 0] / z
        sy = corners_cam[:, 1] / z
        if sx.min() > self.corner_slope or sx.max() < -self.corner_slope:
            return None
        if sy.min() > self.corner_slope or sy.max() < -self.corner_slope:
            return None
        if self.distorted:
            return 0, 0, self.W, self.H  # the lens bends the box: test the whole image
        K = self.cam.K
        x0 = max(int(np.floor(K[0, 0] * sx.min() + K[0, 2])), 0)
        x1 = min(int(np.ceil(K[0, 0] * sx.max() + K[0, 2])) + 1, self.W)
        y0 = max(int(np.floor(K[1, 1] * sy.min() + K[1, 2])), 0)
        y1 = min(int(np.ceil(K[1, 1] * sy.max() + K[1, 2])) + 1, self.H)
        if x0 >= x1 or y0 >= y1:
            return None
        return x0, y0, x1, y1

    def render(self, t: float, rng: np.random.Generator) -> Render:
        """Render the frame at recording time ``t`` (s); ``rng`` draws the sensor noise.

        The whole image is traced with one ray per pixel; the window around each
        UAV is traced again with SUPERSAMPLE x SUPERSAMPLE rays per pixel and
        averaged, so thin parts (rotor disks seen edge-on, arms, legs) show as
        the partial pixels a real camera records.
        """
        T_wc = self.camera_pose(t)
        boxes = self._shape_boxes(t, T_wc)
        full = self._trace(Grid(0, 0, self.W, self.H), self.rays, T_wc, boxes)
        radiance = self._shade(T_wc[:3, 3].astype(np.float32), full)
        fine: dict[str, Trace] = {}
        for name, shape_ids in self.scene.body_range.items():
            parts = [b for b in boxes if b[0] in shape_ids]
            if not parts:
                continue
            x0 = max(min(b[4][0] for b in parts) - 1, 0)
            y0 = max(min(b[4][1] for b in parts) - 1, 0)
            x1 = min(max(b[4][2] for b in parts) + 1, self.W)
            y1 = min(max(b[4][3] for b in parts) + 1, self.H)
            grid = Grid(x0, y0, x1 - x0, y1 - y0, SUPERSAMPLE)
            u, v = grid.points()
            rays = pixel_rays(self.cam, u.ravel(), v.ravel()).reshape(*grid.shape, 3).astype(np.float32)
            near = [b for b in boxes if b[4][0] < x1 and b[4][2] > x0 and b[4][1] < y1 and b[4][3] > y0]
            trace = self._trace(grid, rays, T_wc, near)
            sub = self._shade(T_wc[:3, 3].astype(np.float32), trace)
            s = SUPERSAMPLE
            radiance[y0:y1, x0:x1] = sub.reshape(y1 - y0, s, x1 - x0, s, 3).mean(axis=(1, 3))
            fine[name] = trace
        radiance = self._lamp_glow(T_wc, full.depth, radiance)
        return Render(self._sensor(radiance, rng), full.index.astype(np.int32), full.depth, fine)

    def _shape_boxes(self, t: float, T_wc: np.ndarray) -> list[tuple]:
        """(index, shape, R_world_shape, t_world_shape, pixel box) of every shape that may be in view."""
        R_wc, o = T_wc[:3, :3], T_wc[:3, 3]
        out = []
        for k, shape, R_ws, t_ws in self.placed_shapes(t):
            corners = (_UNIT_CORNERS * shape.size) @ R_ws.T + (t_ws - o)
            box = self._screen_box(corners @ R_wc)
            if box is not None:
                out.append((k, shape, R_ws, t_ws, box))
        return out

    def _trace(self, grid: Grid, rays_cam: np.ndarray, T_wc: np.ndarray, boxes: list[tuple]) -> Trace:
        """Closest hit and surface terms for every sample of ``grid``.

        A depth pass over the shapes (each only inside its pixel box) finds
        the closest shape per sample; the samples are then grouped by shape
        (one stable radix sort of the index image) and each shape evaluates
        its texture and normal on its own samples only.
        """
        R_wc, o64 = T_wc[:3, :3], T_wc[:3, 3]
        o = o64.astype(np.float32)
        D = rays_cam @ R_wc.T.astype(np.float32)
        rows, cols = grid.shape
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where((D[..., 2] < 0) & (o[2] > 0), -o[2] / D[..., 2], np.inf).astype(np.float32)
        index = np.where(np.isfinite(depth), GROUND, NO_HIT).astype(np.int16)

        placed = {}
        for k, shape, R_ws, t_ws, box in boxes:
            win = grid.window(box)
            if win is None:
                continue
            c0, r0, c1, r1 = win
            R32 = R_ws.astype(np.float32)
            o_l = (R_ws.T @ (o64 - t_ws)).astype(np.float32)
            size = shape.size.astype(np.float32)
            tt = INTERSECT[shape.kind](o_l, D[r0:r1, c0:c1].reshape(-1, 3) @ R32, size).reshape(r1 - r0, c1 - c0)
            win_depth = depth[r0:r1, c0:c1]
            closer = tt < win_depth
            if closer.any():
                win_depth[closer] = tt[closer]
                index[r0:r1, c0:c1][closer] = k
                placed[k] = (shape, R32, o_l, size)

        n = rows * cols
        flat_index = index.ravel()
        order = np.argsort(flat_index, kind="stable")
        starts = np.searchsorted(flat_index[order], np.arange(-1, len(self.scene.shapes) + 1))
        D_flat = D.reshape(-1, 3)
        depth_flat = depth.ravel()
        albedo = np.zeros((n, 3), np.float32)
        normal = np.zeros((n, 3), np.float32)
        normal[:, 2] = 1.0
        specular = np.zeros(n, np.float32)
        emission = np.zeros((n, 3), np.float32)

        pix = order[starts[GROUND + 1] : starts[GROUND + 2]]
        if len(pix):
            tg = depth_flat[pix]
            dg = D_flat[pix]
            xy = o[:2] + tg[:, None] * dg[:, :2]
            # footprint of a sample on the ground: between t/f across and t/(f cos) along the ray
            footprint = tg / (self.focal * grid.scale * np.sqrt(np.maximum(np.abs(dg[:, 2]), 0.02)))
            albedo[pix] = self.scene.world.ground.sample(xy, footprint)

        lit_fraction = self.scene.world.lighting.lit_windows
        for k, (shape, R32, o_l, size) in placed.items():
            pix = order[starts[k + 1] : starts[k + 2]]
            if not len(pix):
                continue
            p_l = o_l + depth_flat[pix, None] * (D_flat[pix] @ R32)
            n_l = NORMAL[shape.kind](p_l, size)
            m = shape.material
            albedo[pix] = surface_albedo(m, shape.kind, p_l, n_l, self.seed + k)
            normal[pix] = n_l @ R32.T
            specular[pix] = m.specular
            if m.emission > 0:
                emission[pix] = m.emission * np.asarray(m.color, np.float32)
            if m.texture == "windows" and lit_fraction > 0:
                lit = lit_windows(p_l, n_l, m.scale, lit_fraction, self.seed + k)
                emission[pix[lit]] += np.array([0.5, 0.38, 0.2], np.float32)
        hw3 = (rows, cols, 3)
        return Trace(grid, D, depth, index, albedo.reshape(hw3), normal.reshape(hw3),
                     specular.reshape(rows, cols), emission.reshape(hw3))

    def _shade(self, o: np.ndarray, tr: Trace) -> np.ndarray:
        """Radiance (rows, cols, 3) of a trace: sky where nothing was hit, lit surfaces elsewhere."""
        light = self.scene.world.lighting
        D, depth, index = tr.rays, tr.depth, tr.index
        albedo, n, specular, emission = tr.albedo, tr.normal, tr.specular, tr.emission
        sky = index == NO_HIT
        amb = (0.6 + 0.4 * n[..., 2])[..., None] * light.ambient.astype(np.float32)
        col = albedo * amb
        shiny = np.nonzero((specular > 0) & ~sky)
        view = -D[shiny]
        if np.any(light.sun > 0):
            sun_dir = light.sun_dir.astype(np.float32)
            ndl = np.maximum(n @ sun_dir, 0)
            col += albedo * ndl[..., None] * light.sun.astype(np.float32)
            h = sun_dir + view
            h /= np.linalg.norm(h, axis=1, keepdims=True)
            ns = n[shiny]
            hi = specular[shiny] * np.maximum(np.einsum("ij,ij->i", ns, h), 0) ** 48 * (ndl[shiny] > 0)
            col[shiny] += hi[:, None] * light.sun.astype(np.float32)
        if light.lamp_pos is not None:
            dep = np.where(sky, 0, depth)[..., None]
            L = light.lamp_pos.astype(np.float32) - (o + dep * D)
            dist2 = np.maximum(np.einsum("...i,...i->...", L, L), 0.25)
            L /= np.sqrt(dist2)[..., None]
            ndl = np.maximum(np.einsum("...i,...i->...", n, L), 0)
            lamp = light.lamp.astype(np.float32)
            col += albedo * (ndl / dist2)[..., None] * lamp
            Ls = L[shiny]
            h = Ls + view
            h /= np.linalg.norm(h, axis=1, keepdims=True)
            # a broad glossy lobe: the lamp's reflection on shells and rotors makes the
            # target stand out at night, as the paper observes for its LL subset
            glint = specular[shiny] * np.maximum(np.einsum("ij,ij->i", n[shiny], h), 0) ** 12
            col[shiny] += (4.0 * glint * (ndl[shiny] > 0) / dist2[shiny])[:, None] * lamp
        col += emission
        if np.any(light.sun > 0):
            fog = np.exp(-np.where(sky, 0, depth) / HAZE_M)[..., None]
            col = col * fog + light.sky_horizon.astype(np.float32) * (1 - fog)
        if sky.any():
            col[sky] = self._sky(D[sky])
        return col

    def _sky(self, d: np.ndarray) -> np.ndarray:
        light = self.scene.world.lighting
        elev = np.clip(d[:, 2], 0, 1)
        mix = np.sqrt(elev)[:, None]
        col = light.sky_horizon * (1 - mix) + light.sky_zenith * mix
        if light.clouds > 0:
            tex = self.scene.world.sky_clouds
            n = tex.shape[0]
            az = (np.arctan2(d[:, 1], d[:, 0]) / (2 * np.pi) + 0.5) * n
            ev = np.clip(elev * 4, 0, 0.999) * n
            c = tex[ev.astype(int) % n, az.astype(int) % n]
            cover = np.clip((c - (1 - light.clouds)) / max(light.clouds, 1e-3), 0, 1)[:, None]
            col = col * (1 - 0.8 * cover) + 0.8 * cover * np.array([0.85, 0.86, 0.88])
        return col.astype(np.float32)

    def _lamp_glow(self, T_wc: np.ndarray, depth: np.ndarray, radiance: np.ndarray) -> np.ndarray:
        """The bright halo around a visible street lamp head at night."""
        light = self.scene.world.lighting
        if light.lamp_pos is None:
            return radiance
        p_cam = T_wc[:3, :3].T @ (light.lamp_pos - T_wc[:3, 3])
        if p_cam[2] <= 0.1:
            return radiance
        u, v = project(self.cam, p_cam[None])[0]
        if not (-100 <= u < self.W + 100 and -100 <= v < self.H + 100):
            return radiance
        ui, vi = int(np.clip(round(u), 0, self.W - 1)), int(np.clip(round(v), 0, self.H - 1))
        if (0 <= u < self.W and 0 <= v < self.H) and depth[vi, ui] < np.linalg.norm(p_cam) - 0.5:
            return radiance  # the lamp head is hidden behind something
        r = 160
        x0, x1 = max(int(u) - r, 0), min(int(u) + r, self.W)
        y0, y1 = max(int(v) - r, 0), min(int(v) + r, self.H)
        if x0 >= x1 or y0 >= y1:
            return radiance
        yy, xx = np.mgrid[y0:y1, x0:x1]
        dist = np.hypot(xx - u, yy - v).astype(np.float32)
        scale = 6.0 / np.linalg.norm(p_cam)
        g = 2.5 * np.exp(-((dist * scale / 4.0) ** 2)) + 0.12 * np.exp(-dist * scale / 25.0)
        radiance[y0:y1, x0:x1] += g[..., None] * (light.lamp / light.lamp.max()).astype(np.float32)
        return radiance

    def _sensor(self, radiance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Gain, tone curve, noise, quantisation; returns BGR uint8."""
        light = self.scene.world.lighting
        v = np.clip(radiance * light.exposure, 0, 1) ** (1 / 2.2) * 255.0
        v = cv2.GaussianBlur(v, (0, 0), 0.5)
        n = v.size
        start = int(rng.integers(0, len(self.noise_bank) - n))
        noise = self.noise_bank[start : start + n].reshape(v.shape)
        v = v + light.black + noise * np.sqrt(light.noise**2 + light.shot**2 * v)
        rgb = np.clip(np.rint(v), 0, 255).astype(np.uint8)
        return np.ascontiguousarray(rgb[..., ::-1])
