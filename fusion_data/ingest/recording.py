"""One recording, from one or several files, read as raw messages in log-time order.

Formats: ROS1 ``.bag`` (uncompressed, lz4 or bz2 chunks), ROS2 bag folders
(``metadata.yaml`` with sqlite3 or mcap storage, one or several files), bare
``.mcap`` files of the ``ros2`` profile (all through rosbags) and of the
``ros1`` profile (through the mcap library: rosbags reads MCAP only as ROS2
storage and refuses the ros1 profile).

Messages come out raw (bytes and their serialisation, ``ros1`` or ``cdr``);
only the topics asked for are read, and only their message definitions are
parsed, so a channel whose definition no parser understands (the service
channels of ``../shared/data/real/ros2_mcap_edge``) does not stop a build
that does not need it. A recording whose end is damaged (a bag cut short, an
MCAP without its summary) is read sequentially up to the damage, and
``damage`` says where it broke.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from fusion_data.errors import InputError
from fusion_data.ingest.typestore import TF_MESSAGE_MSG


@dataclass(frozen=True)
class TopicInfo:
    """A topic of a recording: message type (``pkg/msg/Name``), count, serialisation, definition."""

    topic: str
    msgtype: str
    count: int
    serialization: str  # "ros1" or "cdr"
    msgdef: str
    msgdef_format: str  # "msg" or "idl"


class RawMessage(NamedTuple):
    """One message as stored: topic, type, log time (ns), bytes, serialisation.

    A named tuple: one is made per message, and a frozen dataclass costs
    several times as much to create.
    """

    topic: str
    msgtype: str
    log_ns: int
    data: bytes | memoryview
    serialization: str


def _normalise(msgtype: str) -> str:
    """``sensor_msgs/Image`` -> ``sensor_msgs/msg/Image``."""
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[-1]}" if len(parts) == 2 else msgtype


class _Source:
    """One file or bag folder. Subclasses fill ``topics`` and ``span`` and implement ``read``."""

    path: Path
    topics: dict[str, TopicInfo]
    span: tuple[int, int] = (0, 0)  # first and last log time (ns)
    damage: str | None = None

    def read(self, topics: set[str], start_ns: int | None, stop_ns: int | None) -> Iterator[RawMessage]:
        raise NotImplementedError

    def close(self) -> None:
        """Release files."""


class _RosbagsSource(_Source):
    """ROS1 bags and ROS2 bags / bare ROS2 MCAP files through rosbags' own readers."""

    def __init__(self, path: Path, ros1: bool) -> None:
        from rosbags.rosbag1 import Reader as Reader1
        from rosbags.rosbag2 import Reader as Reader2

        self.path = path
        self.ros1 = ros1
        self.reader = Reader1(path) if ros1 else Reader2(path)
        self.reader.open()
        # rosbags' end_time is just after the last message; the span holds the last log time itself
        start, end = int(self.reader.start_time), int(self.reader.end_time)
        self.span = (start, max(start, end - 1))
        self.topics = {}
        counts: dict[str, int] = {}
        for c in self.reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        for c in self.reader.connections:
            fmt = "idl" if getattr(c.msgdef.format, "name", "") == "IDL" else "msg"
            self.topics.setdefault(c.topic, TopicInfo(c.topic, c.msgtype, counts[c.topic], "ros1" if ros1 else "cdr",
                                                      c.msgdef.data, fmt))

    def read(self, topics: set[str], start_ns: int | None, stop_ns: int | None) -> Iterator[RawMessage]:
        conns = [c for c in self.reader.connections if c.topic in topics]
        if not conns:
            return
        ser = "ros1" if self.ros1 else "cdr"
        for conn, log_ns, data in self.reader.messages(conns, start=start_ns, stop=stop_ns):
            yield RawMessage(conn.topic, conn.msgtype, log_ns, data, ser)

    def close(self) -> None:
        self.reader.close()


