"""fusion_data.ingest.recording.Recording on synthetic recordings of every format, on files joined into one
recording, on damaged and bogus files, and on a real ROS2 MCAP with channels rosbags cannot parse.

References are independent of the class under test: the recorder's own counts, rosbags' readers, the mcap
library (with mcap_ros2's decoder), and the same synthetic scene written in another format.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import struct
from functools import cache
from pathlib import Path
from typing import get_args

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_typestore

from fusion_data.errors import InputError
from fusion_data.ingest.decode import CAMERA_TYPES, LIDAR_TYPES, POSE_TYPES, decode_cloud, image_to_bgr
from fusion_data.ingest.recording import RECORDING_SUFFIXES, Recording, recording_name
from fusion_data.rig import load_rig
from fusion_data.synth.config import Format, SynthConfig

TOPICS = load_rig("bit-mid40-zed2").topics
FORMATS = get_args(Format)  # every format the synthetic recorder writes
ROS1_FORMATS = ("bag", "mcap-ros1")
START = SynthConfig().start_time_ns
LIVOX = {True: "livox_ros_driver/msg/CustomMsg", False: "livox_ros_driver2/msg/CustomMsg"}
EXPECTED_TYPES = {
    TOPICS.camera: "sensor_msgs/msg/Image",
    TOPICS.camera_info: "sensor_msgs/msg/CameraInfo",
    TOPICS.pose: "geometry_msgs/msg/PoseStamped",
    TOPICS.velocity: "geometry_msgs/msg/TwistStamped",
    TOPICS.imu: "sensor_msgs/msg/Imu",
    TOPICS.target_pose: "geometry_msgs/msg/PoseStamped",
    "/tf_static": "tf2_msgs/msg/TFMessage",
}


def digest(data) -> str:
    return hashlib.sha1(bytes(data)).hexdigest()


def independent_counts(path: Path, fmt: str) -> dict[str, int]:
    """topic -> messages, counted by rosbags (bags) or by the mcap library (ros1-profile MCAP)."""
    counts: dict[str, int] = {}
    if fmt == "mcap-ros1":
        with open(path, "rb") as f:
            for _, channel, _ in make_reader(f).iter_messages():
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
        return counts
    with AnyReader([path]) as reader:
        for conn, _, _ in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
    return counts


@cache
def stream(path: Path, topics: tuple[str, ...] | None = None) -> list[tuple[str, str, int, str, str]]:
    """(topic, type, log time, sha1 of the bytes, serialisation) of Recording.messages, in its order."""
    with Recording([path]) as rec:
        wanted = rec.topics if topics is None else topics
        return [(m.topic, m.msgtype, m.log_ns, digest(m.data), m.serialization) for m in rec.messages(wanted)]


@pytest.fixture(scope="module")
def recordings(recording) -> dict[str, Path]:
    return {fmt: recording(format=fmt).path for fmt in FORMATS}


# -- every format lists and reads the same recording -----------------------------------------------------
@pytest.mark.parametrize("fmt", FORMATS)
def test_topics_types_counts(recording, fmt: str) -> None:
    summary = recording(format=fmt)
    ros1 = fmt in ROS1_FORMATS
    with Recording([summary.path]) as rec:
        assert rec.damage == []
        assert rec.name == summary.path.name.removesuffix(".bag").removesuffix(".mcap")
        want = {**EXPECTED_TYPES, TOPICS.lidar: LIVOX[ros1]}
        assert {t: i.msgtype for t, i in rec.topics.items()} == want
        assert {t: i.count for t, i in rec.topics.items()} == summary.counts == independent_counts(summary.path, fmt)
        assert {i.serialization for i in rec.topics.values()} == {"ros1" if ros1 else "cdr"}
        assert all(i.msgdef.strip() for i in rec.topics.values())
        # what messages() yields agrees with the listing
        got: dict[str, int] = {}
        for topic, *_ in stream(summary.path):
            got[topic] = got.get(topic, 0) + 1
        assert got == summary.counts


def test_same_topics_across_formats(recordings) -> None:
    listings = {}
    for fmt, path in recordings.items():
        with Recording([path]) as rec:
            # the only type that differs between ROS1 and ROS2 is the Livox driver's package
            listings[fmt] = {t: (i.msgtype.replace("livox_ros_driver2/", "livox_ros_driver/"), i.count)
                             for t, i in rec.topics.items()}
    assert listings["bag"] == listings["mcap"] == listings["db3"] == listings["mcap-ros1"]


@cache
def lidar_and_camera(path: Path):
    """Log times, decoded clouds and BGR images of the LiDAR and camera topics of one recording."""
    with Recording([path]) as rec:
        lidar, camera = [], []
        for m in rec.messages([TOPICS.lidar]):
            c = decode_cloud(m.msgtype, m.data, m.serialization)
            lidar.append((m.log_ns, c.stamp_ns, c.frame_id, c.xyz.copy(), c.offsets_ns.copy()))
        for m in rec.messages([TOPICS.camera]):
            stamp, bgr = image_to_bgr(rec.deserialize(m))
            camera.append((m.log_ns, stamp, bgr))
        both = [m.log_ns for m in rec.messages([TOPICS.lidar, TOPICS.camera])]
    return lidar, camera, both


def test_lidar_and_camera_equal_across_formats(recordings) -> None:
    ref_lidar, ref_camera, _ = lidar_and_camera(recordings["bag"])
    assert len(ref_lidar) == 150 and len(ref_camera) == 15
    for fmt, path in recordings.items():
        lidar, camera, both = lidar_and_camera(path)
        assert len(lidar) == len(ref_lidar) and len(camera) == len(ref_camera), fmt
        for logs in ([x[0] for x in lidar], [x[0] for x in camera], both):
            assert np.all(np.diff(logs) >= 0), fmt  # log-time order
        assert len(both) == len(lidar) + len(camera)
        for a, b in zip(lidar, ref_lidar, strict=True):
            assert a[:3] == b[:3], fmt
            np.testing.assert_array_equal(a[3], b[3])
            np.testing.assert_array_equal(a[4], b[4])
        for a, b in zip(camera, ref_camera, strict=True):
            assert a[:2] == b[:2], fmt
            np.testing.assert_array_equal(a[2], b[2])


def test_livox_bag_against_rosbags(recordings) -> None:
    """The decoded synthetic scans agree with rosbags' own deserialisation (a few scans: it is slow)."""
    from readback import reader_store

    lidar, _, _ = lidar_and_camera(recordings["bag"])
    with AnyReader([recordings["bag"]], default_typestore=reader_store(True)) as reader:
        conns = [c for c in reader.connections if c.topic == TOPICS.lidar]
        for i, (conn, log_ns, raw) in enumerate(reader.messages(connections=conns)):
            if i % 50:
                continue
            msg = reader.deserialize(raw, conn.msgtype)
            assert log_ns == lidar[i][0]
            np.testing.assert_array_equal(lidar[i][3], np.array([[p.x, p.y, p.z] for p in msg.points], np.float32))
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            assert lidar[i][1] == stamp
            np.testing.assert_array_equal(lidar[i][4], np.array([p.offset_time for p in msg.points]) +
                                          msg.timebase - stamp)


