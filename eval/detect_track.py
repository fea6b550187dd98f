"""``fusion detect``'s tracking: the detector's twist and the target's truth from the recording, the vEKF run
in time order, and Table IV.

:class:`Streams` collects, as the recording streams by, the body velocity
(the rig's ``velocity`` topic), the angular rate (``imu``, else the twist's
own), the detector's poses and the target's true pose (``target_pose``).
Camera frames leave the build's loop half a second after they arrive (the
sync waits for late scans), so every twist up to a frame's time is in when
the frame is tracked: :class:`Tracker` predicts through them, then updates
with the frame's Algorithm 1 estimate. Each prediction and update is a row
of ``track.csv``; where the truth is known, its error counts in Table IV
(RMSE and standard deviation per axis, of the vEKF and of Algorithm 1's raw
estimates, in the world frame).
"""

from __future__ import annotations

import bisect
import warnings
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from fusion_eval.detect_outputs import Outputs

from fusion_data.ingest.decode import imu_of, poses_of, velocity_of
from fusion_data.ingest.recording import RawMessage, Recording
from fusion_data.rig import Rig
from fusion_data.tracking.observation import Observation
from fusion_data.tracking.vekf import VEKF, VEKFConfig

#: The truth counts for an estimate within this many nanoseconds of it.
TRUTH_TOLERANCE_NS = 50_000_000
#: Poses kept behind the newest (for world positions of predictions), in seconds of stream.
KEEP_S = 5.0


@dataclass
class _Series:
    """Stamped samples in arrival order (recorders write each topic in stamp order), oldest dropped."""

    stamps: deque[int] = field(default_factory=deque)
    values: deque[np.ndarray] = field(default_factory=deque)

    def add(self, stamp: int, value: np.ndarray) -> None:
        self.stamps.append(stamp)
        self.values.append(value)

    def nearest(self, t: int, tolerance: int) -> np.ndarray | None:
        """The sample nearest ``t`` within ``tolerance`` ns (None without one); older ones are dropped."""
        while len(self.stamps) > 1 and self.stamps[1] <= t - int(KEEP_S * 1e9):
            self.stamps.popleft()
            self.values.popleft()
        if not self.stamps:
            return None
        i = bisect.bisect_left(self.stamps, t)
        best = min((j for j in (i - 1, i) if 0 <= j < len(self.stamps)), key=lambda j: abs(self.stamps[j] - t))
        return self.values[best] if abs(self.stamps[best] - t) <= tolerance else None


@dataclass
class Streams:
    """The recording's twist, angular rate, detector poses and target truth, as they stream by."""

    rig: Rig
    velocity: str | None
    imu: str | None
    pose: str | None
    truth: str | None
    twists: deque[tuple[int, np.ndarray, np.ndarray]] = field(default_factory=deque)
    rates: _Series = field(default_factory=_Series)
    poses: _Series = field(default_factory=_Series)
    targets: _Series = field(default_factory=_Series)

    @classmethod
    def of(cls, rec: Recording, rig: Rig) -> Streams:
        """The rig's topics the recording has (a missing one is None)."""
        t = rig.topics

        def have(name: str | None) -> str | None:
            return name if name is not None and name in rec.topics else None

        return cls(rig, have(t.velocity), have(t.imu), have(t.pose), have(t.target_pose))

    def handlers(self, rec: Recording) -> dict:
        """Message handlers by topic, for :class:`fusion_data.dataset.stream.FrameLoop`'s ``extra``."""
        frames = self.rig.frames
        out = {}
        if self.velocity:
            out[self.velocity] = lambda m: self.twists.append(velocity_of(rec.deserialize(m), m.msgtype))
        if self.imu:
            out[self.imu] = lambda m: self._rate(imu_of(rec.deserialize(m)))
        if self.pose:
            out[self.pose] = lambda m: self._poses(self.poses, rec, m, frames.body)
        if self.truth:
            out[self.truth] = lambda m: self._poses(self.targets, rec, m, "target")
        return out

    def _rate(self, imu: tuple[int, np.ndarray, np.ndarray, np.ndarray]) -> None:
        self.rates.add(imu[0], imu[2])

    def _poses(self, series: _Series, rec: Recording, msg: RawMessage, child: str) -> None:
        offset = self.rig.time_offsets.pose_ns
        for stamp, T in poses_of(rec.deserialize(msg), msg.msgtype, self.rig.frames.world, child):
            series.add(stamp + offset, T)


