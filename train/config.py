"""Model and training configs (YAML presets in configs/model and configs/train, validated by pydantic).

A model config says which detector to build: its ``architecture`` (an entry
of :mod:`fusion_train.detectors`, Gaussian YOLOv3 by default) and the member
of that family: width and depth multipliers over Darknet-53 and the YOLOv3
neck (1.0 and 1.0 is the paper's full model), and the anchors in input pixels
(nine for Gaussian YOLOv3; the architecture checks the count). The input
channels and the class count are not part of it: they come from the modality
and the dataset, and are stored next to it in every checkpoint.

A training config holds everything else that shapes a run: input size, batch,
optimizer, schedule, loss options, augmentations and validation thresholds.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from fusion_data.config import StrictModel

#: The reference cfg's anchors (Gaussian YOLOv3 on BDD), in input pixels at 512x512, smallest first.
REFERENCE_ANCHORS = [[7, 10], [14, 24], [27, 43], [32, 97], [57, 64], [92, 109], [73, 175], [141, 178], [144, 291]]

#: The input channels of each modality, in the order the model sees them.
MODALITY_CHANNELS = {"fused": ("R", "G", "B", "X", "Y", "Z"), "rgb": ("R", "G", "B"), "xyz": ("X", "Y", "Z")}

Modality = Literal["fused", "rgb", "xyz"]


class ModelConfig(StrictModel):
    """One member of a detector family (by default Gaussian YOLOv3 / Darknet-53)."""

    architecture: str = Field("gaussian-yolov3", description="The detector (an entry of fusion_train.detectors); "
                              "configs and checkpoints without it are Gaussian YOLOv3.")
    name: str = "full"
    width: float = Field(1.0, gt=0, le=2, description="Channel multiplier (1.0: Darknet-53's 32..1024).")
    depth: float = Field(1.0, gt=0, le=2, description="Residual-block multiplier (1.0: stages of 1, 2, 8, 8, 4).")
    anchors: list[tuple[float, float]] = Field(default_factory=lambda: [(float(w), float(h))
                                                                        for w, h in REFERENCE_ANCHORS],
                                               description="(w, h) in input pixels, smallest first; Gaussian "
                                               "YOLOv3 takes nine: masks 6-8 go to stride 32, 3-5 to 16, 0-2 to 8.")

    @field_validator("anchors")
    @classmethod
    def _positive(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if any(w <= 0 or h <= 0 for w, h in v):
            raise ValueError("anchor sizes must be positive")
        return v

    @model_validator(mode="after")
    def _fits_the_architecture(self) -> ModelConfig:
        from fusion_train.detectors import architectures, get_detector  # the registry imports this module

        if self.architecture not in architectures():
            raise ValueError(f"architecture {self.architecture!r}: expected one of {', '.join(architectures())}")
        get_detector(self.architecture).check_config(self)
        return self


class LossConfig(StrictModel):
    """Options of the Gaussian YOLOv3 loss (defaults: the reference code)."""

    box: Literal["nll", "nll+giou"] = Field("nll", description="nll: Gaussian NLL on x, y, w, h (reference); "
                                            "nll+giou: GIoU for the box means, NLL for the sigmas (AlexeyAB).")
    gradient: Literal["autograd", "darknet"] = Field(
        "autograd", description="autograd: the true gradient; darknet: skip the sigmoid derivative of the box "
        "x, y means and the sigmas, as the reference's hand-written backward pass does.")
    iou_normalizer: float = Field(1.0, ge=0, description="Scale of the box-mean gradient (NLL or GIoU).")
    uc_normalizer: float = Field(1.0, ge=0, description="Scale of the sigma (uncertainty) gradient.")
    obj_normalizer: float = Field(1.0, ge=0, description="Scale of the objectness term.")
    ignore_thresh: float = Field(0.5, ge=0, le=1, description="Negatives whose best IoU exceeds this are ignored.")
    iou_thresh: float = Field(1.0, gt=0, le=1, description="Besides the best anchor, every anchor whose shape IoU "
                              "with a box exceeds this trains on it (AlexeyAB's iou_thresh; 1: the best only, as "
                              "the reference).")


class AugmentConfig(StrictModel):
    """Augmentations that keep RGB and XYZ consistent; each off at 0."""

    hflip: float = Field(0.5, ge=0, le=1, description="Probability of a horizontal flip (mirrors the scene: the "
                         "LiDAR y coordinate changes sign).")
    scale: float = Field(0.25, ge=0, lt=1, description="Random zoom in [1 - scale, 1 + scale] of both images.")
    translate: float = Field(0.1, ge=0, lt=1, description="Random shift, a fraction of the input size.")
    hue: float = Field(0.1, ge=0, le=0.5, description="RGB hue shift, a fraction of the colour circle.")
    saturation: float = Field(1.5, ge=1, description="RGB saturation factor in [1/s, s].")
    exposure: float = Field(1.5, ge=1, description="RGB brightness factor in [1/e, e].")
    mosaic: float = Field(0.0, ge=0, le=1, description="Probability of a 2x2 mosaic of four samples.")
    camera_dropout: float = Field(0.0, ge=0, le=1, description="Probability that a fused model's sample shows "
                                  "a camera that sees nothing (RGB black before the letterbox, as in complete "
                                  "darkness), so that it also learns to find the target from XYZ alone (modality "
                                  "dropout).")
    lidar_dropout: float = Field(0.0, ge=0, le=1, description="Probability that a fused model's sample shows a "
                                 "LiDAR that returned nothing (XYZ without data), so that it also learns to find "
                                 "the target from RGB alone; never together with camera_dropout on one sample.")
    xyz_zoom: Literal["keep", "range"] = Field(
        "range", description="What a zoom does to XYZ: range: the scene as if at 1/zoom its range (X, forward, "
        "divided by the zoom; Y and Z kept), what a sensor would see, and the better of the two in every "
        "measurement so far; keep: coordinates keep their values (a bigger target at the same range).")

    @model_validator(mode="after")
    def _one_modality_dropped_at_most(self) -> AugmentConfig:
        if self.camera_dropout + self.lidar_dropout > 1:
            raise ValueError(f"camera_dropout {self.camera_dropout} + lidar_dropout {self.lidar_dropout} exceeds 1 "
                             "(a sample loses one modality at most)")
        return self


class TrainConfig(StrictModel):
    """Everything that shapes a training run besides the model and the data."""

    epochs: int = Field(100, ge=1)
    batch: int = Field(16, ge=1, description="Images per optimizer step, over all processes.")
    imgsz: tuple[int, int] = Field((512, 512), description="Network input (width, height), multiples of 32.")
    optimizer: Literal["sgd", "adam"] = "sgd"
    lr: float = Field(0.001, gt=0, description="Peak learning rate (the reference cfg: 0.001 for SGD).")
    momentum: float = Field(0.9, ge=0, lt=1)
    weight_decay: float = Field(0.0005, ge=0)
    burn_in: int = Field(1000, ge=0, description="Iterations of lr * (i / burn_in)^4 warm-up, as darknet.")
    schedule: Literal["step", "cosine"] = "step"
    steps: tuple[float, float] = Field((0.8, 0.9), description="Step schedule: lr x0.1 at these fractions.")
    grad_clip: float = Field(10.0, ge=0, description="Max gradient norm (0: off).")
    ema: bool = Field(False, description="Keep an exponential moving average of the weights for validation.")
    ema_decay: float = Field(0.9999, gt=0, lt=1)
    ema_ramp: int = Field(2000, ge=1, description="Updates over which the EMA decay ramps up to ema_decay "
                          "(decay x (1 - exp(-updates / ema_ramp)); 2000 as ultralytics, for long runs).")
    amp: Literal["auto", "native", "on", "off"] = Field(
        "auto", description="Mixed precision (bf16 on a CPU, fp16 or bf16 on CUDA). auto: on for CUDA; native: on "
        "for CUDA and for a CPU that computes bf16 in hardware (AVX-512 BF16 or AMX), where it is faster; on: "
        "everywhere (a CPU without those instructions has no measured gain); off: nowhere.")
    channels_last: bool = Field(False, description="Train in the channels-last memory layout (NHWC), which "
                                "oneDNN's CPU convolutions and CUDA's tensor cores run faster; the same model, "
                                "other rounding.")
    loss: LossConfig = Field(default_factory=LossConfig)
    augment: AugmentConfig = Field(default_factory=AugmentConfig)
    workers: int = Field(-1, ge=-1, description="Data-loader processes per training process (-1: automatic).")
    cache: Literal["auto", "ram", "none"] = Field(
        "auto", description="Keep decoded train and val samples in memory (auto: when they fit in a quarter of "
        "the available memory).")
    val_conf: float = Field(0.005, ge=0, le=1, description="Score threshold of validation detections.")
    val_nms: float = Field(0.45, gt=0, le=1, description="NMS IoU of validation detections.")
    val_every: int = Field(1, ge=1, description="Validate every this many epochs (and after the last).")
    seed: int = Field(0, ge=0)

    @field_validator("amp", mode="before")
    @classmethod
    def _yaml_booleans(cls, v: object) -> object:
        # YAML reads a bare on / off as a boolean
        return {True: "on", False: "off"}.get(v, v) if isinstance(v, bool) else v

    @field_validator("imgsz")
    @classmethod
    def _multiple_of_32(cls, v: tuple[int, int]) -> tuple[int, int]:
        if any(s < 32 or s % 32 for s in v):
            raise ValueError(f"input size {v[0]}x{v[1]}: both sides must be positive multiples of 32")
        return v

    @model_validator(mode="after")
    def _ordered_steps(self) -> TrainConfig:
        if not 0 < self.steps[0] <= self.steps[1] <= 1:
            raise ValueError("steps must satisfy 0 < first <= second <= 1")
        return self