@pytest.mark.parametrize("fmt", FORMATS)
def test_span_is_first_and_last_log_time(recordings, fmt: str) -> None:
    logs = [m[2] for m in stream(recordings[fmt])]
    with Recording([recordings[fmt]]) as rec:
        assert rec.span_ns == (min(logs), max(logs))


@pytest.mark.parametrize("fmt", FORMATS)
def test_messages_time_range(recordings, fmt: str) -> None:
    full = stream(recordings[fmt])
    logs = [m[2] for m in full]
    start, stop = logs[100], logs[700]  # exact log times: start is inclusive, stop exclusive
    assert start < stop
    with Recording([recordings[fmt]]) as rec:
        def ranged(a, b):
            return [(m.topic, m.log_ns, digest(m.data)) for m in rec.messages(rec.topics, a, b)]

        def expect(a, b):
            return [(t, log, d) for t, _, log, d, _ in full if (a is None or log >= a) and (b is None or log < b)]

        got = ranged(start, stop)
        assert got == expect(start, stop)
        assert got[0][1] == start and all(log < stop for _, log, _ in got)
        assert ranged(start, None) == expect(start, None)
        assert ranged(None, stop) == expect(None, stop)
        assert ranged(stop, stop) == []
        # one topic only, inside the range
        cams = [m.log_ns for m in rec.messages([TOPICS.camera], start, stop)]
        assert cams == [log for t, _, log, _, _ in full if t == TOPICS.camera and start <= log < stop]


