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
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from fusion_data.errors import FusionError, InputError
from fusion_data.ingest.ros1_stream import Ros1FormatError, StreamState, read_sequential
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
    span: tuple[int, int] | None = None  # first and last log time (ns); None without messages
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
        if self.reader.message_count:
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
        self.path = path
        # one pass over the file to learn its connections and where it ends
        state = StreamState()
        logs = [log_ns for _, log_ns, _ in read_sequential(path, state)]
        self.span = (min(logs), max(logs)) if logs else None
        self.topics = {}
        for conn in state.connections.values():
            info = self.topics.get(conn.topic)
            n = state.read.get(conn.id, 0) + (info.count if info else 0)
            self.topics[conn.topic] = TopicInfo(conn.topic, _normalise(conn.msgtype), n, "ros1", conn.msgdef, "msg")
        found = "; ".join(state.problems()) or "the data ends (no damage found in the records)"
        self.damage = f"{path}: index unusable ({why}); read sequentially, {found}"

    def read(self, topics: set[str], start_ns: int | None, stop_ns: int | None) -> Iterator[RawMessage]:
        for conn, log_ns, data in read_sequential(self.path, StreamState()):
            if conn.topic in topics and _in_range(log_ns, start_ns, stop_ns):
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
        except Exception as err:  # any failure to seek means: read sequentially
            self.sequential = True
            self.profile, schemas, channels, counts, cut = self._scan()
            found = cut or "the file ends cleanly"
            self.damage = f"{self.path}: summary unusable ({_first_line(err)}); read sequentially, {found}"
        else:
            if stats is not None:
                counts = dict(stats.channel_message_counts)
                if stats.message_count:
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
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        counts: dict[int, int] = {}
        profile = ""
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
        except Exception as err:  # the damage: stop here
            size = self.path.stat().st_size
            after = f", after the message logged at {last} ns" if first is not None else ""
            cut = f"the data ends at byte {good} of {size}{after}: a record is cut off ({type(err).__name__})"
        self.span = None if first is None else (first, last)
        return profile, schemas, channels, counts, cut

    def read(self, topics: set[str], start_ns: int | None, stop_ns: int | None) -> Iterator[RawMessage]:
        wanted = {cid: ch for cid, ch in self.channels.items() if ch.topic in topics}
        if not wanted:
            return
        ser = {cid: ("ros1" if ch.message_encoding == "ros1" else "cdr") for cid, ch in wanted.items()}
        names = {cid: self.topics[ch.topic].msgtype for cid, ch in wanted.items()}
        if self.sequential:
            for cid, log_ns, data in self._records(set(wanted), start_ns, stop_ns):
                yield RawMessage(wanted[cid].topic, names[cid], log_ns, data, ser[cid])
            return
        from mcap.reader import make_reader

        self.file.seek(0)
        reader = make_reader(self.file)
        for _, ch, msg in reader.iter_messages(topics=[ch.topic for ch in wanted.values()], starting_at=start_ns,
                                               ending_before=stop_ns, log_time_order=True):
            yield RawMessage(ch.topic, names[ch.id], msg.log_time, msg.data, ser[ch.id])

    def _records(self, channels: set[int], start_ns: int | None,
                 stop_ns: int | None) -> Iterator[tuple[int, int, bytes]]:
        """(channel id, log time, data) of the messages in file order, up to the damage (``self.damage``)."""
        from mcap.records import Message
        from mcap.stream_reader import StreamReader

        self.file.seek(0)
        try:
            for rec in StreamReader(self.file, skip_magic=False).records:
                if isinstance(rec, Message) and rec.channel_id in channels and \
                        _in_range(rec.log_time, start_ns, stop_ns):
                    yield rec.channel_id, rec.log_time, rec.data
        except Exception:  # the damage, reported in self.damage: the usable part ends here
            return

    def close(self) -> None:
        self.file.close()


def _in_range(log_ns: int, start_ns: int | None, stop_ns: int | None) -> bool:
    """Whether a log time lies in [start, stop) (None: open on that side)."""
    return (start_ns is None or log_ns >= start_ns) and (stop_ns is None or log_ns < stop_ns)


