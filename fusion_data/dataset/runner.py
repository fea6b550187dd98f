"""Building one job: its recording's messages through the sync, ready frames into samples, samples to disk.

The recording streams through once (:class:`~fusion_data.dataset.stream.FrameLoop`,
the loop ``fusion detect`` shares); each camera frame whose wait is over
becomes a sample (:class:`~fusion_data.dataset.frames.FrameBuilder`)
that the :class:`~fusion_data.dataset.writer.SampleWriter` writes. A job whose
part list already holds samples (``--resume``) skips those; a finished job
leaves its result beside its part list, unless labels were missing.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import Any

from fusion_data.dataset.camera_fit import fit_camera
from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.frames import FrameBuilder, FramePreparer, preprocessor
from fusion_data.dataset.jobs import Job, JobResult
from fusion_data.dataset.label_sources import label_source
from fusion_data.dataset.parts import done_path, done_rows, part_path
from fusion_data.dataset.stream import FrameLoop
from fusion_data.dataset.sync import FrameSync
from fusion_data.dataset.topics import JobTopics, job_topics
from fusion_data.dataset.writer import SampleWriter
from fusion_data.files import atomic_write, fs_error
from fusion_data.ingest.recording import RawMessage, Recording
from fusion_data.rig import Rig


def run_job(job: Job, rig: Rig, cfg: BuildConfig, out: Path, progress: bool = False,
            position: int = 0) -> JobResult:
    """Build one job's samples into ``out`` (its part list records each finished sample).

    ``rig`` is the dataset's; a job with its own rig reads its recording with
    that one, its frames fitted to the dataset's image size
    (:mod:`~fusion_data.dataset.camera_fit`). ``progress`` shows a bar at line
    ``position`` (one line per parallel worker).

    Raises:
        InputError: a topic is missing, the labels cannot be read, or a file
            cannot be written (named with the cause).
    """
    t_start = time.perf_counter()
    result = JobResult(job.key, job.name, job.chunk)
    done = {row.id for row in done_rows(part_path(out, job.key))}
    source = job.rig or rig
    fit = fit_camera(source.camera, rig.camera.width, rig.camera.height, cfg.camera_fit, job.name)
    with Recording(job.paths, name=job.name) as rec:
        result.damage = rec.damage
        topics = job_topics(rec, source, cfg)
        pre = preprocessor(source, cfg, fit.camera)
        labels = label_source(cfg, Path(job.paths[0]), pre.camera, source, fit)
        prep = FramePreparer(job, cfg, rec, topics, pre, fit, source.time_offsets.camera_ns, result)
        frames = FrameBuilder(prep, labels, done)
        with SampleWriter(out, part_path(out, job.key)) as writer, _bar(job, rec, topics, progress, position) as bar:
            FrameLoop(job, source, cfg, rec, topics, result, _Builder(frames, writer, bar)).run()
        result.label_problems = labels.problems
    result.seconds = time.perf_counter() - t_start
    if not result.label_problems:  # a job with label problems stays unfinished for --resume
        marker = done_path(out, job.key)
        try:
            atomic_write(marker, json.dumps(asdict(result)))
        except OSError as err:
            raise fs_error(marker, err) from err
    return result


class _Builder:
    """The build's handler of ready frames: each one a sample, written; the bar moved on."""

    def __init__(self, frames: FrameBuilder, writer: SampleWriter, bar: Any) -> None:
        self.frames, self.writer, self.bar = frames, writer, bar

    def __call__(self, msg: RawMessage, sync: FrameSync[RawMessage]) -> None:
        before = self.frames.result.frames
        sample = self.frames.build(msg, sync)
        if sample is not None:
            self.writer.submit(sample)
        if self.bar is not None:
            self.bar.update(self.frames.result.frames - before)


@contextmanager
def _bar(job: Job, rec: Recording, topics: JobTopics, progress: bool, position: int) -> Iterator[Any]:
    """A progress bar over the job's frames (None without ``progress``)."""
    if not progress:
        yield None
        return
    from tqdm import tqdm

    total = rec.topics[topics.camera].count
    if job.start_ns is not None and job.stop_ns is not None:  # a chunk: its share of the frames
        t0, t1 = rec.span_ns
        total = round(total * (job.stop_ns - job.start_ns) / max(t1 - t0 + 1, 1))
    desc = job.name if job.start_ns is None else f"{job.name} [{job.chunk + 1}]"
    bar = tqdm(total=total, unit="frame", desc=desc, leave=False, position=position)
    try:
        yield bar
    finally:
        bar.close()