# -- several files, one recording ------------------------------------------------------------------------
def raw_bag(path: Path) -> list[tuple[str, int, str]]:
    with Ros1Reader(path) as reader:
        return [(c.topic, log, digest(raw)) for c, log, raw in reader.messages()]


def test_recording_of_two_files(recording) -> None:
    a = recording(format="bag").path
    b = recording(format="bag", seed=1, start_time_ns=START + 1_000_000_000).path  # overlaps a's last 0.5 s
    ref_a, ref_b = raw_bag(a), raw_bag(b)
    assert max(x[1] for x in ref_a) > min(x[1] for x in ref_b)  # the spans overlap: the merge must interleave
    for paths in ([a, b], [b, a]):
        with Recording(paths) as rec:
            assert rec.name == paths[0].stem
            got = [(m.topic, m.log_ns, digest(m.data)) for m in rec.messages(rec.topics)]
            logs = [x[1] for x in got]
            assert np.all(np.diff(logs) >= 0)
            assert sorted(got) == sorted(ref_a + ref_b)
            assert {t: i.count for t, i in rec.topics.items()} == {
                t: sum(1 for x in ref_a + ref_b if x[0] == t) for t in {x[0] for x in ref_a + ref_b}}
            first, last = rec.span_ns
            assert first == min(logs) == START
            assert last >= max(logs) and last - max(logs) <= 1
            # a range across the seam
            lo, hi = START + 900_000_000, START + 1_200_000_000
            part = [(m.topic, m.log_ns) for m in rec.messages([TOPICS.lidar, TOPICS.pose], lo, hi)]
            assert part == sorted(part, key=lambda x: x[1])
            assert sorted(part) == sorted((t, log) for t, log, _ in ref_a + ref_b
                                          if t in (TOPICS.lidar, TOPICS.pose) and lo <= log < hi)
            assert {log >= START + 1_000_000_000 for _, log in part} == {True, False}


# -- require --------------------------------------------------------------------------------------------
def test_require(recordings) -> None:
    with Recording([recordings["bag"]]) as rec:
        info = rec.require("camera", TOPICS.camera, CAMERA_TYPES)
        assert info.topic == TOPICS.camera and info.msgtype == "sensor_msgs/msg/Image"
        assert rec.require("lidar", TOPICS.lidar, LIDAR_TYPES).msgtype == LIVOX[True]

        with pytest.raises(InputError) as err:
            rec.require("camera", "/camera/image_raw", CAMERA_TYPES)
        text = str(err.value)
        assert "/camera/image_raw" in text and "camera" in text
        for topic, i in rec.topics.items():  # the recording's topics with their types
            assert f"{topic} [{i.msgtype}]" in text
        hint = text.split("right type")[1]
        assert TOPICS.camera in hint.split("recording topics")[0]  # suggested: the topic of a right type
        assert TOPICS.imu not in hint.split("recording topics")[0]

        with pytest.raises(InputError) as err:
            rec.require("pose", "/nowhere", POSE_TYPES)
        hint = str(err.value).split("right type")[1].split("recording topics")[0]
        assert TOPICS.pose in hint and TOPICS.target_pose in hint and TOPICS.camera not in hint

        with pytest.raises(InputError) as err:
            rec.require("camera", TOPICS.imu, CAMERA_TYPES)
        text = str(err.value)
        assert TOPICS.imu in text and "sensor_msgs/msg/Imu" in text
        assert "sensor_msgs/msg/Image" in text and "sensor_msgs/msg/CompressedImage" in text
        assert TOPICS.camera in text  # suggestion

        with pytest.raises(InputError) as err:
            rec.require("camera", TOPICS.imu, ["sensor_msgs/msg/NavSatFix"])
        assert "sensor_msgs/msg/NavSatFix" in str(err.value) and "sensor_msgs/msg/Imu" in str(err.value)