class Estimate(NamedTuple):
    """A frame's positions in the world frame: the one to report (the vEKF's, or without it Algorithm 1's),
    Algorithm 1's own, and the target's truth; None where there is none."""

    world: np.ndarray | None
    raw: np.ndarray | None
    truth: np.ndarray | None


class Tracker:
    """The vEKF over one recording: predictions through the twists, an update per Algorithm 1 estimate."""

    def __init__(self, rig: Rig, motion: str, streams: Streams, outputs: Outputs, name: str) -> None:
        self.streams, self.outputs, self.name = streams, outputs, name
        self.T_body_lidar = rig.extrinsics.T_body_lidar.matrix()
        self.ekf = VEKF(VEKFConfig.model_validate({"motion": motion, "T_body_sensor": rig.extrinsics.T_body_lidar}))
        self.enabled = streams.velocity is not None
        if not self.enabled:
            warnings.warn(f"{name}: the recording has no {rig.topics.velocity or 'velocity'} topic: detections and "
                          "Algorithm 1's positions are written, the vEKF is off", stacklevel=3)
        self.errors: dict[str, list[np.ndarray]] = {"vekf": [], "algorithm1": []}

    def frame(self, t: int, obs: Observation | None, T_world_lidar: np.ndarray) -> Estimate:
        """The frame at ``t``: predictions up to it, the update with ``obs``; its positions."""
        raw = None if obs is None else T_world_lidar[:3, :3] @ obs.position + T_world_lidar[:3, 3]
        truth = self._truth(t)
        if raw is not None:
            self._error("algorithm1", t, raw)
        if not self.enabled:
            return Estimate(raw, raw, truth)
        self._predict_until(t)
        if obs is None:
            world = self._row(t, T_world_lidar, "predict") if self.ekf.initialized else None
            return Estimate(world, None, truth)
        self.ekf.update(t, obs.position, obs.covariance)
        return Estimate(self._row(t, T_world_lidar, "update"), raw, truth)

    def finish(self) -> None:
        """Table IV of this recording into the outputs, where the truth was known."""
        table = {k: _stats(v) for k, v in self.errors.items() if v}
        if table:
            self.outputs.tables[self.name] = table

    def _predict_until(self, t: int) -> None:
        """Every twist stamped up to ``t``, each a prediction row once the filter has a state."""
        s = self.streams
        while s.twists and s.twists[0][0] <= t:
            stamp, v, w_twist = s.twists.popleft()
            if self.ekf.t_ns is not None and stamp < self.ekf.t_ns:
                continue  # a twist older than the filter's time (it was updated past it)
            rate = s.rates.nearest(stamp, TRUTH_TOLERANCE_NS) if s.imu else None
            self.ekf.predict(stamp, v, w_twist if rate is None else rate)
            if self.ekf.initialized:
                T_world_body = s.poses.nearest(stamp, TRUTH_TOLERANCE_NS)
                if T_world_body is not None:
                    self._row(stamp, T_world_body @ self.T_body_lidar, "predict")

    def _row(self, t: int, T_world_lidar: np.ndarray, kind: str) -> np.ndarray:
        """Write the filter's world estimate at ``t`` and count its error; the estimate."""
        p = self.ekf.world_position(T_world_lidar)
        var = np.diag(self.ekf.world_covariance(T_world_lidar))
        self.outputs.track(self.name, t, p, var, kind)
        self._error("vekf", t, p)
        return p

    def _truth(self, t: int) -> np.ndarray | None:
        """The target's true world position at ``t`` (None without a truth topic or a sample near ``t``)."""
        T = self.streams.targets.nearest(t, TRUTH_TOLERANCE_NS) if self.streams.truth else None
        return None if T is None else T[:3, 3]

    def _error(self, key: str, t: int, p: np.ndarray) -> None:
        truth = self._truth(t)
        if truth is not None:
            self.errors[key].append(p - truth)


def _stats(errors: list[np.ndarray]) -> dict:
    """Per-axis RMSE and standard deviation (m) of world-frame errors, and their count."""
    e = np.array(errors)
    return {"rmse": np.sqrt((e**2).mean(0)).round(4).tolist(), "std": e.std(0).round(4).tolist(), "n": len(e)}
