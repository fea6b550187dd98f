"""A sequential reader for ROS1 bags whose index is missing or damaged (a recording cut short, a flipped bit).

rosbags reads a bag through the index at its end and refuses one without it,
which is what a bag looks like when the recorder was killed or the disk
filled up. This reader walks the records from the start instead (bag format
2.0: connection and message records, inside chunks that may be bz2 or lz4
compressed) and stops at the first record that is cut off, reporting the
byte offset. Everything before the damage is usable.

A record whose length fields are whole but whose content is not (a chunk
that does not decompress, a header without its op or with the fields of
another record type) is skipped and noted, and the reading goes on with the
next record. Where the index survives, the message counts it lists are
compared with those read, so that no loss goes unreported.
"""

from __future__ import annotations

import bz2
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

MAGIC = b"#ROSBAG V2.0\n"
OP_MESSAGE, OP_BAG_HEADER, OP_INDEX, OP_CHUNK, OP_CHUNK_INFO, OP_CONNECTION = 0x02, 0x03, 0x04, 0x05, 0x06, 0x07

#: The header fields each record type must have, with their sizes in bytes (None: any size).
_FIELDS: dict[int, dict[str, int | None]] = {
    OP_MESSAGE: {"conn": 4, "time": 8},
    OP_BAG_HEADER: {"index_pos": 8, "conn_count": 4, "chunk_count": 4},
    OP_INDEX: {"ver": 4, "conn": 4, "count": 4},
    OP_CHUNK: {"compression": None, "size": 4},
    OP_CHUNK_INFO: {"ver": 4, "chunk_pos": 8, "start_time": 8, "end_time": 8, "count": 4},
    OP_CONNECTION: {"conn": 4},
}
_KINDS = {OP_MESSAGE: "a message", OP_BAG_HEADER: "a bag header", OP_INDEX: "an index data", OP_CHUNK: "a chunk",
          OP_CHUNK_INFO: "a chunk info", OP_CONNECTION: "a connection"}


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
    """What a sequential read met: the connections, where it stopped early, and what it had to skip.

    ``damaged`` with ``offset`` and ``reason``: the read ended there (a record
    cut off). ``lost``: records skipped on the way (each says where and why).
    ``indexed`` and ``read``: messages per connection id as the index lists
    them (empty without an index) and as read.
    """

    connections: dict[int, Ros1Connection] = field(default_factory=dict)
    damaged: bool = False
    offset: int = 0
    reason: str = ""
    lost: list[str] = field(default_factory=list)
    indexed: dict[int, int] = field(default_factory=dict)
    read: dict[int, int] = field(default_factory=dict)
    orphans: int = 0  # messages of a connection whose record was never read

    def stop(self, offset: int, reason: str) -> None:
        self.damaged, self.offset, self.reason = True, offset, reason

    def problems(self) -> list[str]:
        """Every damage the read met, one phrase each (empty for a whole file)."""
        out = [f"the data ends at byte {self.offset}: {self.reason}"] if self.damaged else []
        out += self.lost
        if self.orphans:
            out.append(f"{self.orphans} messages of connections without a readable connection record were dropped")
        missing = sum(max(n - self.read.get(conn, 0), 0) for conn, n in self.indexed.items())
        if missing:
            out.append(f"{missing} of the {sum(self.indexed.values())} messages the index lists were not read")
        return out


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


def _text(value: bytes) -> str:
    return value.decode("utf-8", "replace")


def _records(buf: bytes, start: int, state: StreamState) -> Iterator[tuple[int, dict[str, bytes], bytes]]:
    """(offset, header fields, data) of consecutive records in ``buf`` from ``start``; stops at a cut-off one."""
    pos = start
    while pos < len(buf):
        if pos + 4 > len(buf):
            state.stop(pos, "record header length cut off")
            return
        (hlen,) = struct.unpack_from("<I", buf, pos)
        if pos + 4 + hlen + 4 > len(buf):
            state.stop(pos, "record header cut off")
            return
        header = buf[pos + 4 : pos + 4 + hlen]
        (dlen,) = struct.unpack_from("<I", buf, pos + 4 + hlen)
        data_start = pos + 8 + hlen
        if data_start + dlen > len(buf):
            state.stop(pos, f"record data cut off ({dlen} bytes expected)")
            return
        yield pos, _fields(header), buf[data_start : data_start + dlen]
        pos = data_start + dlen