# -- damaged and bogus files ----------------------------------------------------------------------------
def truncated_copy(src: Path, folder: Path) -> tuple[Path, Path, int]:
    """A copy of ``src`` cut at 2/3 of its size: (what to open, the file cut, its new size).

    For a ROS2 bag folder the folder is copied and its storage file is cut."""
    if src.is_dir():
        dst = folder / "cut_bag"
        shutil.copytree(src, dst)
        (storage,) = sorted(dst.glob("*.mcap"))
        opened = dst
    else:
        storage = opened = folder / f"cut{src.suffix}"
        shutil.copy(src, storage)
    size = storage.stat().st_size * 2 // 3
    with open(storage, "r+b") as f:
        f.truncate(size)
    return opened, storage, size


@pytest.mark.parametrize("fmt", [*ROS1_FORMATS, "mcap"])
def test_truncated_recording(recordings, tmp_path: Path, fmt: str) -> None:
    src = recordings[fmt]
    cut, storage, _ = truncated_copy(src, tmp_path)
    full = stream(src)
    with Recording([cut]) as rec:
        assert len(rec.damage) == 1
        assert str(storage) in rec.damage[0]
        got = [(m.topic, m.msgtype, m.log_ns, digest(m.data), m.serialization) for m in rec.messages(rec.topics)]
        assert 0.4 * len(full) < len(got) < len(full)
        assert got == full[: len(got)]  # complete messages from before the damage, in order
        assert {t: i.count for t, i in rec.topics.items() if i.count} == \
            {t: sum(1 for x in got if x[0] == t) for t in {x[0] for x in got}}
        lidar = list(rec.messages([TOPICS.lidar]))
        assert lidar
        for m in lidar:
            assert decode_cloud(m.msgtype, m.data, m.serialization).xyz.shape == (1000, 3)
        for m in rec.messages([TOPICS.camera, TOPICS.pose]):
            rec.deserialize(m)
        logs = [x[2] for x in got]
        lo, hi = logs[len(logs) // 4], logs[len(logs) // 2]
        assert [m.log_ns for m in rec.messages(rec.topics, lo, hi)] == [x for x in logs if lo <= x < hi]
        assert rec.span_ns == (min(logs), max(logs))


def _damage_position(text: str, size: int, span: tuple[int, int]) -> bool:
    """Whether a damage note says where the file broke: a byte offset inside the file or a log time of it."""
    import re

    offsets = [int(n) for n in re.findall(r"(?:byte|offset)s?\s*(\d+)", text)]
    times = [int(n) for n in re.findall(r"\d+", text) if span[0] <= int(n) <= span[1]]
    return any(0 < n <= size for n in offsets) or bool(times)


@pytest.mark.parametrize("fmt", [*ROS1_FORMATS, "mcap"])
def test_truncated_recording_damage_says_where(recordings, tmp_path: Path, fmt: str) -> None:
    src = recordings[fmt]
    cut, _, size = truncated_copy(src, tmp_path)
    with Recording([src]) as whole:
        span = whole.span_ns
    with Recording([cut]) as rec:
        assert _damage_position(rec.damage[0], size, span), rec.damage[0]


def test_missing_path(tmp_path: Path) -> None:
    for path in (tmp_path / "nothing.bag", tmp_path / "nothing.mcap", tmp_path / "nothing"):
        with pytest.raises(InputError, match="nothing"):
            Recording([path])
    with pytest.raises(InputError):
        Recording([])


def test_folder_without_metadata(tmp_path: Path) -> None:
    folder = tmp_path / "not_a_bag"
    folder.mkdir()
    (folder / "data.txt").write_text("hello")
    with pytest.raises(InputError, match="not_a_bag"):
        Recording([folder])


def test_random_bytes_bag(tmp_path: Path) -> None:
    for name, data in [("random.bag", os.urandom(4096)), ("empty.bag", b"")]:
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(InputError, match=name):
            Recording([path])


@pytest.mark.parametrize("name,data", [("empty.mcap", b""), ("random.mcap", b"\x17" * 7 + os.urandom(4096))])
def test_not_an_mcap(tmp_path: Path, name: str, data: bytes) -> None:
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(InputError, match=name):
        Recording([path])


def test_a_bad_file_among_good_ones(recordings, tmp_path: Path) -> None:
    bad = tmp_path / "bad.bag"
    bad.write_bytes(os.urandom(1000))
    with pytest.raises(InputError, match=r"bad\.bag"):
        Recording([recordings["bag"], bad])


def test_mcap_without_statistics(tmp_path: Path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "nostats.mcap"
    with open(path, "wb") as f:
        w = Writer(f, use_statistics=False)
        w.start(profile="ros1", library="test")
        sid = w.register_schema(name="std_msgs/String", encoding="ros1msg", data=b"string data\n")
        cid = w.register_channel(topic="/chatter", message_encoding="ros1", schema_id=sid)
        for i in range(5):
            s = f"hello {i}".encode()
            w.add_message(cid, log_time=START + i * 1000, publish_time=START + i * 1000,
                          data=struct.pack("<I", len(s)) + s, sequence=i)
        w.finish()
    with Recording([path]) as rec:
        msgs = [rec.deserialize(m).data for m in rec.messages(["/chatter"])]
        assert msgs == [f"hello {i}" for i in range(5)]
        assert rec.topics["/chatter"].count == 5
        assert rec.span_ns == (START, START + 4000)


# -- names ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name, want", [
    ("flight.bag", "flight"), ("flight.mcap", "flight"), ("flight.db3", "flight"), ("FLIGHT.BAG", "FLIGHT"),
    ("flight", "flight"), ("flight.v2.bag", "flight.v2"), ("flight.bag.orig", "flight.bag.orig"),
])
def test_recording_name(name: str, want: str) -> None:
    assert recording_name(Path("/data") / name) == recording_name(f"/data/{name}") == want


