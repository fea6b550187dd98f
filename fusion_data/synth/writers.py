"""Recording writers: ROS1 .bag, ROS2 bag directories (mcap or sqlite3 storage), ROS1-profile MCAP.

All take already serialised messages (see ``encode.py``) and write them in
the order given, which the recorder keeps sorted by log time as a real
recorder does. The ROS1 bag and the ROS2 bags are written with rosbags; the
ROS1-profile MCAP with the mcap library, because rosbags writes MCAP only
inside ROS2 bags (CDR). Connection metadata (md5 sums and full message
definitions for ROS1, type hashes and QoS for ROS2) comes from the type store.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Protocol

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer

from fusion_data.ingest.typestore import Profile, typestore
from fusion_data.synth.config import Format

_ZERO = QosTime(0, 0)
_QOS_SENSOR = Qos(QosHistory.KEEP_LAST, 5, QosReliability.BEST_EFFORT, QosDurability.VOLATILE,
                  _ZERO, _ZERO, QosLiveliness.AUTOMATIC, _ZERO, False)
_QOS_RELIABLE = Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE,
                    _ZERO, _ZERO, QosLiveliness.AUTOMATIC, _ZERO, False)
_QOS_LATCHED = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
                   _ZERO, _ZERO, QosLiveliness.AUTOMATIC, _ZERO, False)


def profile_of(fmt: str) -> Profile:
    """Wire profile of a recording format: ROS1 serialisation or ROS2 CDR."""
    return "ros1" if fmt in ("bag", "mcap-ros1") else "ros2"


class RecordingWriter(Protocol):
    """What the recorder needs from a writer."""

    def add_topic(self, topic: str, msgtype: str, *, latched: bool = False, sensor: bool = False) -> object:
        """Register a topic; returns the handle :meth:`write` takes."""

    def write(self, handle: object, log_time_ns: int, data: bytes) -> None:
        """Write one serialised message at its log time."""

    def close(self) -> None:
        """Finish the file (indexes, metadata)."""

    def abort(self) -> None:
        """Release the file after a failure, without finishing it (the caller discards it)."""


class Ros1BagWriter:
    """ROS1 .bag (format 2.0), optionally with lz4 or bz2 chunk compression."""

    def __init__(self, path: Path, compression: str = "none") -> None:
        self._w = Ros1Writer(path)
        if compression != "none":
            self._w.set_compression(getattr(Ros1Writer.CompressionFormat, compression.upper()))
        self._w.open()
        self._store = typestore("ros1")

    def add_topic(self, topic: str, msgtype: str, *, latched: bool = False, sensor: bool = False) -> object:
        return self._w.add_connection(topic, msgtype, typestore=self._store, callerid="/fusion_synth",
                                      latching=1 if latched else None)

    def write(self, handle: object, log_time_ns: int, data: bytes) -> None:
        self._w.write(handle, log_time_ns, data)  # type: ignore[arg-type]

    def close(self) -> None:
        self._w.close()

    def abort(self) -> None:
        self._w.abort()


class Ros2BagWriter:
    """ROS2 bag directory (metadata.yaml + one storage file), mcap or sqlite3 storage."""

    def __init__(self, path: Path, storage: str) -> None:
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self._w = Ros2Writer(path, version=8, storage_plugin=plugin)
        self._w.open()
        self._store = typestore("ros2")

    def add_topic(self, topic: str, msgtype: str, *, latched: bool = False, sensor: bool = False) -> object:
        qos = _QOS_LATCHED if latched else _QOS_SENSOR if sensor else _QOS_RELIABLE
        return self._w.add_connection(topic, msgtype, typestore=self._store, offered_qos_profiles=[qos])

    def write(self, handle: object, log_time_ns: int, data: bytes) -> None:
        self._w.write(handle, log_time_ns, data)  # type: ignore[arg-type]

    def close(self) -> None:
        self._w.close()

    def abort(self) -> None:
        # rosbags' ROS2 writer has no abort; closing releases the storage file, which is discarded
        with contextlib.suppress(Exception):
            self._w.close()


class McapRos1Writer:
    """A bare .mcap file with the ``ros1`` profile (ros1msg schemas, ROS1-serialised messages)."""

    def __init__(self, path: Path) -> None:
        from mcap.writer import CompressionType, Writer

        self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._file, compression=CompressionType.LZ4)
        self._w.start(profile="ros1", library="fusion-synth")
        self._store = typestore("ros1")
        self._schemas: dict[str, int] = {}
        self._seq: dict[int, int] = {}

    def add_topic(self, topic: str, msgtype: str, *, latched: bool = False, sensor: bool = False) -> object:
        msgdef, md5 = self._store.generate_msgdef(msgtype)
        name = msgtype.replace("/msg/", "/")
        if name not in self._schemas:
            self._schemas[name] = self._w.register_schema(name=name, encoding="ros1msg", data=msgdef.encode())
        meta = {"md5sum": md5, "callerid": "/fusion_synth"}
        if latched:
            meta["latching"] = "1"
        channel = self._w.register_channel(topic=topic, message_encoding="ros1",
                                           schema_id=self._schemas[name], metadata=meta)
        self._seq[channel] = 0
        return channel

    def write(self, handle: object, log_time_ns: int, data: bytes) -> None:
        channel = int(handle)  # type: ignore[call-overload]
        self._w.add_message(channel, log_time=log_time_ns, data=data, publish_time=log_time_ns,
                            sequence=self._seq[channel])
        self._seq[channel] += 1

    def close(self) -> None:
        self._w.finish()
        self._file.close()

    def abort(self) -> None:
        self._file.close()


def open_writer(fmt: Format, path: Path, compression: str = "none") -> RecordingWriter:
    """A writer for ``fmt`` (:data:`fusion_data.synth.config.Format`) creating ``path``."""
    if fmt == "bag":
        return Ros1BagWriter(path, compression)
    if fmt in ("mcap", "db3"):
        return Ros2BagWriter(path, "mcap" if fmt == "mcap" else "sqlite3")
    if fmt == "mcap-ros1":
        return McapRos1Writer(path)
    raise ValueError(f"unknown recording format {fmt!r}")