class _Ros1StreamSource(_Source):
    """A ROS1 bag without a usable index, read record by record up to its damage."""

    def __init__(self, path: Path, why: str) -> None:
        from fusion_data.ingest.ros1_stream import StreamState, read_sequential

        self.path = path
        self._read = read_sequential
        self._state_cls = StreamState
        # one pass over the file to learn its connections and where it ends
        state = StreamState()
        counts: dict[int, int] = {}
        first, last = None, 0
        for conn, log_ns, _ in read_sequential(path, state):
            counts[conn.id] = counts.get(conn.id, 0) + 1
            first = log_ns if first is None else min(first, log_ns)
            last = max(last, log_ns)
        self.span = (first or 0, last)
        self.topics = {}
        for conn in state.connections.values():
            info = self.topics.get(conn.topic)
            n = counts.get(conn.id, 0) + (info.count if info else 0)
            self.topics[conn.topic] = TopicInfo(conn.topic, _normalise(conn.msgtype), n, "ros1", conn.msgdef, "msg")
        where = f"at byte {state.offset}: {state.reason}" if state.damaged else "(no damage found in the records)"
        self.damage = f"{path}: index unusable ({why}); read sequentially, the data ends {where}"

    def read(self, topics: set[str], start_ns: int | None, stop_ns: int | None) -> Iterator[RawMessage]:
        state = self._state_cls()
        for conn, log_ns, data in self._read(self.path, state):
            if conn.topic in topics and (start_ns is None or log_ns >= start_ns) and (stop_ns is None or log_ns < stop_ns):
                yield RawMessage(conn.topic, _normalise(conn.msgtype), log_ns, data, "ros1")