def test_a_recording_is_named_after_its_first_file(tmp_path: Path) -> None:
    folder = empty_recording(tmp_path, "db3", with_topic=True)
    (db3,) = folder.glob("*.db3")
    for path in (folder, db3):  # the ROS2 bag folder and its bare sqlite3 file
        with Recording([path]) as rec:
            assert rec.name == "empty_db3"
    with Recording([folder], name="given") as rec:
        assert rec.name == "given"


def test_an_unknown_suffix_lists_the_formats(tmp_path: Path) -> None:
    path = tmp_path / "flight.rosbag"
    path.write_bytes(b"#ROSBAG V2.0\n")
    with pytest.raises(InputError) as info:
        Recording([path])
    assert str(info.value).startswith(f"{path}: unknown recording format")
    assert all(suffix in str(info.value) for suffix in RECORDING_SUFFIXES) and "ROS2 bag folder" in str(info.value)


# -- recordings without messages ------------------------------------------------------------------------
def empty_recording(folder: Path, fmt: str, with_topic: bool) -> Path:
    """A recording of ``fmt`` holding no message (and one topic, or none), written by rosbags or mcap."""
    from mcap.writer import Writer

    ros2 = get_typestore(Stores.ROS2_HUMBLE)
    if fmt == "bag":
        path = folder / "empty.bag"
        with Ros1Writer(path) as w:
            if with_topic:
                w.add_connection("/chatter", "std_msgs/msg/String", typestore=get_typestore(Stores.ROS1_NOETIC))
    elif fmt == "mcap-ros1":
        path = folder / "empty.mcap"
        with open(path, "wb") as f:
            w = Writer(f)
            w.start(profile="ros1", library="test")
            if with_topic:
                sid = w.register_schema(name="std_msgs/String", encoding="ros1msg", data=b"string data\n")
                w.register_channel(topic="/chatter", message_encoding="ros1", schema_id=sid)
            w.finish()
    else:
        path = folder / f"empty_{fmt}"
        plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
        with Ros2Writer(path, version=8, storage_plugin=plugin) as w:
            if with_topic:
                w.add_connection("/chatter", "std_msgs/msg/String", typestore=ros2)
    return path


@pytest.mark.parametrize("with_topic", [False, True])
@pytest.mark.parametrize("fmt", FORMATS)
def test_a_recording_without_messages(tmp_path: Path, fmt: str, with_topic: bool) -> None:
    path = empty_recording(tmp_path, fmt, with_topic)
    with Recording([path]) as rec:
        assert rec.span_ns == (0, 0)
        assert rec.damage == []
        assert {t: i.count for t, i in rec.topics.items()} == ({"/chatter": 0} if with_topic else {})
        assert list(rec.messages(rec.topics)) == []


def test_an_empty_file_leaves_the_span_of_the_others(recordings, tmp_path: Path) -> None:
    empty = empty_recording(tmp_path, "bag", with_topic=True)
    with Recording([recordings["bag"]]) as rec:
        span = rec.span_ns
    assert span[0] > 0
    for paths in ([empty, recordings["bag"]], [recordings["bag"], empty]):
        with Recording(paths) as rec:
            assert rec.span_ns == span


