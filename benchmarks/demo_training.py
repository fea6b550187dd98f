"""How the demo trains its three models on a CPU: one after another, or at the same time in processes.

    python benchmarks/demo_training.py DATASET [--epochs 2] [--out /tmp/demo-training]

DATASET is a demo dataset (``fusion demo`` writes one to runs/demo/dataset). It times
one model trained in this process with every core, then the three models trained at
once by ``fusion_train.pool.train_jobs`` (one process each, with an equal share of the cores),
with the demo's default settings and no validation until the last epoch. Wall times
include loading the sample cache, the processes' start and the last validation.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from fusion_pipeline.preset import load_preset, train_settings
from fusion_pipeline.stages import MODALITIES
from fusion_train.data import read_split
from fusion_train.pool import TrainJob, train_jobs

from fusion_data.dataset.reader import Dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("/tmp/demo-training"))
    args = parser.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    settings = train_settings(load_preset("default").replace(epochs=args.epochs, val_every=10**6))
    images = len(read_split(Dataset(args.dataset), "train")) * args.epochs
    t = time.perf_counter()
    train_jobs([TrainJob("one model", args.dataset, "fused", args.out / "alone")], *settings, "cpu", False, print)
    one = time.perf_counter() - t
    t = time.perf_counter()
    train_jobs([TrainJob(m, args.dataset, m, args.out / m) for m in MODALITIES], *settings, "cpu", False, print)
    three = time.perf_counter() - t
    print(f"| one model in one process, all cores | {one:.0f} s | {images / one:.1f} images/s |")
    print(f"| three models at once, one process each | {three:.0f} s | {3 * images / three:.1f} images/s together |")
    print(f"three models one after another: {3 * one:.0f} s; at once: {three:.0f} s ({3 * one / three:.2f}x faster)")


if __name__ == "__main__":  # the training processes are spawned: they import this file
    main()
