"""A sequential reader for ROS1 bags whose index is missing or damaged (a recording cut short).

rosbags reads a bag through the index at its end and refuses one without it,
which is what a bag looks like when the recorder was killed or the disk
filled up. This reader walks the records from the start instead (bag format
2.0: connection and message records, inside chunks that may be bz2 or lz4
compressed) and stops at the first record that is cut off, reporting the
byte offset. Everything before the damage is usable.
"""

from __future__ import annotations

import bz2
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

MAGIC = b"#ROSBAG V2.0\n"
OP_MESSAGE, OP_BAG_HEADER, OP_INDEX, OP_CHUNK, OP_CHUNK_INFO, OP_CONNECTION = 0x02, 0x03, 0x04, 0x05, 0x06, 0x07


class Ros1FormatError(Exception):
    """The bytes are not a ROS1 bag (version 2.0)."""


@dataclass
class Ros1Connection:
    """A connection record: topic, message type, md5 and full message definition."""

    id: int
    topic: str
    msgtype: str  # as written in the bag, e.g. sensor_msgs/Image
    md5sum: str
    msgdef: str


@dataclass
class StreamState:
    """Where a sequential read stopped: ``damaged`` with the offset and reason when it ended early."""

    connections: dict[int, Ros1Connection] = field(default_factory=dict)
    damaged: bool = False
    offset: int = 0
    reason: str = ""


def _fields(header: bytes) -> dict[str, bytes]:
    out, pos = {}, 0
    while pos + 4 <= len(header):
        (n,) = struct.unpack_from("<I", header, pos)
        pos += 4
        entry = header[pos : pos + n]
        pos += n
        name, _, value = entry.partition(b"=")
        out[name.decode("ascii", "replace")] = value
    return out


def _records(buf: bytes, start: int, state: StreamState) -> Iterator[tuple[int, dict[str, bytes], bytes]]:
    """(offset, header fields, data) of consecutive records in ``buf`` from ``start``."""
    pos = start
    while pos < len(buf):
        if pos + 4 > len(buf):
            state.damaged, state.offset, state.reason = True, pos, "record header length cut off"
            return
        (hlen,) = struct.unpack_from("<I", buf, pos)
        if pos + 4 + hlen + 4 > len(buf):
            state.damaged, state.offset, state.reason = True, pos, "record header cut off"
            return
        header = buf[pos + 4 : pos + 4 + hlen]
        (dlen,) = struct.unpack_from("<I", buf, pos + 4 + hlen)
        data_start = pos + 8 + hlen
        if data_start + dlen > len(buf):
            state.damaged, state.offset, state.reason = True, pos, f"record data cut off ({dlen} bytes expected)"
            return
        yield pos, _fields(header), buf[data_start : data_start + dlen]
        pos = data_start + dlen


def _decompress(kind: str, data: bytes) -> bytes:
    if kind == "none":
        return data
    if kind == "bz2":
        return bz2.decompress(data)
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise Ros1FormatError(f"unknown chunk compression {kind!r}")


def read_sequential(path: Path, state: StreamState) -> Iterator[tuple[Ros1Connection, int, bytes]]:
    """(connection, log time ns, raw message) in file order, until the end or the first damaged record.

    ``state`` collects the connections and, at the end, whether and where the
    read stopped early.
    """
    buf = Path(path).read_bytes() if Path(path).stat().st_size < (1 << 31) else None
    if buf is None:  # a very large bag: map it instead of reading it into memory
        import mmap

        with open(path, "rb") as f:
            buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)  # type: ignore[assignment]
    if bytes(buf[: len(MAGIC)]) != MAGIC:
        raise Ros1FormatError(f"{path}: not a ROS1 bag (version 2.0 magic missing)")

    def handle(fields: dict[str, bytes], data: bytes) -> Iterator[tuple[Ros1Connection, int, bytes]]:
        op = fields.get("op", b"\0")[0]
        if op == OP_CONNECTION:
            conn_id = struct.unpack("<I", fields["conn"])[0]
            info = _fields(data)
            state.connections[conn_id] = Ros1Connection(
                conn_id, fields.get("topic", info.get("topic", b"")).decode(), info.get("type", b"").decode(),
                info.get("md5sum", b"").decode(), info.get("message_definition", b"").decode(),
            )
        elif op == OP_MESSAGE:
            conn_id = struct.unpack("<I", fields["conn"])[0]
            sec, nsec = struct.unpack("<II", fields["time"])
            conn = state.connections.get(conn_id)
            if conn is not None:
                yield conn, sec * 1_000_000_000 + nsec, data

    for pos, fields, data in _records(buf, len(MAGIC), state):  # type: ignore[arg-type]
        op = fields.get("op", b"\0")[0]
        if op == OP_CHUNK:
            kind = fields.get("compression", b"none").decode()
            try:
                inner = _decompress(kind, bytes(data))
            except Exception as err:  # noqa: BLE001 - a damaged chunk ends the usable part
                state.damaged, state.offset = True, pos
                state.reason = f"chunk could not be decompressed ({kind}): {err}"
                return
            chunk_state = StreamState(state.connections)
            for _, f2, d2 in _records(inner, 0, chunk_state):
                yield from handle(f2, d2)
            if chunk_state.damaged:
                state.damaged, state.offset, state.reason = True, pos, f"inside a chunk: {chunk_state.reason}"
                return
        elif op in (OP_CONNECTION, OP_MESSAGE):
            yield from handle(fields, data)
        elif op in (OP_INDEX, OP_CHUNK_INFO, OP_BAG_HEADER):
            continue
