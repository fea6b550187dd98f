"""Frames of another camera size brought to the dataset's: a resize or a centre crop, intrinsics adjusted exactly.

A dataset has one image size (its rig's camera). A recording whose own rig
(the manifest's ``rig``) has another camera is fitted to it: ``resize``
scales each axis to the dataset's size, ``crop`` cuts the centre out of a
larger frame. The fitted camera's intrinsics follow the same map
(:func:`fusion_data.camera_models.refit_params`), and the LiDAR is projected
through the fitted camera, so the XYZ image lines up with the fitted RGB as
it does with an unfitted one. Boxes in the recording's pixels (the synthetic
sidecar) move by the same map.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from fusion_data.camera_models import refit_params
from fusion_data.errors import ConfigError
from fusion_data.rig import Camera

FitMode = Literal["resize", "crop"]


@dataclass(frozen=True)
class CameraFit:
    """The map from a recording's frames to the dataset's: resize by (sx, sy), then crop at (x0, y0)."""

    source: Camera
    camera: Camera  # the fitted camera: the dataset's size
    sx: float = 1.0
    sy: float = 1.0
    x0: int = 0
    y0: int = 0

    @property
    def identity(self) -> bool:
        """Whether frames are used as they are."""
        return (self.sx, self.sy, self.x0, self.y0) == (1.0, 1.0, 0, 0)

    def image(self, bgr: np.ndarray) -> np.ndarray:
        """A frame of the source camera as the dataset's image."""
        if self.identity:
            return bgr
        if (self.sx, self.sy) != (1.0, 1.0):
            size = (round(self.source.width * self.sx), round(self.source.height * self.sy))
            shrink = self.sx * self.sy < 1
            bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        w, h = self.camera.width, self.camera.height
        return np.ascontiguousarray(bgr[self.y0 : self.y0 + h, self.x0 : self.x0 + w])

    def box(self, box: tuple[float, float, float, float]) -> tuple[float, float, float, float] | None:
        """A box in source pixels (OpenCV convention) in the dataset's image, clipped to it; None when outside."""
        x1, y1, x2, y2 = box
        w, h = self.camera.width, self.camera.height
        u1 = min(max((x1 + 0.5) * self.sx - 0.5 - self.x0, -0.5), w - 0.5)
        u2 = min(max((x2 + 0.5) * self.sx - 0.5 - self.x0, -0.5), w - 0.5)
        v1 = min(max((y1 + 0.5) * self.sy - 0.5 - self.y0, -0.5), h - 0.5)
        v2 = min(max((y2 + 0.5) * self.sy - 0.5 - self.y0, -0.5), h - 0.5)
        return (u1, v1, u2, v2) if u2 > u1 and v2 > v1 else None


def fit_camera(source: Camera, width: int, height: int, mode: FitMode = "resize", where: str = "") -> CameraFit:
    """How ``source``'s frames become ``width`` x ``height`` images.

    Raises:
        ConfigError: ``crop`` of a frame smaller than the dataset's (named with ``where``).
    """
    if (source.width, source.height) == (width, height):
        return CameraFit(source, source)
    if mode == "resize":
        sx, sy, x0, y0 = width / source.width, height / source.height, 0, 0
    else:
        if source.width < width or source.height < height:
            raise ConfigError(f"{where}: its {source.width}x{source.height} frames cannot be cropped to the "
                              f"dataset's {width}x{height}; use camera_fit: resize")
        sx, sy, x0, y0 = 1.0, 1.0, (source.width - width) // 2, (source.height - height) // 2
    model, params = refit_params(source.model, source.params, sx, sy, x0, y0)
    fitted = source.model_copy(update={"model": model, "params": params, "width": width, "height": height})
    return CameraFit(source, fitted, sx, sy, x0, y0)
