"""Ground truth of a synthetic recording: exact 2D boxes of the UAVs in every camera frame.

Computed while the world renders and written as the recording's sidecar
(``NAME.truth.json``, format and reading in :mod:`fusion_data.dataset.sidecar`),
so a dataset can be labelled without any detector and every test can check the
geometry against an independent projection.

Boxes are ``[x_min, y_min, x_max, y_max]`` in pixel coordinates where integer
values are pixel centres (OpenCV's convention): the image spans -0.5 .. W-0.5,
and a box around pixels 10..20 is [9.5, ..., 20.5, ...]. ``box_full`` bounds
the UAV's whole projection (the amodal box), computed from its exact surface;
``box`` is what a careful labeller draws: the box of the visible UAV, i.e.
``box_full`` clipped to the image when nothing hides it, else the extent of its
visible part measured on a supersampled render.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fusion_data.dataset.sidecar import write_truth
from fusion_data.lidar_models import Lidar
from fusion_data.synth.camera import (
    SUPERSAMPLE,
    CameraSim,
    Grid,
    Render,
    Trace,
    pixel_rays,
    project,
    shape_surface_points,
)
from fusion_data.synth.shapes import INTERSECT, Shape

#: the sidecar's names, importable from here too (the recorder and older scripts take them from this module)
#: the synthetic world's classes; an object's ``class_id`` indexes this tuple
CLASSES = ("target", "distractor")


def _round(values: np.ndarray, digits: int = 3) -> list[float]:
    return [round(float(v), digits) for v in values]


def _silhouette(trace: Trace) -> np.ndarray:
    """The samples of a UAV's window that see it when nothing is in the way (every UAV window has them)."""
    if trace.silhouette is None:
        raise ValueError("a UAV window traced without its silhouette")
    return trace.silhouette


