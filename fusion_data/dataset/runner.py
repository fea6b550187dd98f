"""Building one job: its recording's messages through the sync, ready frames into samples, samples to disk.

The recording streams through once in log-time order (a chunk also reads the
stretch before it, for its first frames' scans). Scans and poses are decoded
into the :class:`~fusion_data.dataset.sync.FrameSync`; each camera frame whose
wait is over becomes a sample (:class:`~fusion_data.dataset.frames.FrameBuilder`)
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
from fusion_data.dataset.frames import FrameBuilder, preprocessor
from fusion_data.dataset.jobs import Job, JobResult
from fusion_data.dataset.label_sources import label_source
from fusion_data.dataset.parts import done_path, done_rows, part_path
from fusion_data.dataset.skips import Skip
from fusion_data.dataset.sync import NS, FrameSync
from fusion_data.dataset.topics import JobTopics, job_topics
from fusion_data.dataset.writer import SampleWriter
from fusion_data.errors import FusionError
from fusion_data.files import atomic_write, fs_error
from fusion_data.ingest.decode import decode_cloud, poses_of
from fusion_data.ingest.recording import RawMessage, Recording
from fusion_data.preprocess.accumulate import Scan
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
        frames = FrameBuilder(job, cfg, rec, topics, labels, pre, fit, source.time_offsets.camera_ns, done, result)
        with SampleWriter(out, part_path(out, job.key)) as writer, _bar(job, rec, topics, progress, position) as bar:
            _JobStream(job, source, cfg, rec, topics, frames, writer, bar).run()
        result.label_problems = labels.problems
    result.seconds = time.perf_counter() - t_start
    if not result.label_problems:  # a job with label problems stays unfinished for --resume
        marker = done_path(out, job.key)
        try:
            atomic_write(marker, json.dumps(asdict(result)))
        except OSError as err:
            raise fs_error(marker, err) from err
    return result


class _JobStream:
    """The message loop of one job: scans and poses into the sync, ready frames built and written."""

    def __init__(self, job: Job, rig: Rig, cfg: BuildConfig, rec: Recording, topics: JobTopics,
                 frames: FrameBuilder, writer: SampleWriter, bar: Any) -> None:
        self.job, self.rig, self.cfg, self.rec, self.topics = job, rig, cfg, rec, topics
        self.frames, self.writer, self.bar, self.result = frames, writer, bar, frames.result
        self.tolerance_ns = int(cfg.pose_tolerance_ms * 1e6)
        self.hold_ns = int(cfg.sync_window_ms * 1e6)
        self.k = cfg.scans(rig.lidar)
        self.sync: FrameSync[RawMessage] = FrameSync(self.k, self.hold_ns, self.tolerance_ns)

    def run(self) -> None:
        """Read the job's window of the recording and build every frame in it."""
        for msg in self.rec.messages(self.topics.names, *self._window()):
            if not self._take(msg):
                continue
            for frame in self.sync.ready(msg.log_ns):
                self._build(frame)
            self.sync.trim()
        for frame in self.sync.drain():
            self._build(frame)

    def _window(self) -> tuple[int | None, int | None]:
        """Log times to read: a chunk also reads the stretch before it, for its first frames' scans and poses."""
        job = self.job
        preroll = int(self.k * self.rig.lidar.scan_period_s * NS) + self.hold_ns + self.tolerance_ns + NS
        start = None if job.start_ns is None else job.start_ns - preroll
        stop = None if job.stop_ns is None else job.stop_ns + self.hold_ns + self.tolerance_ns
        return start, stop

    def _take(self, msg: RawMessage) -> bool:
        """Put a message where it belongs; False for a scan that does not decode (counted)."""
        offsets, frames = self.rig.time_offsets, self.rig.frames
        target = self.topics.target
        if msg.topic == self.topics.lidar.topic:
            try:
                cloud = decode_cloud(msg.msgtype, msg.data, msg.serialization)
            except FusionError as err:
                self.result.skip(Skip("lidar_decode", str(err)))
                return False
            stamp = cloud.stamp_ns + offsets.lidar_ns
            if not self.sync.add_scan(Scan(cloud.xyz, stamp, cloud.offsets_ns)):
                self.result.skip(Skip("duplicate_scan", f"{self.job.name}: two scans at {stamp} ns"))
        elif self.topics.pose is not None and msg.topic == self.topics.pose.topic:
            for stamp, T in poses_of(self.rec.deserialize(msg), msg.msgtype, frames.world, frames.body):
                self.sync.add_pose(stamp + offsets.pose_ns, T)
        elif target is not None and msg.topic == target.topic:
            for stamp, T in poses_of(self.rec.deserialize(msg), msg.msgtype, frames.world,
                                     self.cfg.labels.target_frame):
                self.sync.add_target(stamp + offsets.pose_ns, T)
        else:
            self.sync.add_frame(msg.log_ns, msg)
        return True

    def _build(self, msg: RawMessage) -> None:
        before = self.result.frames
        sample = self.frames.build(msg, self.sync)
        if sample is not None:
            self.writer.submit(sample)
        if self.bar is not None:
            self.bar.update(self.result.frames - before)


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
