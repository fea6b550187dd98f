"""fusion_data.ingest.ros1_stream on bags built here record by record (bag format 2.0, written by hand):
records of the wrong shape are skipped and noted, messages of unknown connections are counted, and the
counts of the index are checked against what was read."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from fusion_data.ingest.ros1_stream import MAGIC, Ros1FormatError, StreamState, read_sequential, record_problem

T0 = 1_717_243_200


def field(name: str, value: bytes) -> bytes:
    entry = name.encode() + b"=" + value
    return struct.pack("<I", len(entry)) + entry


def record(fields: dict[str, bytes], data: bytes = b"") -> bytes:
    header = b"".join(field(k, v) for k, v in fields.items())
    return struct.pack("<I", len(header)) + header + struct.pack("<I", len(data)) + data


def connection(conn: int, topic: str = "/chatter") -> bytes:
    info = b"".join([field("topic", topic.encode()), field("type", b"std_msgs/String"),
                     field("md5sum", b"992ce8a1687cec8c8bd883ec73ca41d1"),
                     field("message_definition", b"string data\n")])
    return record({"op": b"\x07", "conn": struct.pack("<I", conn), "topic": topic.encode()}, info)


def message(conn: int, i: int) -> bytes:
    text = f"hello {i}".encode()
    return record({"op": b"\x02", "conn": struct.pack("<I", conn), "time": struct.pack("<II", T0 + i, 0)},
                  struct.pack("<I", len(text)) + text)


def chunk(*records: bytes) -> bytes:
    body = b"".join(records)
    return record({"op": b"\x05", "compression": b"none", "size": struct.pack("<I", len(body))}, body)


def chunk_info(counts: dict[int, int]) -> bytes:
    fields = {"op": b"\x06", "ver": struct.pack("<I", 1), "chunk_pos": struct.pack("<Q", 0),
              "start_time": struct.pack("<II", T0, 0), "end_time": struct.pack("<II", T0 + 9, 0),
              "count": struct.pack("<I", len(counts))}
    return record(fields, b"".join(struct.pack("<II", c, n) for c, n in counts.items()))


def read(tmp_path: Path, *records: bytes) -> tuple[list[int], StreamState]:
    path = tmp_path / "hand.bag"
    path.write_bytes(MAGIC + b"".join(records))
    state = StreamState()
    return [log // 1_000_000_000 - T0 for _, log, _ in read_sequential(path, state)], state


def test_a_whole_bag_has_no_problem(tmp_path: Path) -> None:
    got, state = read(tmp_path, chunk(connection(0), message(0, 0), message(0, 1)), chunk(message(0, 2)),
                      chunk_info({0: 3}))
    assert got == [0, 1, 2]
    assert state.problems() == []
    assert state.connections[0].topic == "/chatter" and state.read == {0: 3} == state.indexed


def test_a_record_without_op_is_skipped_and_noted(tmp_path: Path) -> None:
    garbled = record({"np": b"\x05", "compression": b"none", "size": struct.pack("<I", 0)}, message(0, 1))
    first = len(MAGIC) + len(chunk(connection(0), message(0, 0)))
    got, state = read(tmp_path, chunk(connection(0), message(0, 0)), garbled, chunk(message(0, 2)),
                      chunk_info({0: 3}))
    assert got == [0, 2]  # the reading goes on after the bad record
    problems = state.problems()
    assert problems[0] == (f"the record at byte {first} is unreadable (no valid op field (op = b'')); "
                           "what it held is lost")
    assert problems[1] == "1 of the 3 messages the index lists were not read"


@pytest.mark.parametrize("fields, problem", [
    ({"op": b"\x09"}, "no valid op field (op = b'\\t')"),
    ({"op": b"\x05\x05", "compression": b"none", "size": b"\0" * 4}, "no valid op field"),
    ({"op": b"\x04", "compression": b"none", "size": b"\0" * 4}, "an index data record without its ver, conn, count"),
    ({"op": b"\x02", "conn": b"\0" * 4, "time": b"\0" * 7}, "a message record whose time field(s) have the wrong size"),
    ({"op": b"\x07"}, "a connection record without its conn field(s)"),
])
def test_record_problem(fields: dict[str, bytes], problem: str) -> None:
    assert problem in (record_problem(fields) or "")


def test_record_problem_of_whole_records() -> None:
    for op, fields in [(b"\x05", {"compression": b"lz4", "size": b"\0" * 4}), (b"\x07", {"conn": b"\0" * 4}),
                       (b"\x02", {"conn": b"\0" * 4, "time": b"\0" * 8})]:
        assert record_problem({"op": op, **fields}) is None


def test_messages_of_an_unknown_connection_are_counted(tmp_path: Path) -> None:
    got, state = read(tmp_path, chunk(connection(0), message(0, 0), message(1, 1), message(1, 2)))
    assert got == [0]
    assert state.problems() == ["2 messages of connections without a readable connection record were dropped"]


def test_a_chunk_cut_off_inside_loses_its_later_messages_only(tmp_path: Path) -> None:
    inner = connection(0) + message(0, 0) + message(0, 1)[:-3]
    bad = record({"op": b"\x05", "compression": b"none", "size": struct.pack("<I", len(inner))}, inner)
    got, state = read(tmp_path, bad, chunk(message(0, 2)))
    assert got == [0, 2]
    (note,) = state.problems()
    assert note.startswith(f"the chunk at byte {len(MAGIC)} is cut off inside at its byte ") and "lost" in note


def test_an_unknown_compression_loses_the_chunk(tmp_path: Path) -> None:
    odd = record({"op": b"\x05", "compression": b"zstd", "size": struct.pack("<I", 0)}, message(0, 1))
    got, state = read(tmp_path, chunk(connection(0), message(0, 0)), odd)
    assert got == [0]
    (note,) = state.problems()
    assert "could not be decompressed ('zstd'" in note and "its messages are lost" in note


def test_a_cut_off_record_ends_the_read(tmp_path: Path) -> None:
    whole = chunk(connection(0), message(0, 0))
    body = message(0, 1)
    got, state = read(tmp_path, whole, chunk(body)[:-2])
    assert got == [0]
    assert state.damaged and state.offset == len(MAGIC) + len(whole)
    want = f"the data ends at byte {state.offset}: record data cut off ({len(body)} bytes expected)"
    assert state.problems() == [want]


def test_not_a_bag(tmp_path: Path) -> None:
    path = tmp_path / "x.bag"
    path.write_bytes(b"#ROSBAG V1.2\n" + b"\0" * 20)
    with pytest.raises(Ros1FormatError, match=r"x\.bag"):
        list(read_sequential(path, StreamState()))
