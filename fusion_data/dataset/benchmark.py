"""Build speed and automatic-label quality (``fusion bench build``), on synthetic recordings.

Speed: the whole of ``build_dataset`` (read, decode, accumulate, project,
up-sample, encode and write the PNGs, labels, samples.csv) over the same
recordings, once with one worker held to one core, once with one worker free
to use the machine (its PNG writer thread runs beside it), and once per
further worker count asked for. Samples per second is samples written over
wall time, the set-up of the build included.

Labels: the same recording built with the synthetic sidecar's boxes and with
boxes projected from the recorded target-pose topic; the mean IoU of the two
over frames where the true box is at least ``min_px`` wide.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from fusion_data.dataset.build import build_dataset
from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.labels import Box
from fusion_data.dataset.manifest import Entry
from fusion_data.dataset.reader import Dataset
from fusion_data.ingest.recording import recording_name
from fusion_data.rig import Rig


@dataclass
class BuildRow:
    """One configuration: median wall seconds and the samples it wrote."""

    name: str
    workers: int
    seconds: float
    samples: int
    one_core: bool = False

    @property
    def rate(self) -> float:
        return self.samples / self.seconds


@dataclass
class LabelAgreement:
    """Automatic against true boxes: mean IoU, boxes compared, true boxes the automatic labels missed."""

    mean_iou: float
    boxes: int
    missed: int


def synth_recordings(folder: Path, count: int, duration_s: float) -> list[Path]:
    """``count`` GL recordings (ROS1 bags, raw images, CustomMsg) of ``duration_s``, seeds 0, 1, ..."""
    from fusion_data.synth.config import SynthConfig
    from fusion_data.synth.recorder import synthesize

    flights = ("circle", "square", "line", "hover")
    paths = []
    for i in range(count):
        cfg = SynthConfig(duration_s=duration_s, seed=i, flight=flights[i % len(flights)])
        paths.append(synthesize(cfg, folder / f"flight{i}.bag").path)
    return paths


def _entries(paths: list[Path]) -> list[Entry]:
    return [Entry([p], "GL", "train", name=recording_name(p)) for p in paths]


def _timed_build(paths: list[Path], rig: Rig, cfg: BuildConfig, out: Path, workers: int) -> tuple[float, int]:
    t = time.perf_counter()
    summary = build_dataset(_entries(paths), rig, cfg, out, overwrite=True, workers=workers)
    return time.perf_counter() - t, summary.samples


def run_build_bench(paths: list[Path], rig: Rig, cfg: BuildConfig, workers: list[int], repeats: int = 1,
                    folder: Path | None = None) -> list[BuildRow]:
    """Median build time of ``paths`` under ``cfg``: one worker on one core, then each count in ``workers``."""
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        out = Path(tmp) / "dataset"
        _timed_build(paths[:1], rig, cfg, out, 1)  # warm the page cache and the compiled kernels
        plans: list[tuple[str, int, list[int] | None]] = []
        if len(cores) > 1:
            plans.append(("1 worker, held to one core", 1, cores[:1]))
        plans += [(f"{w} worker{'s' if w > 1 else ''}", w, None) for w in workers]
        rows = []
        for name, w, pin in plans:
            times, samples = [], 0
            for _ in range(repeats):
                if pin:
                    os.sched_setaffinity(0, pin)
                try:
                    seconds, samples = _timed_build(paths, rig, cfg, out, w)
                finally:
                    if pin:
                        os.sched_setaffinity(0, cores)
                times.append(seconds)
            rows.append(BuildRow(name, w, statistics.median(times), samples, one_core=pin is not None))
    return rows


def _iou(a: Box, b: Box) -> float:
    iw = max(0.0, min(a.x1, b.x1) - max(a.x0, b.x0))
    ih = max(0.0, min(a.y1, b.y1) - max(a.y0, b.y0))
    inter = iw * ih
    return inter / (a.width * a.height + b.width * b.height - inter)


def label_agreement(path: Path, rig: Rig, cfg: BuildConfig, target_topic: str, min_px: float = 10.0,
                    folder: Path | None = None) -> LabelAgreement:
    """Build ``path`` with true and with automatic labels and compare the boxes frame by frame."""
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        def labelled(**labels: str) -> BuildConfig:  # the configured target model and box floor, another source
            return cfg.model_copy(update={"labels": cfg.labels.model_copy(update=labels)})

        truth = build_dataset(_entries([path]), rig, labelled(source="truth"), Path(tmp) / "truth")
        auto = build_dataset(_entries([path]), rig, labelled(source="topic", topic=target_topic), Path(tmp) / "auto")
        a, b = Dataset(truth.out), Dataset(auto.out)
        autos = {r.id: r for r in b.rows}
        ious, missed = [], 0
        for ra in a.rows:
            true = [x for x in a.boxes(ra) if x.width >= min_px]
            if not true:
                continue
            got = b.boxes(autos[ra.id]) if ra.id in autos else []
            if not got:
                missed += 1
                continue
            ious.append(max(_iou(true[0], g) for g in got))
    return LabelAgreement(statistics.fmean(ious) if ious else float("nan"), len(ious), missed)


def format_build_table(rows: list[BuildRow]) -> str:
    base = next((r for r in rows if r.workers == 1 and not r.one_core), rows[0]).rate
    lines = ["| configuration | s (median) | samples | samples/s | vs 1 worker |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.name} | {r.seconds:.2f} | {r.samples} | {r.rate:.1f} | {r.rate / base:.2f}x |")
    return "\n".join(lines)
