"""One pass over a recording: scans and poses into the sync, each camera frame out once its wait is over.

The loop the build (:mod:`~fusion_data.dataset.runner`) and ``fusion detect``
share, so both see exactly the same frames with the same scans and poses. The
recording streams through once in log-time order (a chunk also reads the
stretch before it, for its first frames' scans). Scans and poses are decoded
into the :class:`~fusion_data.dataset.sync.FrameSync`; a camera frame whose
wait is over goes to ``on_frame`` with the sync; messages of any ``extra``
topic go to their handler as they come (``fusion detect`` takes the
detector's poses, velocity and IMU and the target's true pose this way).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.jobs import Job, JobResult
from fusion_data.dataset.skips import Skip
from fusion_data.dataset.sync import NS, FrameSync
from fusion_data.dataset.topics import JobTopics
from fusion_data.errors import FusionError
from fusion_data.ingest.decode import decode_cloud, poses_of
from fusion_data.ingest.recording import RawMessage, Recording
from fusion_data.preprocess.accumulate import Scan
from fusion_data.rig import Rig

OnFrame = Callable[[RawMessage, FrameSync[RawMessage]], None]


class FrameLoop:
    """The message loop of one job: its window of the recording, each ready camera frame to ``on_frame``."""

    def __init__(self, job: Job, rig: Rig, cfg: BuildConfig, rec: Recording, topics: JobTopics, result: JobResult,
                 on_frame: OnFrame, extra: Mapping[str, Callable[[RawMessage], None]] | None = None) -> None:
        self.job, self.rig, self.cfg, self.rec, self.topics, self.result = job, rig, cfg, rec, topics, result
        self.on_frame, self.extra = on_frame, dict(extra or {})
        self.tolerance_ns = int(cfg.pose_tolerance_ms * 1e6)
        self.hold_ns = int(cfg.sync_window_ms * 1e6)
        self.k = cfg.scans(rig.lidar)
        self.sync: FrameSync[RawMessage] = FrameSync(self.k, self.hold_ns, self.tolerance_ns)

    def run(self) -> None:
        """Read the job's window of the recording and hand out every frame in it."""
        for msg in self.rec.messages(self.topics.names | set(self.extra), *self._window()):
            if not self._take(msg):
                continue
            for frame in self.sync.ready(msg.log_ns):
                self.on_frame(frame, self.sync)
            self.sync.trim()
        for frame in self.sync.drain():
            self.on_frame(frame, self.sync)

    def _window(self) -> tuple[int | None, int | None]:
        """Log times to read: a chunk also reads the stretch before it, for its first frames' scans and poses."""
        job = self.job
        preroll = int(self.k * self.rig.lidar.scan_period_s * NS) + self.hold_ns + self.tolerance_ns + NS
        start = None if job.start_ns is None else job.start_ns - preroll
        stop = None if job.stop_ns is None else job.stop_ns + self.hold_ns + self.tolerance_ns
        return start, stop

    def _take(self, msg: RawMessage) -> bool:
        """Put a message where it belongs (an ``extra`` handler sees it first, even on the sync's own topics);
        False for a scan that does not decode (counted) and a message of an extra topic only."""
        offsets, frames = self.rig.time_offsets, self.rig.frames
        target = self.topics.target
        handler = self.extra.get(msg.topic)
        if handler is not None:
            handler(msg)
            if msg.topic not in self.topics.names:
                return False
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
