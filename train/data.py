"""Training and evaluation data from an RGBXYZ dataset folder (format version 1), as torch tensors.

Reads only the documented format (through :class:`fusion_data.dataset.reader.Dataset`),
so any dataset in that format trains, however it was made.

Input normalisation, stored in every checkpoint (:class:`Normalization`):

- RGB: ``value / 255`` in R, G, B order; letterbox padding 127 / 255 (darknet's 0.5 grey in 8 bits).
- XYZ: each coordinate in metres divided by its root-mean-square over the
  valid pixels of the training split, so each channel has unit RMS; pixels
  without LiDAR data stay 0 (as in the dataset), padding is 0 too. No mean is
  subtracted, so "no data" stays distinguishable: x (forward range) is
  positive wherever there is a return.

Channels by modality: ``fused`` R, G, B, X, Y, Z; ``rgb`` R, G, B; ``xyz`` X, Y, Z.

Augmentation randomness comes from ``(seed, epoch, index)`` alone, so a
resumed run and a run with a different number of loader processes see the
same images.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch
from fusion_train import augment
from fusion_train.config import MODALITY_CHANNELS, AugmentConfig, Modality
from torch.utils.data import Sampler

from fusion_data.dataset.format import decode_xyz
from fusion_data.dataset.reader import Dataset, SampleRow
from fusion_data.errors import InputError

#: Training samples read to estimate the XYZ scales.
XYZ_SCALE_SAMPLES = 64


@dataclass(frozen=True)
class Normalization:
    """How raw pixels become network inputs (see the module docstring)."""

    rgb_scale: float = 255.0
    xyz_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    rgb_pad: float = 127 / 255
    xyz_pad: float = 0.0

    def to_dict(self) -> dict:
        """Plain values for checkpoints and export metadata."""
        d = asdict(self)
        d["xyz_scale"] = [float(v) for v in self.xyz_scale]
        return d

    @classmethod
    def from_dict(cls, d: object) -> Normalization:
        """Inverse of :meth:`to_dict`.

        Raises:
            ValueError: not such a block: a key missing, a value not a finite number, a scale not positive,
                ``xyz_scale`` not three values (the message says which).
        """
        if not isinstance(d, dict):
            raise ValueError(f"expected a mapping, got {type(d).__name__}")
        missing = [k for k in ("rgb_scale", "xyz_scale", "rgb_pad", "xyz_pad") if k not in d]
        if missing:
            raise ValueError(f"lacks {', '.join(missing)}")
        xyz = d["xyz_scale"]
        if not isinstance(xyz, (list, tuple)) or len(xyz) != 3:
            raise ValueError(f"xyz_scale {xyz!r}: expected three scales")
        values = {"rgb_scale": d["rgb_scale"], "xyz_scale x": xyz[0], "xyz_scale y": xyz[1], "xyz_scale z": xyz[2],
                  "rgb_pad": d["rgb_pad"], "xyz_pad": d["xyz_pad"]}
        for key, v in values.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{key} {v!r}: expected a finite number")
            if "scale" in key and v <= 0:
                raise ValueError(f"{key} {v!r}: a scale must be positive")
        return cls(float(d["rgb_scale"]), (float(xyz[0]), float(xyz[1]), float(xyz[2])), float(d["rgb_pad"]),
                   float(d["xyz_pad"]))


def estimate_xyz_scale(ds: Dataset, rows: Sequence[SampleRow], n: int = XYZ_SCALE_SAMPLES) -> tuple[float, ...]:
    """Per-channel RMS (metres) of the valid XYZ pixels of up to ``n`` evenly spaced rows."""
    if not rows:
        raise InputError(f"{ds.root}: no training samples to estimate the XYZ normalisation from")
    picks = [rows[i] for i in np.linspace(0, len(rows) - 1, min(n, len(rows))).round().astype(int)]
    sq, count = np.zeros(3), 0
    for row in picks:
        xyz, valid = decode_xyz(ds.read_xyz(row))  # the XYZ file only: the image is not needed
        v = xyz[valid].astype(np.float64)
        sq += (v * v).sum(0)
        count += len(v)
    if count == 0:
        return (1.0, 1.0, 1.0)
    rms = np.sqrt(sq / count)
    return tuple(float(max(r, 1e-3)) for r in rms)


def to_input(bgr: np.ndarray, xyz: np.ndarray, modality: Modality, norm: Normalization) -> np.ndarray:
    """BGR uint8 + XYZ metres (H, W, 3 each) -> normalised (C, H, W) float32 for the modality."""
    channels = MODALITY_CHANNELS[modality]
    out = np.empty((len(channels), *bgr.shape[:2]), np.float32)
    for i, c in enumerate(channels):  # one pass per channel, straight into the (C, H, W) layout
        if c in "RGB":
            np.multiply(bgr[..., "BGR".index(c)], np.float32(1.0 / norm.rgb_scale), out=out[i], dtype=np.float32)
        else:
            np.multiply(xyz[..., "XYZ".index(c)], np.float32(1.0 / norm.xyz_scale["XYZ".index(c)]), out=out[i])
    return out


def load_raw(ds: Dataset, row: SampleRow) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sample as BGR uint8, its XYZ PNG as stored (uint16, encoded) and boxes (N, 5) in edge coordinates."""
    bgr, png = ds.read_images(row)
    boxes = np.array([[b.cls, b.x0 + 0.5, b.y0 + 0.5, b.x1 + 0.5, b.y1 + 0.5] for b in ds.boxes(row)],
                     np.float64).reshape(-1, 5)
    return bgr, png, boxes