MCAP_MAGIC = b"\x89MCAP0\r\n"


def _mcap_profile(path: Path) -> str:
    """The profile in an MCAP file's header ("" when unreadable)."""
    from mcap.stream_reader import StreamReader

    try:
        with open(path, "rb") as f:
            rec = next(iter(StreamReader(f, skip_magic=False).records))
            return getattr(rec, "profile", "")
    except Exception:  # not readable as MCAP
        return ""


def _first_line(err: BaseException) -> str:
    """An exception's message on one line (the CLI prints errors on one line)."""
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__


def _open_bag_folder(path: Path) -> _Source:
    """A ROS2 bag folder; a damaged one of one MCAP file is read through the mcap library."""
    if not (path / "metadata.yaml").is_file():
        raise InputError(f"{path}: a folder, but not a ROS2 bag (no metadata.yaml)")
    try:
        return _RosbagsSource(path, ros1=False)
    except Exception as err:  # fall back to the storage files themselves
        files = sorted(path.glob("*.mcap"))
        if len(files) == 1:
            src = _McapSource(files[0])
            src.damage = src.damage or f"{path}: {_first_line(err)}"
            return src
        raise InputError(f"{path}: cannot read ROS2 bag: {_first_line(err)}") from err


def _open_ros1_bag(path: Path) -> _Source:
    """A ROS1 bag through rosbags, or record by record when its index is unusable."""
    try:
        return _RosbagsSource(path, ros1=True)
    except Exception as err:  # rosbags needs the index: read the records instead
        try:
            return _Ros1StreamSource(path, _first_line(err))
        except Ros1FormatError as bad:
            raise InputError(str(bad)) from bad