def record_problem(fields: dict[str, bytes]) -> str | None:
    """Why a record header is unreadable (no op, an unknown op, a field missing or of the wrong size), or None."""
    op = fields.get("op", b"")
    if len(op) != 1 or op[0] not in _FIELDS:
        return f"no valid op field (op = {op!r})"
    kind, wanted = _KINDS[op[0]], _FIELDS[op[0]]
    missing = [name for name in wanted if name not in fields]
    if missing:
        return f"{kind} record without its {', '.join(missing)} field(s)"
    wrong = [name for name, size in wanted.items() if size is not None and len(fields[name]) != size]
    if wrong:
        return f"{kind} record whose {', '.join(wrong)} field(s) have the wrong size"
    return None


def _decompress(kind: str, data: bytes) -> bytes:
    if kind == "none":
        return data
    if kind == "bz2":
        return bz2.decompress(data)
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise Ros1FormatError(f"unknown chunk compression {kind!r}")


def _map(path: Path) -> bytes:
    """The file's bytes: read into memory, or mapped for a very large bag."""
    if path.stat().st_size < (1 << 31):
        return path.read_bytes()
    import mmap

    with open(path, "rb") as f:
        return mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)  # type: ignore[return-value]


def _connection(fields: dict[str, bytes], data: bytes, state: StreamState) -> None:
    conn_id = struct.unpack("<I", fields["conn"])[0]
    info = _fields(data)
    state.connections[conn_id] = Ros1Connection(
        conn_id, _text(fields.get("topic", info.get("topic", b""))), _text(info.get("type", b"")),
        _text(info.get("md5sum", b"")), _text(info.get("message_definition", b"")),
    )


def _chunk_info(data: bytes, state: StreamState) -> None:
    """Add the per-connection message counts of a chunk info record to ``state.indexed``."""
    for i in range(len(data) // 8):
        conn, count = struct.unpack_from("<II", data, 8 * i)
        state.indexed[conn] = state.indexed.get(conn, 0) + count


def _handle(pos: int, fields: dict[str, bytes], data: bytes,
            state: StreamState) -> Iterator[tuple[Ros1Connection, int, bytes]]:
    """The messages of one record (a chunk's included), filling ``state`` with what else it holds."""
    problem = record_problem(fields)
    if problem is not None:
        state.lost.append(f"the record at byte {pos} is unreadable ({problem}); what it held is lost")
        return
    op = fields["op"][0]
    if op == OP_CHUNK:
        yield from _chunk(pos, fields, data, state)
    elif op == OP_CONNECTION:
        _connection(fields, data, state)
    elif op == OP_MESSAGE:
        conn_id = struct.unpack("<I", fields["conn"])[0]
        sec, nsec = struct.unpack("<II", fields["time"])
        conn = state.connections.get(conn_id)
        if conn is None:
            state.orphans += 1
            return
        state.read[conn_id] = state.read.get(conn_id, 0) + 1
        yield conn, sec * 1_000_000_000 + nsec, data
    elif op == OP_CHUNK_INFO:
        _chunk_info(data, state)


def _chunk(pos: int, fields: dict[str, bytes], data: bytes,
           state: StreamState) -> Iterator[tuple[Ros1Connection, int, bytes]]:
    """The messages of a chunk; one that does not decompress, or whose records are cut off, is noted."""
    kind = _text(fields["compression"])
    try:
        inner = _decompress(kind, bytes(data))
    except Exception as err:  # a damaged chunk: its messages are lost, the next chunk may be whole
        state.lost.append(f"the chunk at byte {pos} could not be decompressed ({kind!r}: {err}); its messages are lost")
        return
    inside = StreamState(state.connections, read=state.read)
    for inner_pos, inner_fields, inner_data in _records(inner, 0, inside):
        yield from _handle(inner_pos, inner_fields, inner_data, inside)
    state.orphans += inside.orphans
    state.lost += [f"in the chunk at byte {pos}: {note}" for note in inside.lost]
    if inside.damaged:
        state.lost.append(f"the chunk at byte {pos} is cut off inside at its byte {inside.offset} ({inside.reason}); "
                          "its later messages are lost")


def read_sequential(path: Path, state: StreamState) -> Iterator[tuple[Ros1Connection, int, bytes]]:
    """(connection, log time ns, raw message) in file order, until the end or the first cut-off record.

    ``state`` collects the connections and, at the end, what was damaged
    (:meth:`StreamState.problems`).

    Raises:
        Ros1FormatError: the file does not start with the bag 2.0 magic.
    """
    buf = _map(Path(path))
    if bytes(buf[: len(MAGIC)]) != MAGIC:
        raise Ros1FormatError(f"{path}: not a ROS1 bag (version 2.0 magic missing)")
    for pos, fields, data in _records(buf, len(MAGIC), state):
        yield from _handle(pos, fields, data, state)