# -- a flipped bit in a ROS1 bag ------------------------------------------------------------------------
CHATTER = 60
CHUNK_OP = b"op=\x05"


def chatter_bag(path: Path, lz4: bool = False) -> Path:
    """A ROS1 bag of CHATTER std_msgs/String messages in several small chunks."""
    store = get_typestore(Stores.ROS1_NOETIC)
    w = Ros1Writer(path)
    if lz4:
        w.set_compression(Ros1Writer.CompressionFormat.LZ4)
    w.chunk_threshold = 300
    with w:
        conn = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        for i in range(CHATTER):
            msg = store.types["std_msgs/msg/String"](data=f"hello {i:03d}")
            w.write(conn, START + i * 1_000_000, store.serialize_ros1(msg, "std_msgs/msg/String"))
    return path


def walk(data: bytes, start: int) -> list[tuple[int, bytes, bytes]]:
    """(offset, header, data) of consecutive bag records, walked here by hand."""
    out, pos = [], start
    while pos < len(data):
        (hlen,) = struct.unpack_from("<I", data, pos)
        (dlen,) = struct.unpack_from("<I", data, pos + 4 + hlen)
        out.append((pos, data[pos + 4 : pos + 4 + hlen], data[pos + 8 + hlen : pos + 8 + hlen + dlen]))
        pos += 8 + hlen + dlen
    return out


def chunks_of(path: Path) -> list[tuple[int, bytes, bytes]]:
    """The chunk records (offset, header, data) of a bag."""
    return [r for r in walk(path.read_bytes(), len(b"#ROSBAG V2.0\n")) if CHUNK_OP in r[1]]


def message_times(chunk_data: bytes) -> set[int]:
    """Log times of the message records inside an (uncompressed) chunk's data."""
    times = set()
    for _, header, _ in walk(chunk_data, 0):
        if b"op=\x02" in header:
            sec, nsec = struct.unpack_from("<II", header, header.index(b"time=") + 5)
            times.add(sec * 1_000_000_000 + nsec)
    return times


def flipped(src: Path, dst: Path, at: int, bit: int) -> Path:
    data = bytearray(src.read_bytes())
    data[at] ^= 1 << bit
    dst.write_bytes(bytes(data))
    return dst


def texts(path: Path) -> list[tuple[int, str]]:
    """(log time, text) of the chatter messages, through Recording."""
    with Recording([path]) as rec:
        return [(m.log_ns, rec.deserialize(m).data) for m in rec.messages(["/chatter"])]


def the_one_damage(path: Path) -> str:
    with Recording([path]) as rec:
        (note,) = rec.damage
    assert str(path) in note and "\n" not in note
    return note


# where in a chunk's record header to flip which bit: the op value (a chunk becomes index data), the
# op field's name (no op at all), the compression name (into a byte that is not UTF-8)
FLIPS = {"op value": (CHUNK_OP, 3, 0), "op name": (CHUNK_OP, 0, 1), "compression": (b"compression=", 12, 7)}


@pytest.mark.parametrize("flip", FLIPS)
def test_a_flipped_bit_in_a_chunk_header_is_reported_as_lost_messages(tmp_path: Path, flip: str) -> None:
    src = chatter_bag(tmp_path / "chatter.bag")
    chunks = chunks_of(src)
    assert len(chunks) >= 4
    pos, header, body = chunks[1]
    marker, offset, bit = FLIPS[flip]
    bad = flipped(src, tmp_path / "bad.bag", pos + 4 + header.index(marker) + offset, bit)
    with Ros1Reader(src) as reader:  # the reference: rosbags on the whole file
        full = [(log, raw) for _, log, raw in reader.messages()]
    lost = message_times(body)
    assert len(full) == CHATTER and 0 < len(lost) < CHATTER
    assert texts(bad) == [(log, text) for log, text in texts(src) if log not in lost]
    note = the_one_damage(bad)
    assert "no damage" not in note
    assert f"at byte {pos} " in note and " lost" in note  # where, and that something was lost there
    assert f"{len(lost)} of the {CHATTER} messages the index lists were not read" in note


