"""The data side of a training run: splits, normalisation, anchors and the loaders.

Bad label files fail when the run starts, not after an epoch; the XYZ
normalisation and (with ``--anchors auto``) the anchors come from the
training split; a resumed run takes both from its checkpoint.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from fusion_train.anchors import kmeans_anchors, mean_best_iou
from fusion_train.augment import letterbox_params
from fusion_train.config import Modality, TrainConfig
from fusion_train.data import (
    DetectionDataset,
    EpochSampler,
    Normalization,
    cache_fits,
    collate,
    estimate_xyz_scale,
    read_split,
)
from fusion_train.distributed import Dist

from fusion_data.dataset.reader import Dataset, SampleRow
from fusion_data.errors import FusionError, StateError

#: The build settings a model's input depends on, recorded in its checkpoints so that ``fusion detect`` makes
#: the same XYZ images from a recording.
PREPROCESS_KEYS = ("accumulate_ms", "k", "method", "gamma", "kernel", "kd_cap", "kr_mode", "sign", "deskew",
                   "pose_mode")


@dataclass
class RunData:
    """A run's dataset and its train and val rows (labels checked)."""

    ds: Dataset
    train_rows: list[SampleRow]
    val_rows: list[SampleRow]

    @classmethod
    def read(cls, dataset: str | Path, fingerprint: str | None = None, run: Path | None = None) -> RunData:
        """Open the dataset and read its splits.

        Raises:
            InputError: a bad dataset, split or label file.
            StateError: ``fingerprint`` (of the run being resumed) is not this dataset's.
        """
        ds = Dataset(dataset)
        own = ds.meta.get("fingerprint")
        if fingerprint and own and fingerprint != own:
            raise StateError(f"{dataset}: not the dataset run {run} was trained on (fingerprint differs)")
        train_rows = read_split(ds, "train")
        val_rows = ds.select(split="val")
        for row in (*train_rows, *val_rows):  # bad label files fail now, not after an epoch
            ds.boxes(row)
        return cls(ds, train_rows, val_rows)

    def identity(self) -> dict:
        """What a checkpoint records about the dataset (a resumed run must find the same fingerprint)."""
        whole = self.ds.identity()
        build = self.ds.meta.get("build") or {}
        return {"path": whole["path"], "fingerprint": str(whole["fingerprint"] or ""), "classes": whole["classes"],
                "channels": whole["channels"], "image_size": whole["image_size"],
                "build": {key: build.get(key) for key in PREPROCESS_KEYS if key in build}}

    def normalization(self, modality: Modality) -> Normalization:
        """The XYZ scales of the training split (none for an RGB model)."""
        scale = estimate_xyz_scale(self.ds, self.train_rows) if modality != "rgb" else (1.0, 1.0, 1.0)
        return Normalization(xyz_scale=(scale[0], scale[1], scale[2]))

    def anchors(self, imgsz: tuple[int, int], k: int, seed: int) -> tuple[list[list[float]], float]:
        """``k`` anchors from k-means on the training boxes as the letterbox scales them; their mean best IoU."""
        return auto_anchors(self.ds, self.train_rows, imgsz, seed, k)


def auto_anchors(ds: Dataset, rows: list, imgsz: tuple[int, int], seed: int,
                 k: int = 9) -> tuple[list[list[float]], float]:
    """k-means anchors of the training boxes as the letterbox scales them; and their mean best IoU."""
    scale, _ = letterbox_params((ds.width, ds.height), imgsz)
    wh = np.array([[b.width * scale, b.height * scale] for r in rows for b in ds.boxes(r)]).reshape(-1, 2)
    anchors = kmeans_anchors(wh, k, seed=seed)
    return [[round(float(w), 2), round(float(h), 2)] for w, h in anchors], mean_best_iou(wh, anchors)


@dataclass
class Loaders:
    """The training loader (sharded over the processes) and the val dataset (validated on rank 0)."""

    train: torch.utils.data.DataLoader
    sampler: EpochSampler
    val: DetectionDataset


def make_loaders(data: RunData, modality: Modality, norm: Normalization, cfg: TrainConfig, dist: Dist,
                 device: torch.device, workers: int, progress: bool) -> Loaders:
    """The loaders of a run; samples cached in memory when the config asks for it or they fit."""
    train_data = DetectionDataset(data.ds, data.train_rows, modality, norm, cfg.imgsz, cfg.augment, seed=cfg.seed)
    val_data = DetectionDataset(data.ds, data.val_rows, modality, norm, cfg.imgsz, None)
    n = len(data.train_rows) + len(data.val_rows)
    if cfg.cache == "ram" or (cfg.cache == "auto" and cache_fits(data.ds, n, dist.world)):
        train_data.preload(progress and dist.main)
        if dist.main:
            val_data.preload(progress)
    sampler = EpochSampler(len(data.train_rows), cfg.seed, True, dist.rank, dist.world)
    loader = torch.utils.data.DataLoader(train_data, batch_size=cfg.batch // dist.world, sampler=sampler,
                                         num_workers=workers, collate_fn=collate,
                                         pin_memory=device.type == "cuda", persistent_workers=workers > 0,
                                         drop_last=False, prefetch_factor=4 if workers > 0 else None)
    return Loaders(loader, sampler, val_data)


def unwrap_worker_errors(batches: Iterable) -> Iterator:
    """The loader's batches; an error of ours raised in a loader process comes back as its one line.

    (torch re-raises it in the main process with the worker's whole traceback in the message.)
    """
    it = iter(batches)
    while True:
        try:
            batch = next(it)
        except StopIteration:
            return
        except FusionError as err:
            text = str(err)
            if "Original Traceback" not in text:
                raise
            last = text.strip().splitlines()[-1]
            raise type(err)(last.split(": ", 1)[1] if ": " in last else last) from err
        yield batch