class _McapSource(_Source):
    """A bare MCAP file through the mcap library: the ros1 profile, or any MCAP without a usable summary."""

    def __init__(self, path: Path) -> None:
        from mcap.reader import make_reader

        self.path = path
        self.file = open(path, "rb")  # noqa: SIM115 - closed in close()
        self.sequential = False
        try:
            reader = make_reader(self.file)
            summary = reader.get_summary()
            if summary is None:
                raise ValueError("no summary section")
            self.profile = reader.get_header().profile
            schemas, channels = summary.schemas, summary.channels
            stats = summary.statistics
        except Exception as err:  # noqa: BLE001 - any failure to seek means: read sequentially
            self.sequential = True
            self.profile, schemas, channels, counts, cut = self._scan()
            self.damage = f"{self.path}: summary unusable ({err}); read sequentially, {cut or 'the file ends cleanly'}"
        else:
            if stats is not None:
                counts = dict(stats.channel_message_counts)
                self.span = (stats.message_start_time, stats.message_end_time)
            else:  # the Statistics record is optional: count in one pass
                _, _, _, counts, _ = self._scan()
        self.schemas, self.channels = schemas, channels
        self.topics = {}
        for cid, ch in channels.items():
            schema = schemas.get(ch.schema_id)
            name = _normalise(schema.name) if schema else ""
            ser = "ros1" if ch.message_encoding == "ros1" else "cdr"
            fmt = "idl" if schema is not None and schema.encoding == "ros2idl" else "msg"
            msgdef = schema.data.decode("utf-8", "replace") if schema else ""
            prev = self.topics.get(ch.topic)
            n = counts.get(cid, 0) + (prev.count if prev else 0)
            self.topics[ch.topic] = TopicInfo(ch.topic, name, n, ser, msgdef, fmt)

    def _scan(self) -> tuple[str, dict, dict, dict[int, int], str | None]:
        """Read the file record by record: profile, schemas, channels, message counts, and where it breaks.

        Sets ``span``. The last item is None for a whole file, else where the
        last complete record ends and what came after it.
        """
        from mcap.records import Channel, Header, Message, Schema
        from mcap.stream_reader import StreamReader

        self.file.seek(0)
        schemas, channels, counts, profile = {}, {}, {}, ""
        first, last = None, 0
        good = 0  # end of the last complete record
        cut = None
        try:
            for rec in StreamReader(self.file, skip_magic=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
                    first = rec.log_time if first is None else min(first, rec.log_time)
                    last = max(last, rec.log_time)
                elif isinstance(rec, Header):
                    profile = rec.profile
                good = self.file.tell()
        except Exception as err:  # noqa: BLE001 - the damage: stop here
            size = self.path.stat().st_size
            after = f", after the message logged at {last} ns" if first is not None else ""
            cut = f"the data ends at byte {good} of {size}{after}: a record is cut off ({type(err).__name__})"
        self.span = (first or 0, last)
        return profile, schemas, channels, counts, cut

    def read(self, topics: set[str], start_ns: int | None, stop_ns: int | None) -> Iterator[RawMessage]:
        wanted = {cid: ch for cid, ch in self.channels.items() if ch.topic in topics}
        if not wanted:
            return
        ser = {cid: ("ros1" if ch.message_encoding == "ros1" else "cdr") for cid, ch in wanted.items()}
        names = {cid: self.topics[ch.topic].msgtype for cid, ch in wanted.items()}
        if self.sequential:
            from mcap.records import Message
            from mcap.stream_reader import StreamReader

            self.file.seek(0)
            try:
                for rec in StreamReader(self.file, skip_magic=False).records:
                    if isinstance(rec, Message) and rec.channel_id in wanted and \
                            (start_ns is None or rec.log_time >= start_ns) and (stop_ns is None or rec.log_time < stop_ns):
                        ch = wanted[rec.channel_id]
                        yield RawMessage(ch.topic, names[rec.channel_id], rec.log_time, rec.data, ser[rec.channel_id])
            except Exception:  # noqa: BLE001 - the damage reported in self.damage
                return
            return
        from mcap.reader import make_reader

        self.file.seek(0)
        reader = make_reader(self.file)
        for _, ch, msg in reader.iter_messages(topics=[ch.topic for ch in wanted.values()], starting_at=start_ns,
                                               ending_before=stop_ns, log_time_order=True):
            yield RawMessage(ch.topic, names[ch.id], msg.log_time, msg.data, ser[ch.id])

    def close(self) -> None:
        self.file.close()


MCAP_MAGIC = b"\x89MCAP0\r\n"


def _mcap_profile(path: Path) -> str:
    """The profile in an MCAP file's header ("" when unreadable)."""
    from mcap.stream_reader import StreamReader

    try:
        with open(path, "rb") as f:
            rec = next(iter(StreamReader(f, skip_magic=False).records))
            return getattr(rec, "profile", "")
    except Exception:  # noqa: BLE001 - not readable as MCAP
        return ""


def _open_source(path: Path) -> _Source:
    if not path.exists():
        raise InputError(f"{path}: no such recording")
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            raise InputError(f"{path}: a folder, but not a ROS2 bag (no metadata.yaml)")
        try:
            return _RosbagsSource(path, ros1=False)
        except Exception as err:  # noqa: BLE001 - fall back to the storage files themselves
            files = sorted(path.glob("*.mcap"))
            if len(files) == 1:
                src = _McapSource(files[0])
                src.damage = src.damage or f"{path}: {err}"
                return src
            raise InputError(f"{path}: cannot read ROS2 bag: {err}") from None
    suffix = path.suffix.lower()
    if suffix == ".bag":
        try:
            return _RosbagsSource(path, ros1=True)
        except Exception as err:  # noqa: BLE001 - rosbags needs the index: read the records instead
            from fusion_data.ingest.ros1_stream import Ros1FormatError

            try:
                return _Ros1StreamSource(path, str(err))
            except Ros1FormatError as bad:
                raise InputError(str(bad)) from None
    if suffix == ".mcap":
        with open(path, "rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise InputError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
        if _mcap_profile(path) == "ros2":
            try:
                return _RosbagsSource(path, ros1=False)
            except Exception:  # noqa: BLE001 - damaged or unusual: the mcap library reads it
                pass
        return _McapSource(path)
    if suffix == ".db3":
        try:
            return _RosbagsSource(path, ros1=False)
        except Exception as err:  # noqa: BLE001
            raise InputError(f"{path}: cannot read sqlite3 bag: {err}") from None
    raise InputError(f"{path}: unknown recording format (expected .bag, .mcap, .db3 or a ROS2 bag folder)")


class Recording:
    """A recording made of one or several files, read as one log-time-ordered stream.

    Args:
        paths: the files (or ROS2 bag folders) of one recording.
        name: what to call it (default: the first file's stem).

    Raises:
        InputError: a path is missing or not a recording.
    """

    def __init__(self, paths: Sequence[str | Path], name: str | None = None) -> None:
        if not paths:
            raise InputError("no recording files given")
        self.paths = [Path(p) for p in paths]
        self.name = name or _recording_name(self.paths[0])
        #: how errors name the recording: its (first) file
        self.where = str(self.paths[0]) + (f" (and {len(self.paths) - 1} more files)" if len(self.paths) > 1 else "")
        self.sources: list[_Source] = []
        try:
            for p in self.paths:
                self.sources.append(_open_source(p))
        except BaseException:
            self.close()
            raise
        self.topics: dict[str, TopicInfo] = {}
        for src in self.sources:
            for topic, info in src.topics.items():
                prev = self.topics.get(topic)
                self.topics[topic] = info if prev is None else TopicInfo(
                    topic, info.msgtype, prev.count + info.count, info.serialization, info.msgdef, info.msgdef_format)
        self._stores: dict[str, Typestore] = {}

    @property
    def span_ns(self) -> tuple[int, int]:
        """First and last log time over all files."""
        return min(s.span[0] for s in self.sources), max(s.span[1] for s in self.sources)

    @property
    def damage(self) -> list[str]:
        """Where damaged files broke (empty when all are whole)."""
        return [s.damage for s in self.sources if s.damage]

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for src in self.sources:
            src.close()

    def require(self, role: str, topic: str, types: Iterable[str]) -> TopicInfo:
        """The topic for ``role``, checked against the allowed message types.

        Raises:
            InputError: the topic is missing or has another type; the message
                lists the recording's topics and suggests those of a right type.
        """
        types = tuple(types)
        info = self.topics.get(topic)
        if info is not None and info.msgtype in types:
            return info
        listing = ", ".join(f"{t} [{i.msgtype}]" for t, i in sorted(self.topics.items()))
        right = [t for t, i in sorted(self.topics.items()) if i.msgtype in types]
        hint = f"; topics of a right type: {', '.join(right)}" if right else f"; none has a type of {', '.join(types)}"
        if info is None:
            raise InputError(f"{self.where}: {role} topic {topic!r} is not in the recording{hint} "
                             f"(recording topics: {listing})")
        raise InputError(f"{self.where}: {role} topic {topic!r} is {info.msgtype}, expected one of "
                         f"{', '.join(types)}{hint}")

    def messages(self, topics: Iterable[str], start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[RawMessage]:
        """Raw messages of ``topics`` in log-time order across all files (log time in [start, stop))."""
        wanted = set(topics)
        streams = [src.read(wanted, start_ns, stop_ns) for src in self.sources]
        if len(streams) == 1:
            yield from streams[0]
        else:
            yield from heapq.merge(*streams, key=lambda m: m.log_ns)

    def typestore(self, topic: str) -> Typestore:
        """A type store that knows the message type of ``topic`` (parsed from the recording's own definition).

        Raises:
            InputError: the definition cannot be parsed (named with the topic).
        """
        info = self.topics[topic]
        store = self._stores.get(topic)
        if store is not None:
            return store
        try:
            if info.msgdef.strip():
                store = get_typestore(Stores.EMPTY)
                if info.msgdef_format == "idl":
                    sep = "=" * 80 + "\n"
                    parts = info.msgdef.split(sep)[1:] if info.msgdef.startswith(f"{sep}IDL: ") else [info.msgdef]
                    for part in parts:
                        store.register(get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part))
                else:
                    store.register(get_types_from_msg(info.msgdef, info.msgtype))
            else:
                store = _fallback_store(info.serialization)
        except Exception as err:  # noqa: BLE001 - name the channel that failed
            raise InputError(f"{self.where}: cannot parse the message definition of {topic} [{info.msgtype}]: "
                             f"{str(err).splitlines()[0]}") from None
        self._stores[topic] = store
        return store

    def deserialize(self, msg: RawMessage) -> object:
        """The message as a rosbags object (for the small messages: poses, images, camera info)."""
        store = self.typestore(msg.topic)
        if msg.serialization == "ros1":
            return store.deserialize_ros1(msg.data, msg.msgtype)
        return store.deserialize_cdr(msg.data, msg.msgtype)


def _fallback_store(serialization: str) -> Typestore:
    """A store of the standard types for files without definitions (older rosbag2 sqlite3 bags)."""
    store = get_typestore(Stores.ROS1_NOETIC if serialization == "ros1" else Stores.ROS2_HUMBLE)
    if serialization == "ros1":
        store.register(get_types_from_msg(TF_MESSAGE_MSG, "tf2_msgs/msg/TFMessage"))
    return store


def _recording_name(path: Path) -> str:
    name = path.name
    for suffix in (".bag", ".mcap", ".db3"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name
