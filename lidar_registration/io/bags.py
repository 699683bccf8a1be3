"""Bag reading and MCAP writing.

Reading: single ``.mcap`` files (mcap), rosbag2 folders (mcap or sqlite3 storage)
and ROS 1 ``.bag`` files (both through rosbags' ``AnyReader``). Messages are
yielded in log-time order as raw CDR bytes with their type name; deserialise
with :meth:`BagMessage.message` (or :func:`lidar_registration.msgs.deserialize`).

Writing: :class:`McapWriter` writes ROS 2 MCAP (``ros2msg`` schemas with the full
concatenated definitions, ``cdr`` encoding, zstd chunks) that Foxglove and
``ros2 bag`` open. Chunks are flushed as they fill, so a crash leaves a file
whose completed chunks :func:`read_mcap_stream` still reads.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lidar_registration import msgs

__all__ = [
    "BagMessage",
    "TopicInfo",
    "BagReader",
    "McapWriter",
    "write_rosbag2_metadata",
    "read_mcap_stream",
    "LATCHED_TOPICS",
]

log = logging.getLogger(__name__)

#: topics written with transient-local QoS metadata
LATCHED_TOPICS = ("/tf_static", "/map", "map")
#: a background writer's queue item that is a spliced chunk (see ``McapWriter.splice``)
_SPLICE = object()
#: the mcap ``Writer`` internals ``McapWriter.splice`` appends chunks through (mcap 1.6)
_WRITER_INTERNALS = ("finalize_chunk", "flush", "stream", "record_builder", "statistics",
                     "chunk_indices", "compression", "enable_crcs", "index_types",
                     "enable_data_crcs")


@dataclass
class BagMessage:
    """One message of a bag: raw CDR bytes plus where and when."""

    topic: str
    typename: str
    log_time_ns: int
    data: bytes | memoryview

    def message(self) -> Any:
        """Deserialised message object (rosbags Jazzy dataclass)."""
        return msgs.deserialize(self.data, self.typename)


@dataclass
class TopicInfo:
    name: str
    typename: str
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    qos: str = ""

    @property
    def rate_hz(self) -> float:
        if self.count < 2 or self.first_ns is None or self.last_ns == self.first_ns:
            return 0.0
        return (self.count - 1) / ((self.last_ns - self.first_ns) * 1e-9)


def _register_types_from_schema(name: str, encoding: str, text: str) -> None:
    """Teach the typestore a message type found in a bag (unknown extra topics)."""
    if name in msgs.TYPESTORE.types or encoding != "ros2msg":
        return
    from rosbags.typesys import get_types_from_msg

    parts = text.split("=" * 80)
    types: dict[str, Any] = {}
    types.update(get_types_from_msg(parts[0], name))
    for part in parts[1:]:
        lines = part.strip().splitlines()
        if not lines or not lines[0].startswith("MSG: "):
            continue
        sub = lines[0][5:].strip()
        if "/msg/" not in sub:
            sub = sub.replace("/", "/msg/")
        types.update(get_types_from_msg("\n".join(lines[1:]), sub))
    try:
        msgs.TYPESTORE.register(types)
    except Exception as exc:  # a conflicting definition: keep ours, pass raw bytes on
        log.warning("could not register bag type %s: %s", name, exc)


class BagReader:
    """Read a bag (``.mcap`` file, rosbag2 folder, or ROS 1 ``.bag``) in log-time order.

    ``topics()`` lists topics with types, counts and time span; ``messages(topics=...,
    start_ns=..., end_ns=...)`` iterates :class:`BagMessage` in log-time order.
    ``exact_spans=False``: an MCAP's ``topics()`` come from its summary whatever its size
    (exact counts; per-topic first/last times to a chunk), for a caller that needs only
    names, types and counts (``process``: 3 ms instead of ~1 s for a 120 MB bag).
    """

    def __init__(self, path: str | Path, exact_spans: bool = True) -> None:
        self.path = Path(path)
        self.exact_spans = exact_spans
        if not self.path.exists():
            raise FileNotFoundError(f"no bag at {self.path}")
        mcaps = sorted(self.path.glob("*.mcap")) if self.path.is_dir() else []
        if self.path.suffix == ".mcap":
            self._files = [self.path]
        elif self.path.is_dir() and mcaps and not (self.path / "metadata.yaml").exists():
            self._files = mcaps
        elif self.path.is_dir() and mcaps:
            self._files = mcaps
        else:
            self._files = []
        self._topics: dict[str, TopicInfo] | None = None

    @property
    def kind(self) -> str:
        if self._files:
            return "mcap"
        if self.path.suffix == ".bag":
            return "ros1"
        return "rosbag2"

    # -- mcap ------------------------------------------------------------------
    #: above this size, ``topics()`` takes counts from the MCAP summary and per-topic
    #: spans from the chunk indexes (no decompression) instead of reading every message
    FAST_SUMMARY_BYTES = 256 * 1024 * 1024

    @staticmethod
    def _summary_of(f: Path) -> Any:
        from mcap.reader import make_reader

        try:
            with open(f, "rb") as stream:
                return make_reader(stream).get_summary()
        except Exception:  # noqa: BLE001 - a file cut short has no summary
            return None

    def _mcap_summary(self) -> dict[str, TopicInfo]:
        from mcap.reader import make_reader

        topics: dict[str, TopicInfo] = {}
        for f in self._files:
            summary = self._summary_of(f)
            if summary is None:
                log.warning("%s has no summary (a recording cut short?): reading it front to "
                            "back", f)
                for bm in read_mcap_stream(f):
                    info = topics.setdefault(bm.topic, TopicInfo(bm.topic, bm.typename))
                    self._count(info, bm.log_time_ns)
                continue
            if (not self.exact_spans or f.stat().st_size > self.FAST_SUMMARY_BYTES) \
                    and summary.statistics is not None:
                stats = summary.statistics
                for cid, channel in summary.channels.items():  # in first-write order
                    count = stats.channel_message_counts.get(cid, 0)
                    if not count:  # a channel with no message: no topic (as when read)
                        continue
                    schema = summary.schemas.get(channel.schema_id)
                    info = topics.setdefault(channel.topic, TopicInfo(
                        channel.topic, schema.name if schema else "",
                        qos=channel.metadata.get("offered_qos_profiles", "")))
                    info.count += count
                    for chunk in summary.chunk_indexes:
                        if cid in chunk.message_index_offsets:
                            a, b = chunk.message_start_time, chunk.message_end_time
                            info.first_ns = a if info.first_ns is None else min(info.first_ns, a)
                            info.last_ns = b if info.last_ns is None else max(info.last_ns, b)
                continue
            with open(f, "rb") as stream:
                reader = make_reader(stream)
                for schema, channel, message in reader.iter_messages(log_time_order=False):
                    info = topics.get(channel.topic)
                    if info is None:
                        info = topics[channel.topic] = TopicInfo(
                            channel.topic, schema.name if schema else "",
                            qos=channel.metadata.get("offered_qos_profiles", ""))
                    self._count(info, message.log_time)
        return topics

    @staticmethod
    def _count(info: TopicInfo, t: int) -> None:
        info.count += 1
        info.first_ns = t if info.first_ns is None else min(info.first_ns, t)
        info.last_ns = t if info.last_ns is None else max(info.last_ns, t)

    def _iter_mcap(self, topics: set[str] | None, start_ns: int | None,
                   end_ns: int | None) -> Iterator[BagMessage]:
        import heapq

        from mcap.reader import make_reader

        def one(f: Path) -> Iterator[tuple[int, int, BagMessage]]:
            if self._summary_of(f) is None:
                # cut short (crash): stream order, which is log-time order for our recordings
                seq = 0
                for bm in read_mcap_stream(f):
                    if topics and bm.topic not in topics:
                        continue
                    if (start_ns is not None and bm.log_time_ns < start_ns) or \
                            (end_ns is not None and bm.log_time_ns > end_ns):
                        continue
                    seq += 1
                    yield bm.log_time_ns, seq, bm
                return
            with open(f, "rb") as stream:
                reader = make_reader(stream)
                seq = 0
                for schema, channel, message in reader.iter_messages(
                        topics=list(topics) if topics else None, start_time=start_ns,
                        end_time=None if end_ns is None else end_ns + 1,
                        log_time_order=True):
                    name = schema.name if schema else ""
                    if schema is not None:
                        _register_types_from_schema(name, schema.encoding,
                                                    schema.data.decode("utf-8", "replace"))
                    seq += 1
                    yield message.log_time, seq, BagMessage(channel.topic, name,
                                                            message.log_time, message.data)

        if len(self._files) == 1:
            for _, _, m in one(self._files[0]):
                yield m
            return
        for _, _, m in heapq.merge(*(one(f) for f in self._files), key=lambda x: x[:2]):
            yield m

    # -- rosbags (rosbag2 sqlite3, ROS 1) ---------------------------------------
    def _any_reader(self) -> Any:
        from rosbags.highlevel import AnyReader

        return AnyReader([self.path], default_typestore=msgs.TYPESTORE)

    def topics(self) -> dict[str, TopicInfo]:
        """Topics with type, message count and first/last log time."""
        if self._topics is None:
            if self._files:
                self._topics = self._mcap_summary()
            else:
                topics: dict[str, TopicInfo] = {}
                with self._any_reader() as reader:
                    for conn in reader.connections:
                        info = topics.setdefault(conn.topic, TopicInfo(conn.topic, conn.msgtype))
                        info.count += conn.msgcount
                    for conn, t, _ in reader.messages():
                        info = topics[conn.topic]
                        info.first_ns = t if info.first_ns is None else info.first_ns
                        info.last_ns = t
                self._topics = topics
        return self._topics

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[BagMessage]:
        """Messages in log-time order, optionally filtered by topic and time window."""
        wanted = set(topics) if topics is not None else None
        if self._files:
            yield from self._iter_mcap(wanted, start_ns, end_ns)
            return
        with self._any_reader() as reader:
            conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
            kwargs: dict[str, Any] = {"connections": conns}
            if start_ns is not None:
                kwargs["start"] = start_ns
            if end_ns is not None:
                kwargs["stop"] = end_ns + 1
            for conn, t, raw in reader.messages(**kwargs):
                typename = conn.msgtype
                data = raw
                if self.kind == "ros1":
                    # ROS 1 payloads: convert to ROS 2 CDR through the message object
                    msg = reader.deserialize(raw, typename)
                    try:
                        data = msgs.serialize(msg, typename)
                    except Exception as exc:
                        log.warning("cannot convert ROS 1 %s on %s: %s", typename,
                                    conn.topic, exc)
                        continue
                yield BagMessage(conn.topic, typename, t, data)

    def time_span_ns(self) -> tuple[int, int] | None:
        spans = [(i.first_ns, i.last_ns) for i in self.topics().values()
                 if i.first_ns is not None]
        if not spans:
            return None
        return min(s[0] for s in spans), max(s[1] for s in spans)

    def topics_of_type(self, typename: str) -> list[str]:
        """Topics carrying ``typename``, the busiest first."""
        found = [i for i in self.topics().values() if i.typename == typename]
        return [i.name for i in sorted(found, key=lambda i: -i.count)]


_QOS_TRANSIENT_LOCAL = (
    "- history: keep_last\n  depth: 1\n  reliability: reliable\n"
    "  durability: transient_local\n  deadline:\n    sec: 9223372036\n"
    "    nsec: 854775807\n  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  liveliness: automatic\n  liveliness_lease_duration:\n    sec: 9223372036\n"
    "    nsec: 854775807\n  avoid_ros_namespace_conventions: false\n"
)


@dataclass
class McapWriter:
    """Write ROS 2 MCAP: ``with McapWriter(path) as w: w.write(topic, msg, log_time_ns)``.

    ``background``: the MCAP records are built, compressed, checksummed and written by a
    thread of this writer, so that the caller's thread only hands over the bytes
    (compression, CRC and file writes release the GIL: on a second CPU they run beside
    the caller). At most ``background_max_bytes`` of messages wait for the thread (the
    caller then blocks); errors of the thread are raised by :meth:`close`. The file is
    the same as written in the caller's thread (tested).
    """

    path: str | Path
    chunk_size: int = 1024 * 1024
    compression: str = "zstd"
    latched_topics: tuple[str, ...] = LATCHED_TOPICS
    background: bool = False
    background_max_bytes: int = 256 * 1024 * 1024
    #: a temporary recording, read back front to back (``read_mcap_stream``) and deleted:
    #: no chunk CRCs, no message indexes (less work per message and per chunk)
    scratch: bool = False
    #: topics whose messages are also kept in memory, in ``tapped`` (small topics a
    #: caller wants back without reading the file again, e.g. a report's time series)
    tap_topics: frozenset[str] = frozenset()
    _channels: dict[tuple[str, str], int] = field(default_factory=dict, init=False)
    _schemas: dict[str, int] = field(default_factory=dict, init=False)
    #: the records registered with the Writer, by id (written again by ``_announced``)
    _schema_records: dict[int, Any] = field(default_factory=dict, init=False)
    _channel_records: dict[int, Any] = field(default_factory=dict, init=False)
    counts: dict[str, int] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        from mcap.writer import CompressionType, IndexType, Writer

        self.path = Path(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = open(self.path, "wb")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}[self.compression]
        extra = {"enable_crcs": False, "index_types": IndexType.NONE} if self.scratch else {}
        self._writer = Writer(self._stream, chunk_size=self.chunk_size, compression=comp,
                              **extra)
        self._writer.start(profile="ros2", library="lidar_registration")
        #: chunks may be written directly (see ``_write_chunk``)
        self._direct = self.can_splice()
        self._in_file: set[int] = set()  # channels whose records a direct chunk holds
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self.tapped: list[BagMessage] = []
        self._closed = False
        self._thread = None
        self._error: BaseException | None = None  # the background thread's
        if self.background:
            import threading
            from collections import deque

            self._pending: deque = deque()
            self._pending_bytes = 0
            self._cond = threading.Condition()
            self._thread = threading.Thread(target=self._drain_pending, daemon=True,
                                            name=f"mcap-writer:{self.path.name}")
            self._thread.start()

    def _drain_pending(self) -> None:
        """The background thread: write what the caller handed over, in its order."""
        while True:
            with self._cond:
                while not self._pending:
                    self._cond.wait()
                item = self._pending.popleft()
            if item is None:
                return
            if self._error is None:
                try:
                    if item[0] is _SPLICE:  # (_SPLICE, chunk, its bytes, state)
                        self._splice_chunk(item[1], item[3])
                    else:
                        self._add(*item)
                except BaseException as exc:  # noqa: BLE001 - raised again by close()
                    self._error = exc
            with self._cond:
                self._pending_bytes -= len(item[2])
                self._cond.notify_all()

    def _add(self, topic: str, typename: str, data: bytes, log_time_ns: int,
             publish_time_ns: int, seq: int) -> None:
        cid = self._channel(topic, typename)
        if len(data) < self.chunk_size or not self._direct:
            self._writer.add_message(channel_id=cid, log_time=log_time_ns, data=data,
                                     publish_time=publish_time_ns, sequence=seq)
            return
        # a message larger than a chunk (a cloud) is a chunk of its own, written from
        # its bytes as they are: the mcap Writer would copy them ~4 times on the way
        head = self._announced(cid)
        record = _message_head(len(data), cid, seq, log_time_ns, publish_time_ns)
        self._write_chunk([head, record, data], {cid: [(log_time_ns, len(head))]},
                          log_time_ns, log_time_ns)

    def _channel(self, topic: str, typename: str) -> int:
        key = (topic, typename)
        cid = self._channels.get(key)
        if cid is None:
            from mcap.records import Channel, Schema

            sid = self._schemas.get(typename)
            if sid is None:
                data = msgs.msgdef(typename).encode()
                sid = self._writer.register_schema(name=typename, encoding="ros2msg",
                                                   data=data)
                self._schemas[typename] = sid
                self._schema_records[sid] = Schema(id=sid, name=typename, encoding="ros2msg",
                                                   data=data)
            meta = {}
            if topic in self.latched_topics or topic.lstrip("/") in self.latched_topics:
                meta["offered_qos_profiles"] = _QOS_TRANSIENT_LOCAL
            cid = self._writer.register_channel(topic=topic, message_encoding="cdr",
                                                schema_id=sid, metadata=meta)
            self._channels[key] = cid
            self._channel_records[cid] = Channel(id=cid, topic=topic, message_encoding="cdr",
                                                 metadata=meta, schema_id=sid)
        return cid

    def write(self, topic: str, msg: Any, log_time_ns: int, typename: str | None = None,
              publish_time_ns: int | None = None) -> None:
        """Serialise and write one message."""
        typename = typename or msg.__msgtype__
        self.write_raw(topic, typename, msgs.serialize(msg, typename), log_time_ns,
                       publish_time_ns)

    def write_raw(self, topic: str, typename: str, data: bytes | memoryview, log_time_ns: int,
                  publish_time_ns: int | None = None) -> None:
        """Write already-serialised CDR bytes (with ``background``, from any thread)."""
        data = bytes(data)
        t, t_pub = int(log_time_ns), int(publish_time_ns or log_time_ns)
        if self._thread is None:
            seq = self.counts.get(topic, 0)
            self._add(topic, typename, data, t, t_pub, seq)
            self._count(topic, seq, t, typename, data)
            return
        with self._cond:
            self._wait_for_room()
            seq = self.counts.get(topic, 0)  # after the wait: another thread may have written
            self._hand_over((topic, typename, data, t, t_pub, seq))
            self._count(topic, seq, t, typename, data)

    def _wait_for_room(self) -> None:
        """(Holding ``_cond``.) Raise the background thread's error, if any; wait until
        fewer than ``background_max_bytes`` are handed over and not yet written."""
        self._raise_thread_error()
        while self._pending_bytes > self.background_max_bytes:
            self._cond.wait()

    def _hand_over(self, item: tuple) -> None:
        """(Holding ``_cond``.) Queue ``item`` for the background thread; its bytes are
        ``item[2]`` (a message's, or a spliced chunk's)."""
        self._pending.append(item)
        self._pending_bytes += len(item[2])
        self._cond.notify_all()

    def _raise_thread_error(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"writing {self.path} failed: {self._error}") from self._error

    # -- splicing a scratch recording's chunks ---------------------------------------
    def can_splice(self) -> bool:
        """Can :meth:`splice` copy chunks with this mcap version? (It appends them through
        the mcap ``Writer``'s own chunk bookkeeping: indexes, statistics, CRCs.)"""
        w = self._writer
        return all(hasattr(w, f"_Writer__{a}") for a in _WRITER_INTERNALS) \
            and not w._Writer__enable_data_crcs  # (chunks written directly skip its CRC)

    def splice(self, path: str | Path) -> int:
        """Append every message of the MCAP at ``path`` (a recording of this class,
        ``scratch`` or not) chunk by chunk: each chunk's records are copied as they are,
        with their channel ids (and sequence numbers) renumbered into this file's, its
        message indexes rebuilt, and it is compressed as this file's chunks are; nothing
        is decoded and re-added message by message (what merging a part of the graph
        recorded by another process cost: ~1 s of CPU per GB, holding the GIL). The
        chunks are processed where messages are (with ``background``, by the writer's
        thread, in order with the other writes). To every reader the file is the same as
        one written message by message (tested: mcap's indexed and stream readers,
        rosbags). A source cut short (a crash) gives what was complete, as
        :func:`read_mcap_stream`. Returns the chunks appended. See :meth:`can_splice`."""
        from mcap.exceptions import McapError
        from mcap.records import Chunk
        from mcap.stream_reader import StreamReader

        if not self.can_splice():
            raise ValueError("this mcap version's Writer cannot splice chunks")
        _check_magic(path)
        state: tuple[dict, dict] = ({}, {})  # the source's schemas and channels
        n = 0
        with open(path, "rb") as stream:
            try:
                for record in StreamReader(stream, skip_magic=False, emit_chunks=True).records:
                    if isinstance(record, Chunk):
                        self._queue_or_write((_SPLICE, record, record.data, state))
                        n += 1
            except (McapError, EOFError, ValueError) as exc:
                log.info("MCAP %s ends early (%s): spliced what was complete", path, exc)
        return n

    def _queue_or_write(self, item: tuple) -> None:
        """A spliced chunk: processed here, or handed to the background thread."""
        if self._thread is None:
            self._splice_chunk(item[1], item[3])
            return
        with self._cond:
            self._wait_for_room()
            self._hand_over(item)

    def _splice_chunk(self, chunk: Any, state: tuple[dict, dict]) -> None:
        """One source chunk (in the writing thread): its schemas and channels learnt
        (ours registered), then its message records copied, renumbered, after our
        schema and channel records of the channels new in it."""
        import io
        import struct

        from mcap.data_stream import ReadDataStream
        from mcap.opcode import Opcode
        from mcap.records import Channel, Schema

        schemas, ids = state  # source schema id -> name; channel -> (ours, topic, type)
        src = memoryview(_chunk_records(chunk))
        spans: list[tuple[int, int]] = []  # (start, end) of each message record
        new_channels: list[int] = []  # the source's, first met in this chunk
        off = 0
        while off + 9 <= len(src):
            op, length = src[off], struct.unpack_from("<Q", src, off + 1)[0]
            body = off + 9
            if op == Opcode.SCHEMA:
                rec = Schema.read(ReadDataStream(io.BytesIO(src[body:body + length])))
                schemas[rec.id] = rec.name
            elif op == Opcode.CHANNEL:
                rec = Channel.read(ReadDataStream(io.BytesIO(src[body:body + length])))
                if rec.id not in ids:
                    typename = schemas.get(rec.schema_id, "")
                    ids[rec.id] = (self._channel(rec.topic, typename), rec.topic, typename)
                    new_channels.append(rec.id)
            elif op == Opcode.MESSAGE:
                spans.append((off, body + length))
            off = body + length
        if not spans:
            return
        # our schema and channel records, then the message records (the source's own
        # schema and channel records are not copied: their ids are the source's), each
        # a new header (our channel id, our sequence number) and the source's bytes
        head = b"".join(self._announced(ids[c][0]) for c in new_channels)
        parts: list[Any] = [head]
        at = len(head)
        index: dict[int, list[tuple[int, int]]] = {}
        t_lo = t_hi = None
        with self._cond_or_none():  # ``counts`` are shared with the callers' threads
            for start, end in spans:
                cid, _seq, log_time, publish_time = struct.unpack_from("<HIQQ", src,
                                                                       start + 9)
                ours, topic, typename = ids[cid]
                seq = self.counts.get(topic, 0)
                parts.append(_message_head(end - start - 31, ours, seq, log_time,
                                           publish_time))
                parts.append(src[start + 31:end])
                index.setdefault(ours, []).append((log_time, at))
                at += end - start
                t_lo = log_time if t_lo is None else min(t_lo, log_time)
                t_hi = log_time if t_hi is None else max(t_hi, log_time)
                payload = bytes(src[start + 31:end]) if topic in self.tap_topics else b""
                self._count(topic, seq, log_time, typename, payload)
        self._write_chunk(parts, index, t_lo, t_hi)

    def _cond_or_none(self) -> Any:
        """The background thread's lock, or a no-op without one."""
        import contextlib

        return self._cond if self._thread is not None else contextlib.nullcontext()

    def _announced(self, cid: int) -> bytes:
        """Our schema and channel record of ``cid`` for a chunk written directly, the
        first time (a stream reader must meet them before the channel's first message;
        the Writer's own copies come with its next chunk: identical records, as MCAP
        allows); afterwards nothing."""
        from mcap.data_stream import RecordBuilder

        if cid in self._in_file:
            return b""
        self._in_file.add(cid)
        channel = self._channel_records[cid]
        head = RecordBuilder()
        self._schema_records[channel.schema_id].write(head)
        channel.write(head)
        return head.end()

    def _write_chunk(self, parts: list[Any], index: dict[int, list[tuple[int, int]]],
                     t_lo: int, t_hi: int) -> None:
        """Write one chunk whose records are the buffers ``parts`` (message ``index`` by
        our channel id, offsets into their concatenation) as the mcap Writer writes its
        own (``Writer.__finalize_chunk``: the chunk record, its message indexes, its
        chunk index and the statistics); uncompressed, the buffers are written as they
        are (no copy)."""
        import struct
        import zlib

        from mcap.records import ChunkIndex, MessageIndex
        from mcap.writer import CompressionType, IndexType

        w = self._writer
        get = lambda name: getattr(w, f"_Writer__{name}")  # noqa: E731
        get("finalize_chunk")()  # the chunk in progress first (the file's order)
        get("flush")()
        rb, stream, stats = get("record_builder"), get("stream"), get("statistics")
        size = sum(len(p) for p in parts)
        crc = 0
        if get("enable_crcs"):
            for p in parts:
                crc = zlib.crc32(p, crc)
        comp = get("compression")
        if comp == CompressionType.NONE:
            compression, stored = "", parts
        else:
            joined = b"".join(parts)
            if comp == CompressionType.LZ4:
                import lz4.frame

                compression, stored = "lz4", [lz4.frame.compress(joined)]
            else:
                import zstandard

                compression, stored = "zstd", [zstandard.compress(joined)]
        stored_size = sum(len(p) for p in stored)
        name = compression.encode()
        fields = struct.pack("<QQQII", t_lo, t_hi, size, crc, len(name)) + name + \
            struct.pack("<Q", stored_size)
        start = stream.tell()
        stream.write(struct.pack("<BQ", 0x06, len(fields) + stored_size) + fields)
        for p in stored:
            stream.write(p)
        length = stream.tell() - start
        offsets: dict[int, int] = {}
        if get("index_types") & IndexType.MESSAGE:
            for cid, records in index.items():
                offsets[cid] = start + length + rb.count
                MessageIndex(channel_id=cid, records=records).write(rb)
        index_length = rb.count
        get("flush")()
        get("chunk_indices").append(ChunkIndex(
            message_start_time=t_lo, message_end_time=t_hi, chunk_start_offset=start,
            chunk_length=length, message_index_offsets=offsets,
            message_index_length=index_length, compression=compression,
            compressed_size=stored_size, uncompressed_size=size))
        n = sum(len(r) for r in index.values())
        stats.message_start_time = t_lo if stats.message_count == 0 else \
            min(stats.message_start_time, t_lo)
        stats.message_end_time = max(stats.message_end_time, t_hi)
        stats.message_count += n
        stats.chunk_count += 1
        for cid, records in index.items():
            stats.channel_message_counts[cid] += len(records)

    def _count(self, topic: str, seq: int, log_time_ns: int, typename: str,
               data: bytes) -> None:
        if topic in self.tap_topics:
            self.tapped.append(BagMessage(topic, typename, int(log_time_ns), data))
        self.counts[topic] = seq + 1
        self.first_ns = log_time_ns if self.first_ns is None else min(self.first_ns, log_time_ns)
        self.last_ns = log_time_ns if self.last_ns is None else max(self.last_ns, log_time_ns)

    def _join(self) -> None:
        """Wait until the background thread has written everything handed over."""
        if self._thread is None:
            return
        with self._cond:
            self._pending.append(None)
            self._cond.notify_all()
        self._thread.join()
        self._thread = None

    def flush(self) -> None:
        if self._thread is not None:
            with self._cond:
                while self._pending_bytes > 0 or self._pending:
                    self._cond.wait()
        self._stream.flush()

    def close(self) -> None:
        if not self._closed:
            self._join()
            self._closed = True
            try:
                self._raise_thread_error()
                self._writer.finish()
            finally:
                self._stream.close()

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _message_head(data_len: int, channel_id: int, seq: int, log_time_ns: int,
                  publish_time_ns: int) -> bytes:
    """The first 31 bytes of an MCAP Message record whose data are ``data_len`` bytes:
    opcode 0x05, record length, channel id, sequence (mod 2**32), log and publish time."""
    import struct

    return struct.pack("<BQHIQQ", 0x05, 22 + data_len, channel_id, seq & 0xFFFFFFFF,
                       log_time_ns, publish_time_ns)


def _check_magic(path: str | Path) -> None:
    """ValueError unless the file at ``path`` starts with the MCAP magic."""
    with open(path, "rb") as head:
        if head.read(8) != b"\x89MCAP0\r\n":
            raise ValueError(f"{path} is not an MCAP file (bad magic)")


def _chunk_records(chunk: Any) -> bytes:
    """A chunk record's records (decompressed by mcap's reader if compressed)."""
    if not chunk.compression:
        return chunk.data
    from mcap.stream_reader import get_chunk_data_stream

    stream, length = get_chunk_data_stream(chunk)
    return stream.read(length)


def read_mcap_stream(path: str | Path) -> Iterator[BagMessage]:
    """Read an MCAP front to back without its summary: works on a file cut short by a
    crash (the messages of every complete chunk come back)."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    _check_magic(path)
    with open(path, "rb") as stream:
        reader = StreamReader(stream, skip_magic=False)
        try:
            for record in reader.records:
                recs = breakup_chunk(record) if isinstance(record, Chunk) else [record]
                for rec in recs:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Message):
                        ch = channels[rec.channel_id]
                        schema = schemas.get(ch.schema_id)
                        yield BagMessage(ch.topic, schema.name if schema else "", rec.log_time,
                                         rec.data)
        except (McapError, EOFError, ValueError) as exc:
            log.info("MCAP %s ends early (%s): returned what was complete", path, exc)


def _qos_list(qos: str) -> list:
    """Metadata version 9 stores offered QoS profiles as a YAML sequence (MCAP channel
    metadata keeps them as a YAML string)."""
    import yaml

    if not qos:
        return []
    try:
        profiles = yaml.safe_load(qos)
    except yaml.YAMLError:
        return []
    return profiles if isinstance(profiles, list) else []


def write_rosbag2_metadata(bag_dir: str | Path) -> Path:
    """Write ``metadata.yaml`` for a folder holding ``.mcap`` files, so that
    ``ros2 bag play DIR`` and rosbags open it as a rosbag2 bag."""
    import yaml

    bag_dir = Path(bag_dir)
    files = sorted(bag_dir.glob("*.mcap"))
    if not files:
        raise FileNotFoundError(f"no .mcap file in {bag_dir}")
    file_entries = []
    topics: dict[str, TopicInfo] = {}
    start = None
    end = None
    for f in files:
        reader = BagReader(f)
        info = reader.topics()
        span = reader.time_span_ns() or (0, 0)
        file_entries.append({"duration": {"nanoseconds": span[1] - span[0]},
                             "message_count": sum(i.count for i in info.values()),
                             "path": f.name,
                             "starting_time": {"nanoseconds_since_epoch": span[0]}})
        start = span[0] if start is None else min(start, span[0])
        end = span[1] if end is None else max(end, span[1])
        for name, i in info.items():
            t = topics.setdefault(name, TopicInfo(name, i.typename, qos=i.qos))
            t.count += i.count
    meta = {"rosbag2_bagfile_information": {
        "compression_format": "",
        "compression_mode": "",
        "custom_data": None,
        "duration": {"nanoseconds": (end or 0) - (start or 0)},
        "files": file_entries,
        "message_count": sum(t.count for t in topics.values()),
        "relative_file_paths": [f.name for f in files],
        "ros_distro": "jazzy",
        "starting_time": {"nanoseconds_since_epoch": start or 0},
        "storage_identifier": "mcap",
        "topics_with_message_count": [
            {"message_count": t.count,
             "topic_metadata": {"name": t.name, "offered_qos_profiles": _qos_list(t.qos),
                                "serialization_format": "cdr", "type": t.typename,
                                "type_description_hash": msgs.type_hash(t.typename)
                                if t.typename in msgs.TYPESTORE.types else ""}}
            for t in topics.values()],
        "version": 9,
    }}
    out = bag_dir / "metadata.yaml"
    out.write_text(yaml.safe_dump(meta, sort_keys=False))
    return out