def test_a_damaged_chunk_body_found_while_reading_is_an_input_error(tmp_path: Path) -> None:
    """rosbags opens the bag by its intact index and trips over the damage later: one line, naming the file."""
    src = chatter_bag(tmp_path / "chatter.bag")
    pos, header, _ = chunks_of(src)[1]
    body = pos + 8 + len(header)  # the chunk's data starts with its first record's header length
    bad = flipped(src, tmp_path / "bad.bag", body + 3, 6)
    with pytest.raises(InputError) as info:
        texts(bad)
    assert str(info.value).startswith(f"{bad}: cannot read the recording after the message logged at ")
    assert "\n" not in str(info.value) and info.value.__cause__ is not None


def test_a_chunk_that_does_not_decompress_loses_only_its_messages(tmp_path: Path) -> None:
    import lz4.frame

    src = chatter_bag(tmp_path / "lz4.bag", lz4=True)
    chunks = chunks_of(src)
    pos, header, body = chunks[1]
    # garble the lz4 frame's magic number (the chunk no longer decompresses, its length still holds), and
    # cut the file before its last chunk, so that the index is gone and the records are read one by one
    bad = flipped(src, tmp_path / "bad.bag", pos + 8 + len(header), 0)
    bad.write_bytes(bad.read_bytes()[: chunks[-1][0]])
    lost = message_times(lz4.frame.decompress(body)) | message_times(lz4.frame.decompress(chunks[-1][2]))
    assert texts(bad) == [(log, text) for log, text in texts(src) if log not in lost]
    note = the_one_damage(bad)
    assert f"the chunk at byte {pos} could not be decompressed ('lz4'" in note and "its messages are lost" in note
    assert "the data ends" not in note  # it ends at a record boundary: nothing is cut off


# -- a real ROS2 MCAP with service channels -------------------------------------------------------------
def test_ros2_mcap_with_service_channels(real_data: Path) -> None:
    from mcap_ros2.decoder import DecoderFactory

    path = real_data / "ros2_mcap_edge" / "topics_and_services.mcap"
    # why this path exists: rosbags' own reader refuses the whole file
    reader = AnyReader([path])
    with pytest.raises(AnyReaderError, match="parse"):
        reader.open()
    # the reference: the mcap library with mcap_ros2's decoder
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        ref = [(msg.log_time, obj) for _, _, msg, obj in reader.iter_decoded_messages(topics=["/parameter_events"])]
    assert len(ref) == 7
    with Recording([path]) as rec:
        assert rec.damage == []
        assert {"/rosout", "/parameter_events", "/events/write_split", "/add_two_ints/_service_event",
                "/add_two_ints2/_service_event"} <= set(rec.topics)
        assert rec.topics["/parameter_events"].msgtype == "rcl_interfaces/msg/ParameterEvent"
        assert rec.topics["/parameter_events"].count == 7
        assert rec.topics["/add_two_ints/_service_event"].msgtype == "example_interfaces/srv/AddTwoInts_Event"
        msgs = list(rec.messages(["/parameter_events"]))
        assert len(msgs) == 7
        for m, (log, want) in zip(msgs, ref, strict=True):
            assert m.log_ns == log and m.serialization == "cdr"
            got = rec.deserialize(m)
            assert got.node == want.node
            assert (got.stamp.sec, got.stamp.nanosec) == (want.stamp.sec, want.stamp.nanosec)
            assert [p.name for p in got.new_parameters] == [p.name for p in want.new_parameters]
            assert [p.name for p in got.changed_parameters] == [p.name for p in want.changed_parameters]
        for topic in ("/add_two_ints/_service_event", "/add_two_ints2/_service_event"):
            with pytest.raises(InputError, match=topic):
                rec.typestore(topic)
        # the failure stays with that channel: the good ones still deserialise
        assert rec.deserialize(msgs[0]).node == ref[0][1].node


def test_ros2_mcap_only_topics(real_data: Path) -> None:
    path = real_data / "ros2_mcap_edge" / "only_topics.mcap"
    with AnyReader([path]) as reader:
        ref = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
    with Recording([path]) as rec:
        assert {t: (i.msgtype, i.count) for t, i in rec.topics.items()} == ref
        for t in rec.topics:
            rec.typestore(t)
        assert len([rec.deserialize(m) for m in rec.messages(["/parameter_events"])]) == 7