class TruthRecorder:
    """Collects the per-frame ground truth and writes the sidecar atomically."""

    def __init__(self, camera: CameraSim, T_lidar_cam: np.ndarray, lidar: Lidar, header: dict[str, Any]) -> None:
        self.camera = camera
        self.scene = camera.scene
        self.T_lidar_cam = T_lidar_cam
        self.lidar = lidar
        self.header = header
        self.frames: list[dict[str, Any]] = []

    def add_frame(self, index: int, stamp_ns: int, t: float, render: Render, lidar_points: dict[str, int]) -> None:
        """Record the UAVs of one rendered frame; ``lidar_points`` counts LiDAR returns per UAV.

        ``box_full`` is the box of the projected surface. Where nothing hides
        the UAV, ``box`` is that box clipped to the image; where something
        does, it bounds the visible part, measured on the renderer's
        supersampled window (to a quarter pixel).
        """
        T_wc = self.camera.camera_pose(t)
        T_cw = np.linalg.inv(T_wc)
        objects = []
        for name, shapes_range in self.scene.body_range.items():
            obj = self._object(name, shapes_range, t, T_wc, T_cw, render.fine.get(name), lidar_points.get(name, 0))
            if obj is not None:
                objects.append(obj)
        self.frames.append({"index": index, "stamp_ns": int(stamp_ns), "objects": objects})

    def _object(self, name: str, shapes_range: range, t: float, T_wc: np.ndarray, T_cw: np.ndarray,
                trace: Trace | None, lidar_points: int) -> dict[str, Any] | None:
        """The truth of one UAV in a frame (``trace``: its supersampled window, None when out of the image);
        None when it is behind the camera."""
        R_b, p_b = self.scene.body_pose(name, np.array([t]))
        centre_cam = T_cw[:3, :3] @ p_b[0] + T_cw[:3, 3]
        if centre_cam[2] <= 0.1:
            return None  # behind the camera
        pts_body = np.concatenate([shape_surface_points(s) for s in self._shapes(shapes_range)])
        pts_cam = (pts_body @ R_b[0].T + p_b[0]) @ T_cw[:3, :3].T + T_cw[:3, 3]
        if pts_cam[:, 2].min() <= 0.05:
            return None
        uv = project(self.camera.cam, pts_cam)
        box_full = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
        n_full = self._full_pixels(t, T_wc, name, box_full, trace)
        box, n_visible = self._visible(box_full, trace, shapes_range)
        if trace is None:
            fraction: float | None = 0.0  # not in the image
        elif n_full is None:
            fraction = None  # too close to the camera to measure
        else:
            fraction = round(min(n_visible / n_full, 1.0), 4) if n_full else 0.0
        c_lidar = self.T_lidar_cam[:3, :3] @ centre_cam + self.T_lidar_cam[:3, 3]
        angle = float(np.degrees(np.arccos(np.clip(c_lidar[0] / np.linalg.norm(c_lidar), -1, 1))))
        return {
            "class": name,
            "class_id": CLASSES.index(name),
            "visible": box is not None,
            "box": _round(box) if box is not None else None,
            "box_full": _round(box_full),
            "visible_pixels": round(n_visible, 3),
            "visible_fraction": fraction,
            "in_lidar_fov": bool(self.lidar.in_view(c_lidar[None])[0]),
            "lidar_angle_deg": round(angle, 3),
            "lidar_points": int(lidar_points),
            "distance_m": round(float(np.linalg.norm(centre_cam)), 4),
            "position_cam": _round(centre_cam, 4),
        }

    def _shapes(self, shapes_range: range) -> list[Shape]:
        """The shapes of a UAV body (index 0, the ground, is never one)."""
        return [s for s in (self.scene.shapes[k] for k in shapes_range) if s is not None]

    def _full_pixels(self, t: float, T_wc: np.ndarray, name: str, box_full: np.ndarray,
                     trace: Trace | None) -> float | None:
        """The pixels the whole UAV would cover with nothing in the way (None: not measurable)."""
        if trace is None:
            return None
        g = trace.grid
        if box_full[0] > g.x0 - 0.5 and box_full[1] > g.y0 - 0.5 and \
                box_full[2] < g.x0 + g.w - 0.5 and box_full[3] < g.y0 + g.h - 0.5:
            return float(_silhouette(trace).sum() / g.scale**2)  # the whole UAV lies in the traced window
        grid = self._grid_around(box_full)  # cut by the image border: count the silhouette outside it too
        if grid is None:
            return None
        return float(self._coverage(t, T_wc, name, grid).sum() / grid.scale**2)

    def _visible(self, box_full: np.ndarray, trace: Trace | None,
                 shapes_range: range) -> tuple[np.ndarray | None, float]:
        """The box of the visible UAV (None when hidden or out of the image) and its visible pixels."""
        if trace is None:
            return None, 0.0
        g = trace.grid
        seen = np.isin(trace.index, np.array(list(shapes_range)))
        n_visible = float(seen.sum()) / g.scale**2
        if not n_visible:
            return None, n_visible
        w, h = self.camera.W, self.camera.H
        if not (_silhouette(trace) & ~seen).any():
            return np.clip(box_full, -0.5, [w - 0.5, h - 0.5, w - 0.5, h - 0.5]), n_visible
        u, v = g.points()
        half = 0.5 / g.scale
        return np.array([u[seen].min() - half, v[seen].min() - half, u[seen].max() + half, v[seen].max() + half]), \
            n_visible

    @staticmethod
    def _grid_around(box: np.ndarray) -> Grid | None:
        """A grid over the pixels a box touches (image borders ignored), supersampled as far as
        1M samples allow; None for a box too large to count (a UAV right beside the camera)."""
        x0, y0 = int(np.floor(box[0] + 0.5)), int(np.floor(box[1] + 0.5))
        x1, y1 = int(np.floor(box[2] + 0.5)) + 1, int(np.floor(box[3] + 0.5)) + 1
        w, h = max(x1 - x0, 1), max(y1 - y0, 1)
        for scale in (SUPERSAMPLE, 2, 1):
            if w * h * scale * scale <= 1_000_000:
                return Grid(x0, y0, w, h, scale)
        return None

    def _coverage(self, t: float, T_wc: np.ndarray, name: str, grid: Grid) -> np.ndarray:
        """Which samples of ``grid`` see the UAV ``name`` when nothing else is in the way."""
        rows, cols = grid.shape
        u, v = grid.points()
        rays = pixel_rays(self.camera.cam, u.ravel(), v.ravel())
        D = rays @ T_wc[:3, :3].T
        R_b, p_b = self.scene.body_pose(name, np.array([t]))
        o_b = R_b[0].T @ (T_wc[:3, 3] - p_b[0])
        d_b = D @ R_b[0]
        hit = np.zeros(len(D), bool)
        for s in self._shapes(self.scene.body_range[name]):
            hit |= np.isfinite(INTERSECT[s.kind](s.R.T @ (o_b - s.t), d_b @ s.R, s.size))
        return hit.reshape(rows, cols)

    def write(self, path: Path) -> None:
        """Write the sidecar JSON atomically (temporary name, then rename)."""
        write_truth(path, self.header, self.frames)