def _open_mcap(path: Path) -> _Source:
    """A bare MCAP file: the ros2 profile through rosbags, anything else (or a damaged one) through mcap."""
    with open(path, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise InputError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
    if _mcap_profile(path) == "ros2":
        try:
            return _RosbagsSource(path, ros1=False)
        except Exception:  # damaged or unusual: the mcap library reads it
            pass
    return _McapSource(path)


def _open_sqlite(path: Path) -> _Source:
    """A bare rosbag2 sqlite3 file."""
    try:
        return _RosbagsSource(path, ros1=False)
    except Exception as err:  # whatever rosbags refuses, named with the file
        raise InputError(f"{path}: cannot read sqlite3 bag: {_first_line(err)}") from err


#: How each single-file format is opened, by file suffix (matched in lower case).
_OPENERS: dict[str, Callable[[Path], _Source]] = {".bag": _open_ros1_bag, ".mcap": _open_mcap, ".db3": _open_sqlite}
#: The suffixes of the single-file formats (a ROS2 bag folder has none).
RECORDING_SUFFIXES = tuple(_OPENERS)


def _open_source(path: Path) -> _Source:
    if not path.exists():
        raise InputError(f"{path}: no such recording")
    if path.is_dir():
        return _open_bag_folder(path)
    opener = _OPENERS.get(path.suffix.lower())
    if opener is None:
        raise InputError(f"{path}: unknown recording format (expected {', '.join(RECORDING_SUFFIXES)} "
                         "or a ROS2 bag folder)")
    return opener(path)


class Recording:
    """A recording made of one or several files, read as one log-time-ordered stream.

    Args:
        paths: the files (or ROS2 bag folders) of one recording.
        name: what to call it (default: :func:`recording_name` of the first file).

    Raises:
        InputError: a path is missing or not a recording.
    """

    def __init__(self, paths: Sequence[str | Path], name: str | None = None) -> None:
        if not paths:
            raise InputError("no recording files given")
        self.paths = [Path(p) for p in paths]
        self.name = name or recording_name(self.paths[0])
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
        """First and last log time over all files; (0, 0) for a recording without messages."""
        spans = [s.span for s in self.sources if s.span is not None]
        if not spans:
            return (0, 0)
        return min(a for a, _ in spans), max(b for _, b in spans)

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
        """The topic for ``role``, checked against the allowed message types (see :meth:`check_topics`)."""
        self.check_topics([(role, topic, tuple(types))])
        return self.topics[topic]

    def check_topics(self, roles: Iterable[tuple[str, str, tuple[str, ...]]]) -> None:
        """Check each (role, topic, allowed message types) and name every problem at once.

        Raises:
            InputError: one or more topics are missing or of another type: all
                of them, the topics of a right type, the recording's topics,
                and the damage a cut file showed, so one run shows all a rig
                file needs.
        """
        problems = [p for role, topic, types in roles if (p := self._topic_problem(role, topic, types))]
        if not problems:
            return
        listing = ", ".join(f"{t} [{i.msgtype}]" for t, i in sorted(self.topics.items())) or "none"
        damage = "".join(f"; the recording is damaged: {d}" for d in self.damage)
        raise InputError(f"{self.where}: {'; '.join(problems)}; recording topics: {listing}{damage}")

    def _topic_problem(self, role: str, topic: str, types: tuple[str, ...]) -> str | None:
        """What is wrong with ``topic`` for ``role`` (with the topics of a right type), or None."""
        info = self.topics.get(topic)
        if info is not None and info.msgtype in types:
            return None
        right = [t for t, i in sorted(self.topics.items()) if i.msgtype in types]
        hint = f"topics of a right type: {', '.join(right)}" if right else f"none has a type of {', '.join(types)}"
        if info is None:
            return f"{role} topic {topic!r} is not in the recording ({hint})"
        return f"{role} topic {topic!r} is {info.msgtype}, expected one of {', '.join(types)} ({hint})"

    def messages(self, topics: Iterable[str], start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[RawMessage]:
        """Raw messages of ``topics`` in log-time order across all files (log time in [start, stop))."""
        wanted = set(topics)
        streams = [_guarded(src.path, src.read(wanted, start_ns, stop_ns)) for src in self.sources]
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
        except Exception as err:  # name the channel that failed
            raise InputError(f"{self.where}: cannot parse the message definition of {topic} [{info.msgtype}]: "
                             f"{_first_line(err)}") from err
        self._stores[topic] = store
        return store

    def deserialize(self, msg: RawMessage) -> object:
        """The message as a rosbags object (for the small messages: poses, images, camera info)."""
        store = self.typestore(msg.topic)
        if msg.serialization == "ros1":
            return store.deserialize_ros1(msg.data, msg.msgtype)
        return store.deserialize_cdr(msg.data, msg.msgtype)


def _guarded(path: Path, stream: Iterator[RawMessage]) -> Iterator[RawMessage]:
    """``stream``, with a reader failing in the middle of the file (a damaged chunk that the index
    hid at opening) turned into an :class:`InputError` that names the file and the last message read."""
    last = None
    try:
        for msg in stream:
            last = msg.log_ns
            yield msg
    except FusionError:
        raise
    except Exception as err:  # whatever the reader library raises, on one line
        after = "before its first message" if last is None else f"after the message logged at {last} ns"
        raise InputError(f"{path}: cannot read the recording {after}: {_first_line(err)}") from err


def _fallback_store(serialization: str) -> Typestore:
    """A store of the standard types for files without definitions (older rosbag2 sqlite3 bags)."""
    store = get_typestore(Stores.ROS1_NOETIC if serialization == "ros1" else Stores.ROS2_HUMBLE)
    if serialization == "ros1":
        store.register(get_types_from_msg(TF_MESSAGE_MSG, "tf2_msgs/msg/TFMessage"))
    return store


def recording_name(path: str | Path) -> str:
    """What a recording is called, the prefix of its sample ids: its file name without the format suffix.

    ``flight.bag``, ``flight.mcap``, ``flight.db3`` and a ROS2 bag folder
    ``flight/`` are all ``flight``; the suffix is matched case-insensitively,
    as the format is (``FLIGHT.BAG`` is ``FLIGHT``).
    """
    path = Path(path)
    if path.suffix.lower() in RECORDING_SUFFIXES:
        return path.name[: -len(path.suffix)]
    return path.name
