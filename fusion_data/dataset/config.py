"""Configuration of a dataset build (``fusion build-dataset --config BUILD.yaml`` and its options).

Every value is checked here, whether it comes from a YAML file or the command
line, so that a bad one stops the build before the output folder is touched
(a :class:`~fusion_data.errors.ConfigError` naming the key, through
:func:`fusion_data.config.validate`).
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator

from fusion_data.config import StrictModel
from fusion_data.lidar_models import Lidar
from fusion_data.upsampling import Method


class TargetModel(StrictModel):
    """The target UAV's shape for automatic labels from its pose (metres, in its body frame, z up).

    ``quadrotor``: four rotor disks of ``rotor_radius`` at ``motor_radius``
    from the centre (X configuration) at height ``rotor_z``, over a body box
    reaching from ``bottom_z`` to ``top_z`` and ``body_half`` sideways.
    ``box``: a box of ``size`` around ``center``. The defaults are the
    synthetic world's target.
    """

    kind: Literal["quadrotor", "box"] = "quadrotor"
    motor_radius: float = Field(0.165, gt=0)
    rotor_radius: float = Field(0.065, gt=0)
    rotor_z: float = 0.037
    body_half: list[float] = Field(default_factory=lambda: [0.09, 0.076])
    bottom_z: float = -0.121
    top_z: float = 0.066
    size: list[float] = Field(default_factory=lambda: [0.46, 0.46, 0.19])
    center: list[float] = Field(default_factory=lambda: [0.0, 0.0, -0.03])

    @field_validator("body_half", "size", "center")
    @classmethod
    def _lengths(cls, v: list[float], info: ValidationInfo) -> list[float]:
        n = {"body_half": 2, "size": 3, "center": 3}[str(info.field_name)]
        if len(v) != n or not all(math.isfinite(x) for x in v):
            raise ValueError(f"expected {n} finite numbers")
        if info.field_name != "center" and min(v) <= 0:
            raise ValueError("expected positive sizes")
        return v


class LabelConfig(StrictModel):
    """Where labels come from.

    ``truth``: the synthetic world's sidecar (``NAME.truth.json``);
    ``dir``: YOLO files named by sample id, or a COCO JSON (``path``);
    ``topic``: automatic labels from a target-pose topic (``topic``, ``target``);
    ``none``: every label file empty (to label later and import with ``dir``);
    ``auto``: ``truth`` when every recording has a sidecar, else an error.
    """

    source: Literal["auto", "truth", "dir", "topic", "none"] = "auto"
    path: str | None = None
    topic: str | None = None
    target: TargetModel = Field(default_factory=TargetModel)
    target_frame: str = Field("target", description="child frame of the target's TF transforms (TF topics only)")
    min_box_px: float = Field(2.0, ge=0, description="boxes narrower or lower than this (pixels) are dropped")

    @model_validator(mode="after")
    def _needs(self) -> LabelConfig:
        if self.source == "dir" and not self.path:
            raise ValueError("labels.source 'dir' needs labels.path (a folder of YOLO files or a COCO JSON)")
        if self.source == "topic" and not self.topic:
            raise ValueError("labels.source 'topic' needs labels.topic (the target's pose topic)")
        return self


class SplitConfig(StrictModel):
    """How recordings without a split in the manifest are split."""

    by: Literal["recording", "frame"] = "recording"
    ratios: list[float] = Field(default_factory=lambda: [0.7, 0.15, 0.15])
    seed: int = 0

    @model_validator(mode="after")
    def _ratios(self) -> SplitConfig:
        if (len(self.ratios) != 3 or not all(math.isfinite(r) and r >= 0 for r in self.ratios)
                or sum(self.ratios) <= 0):
            raise ValueError(f"splits.ratios must be three non-negative numbers (train, val, test), got {self.ratios}")
        return self


class BuildConfig(StrictModel):
    """Everything a build does, recorded in dataset.yaml."""

    accumulate_ms: float = Field(400.0, gt=0, allow_inf_nan=False,
                                 description="LiDAR time accumulated per frame: scans = ms x the rig's scan rate "
                                 "(the paper's 400 ms: 40 scans at 100 Hz)")
    k: int | None = Field(None, ge=1, description="LiDAR scans accumulated per frame (overrides accumulate_ms)")
    method: Method = "discretized"
    gamma: float = Field(0.1, gt=0, description="discretisation step in pixels: 1/n for a whole n")
    kernel: int = Field(5, ge=1, description="up-sampling window in pixels: odd")
    kd_cap: float = Field(0.05, gt=0, allow_inf_nan=False)
    kr_mode: Literal["paper", "range"] = "paper"
    sign: Literal["signed", "abs"] = "signed"
    deskew: bool = False
    pose_mode: Literal["closest", "interpolate"] = "closest"
    pose_tolerance_ms: float = Field(100.0, gt=0, allow_inf_nan=False,
                                     description="largest gap between a time and its nearest pose")
    sync_window_ms: float = Field(500.0, gt=0, allow_inf_nan=False,
                                  description="how long a frame waits for late scans and poses")
    frame_stride: int = Field(1, ge=1, description="keep every n-th camera frame")
    intrinsics: Literal["rig", "camera_info"] = Field(
        "rig", description="the camera's intrinsics: the rig's (a recording's CameraInfo more than 0.5 px off "
        "warns), or each recording's own CameraInfo")
    camera_fit: Literal["resize", "crop"] = Field("resize", description="how frames of a recording's own rig "
                                                  "become the dataset's image size: resize, or crop the centre")
    classes: list[str] = Field(default_factory=lambda: ["target"])
    labels: LabelConfig = Field(default_factory=LabelConfig)
    splits: SplitConfig = Field(default_factory=SplitConfig)

    def scans(self, lidar: Lidar) -> int:
        """Scans accumulated per frame: ``k`` when given, else ``accumulate_ms`` at the LiDAR's scan rate."""
        return self.k if self.k is not None else lidar.scans_in(self.accumulate_ms)

    @field_validator("kernel")
    @classmethod
    def _odd(cls, v: int) -> int:
        if v % 2 == 0:
            raise ValueError("the up-sampling window must be an odd number of pixels (3, 5, 7, ...)")
        return v

    @field_validator("gamma")
    @classmethod
    def _whole_steps(cls, v: float) -> float:
        steps = 1.0 / v
        if abs(steps - round(steps)) > 1e-9:
            raise ValueError("gamma must be 1/n pixels for a whole n (1, 0.5, 0.2, 0.1, ...)")
        return v

    @field_validator("classes")
    @classmethod
    def _class_names(cls, v: list[str]) -> list[str]:
        if not v or not all(name.strip() for name in v) or len(set(v)) != len(v):
            raise ValueError("expected one or more distinct, non-empty class names")
        return v
