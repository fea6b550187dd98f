"""What a run records besides checkpoints: ``log.csv`` (one row per epoch), TensorBoard scalars, progress lines."""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fusion_data.errors import ConfigError, InputError
from fusion_data.files import atomic_write, fs_error

LOG_COLUMNS = ("epoch", "iteration", "lr", "loss", "box", "obj", "cls", "val_map50", "images_per_s", "seconds")
#: The loss parts summed over an epoch (the keys of :meth:`fusion_train.detectors.base.LossParts.items`).
LOSS_KEYS = ("loss", "box", "obj", "cls")


@dataclass(frozen=True)
class EpochRecord:
    """One finished epoch: its losses (means over the epoch's images), validation and speed."""

    epoch: int  # 1-based
    iteration: int
    lr: float
    losses: dict[str, float]
    val_map50: float | None
    images_per_s: float
    seconds: float

    def row(self) -> dict[str, str]:
        """The ``log.csv`` row."""
        return {"epoch": str(self.epoch), "iteration": str(self.iteration), "lr": f"{self.lr:.6g}",
                **{k: f"{self.losses[k]:.6g}" for k in LOSS_KEYS},
                "val_map50": "" if self.val_map50 is None else f"{self.val_map50:.6f}",
                "images_per_s": f"{self.images_per_s:.2f}", "seconds": f"{self.seconds:.2f}"}

    def line(self, epochs: int) -> str:
        """The progress line printed after the epoch."""
        r = self.row()
        return (f"epoch {self.epoch}/{epochs}: loss {r['loss']} (box {r['box']} obj {r['obj']} cls {r['cls']})"
                + (f", val mAP-50 {self.val_map50:.4f}" if self.val_map50 is not None else "")
                + f", {self.images_per_s:.1f} img/s")


def read_log(path: Path, upto_epoch: int) -> list[dict[str, str]]:
    """The rows of a run's ``log.csv`` up to an epoch (a resumed run drops the rows of the epoch it redoes)."""
    if not path.is_file():
        return []
    try:
        with open(path, newline="", encoding="utf-8") as f:
            return [r for r in csv.DictReader(f) if int(r["epoch"]) <= upto_epoch]
    except OSError as err:
        raise fs_error(path, err, "cannot read the training log") from err
    except (KeyError, ValueError, TypeError) as err:
        raise InputError(f"{path}: damaged training log (no integer epoch column)") from err


def write_log(path: Path, rows: list[dict[str, str]]) -> None:
    """Write ``log.csv`` atomically.

    Raises:
        InputError: it could not be written (the previous log stays).
    """
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, LOG_COLUMNS)
    w.writeheader()
    w.writerows(rows)
    try:
        atomic_write(path, buf.getvalue())
    except OSError as err:
        raise fs_error(path, err, "cannot write the training log") from err


def summary_writer_class() -> Any:
    """TensorBoard's ``SummaryWriter``.

    Raises:
        ConfigError: the tensorboard package is not installed.
    """
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as err:
        raise ConfigError("--tensorboard needs the tensorboard package (pip install tensorboard)") from err
    return SummaryWriter


class Scalars:
    """TensorBoard scalars of a run in ``folder`` (or nothing, when not asked for)."""

    def __init__(self, folder: Path | None) -> None:
        self.writer = summary_writer_class()(str(folder)) if folder is not None else None

    def add(self, record: EpochRecord) -> None:
        if self.writer is None:
            return
        for k in LOSS_KEYS:
            self.writer.add_scalar(f"train/{k}", record.losses[k], record.epoch)
        self.writer.add_scalar("train/lr", record.lr, record.epoch)
        if record.val_map50 is not None:
            self.writer.add_scalar("val/map50", record.val_map50, record.epoch)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
