"""Reading speed (``fusion bench ingest``): our reader and decoders against rosbags on the same file.

Three ways to get the points of every LiDAR scan of one recording, timed in
the same run: rosbags' reader with a minimal numpy view of the raw bytes (the
baseline: the least work that gets xyz), our ``Recording`` + ``decode_cloud``
(what the build uses), and rosbags' generic deserialiser (what a straight
rosbags user would write).
"""

from __future__ import annotations

import statistics
import struct
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fusion_data.bench import BenchReport
from fusion_data.errors import InputError
from fusion_data.ingest.decode import decode_cloud
from fusion_data.ingest.recording import Recording

#: The baseline views Livox points in place; PointCloud2 layouts vary too much for a minimal view.
LIVOX_TYPES = ("livox_ros_driver/msg/CustomMsg", "livox_ros_driver2/msg/CustomMsg")


@dataclass
class ReadRow:
    """One way of reading: median seconds over the repeats, scans and points per second."""

    name: str
    seconds: float
    scans: int
    points: int

    @property
    def scans_per_s(self) -> float:
        return self.scans / self.seconds


def _rosbags_view(path: Path, topic: str) -> tuple[int, int]:
    """rosbags' raw messages, xyz by a numpy view of a ROS1 Livox CustomMsg's points (the baseline)."""
    from rosbags.rosbag1 import Reader

    scans = points = 0
    with Reader(path) as r:
        conns = [c for c in r.connections if c.topic == topic]
        for _, _, raw in r.messages(conns):
            (flen,) = struct.unpack_from("<I", raw, 12)  # seq, sec, nsec, then the frame id
            start = 16 + flen + 8 + 4 + 1 + 3
            (n,) = struct.unpack_from("<I", raw, start)
            xyz = np.ndarray((n, 3), np.float32, raw, offset=start + 8, strides=(19, 4)).copy()  # x after offset_time
            scans += 1
            points += len(xyz)
    return scans, points


def _ours(path: Path, topic: str) -> tuple[int, int]:
    scans = points = 0
    with Recording([path]) as rec:
        for msg in rec.messages([topic]):
            points += len(decode_cloud(msg.msgtype, msg.data, msg.serialization).xyz)
            scans += 1
    return scans, points


def _rosbags_deserialise(path: Path, topic: str) -> tuple[int, int]:
    from rosbags.rosbag1 import Reader

    from fusion_data.ingest.typestore import typestore

    store = typestore("ros1")
    scans = points = 0
    with Reader(path) as r:
        conns = [c for c in r.connections if c.topic == topic]
        for c, _, raw in r.messages(conns):
            msg: Any = store.deserialize_ros1(raw, c.msgtype)  # a generated Livox CustomMsg class
            xyz = np.array([[p.x, p.y, p.z] for p in msg.points], np.float32)
            scans += 1
            points += len(xyz)
    return scans, points


def run_read_bench(path: Path, topic: str = "/livox/lidar", repeats: int = 5, slow_repeats: int = 1) -> list[ReadRow]:
    """Median time of each way over ``repeats`` runs (the generic deserialiser over ``slow_repeats``).

    The two fast ways alternate run by run, so that load from elsewhere on
    the machine falls on both alike.
    """
    if path.suffix != ".bag" or not path.is_file():
        raise InputError(f"{path}: the baseline reads ROS1 .bag files (give one, or no path for a synthetic one)")
    with Recording([path]) as rec:  # before rosbags, whose messages() of no connections yields every message
        rec.require("LiDAR", topic, LIVOX_TYPES)
    ways = (("rosbags raw + numpy view (baseline)", _rosbags_view, repeats),
            ("fusion Recording + decode_cloud", _ours, repeats),
            ("rosbags deserialise_ros1", _rosbags_deserialise, slow_repeats))
    times: dict[str, list[float]] = {name: [] for name, _, _ in ways}
    counts: dict[str, tuple[int, int]] = {}
    for name, fn, _ in ways:
        counts[name] = fn(path, topic)  # warm the page cache and the decoders
    for i in range(max(repeats, slow_repeats)):
        for name, fn, n in ways:
            if i < n:
                t = time.perf_counter()
                fn(path, topic)
                times[name].append(time.perf_counter() - t)
    return [ReadRow(name, statistics.median(times[name]), *counts[name]) for name, _, _ in ways]


def format_read_table(rows: list[ReadRow]) -> str:
    """A markdown table; every way must have read the same scans and points (the table says so)."""
    base = rows[0].scans_per_s
    lines = ["| reader | scans | points | s (median) | scans/s | points/s | vs baseline |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.name} | {r.scans} | {r.points} | {r.seconds:.3f} | {r.scans_per_s:.0f} "
                     f"| {r.points / r.seconds / 1e6:.2f} M | {100 * r.scans_per_s / base:.0f} % |")
    return "\n".join(lines)


def read_report(recording: Path | None = None, topic: str = "/livox/lidar", duration: float = 10.0,
                repeats: int = 5, say: Callable[[str], None] | None = None) -> BenchReport:
    """``fusion bench ingest``: :func:`run_read_bench` on ``recording``, or on a synthetic recording of
    ``duration`` seconds written to a temporary folder (``say`` tells when it is being written)."""
    with tempfile.TemporaryDirectory() as tmp:
        if recording is None:
            from fusion_data.synth.config import SynthConfig
            from fusion_data.synth.recorder import synthesize

            if say is not None:
                say(f"writing a {duration:g} s synthetic recording ...")
            recording = synthesize(SynthConfig(duration_s=duration), Path(tmp) / "bench.bag").path
        rows = run_read_bench(recording, topic, repeats=repeats)
    return BenchReport({"topic": topic, "repeats": repeats}, rows, [
        f"every scan of {topic}, points as float32 xyz; median of {repeats} reads (rosbags deserialise: 1), "
        "page cache warm",
        format_read_table(rows)])
