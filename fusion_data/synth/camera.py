"""The camera: ray-cast rendering of the world, with lighting and sensor noise.

One ray per pixel through the rig's camera model (lens distortion included,
via OpenCV's undistortion of the pixel grid), against the same shapes the
LiDAR sees. A depth pass tests each shape only inside the image box of its
bounding box (compiled, ``kernels.depth_test``); a compiled shader
(``shader.shade``) then evaluates surface and light per pixel: Lambert plus
highlights under the scenario's sun, sky light and street lamp, with haze by
day. The window around each UAV is traced again with 4 x 4 rays per pixel and
averaged, so thin parts show as the partial pixels a real camera records.
Last, the lamp's glow at night and a sensor model (gain, tone curve, read and
shot noise, black level) that makes low light noisy and darkness nearly black
but never zero.

Besides the image, a render returns the index of the shape seen at every
pixel and the supersampled traces of the UAV windows, from which the ground
truth measures boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fusion_data.rig import Camera as CameraConfig
from fusion_data.synth import kernels, shader
from fusion_data.synth.scene import GROUND, NO_HIT, Scene
from fusion_data.synth.shapes import Shape
from fusion_data.synth.textures import surface_noise_image

#: Rays per pixel along each axis in the windows around the UAVs.
SUPERSAMPLE = 4
#: A UAV window larger than this (pixels) is traced at one ray per pixel, not supersampled.
MAX_FINE_PIXELS = 60_000
#: Nothing is seen closer than this to the camera centre along its axis (m).
NEAR_M = 0.05
_UNIT_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
#: The 12 edges of a box as pairs of :data:`_UNIT_CORNERS` indices (corners one bit apart).
_BOX_EDGES = np.array([(i, i ^ bit) for i in range(8) for bit in (1, 2, 4) if i < i ^ bit])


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
        u = self.x0 + (np.arange(self.w * s) + 0.5) / s - 0.5
        v = self.y0 + (np.arange(self.h * s) + 0.5) / s - 0.5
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
    """What the rays of a grid hit: world directions, distance and shape index per sample.

    ``silhouette`` (UAV windows only) marks the samples that see the UAV
    when nothing is in the way.
    """

    grid: Grid
    rays: np.ndarray
    depth: np.ndarray
    index: np.ndarray
    silhouette: np.ndarray | None = None


@dataclass
class Render:
    """A rendered frame.

    Attributes:
        bgr: the image (H, W, 3) uint8, OpenCV channel order.
        shape: index of the shape seen at each pixel centre (-1 sky, 0 ground).
        depth: distance along each pixel's ray (m).
        fine: per UAV in view, the supersampled trace of the window around it.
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
        noise_rng: draws the bank of sensor noise that frames take their noise from.
    """

    def __init__(self, cam: CameraConfig, scene: Scene, T_body_cam: np.ndarray,
                 noise_rng: np.random.Generator) -> None:
        self.cam = cam
        self.scene = scene
        self.T_body_cam = T_body_cam
        self.W, self.H = cam.width, cam.height
        v, u = np.mgrid[0 : self.H, 0 : self.W].astype(np.float64)
        self.rays = pixel_rays(cam, u.ravel(), v.ravel()).reshape(self.H, self.W, 3).astype(np.float32)
        self.pixel_angle = 1.0 / float(np.sqrt(cam.K[0, 0] * cam.K[1, 1]))
        self.corner_slope = float(np.abs(self.rays[..., :2] / self.rays[..., 2:3]).max())
        self.distorted = bool(np.any(cam.distortion[1]))
        self.table = scene.table.rows(np.arange(len(scene.shapes)))  # own copy: body rows move per frame
        self.light = shader.pack_lighting(scene.world.lighting)
        self.noise_image = surface_noise_image()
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
            if owner == "ground" or shape is None:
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
        the camera frame. The part of the box in front of the near plane is a
        convex polytope whose vertices are the corners in front plus the points
        where the box's edges cross the plane; their projections bound the
        shape's image, also for shapes beside or partly behind the camera.
        """
        z = corners_cam[:, 2]
        if z.max() <= NEAR_M:
            return None
        front = corners_cam[z > NEAR_M]
        if len(front) < 8:
            a, b = corners_cam[_BOX_EDGES[:, 0]], corners_cam[_BOX_EDGES[:, 1]]
            za, zb = a[:, 2], b[:, 2]
            cross = (za - NEAR_M) * (zb - NEAR_M) < 0
            f = ((NEAR_M - za[cross]) / (zb[cross] - za[cross]))[:, None]
            front = np.concatenate([front, a[cross] + f * (b[cross] - a[cross])])
        sx = front[:, 0] / front[:, 2]
        sy = front[:, 1] / front[:, 2]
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
        """Render the frame at recording time ``t`` (s); ``rng`` draws the sensor noise."""
        T_wc = self.camera_pose(t)
        boxes = self._place(t, T_wc)
        full = self._trace(Grid(0, 0, self.W, self.H), self.rays, T_wc, boxes)
        radiance = self._shade(T_wc, full)
        fine: dict[str, Trace] = {}
        for name, shape_ids in self.scene.body_range.items():
            parts = [b for b in boxes if b[0] in shape_ids]
            if not parts:
                continue
            x0 = max(min(b[2][0] for b in parts) - 1, 0)
            y0 = max(min(b[2][1] for b in parts) - 1, 0)
            x1 = min(max(b[2][2] for b in parts) + 1, self.W)
            y1 = min(max(b[2][3] for b in parts) + 1, self.H)
            scale = SUPERSAMPLE if (x1 - x0) * (y1 - y0) <= MAX_FINE_PIXELS else 1
            grid = Grid(x0, y0, x1 - x0, y1 - y0, scale)
            u, v = grid.points()
            rays = pixel_rays(self.cam, u.ravel(), v.ravel()).reshape(*grid.shape, 3).astype(np.float32)
            near = [b for b in boxes if b[2][0] < x1 and b[2][2] > x0 and b[2][1] < y1 and b[2][3] > y0]
            trace = self._trace(grid, rays, T_wc, near, silhouette_of=shape_ids)
            sub = self._shade(T_wc, trace)
            radiance[y0:y1, x0:x1] = sub.reshape(y1 - y0, scale, x1 - x0, scale, 3).mean(axis=(1, 3))
            fine[name] = trace
        radiance = self._lamp_glow(T_wc, full.depth, radiance)
        return Render(self._sensor(radiance, rng), full.index.astype(np.int32), full.depth, fine)

    def _place(self, t: float, T_wc: np.ndarray) -> list[tuple[int, Shape, tuple[int, int, int, int]]]:
        """Put every shape at its pose of time ``t`` (into the shape table).

        Returns (index, shape, pixel box) of the shapes in view.
        """
        R_wc, o = T_wc[:3, :3], T_wc[:3, 3]
        out = []
        for k, shape, R_ws, t_ws in self.placed_shapes(t):
            self.table.R[k], self.table.t[k] = R_ws, t_ws
            corners = (_UNIT_CORNERS * shape.size) @ R_ws.T + (t_ws - o)
            box = self._screen_box(corners @ R_wc)
            if box is not None:
                out.append((k, shape, box))
        return out

    def _trace(self, grid: Grid, rays_cam: np.ndarray, T_wc: np.ndarray, boxes: list[tuple],
               silhouette_of: range | None = None) -> Trace:
        """Closest shape and distance for every sample of ``grid`` (the depth pass)."""
        o = T_wc[:3, 3]
        D = np.ascontiguousarray(rays_cam @ T_wc[:3, :3].T.astype(np.float32))
        rows, cols = grid.shape
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where((D[..., 2] < 0) & (o[2] > 0), -o[2] / D[..., 2], np.inf).astype(np.float32)
        index = np.where(np.isfinite(depth), GROUND, NO_HIT).astype(np.int16)
        silhouette = np.zeros((rows, cols), bool) if silhouette_of is not None else None
        unmarked = np.zeros((1, 1), bool)
        marked = silhouette_of if silhouette_of is not None else range(0)
        drawn = silhouette if silhouette is not None else unmarked
        tab = self.table
        for k, _, box in boxes:
            win = grid.window(box)
            if win is None:
                continue
            c0, r0, c1, r1 = win
            mark = k in marked
            kernels.depth_test(D, r0, r1, c0, c1, tab.R[k].T @ (o - tab.t[k]), tab.R[k], tab.size[k],
                               int(tab.kind[k]), depth, index, k, drawn if mark else unmarked, mark)
        return Trace(grid, D, depth, index, silhouette)

    def _shade(self, T_wc: np.ndarray, tr: Trace) -> np.ndarray:
        """Radiance (rows, cols, 3) of a trace."""
        out = np.empty(tr.rays.shape, np.float32)
        g = self.scene.world.ground
        tab = self.table
        shader.shade(tr.rays, tr.depth, tr.index, T_wc[:3, 3], tab.kind, tab.R, tab.t, tab.size, tab.mat,
                     self.noise_image, g.flat, g.sizes, g.offsets, g.metres, g.texel,
                     self.pixel_angle / tr.grid.scale, self.scene.world.sky_clouds, self.light, out)
        return out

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
        v: np.ndarray = np.clip(radiance * light.exposure, 0, 1) ** (1 / 2.2) * 255.0
        v = cv2.GaussianBlur(v, (0, 0), 0.5)
        n = v.size
        start = int(rng.integers(0, len(self.noise_bank) - n))
        noise = self.noise_bank[start : start + n].reshape(v.shape)
        v = v + light.black + noise * np.sqrt(light.noise**2 + light.shot**2 * v)
        rgb = np.clip(np.rint(v), 0, 255).astype(np.uint8)
        return np.ascontiguousarray(rgb[..., ::-1])