@dataclass(frozen=True)
class Letterbox:
    """The map from dataset pixels (edge coordinates) to network input pixels: ``p_in = scale * p + shift``."""

    scale: float
    shift: tuple[float, float]

    def to_image(self, boxes: np.ndarray) -> np.ndarray:
        """(N, 4) corner boxes in input pixels -> dataset pixels (edge coordinates)."""
        out = np.asarray(boxes, np.float64).copy()
        out[:, [0, 2]] = (out[:, [0, 2]] - self.shift[0]) / self.scale
        out[:, [1, 3]] = (out[:, [1, 3]] - self.shift[1]) / self.scale
        return out


def letterboxed(bgr: np.ndarray, png: np.ndarray, boxes: np.ndarray, imgsz: tuple[int, int]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, Letterbox]:
    """A frame (BGR, XYZ as its PNG codes, boxes) letterboxed into the network input: what evaluation and
    ``fusion detect`` feed a model, and the map back to the frame's pixels."""
    s, shift = augment.letterbox_params((bgr.shape[1], bgr.shape[0]), imgsz)
    bgr, png, boxes = augment.affine(bgr, png, boxes, s, shift, imgsz)
    return bgr, png, boxes, Letterbox(s, shift)


class DetectionDataset(torch.utils.data.Dataset):
    """Samples of one split as ``(input, targets, index)``; keys are ``(index, epoch)`` pairs.

    ``targets`` is an (N, 5) float32 tensor ``class, cx, cy, w, h`` in input
    pixels. With ``augment`` None the sample is only letterboxed (evaluation).

    Args:
        ds: the dataset.
        rows: the samples (a split, or some subsets of it).
        modality: fused, rgb or xyz.
        norm: the input normalisation.
        imgsz: network input (width, height).
        augment: augmentation settings, or None.
        seed: base of the per-sample random streams.
    """

    def __init__(self, ds: Dataset, rows: Sequence[SampleRow], modality: Modality, norm: Normalization,
                 imgsz: tuple[int, int], augment: AugmentConfig | None = None, seed: int = 0) -> None:
        if modality not in MODALITY_CHANNELS:
            raise InputError(f"modality {modality!r}: expected one of {', '.join(MODALITY_CHANNELS)}")
        self.ds, self.rows, self.modality, self.norm = ds, list(rows), modality, norm
        self.imgsz = tuple(imgsz)
        self.augment, self.seed = augment, seed
        self._cache: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None

    def preload(self, progress: bool = False) -> None:
        """Read every sample into memory once (the PNGs' decoding is most of a sample's cost).

        Called before the loader starts its processes, which then share the
        arrays copy-on-write. About ``9 * width * height`` bytes per sample.
        """
        rows = self.rows
        if progress:
            from tqdm import tqdm

            rows = tqdm(rows, desc="caching samples", unit="sample", leave=False, dynamic_ncols=True)
        self._cache = [load_raw(self.ds, row) for row in rows]

    def _raw(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._cache is not None:
            return self._cache[index]
        return load_raw(self.ds, self.rows[index])

    def __len__(self) -> int:
        return len(self.rows)

    def letterbox(self, index: int) -> Letterbox:
        """The evaluation letterbox of a sample (the dataset's image size is the same for all)."""
        s, shift = augment.letterbox_params((self.ds.width, self.ds.height), self.imgsz)
        return Letterbox(s, shift)

    def __getitem__(self, key: int | tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor, int]:
        index, epoch = key if isinstance(key, tuple) else (key, 0)
        cfg = self.augment
        if cfg is None:
            bgr, png, boxes, _ = letterboxed(*self._raw(index), (self.imgsz[0], self.imgsz[1]))
        else:
            rng = np.random.default_rng([self.seed, epoch, index])
            if cfg.mosaic and rng.random() < cfg.mosaic:
                others = rng.integers(0, len(self.rows), 3)
                parts = [self._augmented_raw(int(i), rng, cfg) for i in (index, *others)]
                bgr, png, boxes = augment.mosaic(parts, self.imgsz, rng, cfg.xyz_zoom == "range")
            else:
                bgr, png, boxes = self._augmented_raw(index, rng, cfg)
                scale, shift = augment.random_affine((bgr.shape[1], bgr.shape[0]), self.imgsz, rng, cfg.scale,
                                                     cfg.translate)
                bgr, png, boxes = augment.affine(bgr, png, boxes, scale, shift, self.imgsz)
                if cfg.xyz_zoom == "range" and self.modality != "rgb":
                    png = augment.range_zoom(png, scale / self.letterbox(index).scale)
            if self.modality != "xyz":  # after the warp: the jitter costs the input's size, not the image's
                bgr = augment.hsv(bgr, rng, cfg.hue, cfg.saturation, cfg.exposure)
        xyz, _ = decode_xyz(png)
        x = torch.from_numpy(to_input(bgr, xyz, self.modality, self.norm))
        t = np.zeros((len(boxes), 5), np.float32)
        if len(boxes):
            t[:, 0] = boxes[:, 0]
            t[:, 1] = (boxes[:, 1] + boxes[:, 3]) / 2
            t[:, 2] = (boxes[:, 2] + boxes[:, 4]) / 2
            t[:, 3] = boxes[:, 3] - boxes[:, 1]
            t[:, 4] = boxes[:, 4] - boxes[:, 2]
        return x, torch.from_numpy(t), index

    def _augmented_raw(self, index: int, rng: np.random.Generator,
                     cfg: AugmentConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A sample at the dataset's size, maybe mirrored, and for a fused model maybe with a dark camera or an
        empty LiDAR."""
        bgr, png, boxes = self._raw(index)
        if cfg.hflip and rng.random() < cfg.hflip:
            bgr, png, boxes = augment.hflip(bgr, png, boxes)
        if self.modality == "fused" and (cfg.camera_dropout or cfg.lidar_dropout):
            u = rng.random()  # one draw: a sample loses at most one modality
            if u < cfg.camera_dropout:
                bgr = np.zeros_like(bgr)  # a camera that sees nothing; the warp that follows adds the padding
            elif u < cfg.camera_dropout + cfg.lidar_dropout:
                png = np.zeros_like(png)  # a LiDAR that returned nothing: every pixel without data
        return bgr, png, boxes


def cache_fits(ds: Dataset, n_samples: int, processes: int = 1, fraction: float = 0.25) -> bool:
    """Whether ``n_samples`` decoded samples (per process) fit in ``fraction`` of the available memory."""
    need = n_samples * ds.width * ds.height * 9 * processes
    try:
        available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return False
    return need <= fraction * available


def collate(batch: list[tuple[torch.Tensor, torch.Tensor, int]]) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """Stack inputs; targets become one (N, 6) tensor ``image, class, cx, cy, w, h``."""
    images = torch.stack([b[0] for b in batch])
    targets = [torch.cat([torch.full((len(b[1]), 1), float(i)), b[1]], 1) for i, b in enumerate(batch)]
    return images, torch.cat(targets) if targets else torch.zeros(0, 6), [b[2] for b in batch]


class EpochSampler(Sampler):
    """Yields ``(index, epoch)`` keys: a seeded shuffle per epoch, sharded over distributed ranks.

    Every rank draws the same permutation (seed + epoch) and takes every
    ``world``-th index from ``rank``, padded so that all ranks take the same
    number of steps.
    """

    def __init__(self, n: int, seed: int, shuffle: bool = True, rank: int = 0, world: int = 1) -> None:
        self.n, self.seed, self.shuffle, self.rank, self.world = n, seed, shuffle, rank, world
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """The epoch whose order (and augmentation streams) to yield next."""
        self.epoch = epoch

    def __len__(self) -> int:
        return math.ceil(self.n / self.world)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
            order = torch.randperm(self.n, generator=g).tolist()
        else:
            order = list(range(self.n))
        total = len(self) * self.world
        order = (order * math.ceil(total / max(self.n, 1)))[:total]
        return iter((i, self.epoch) for i in order[self.rank::self.world])


def read_split(ds: Dataset, split: str) -> list[SampleRow]:
    """The rows of a split, or a clear error naming the dataset and the splits it has."""
    rows = ds.select(split=split)
    if not rows:
        have = sorted({r.split for r in ds.rows})
        raise InputError(f"{ds.root}: no samples in split {split!r} (splits: {', '.join(have) or 'none'})")
    return rows

