"""Open robot logs and stream their messages, deserialised with rosbags' typestores.

Formats (guessed from the path, one reader per family):

- standalone MCAP (``.mcap``, ``ros2`` or ``ros1`` profile): the ``mcap`` library reads records,
  rosbags' typestore decodes CDR / ROS1 payloads from the schema text stored in the file;
- ROS1 ``.bag`` (one file, split files, or a folder of them) and ROS2 bag folders
  (``metadata.yaml``, sqlite3 or mcap storage): :class:`rosbags.highlevel.AnyReader`.

Several paths are merged by log time. Times are integer nanoseconds; ``log_time_ns`` is the
recorder's receive time, geometry uses the header stamp carried inside each message.
"""

from __future__ import annotations

import heapq
import os
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any, Literal

from trailmap.errors import DamagedLogError, InputError

LogFormat = Literal["mcap", "ros1", "ros2"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROSBAG_MAGIC = b"#ROSBAG V2.0"
SQLITE_MAGIC = b"SQLite format 3\x00"

_IDL_SEP = "=" * 80 + "\n"


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a log: normalised type name (``pkg/msg/Type``), message count, encoding."""

    name: str
    msgtype: str
    count: int
    encoding: str = "cdr"
    decodable: bool = True
    reason: str = ""


@dataclass(frozen=True)
class Message:
    """A deserialised message with its topic, type and log (receive) time in ns."""

    topic: str
    msgtype: str
    log_time_ns: int
    msg: Any


@dataclass
class ReadReport:
    """What could not be read: corrupt messages per topic, truncation, damaged chunks."""

    corrupt: Counter[str] = field(default_factory=Counter)
    first_error: dict[str, str] = field(default_factory=dict)
    truncated: bool = False
    bytes_lost: int = 0
    damaged_chunks: int = 0
    notes: list[str] = field(default_factory=list)
    recovered: Counter[str] = field(default_factory=Counter)
    lost: Counter[str] = field(default_factory=Counter)

    def add_corrupt(self, topic: str, error: object) -> None:
        self.corrupt[topic] += 1
        self.first_error.setdefault(topic, str(error).splitlines()[0][:160] if error else "")

    @property
    def ok(self) -> bool:
        return not (self.corrupt or self.truncated or self.damaged_chunks or self.notes)

    def lines(self) -> list[str]:
        """One human-readable line per problem."""
        out = list(self.notes)
        if self.truncated:
            out.append(
                f"log is truncated: the last {self.bytes_lost} bytes hold no whole chunk "
                "(messages there are lost unless recovered below)"
            )
        if self.damaged_chunks:
            out.append(
                f"{self.damaged_chunks} damaged chunk(s) (CRC or decompression error): whole "
                "records kept up to the first bad one, their payloads unverified"
            )
        if self.recovered:
            out.append(
                f"{sum(self.recovered.values())} whole message(s) recovered from cut or damaged "
                f"chunks ({_per_topic(self.recovered)})"
            )
        if self.lost:
            out.append(f"{sum(self.lost.values())} message(s) lost ({_per_topic(self.lost)})")
        for topic, n in sorted(self.corrupt.items()):
            out.append(f"{n} corrupt message(s) skipped on {topic} ({self.first_error[topic]})")
        return out


def _per_topic(counts: Counter[str]) -> str:
    return ", ".join(f"{t} {n}" for t, n in sorted(counts.items()))


def add_tf_types(store: Any) -> None:
    """Register tf2_msgs/msg/TFMessage and ROS1 tf/msg/tfMessage in ``store`` where absent
    (rosbags' Noetic store lacks both; its ROS2 stores have the first), and velodyne_msgs'
    VelodynePacket / VelodyneScan (in none of them)."""
    from rosbags.typesys import get_types_from_msg

    text = "geometry_msgs/TransformStamped[] transforms\n"
    for name in ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"):
        if name not in store.fielddefs:
            store.register(get_types_from_msg(text, name))
    from trailmap.io.velodyne import add_velodyne_types

    add_velodyne_types(store)


def normalize_msgtype(name: str) -> str:
    """``sensor_msgs/PointCloud2`` (ROS1) -> ``sensor_msgs/msg/PointCloud2``; ROS2 names kept."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name.strip()


class LogReader(ABC):
    """A log opened for streaming; use as a context manager.

    ``topics`` maps each topic to its :class:`TopicInfo`; ``start_ns``/``end_ns`` span the log
    times (None for an empty log); ``report`` collects what could not be read.
    """

    format: LogFormat
    paths: tuple[Path, ...]
    topics: dict[str, TopicInfo]
    start_ns: int | None
    end_ns: int | None

    def __init__(self) -> None:
        self.report = ReadReport()

    @property
    def name(self) -> str:
        """Short display name of the log (first path, with the count of further paths)."""
        first = self.paths[0].name or str(self.paths[0])
        return first if len(self.paths) == 1 else f"{first} (+{len(self.paths) - 1} more)"

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) * 1e-9

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[Message]:
        """Deserialised messages of ``topics`` (all decodable topics if None) in log-time order.

        Corrupt messages are skipped and counted in ``report``; asking for a topic that is not
        in the log, or whose type cannot be decoded, raises :class:`InputError`.
        """
        if topics is None:
            wanted = {t for t, info in self.topics.items() if info.decodable}
        else:
            wanted = set(topics)
            for topic in sorted(wanted):
                self._check_topic(topic)
        if not wanted:
            return iter(())
        return self._iter(wanted)

    def first_message(self, topic: str) -> Message | None:
        """The first decodable message of ``topic`` (None when it has none)."""
        gen = self.messages([topic])
        try:
            return next(gen, None)
        finally:
            close = getattr(gen, "close", None)
            if close is not None:
                close()

    def topic_span(self, topic: str) -> tuple[int, int] | None:
        """First and last log time (ns) of ``topic`` when the format indexes them cheaply."""
        return None

    def _check_topic(self, topic: str) -> None:
        info = self.topics.get(topic)
        if info is None:
            known = ", ".join(sorted(self.topics)[:12]) or "none"
            raise InputError(f"topic {topic} is not in {self.name} (its topics: {known})")
        if not info.decodable:
            raise InputError(
                f"topic {topic} in {self.name} has type {info.msgtype} that cannot be decoded "
                f"({info.reason}): record it with its message definition or use another topic"
            )

    def index_digests(self, topics: Iterable[str]) -> dict[str, str] | None:
        """A digest (32 hex) per topic from the log's index alone, without reading the
        messages; None when the format or the file has no index that can stand for its
        content (then the caller digests :meth:`raw_messages`)."""
        return None

    def raw_messages(self, topics: Iterable[str]) -> Iterator[tuple[str, int, bytes]]:
        """(topic, log time ns, serialised bytes) of every message on ``topics`` (log order),
        without deserialising: what the stage cache digests to identify a log's content."""
        wanted = set(topics) & set(self.topics)
        return self._iter_raw(wanted) if wanted else iter(())

    @abstractmethod
    def _iter(self, topics: set[str]) -> Iterator[Message]: ...

    @abstractmethod
    def _iter_raw(self, topics: set[str]) -> Iterator[tuple[str, int, bytes]]: ...

    @abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Standalone MCAP


@dataclass
class _Channel:
    topic: str
    msgtype: str
    encoding: str
    decode: Callable[[bytes], Any] | None
    reason: str = ""


class _TypeResolver:
    """Builds per-channel deserialisers from MCAP schemas and rosbags' default typestores."""

    def __init__(self) -> None:
        from rosbags.typesys import Stores, get_typestore

        self._stores = {
            "cdr": get_typestore(Stores.LATEST),
            "ros1": get_typestore(Stores.ROS1_NOETIC),
        }
        add_tf_types(self._stores["ros1"])
        add_tf_types(self._stores["cdr"])
        self._private: dict[tuple[str, str, bytes], Any] = {}

    def channel(self, topic: str, encoding: str, schema: Any | None) -> _Channel:
        name = normalize_msgtype(schema.name) if schema is not None else "?"
        if encoding not in self._stores:
            return _Channel(topic, name, encoding, None, f"message encoding {encoding!r}")
        if schema is None:
            return _Channel(topic, name, encoding, None, "no schema")
        store = self._stores[encoding]
        data = bytes(schema.data)
        if data:
            try:
                types = _parse_schema(schema.encoding, data.decode(), name)
            except Exception as exc:
                return _Channel(topic, name, encoding, None, f"bad schema: {exc}"[:120])
            if types is None:
                return _Channel(topic, name, encoding, None, f"schema {schema.encoding!r}")
            store = self._register(encoding, name, data, types)
        elif name not in store.fielddefs:
            return _Channel(topic, name, encoding, None, "unknown type, no message definition")
        if encoding == "cdr":
            return _Channel(topic, name, encoding, lambda raw: store.deserialize_cdr(raw, name))
        return _Channel(topic, name, encoding, lambda raw: store.deserialize_ros1(raw, name))

    def _register(self, encoding: str, name: str, data: bytes, types: dict) -> Any:
        from rosbags.typesys import Stores, TypesysError, get_typestore

        store = self._stores[encoding]
        try:
            store.register(types)
            return store
        except TypesysError:
            # The file's definition differs from the default store's: use it on its own.
            key = (encoding, name, data)
            if key not in self._private:
                private = get_typestore(Stores.EMPTY)
                private.register(types)
                self._private[key] = private
            return self._private[key]


def _parse_schema(encoding: str, text: str, name: str) -> dict | None:
    """Types defined by a schema text (ros1msg / ros2msg with ``===`` sections, or ros2idl)."""
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    if encoding in ("ros1msg", "ros2msg"):
        return dict(get_types_from_msg(text, name))
    if encoding == "ros2idl":
        types: dict = {}
        if text.startswith(_IDL_SEP + "IDL: "):
            for part in text.split(_IDL_SEP)[1:]:
                types.update(get_types_from_idl(part.split("\n", 1)[1]))
        else:
            types.update(get_types_from_idl(text))
        return types
    return None


class McapLogReader(LogReader):
    """A standalone MCAP file read with the ``mcap`` library.

    Indexed files are read chunk by chunk in log-time order (``iter_messages``); files without
    summary, and any file with ``recover=True``, are read linearly in file order, skipping
    damaged chunks and stopping at a truncation (both reported).
    """

    format: LogFormat = "mcap"

    def __init__(self, path: Path, *, recover: bool = False) -> None:
        super().__init__()
        from mcap.exceptions import InvalidMagic
        from mcap.reader import make_reader

        self.paths = (path,)
        self._file: IO[bytes] = path.open("rb")
        self._size = path.stat().st_size
        self._pools: set[ThreadPoolExecutor] = set()  # read-ahead threads, joined by close()
        self._types = _TypeResolver()
        self._channels: dict[int, _Channel] = {}
        self._spans: dict[int, tuple[int, int]] = {}
        self._damaged: set[int] = set()
        self._passed = False
        try:
            self._reader = make_reader(self._file)
            self.profile = self._reader.get_header().profile
        except Exception as exc:
            self._file.close()
            if isinstance(exc, InvalidMagic):
                raise InputError(f"{path} is not an MCAP file (bad magic bytes)") from None
            why = str(exc).strip() or type(exc).__name__
            if path.stat().st_size < 64:
                why = f"only {path.stat().st_size} bytes: cut before its header ended"
            raise InputError(f"{path} is not a readable MCAP file ({why}); check that the "
                             "file was copied completely") from None
        summary, problem = self._read_summary()
        self._indexed = bool(summary is not None and summary.chunk_indexes and not recover)
        self._summary = summary if self._indexed and not problem else None
        if problem and not recover:
            self._file.close()
            raise DamagedLogError(
                f"{path} is truncated or damaged ({problem}); run again with --recover to read "
                "its readable part"
            )
        if summary is not None and summary.statistics is not None and not (problem or recover):
            counts = Counter(summary.statistics.channel_message_counts)
            for cid, ch in summary.channels.items():
                schema = summary.schemas.get(ch.schema_id)
                self._channels[cid] = self._types.channel(ch.topic, ch.message_encoding, schema)
            stats = summary.statistics
            start = stats.message_start_time if stats.message_count else None
            end = stats.message_end_time if stats.message_count else None
        else:
            counts, start, end = self._scan()
            if summary is not None and summary.statistics is not None:
                for cid, n in summary.statistics.channel_message_counts.items():
                    ch = summary.channels.get(cid)
                    if ch is not None and n > counts.get(cid, 0):
                        self.report.lost[ch.topic] += n - counts.get(cid, 0)
        self.start_ns, self.end_ns = start, end
        self.topics = _topic_table(self._channels, counts)

    def _read_summary(self) -> tuple[Any, str]:
        try:
            return self._reader.get_summary(), ""
        except Exception as exc:
            return None, f"no valid summary at its end: {type(exc).__name__}"

    def _scan(self) -> tuple[Counter[int], int | None, int | None]:
        """Linear pass for counts and time span (files without summary, or in recovery)."""
        from mcap.records import Message as McapMessage

        counts: Counter[int] = Counter()
        spans = self._spans
        for rec in self._linear_records():
            if isinstance(rec, McapMessage):
                counts[rec.channel_id] += 1
                t = rec.log_time
                lo, hi = spans.get(rec.channel_id, (t, t))
                spans[rec.channel_id] = (min(lo, t), max(hi, t))
        start = min((lo for lo, _ in spans.values()), default=None)
        end = max((hi for _, hi in spans.values()), default=None)
        return counts, start, end

    def index_digests(self, topics: Iterable[str]) -> dict[str, str] | None:
        """Per-topic digests from the summary's chunk indexes, each chunk's CRC32 of its
        uncompressed records and the message index entries (log time, offset in the chunk) of
        the topic's messages: no chunk is decompressed. A change in any message of a topic
        changes its chunk's CRC, so its digest (it also changes when another topic's message
        in the same chunk does). None, for a full read instead, when the file is not indexed,
        a chunk has no CRC (a writer may leave it 0) or the message indexes do not account
        for every message the statistics count."""
        import hashlib

        summary = self._summary
        if summary is None or summary.statistics is None:
            return None
        wanted = set(topics)
        ids = {cid: ch.topic for cid, ch in summary.channels.items() if ch.topic in wanted}
        hashes = {t: hashlib.blake2b(b"mcap-index\0" + t.encode(), digest_size=16)
                  for t in wanted}
        seen: Counter[int] = Counter()
        with self.paths[0].open("rb") as f:  # own handle: the reader's may be mid-read
            if not self._digest_chunks(f, summary, ids, hashes, seen):
                return None
        counts = summary.statistics.channel_message_counts
        if any(seen[cid] != counts.get(cid, 0) for cid in ids):
            return None
        return {t: h.hexdigest() for t, h in hashes.items()}

    @staticmethod
    def _digest_chunks(f: IO[bytes], summary: Any, ids: dict[int, str], hashes: dict,
                       seen: Counter[int]) -> bool:
        """Feed each chunk's (size, CRC, message index entries) to the hashes of ``ids``'
        topics; False when a chunk has no CRC or its records are not where the index says."""
        import struct

        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            present = sorted(cid for cid in ci.message_index_offsets if cid in ids)
            if not present:
                continue
            f.seek(ci.chunk_start_offset)
            head = f.read(37)  # opcode, record length, start, end, uncompressed size, CRC
            if len(head) < 37 or head[0] != 0x06:
                return False
            size, crc = struct.unpack_from("<QI", head, 25)
            if crc == 0:
                return False
            f.seek(min(ci.message_index_offsets.values()))
            block = f.read(ci.message_index_length)
            for cid in present:
                entries = _index_entries(ci, block, cid)
                if entries is None:
                    return False
                n_bytes = len(entries)
                seen[cid] += n_bytes // 16
                h = hashes[ids[cid]]
                h.update(struct.pack("<QIQ", size, crc, n_bytes))
                h.update(entries)
        return True

    def topic_span(self, topic: str) -> tuple[int, int] | None:
        ids = [cid for cid, ch in self._channels.items() if ch.topic == topic]
        if not self._indexed:
            found = [self._spans[c] for c in ids if c in self._spans]
            return (min(a for a, _ in found), max(b for _, b in found)) if found else None
        try:
            first = next(self._reader.iter_messages(topics=[topic]), None)
            last = next(self._reader.iter_messages(topics=[topic], reverse=True), None)
        except Exception:
            return None
        if first is None or last is None:
            return None
        return first[2].log_time, last[2].log_time

    def _linear_records(self) -> Iterator[Any]:
        """Records in file order; channels/schemas registered on the way. A damaged chunk
        gives the whole records of its readable prefix; a truncation ends the pass after the
        whole records of the cut chunk. Both are recorded in ``report`` (on the first pass)."""
        from mcap.records import Channel, Chunk, Schema
        from mcap.records import Message as McapMessage
        from mcap.stream_reader import StreamReader, breakup_chunk

        schemas: dict[int, Any] = {}
        damaged: set[int] = self._damaged
        first_pass = not self._passed
        self._passed = True

        def unpack(inner: Iterable[Any], salvaged: bool) -> Iterator[Any]:
            for r in inner:
                if isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Channel):
                    if r.id not in self._channels:
                        schema = schemas.get(r.schema_id)
                        self._channels[r.id] = self._types.channel(
                            r.topic, r.message_encoding, schema
                        )
                else:
                    if salvaged and first_pass and isinstance(r, McapMessage):
                        ch = self._channels.get(r.channel_id)
                        self.report.recovered[ch.topic if ch else f"channel {r.channel_id}"] += 1
                    yield r

        with self.paths[0].open("rb") as f:  # own handle: passes may interleave
            records = StreamReader(f, emit_chunks=True).records
            while True:
                pos = f.tell()
                try:
                    rec = next(records)
                except StopIteration:
                    return
                except Exception:
                    self.report.truncated = True
                    self.report.bytes_lost = max(self.report.bytes_lost, self._size - pos)
                    yield from unpack(_cut_chunk_records(self.paths[0], pos), True)
                    return
                if isinstance(rec, Chunk):
                    try:
                        inner = breakup_chunk(rec, validate_crc=True)
                        salvaged = False
                    except Exception:
                        damaged.add(pos)
                        self.report.damaged_chunks = len(damaged)
                        inner = _whole_records(_decompress_prefix(rec.compression, bytes(rec.data)))
                        salvaged = True
                else:
                    inner, salvaged = [rec], False
                yield from unpack(inner, salvaged)

    def _records(self, topics: set[str]) -> Iterator[tuple[_Channel, int, bytes]]:
        """(channel, log time, serialised message) of ``topics`` in log order: through the
        index, or read linearly (``recover``)."""
        from mcap.records import Message as McapMessage

        if self._indexed:
            try:
                if self._summary is not None and all(
                        ci.message_index_offsets for ci in self._summary.chunk_indexes):
                    yield from self._indexed_records(topics)
                    return
                for _schema, channel, rec in self._reader.iter_messages(topics=topics):
                    yield self._channels[channel.id], rec.log_time, rec.data
            except InputError:
                raise
            except Exception as exc:
                raise DamagedLogError(
                    f"{self.paths[0]} is damaged ({type(exc).__name__}: {exc}); run again with "
                    "--recover to skip damaged chunks"
                ) from None
            return
        for rec in self._linear_records():
            if isinstance(rec, McapMessage):
                ch = self._channels.get(rec.channel_id)
                if ch is not None and ch.topic in topics:
                    yield ch, rec.log_time, rec.data

    def _indexed_records(self, topics: set[str]) -> Iterator[tuple[_Channel, int, bytes]]:
        """The messages of ``topics`` through the chunk and message indexes, in the order of
        ``iter_messages`` (log time, then chunk offset, then position in the chunk): a chunk
        is decompressed only up to the end of its last message of ``topics`` (the pose pass
        over a log of images and scans decompresses about half its bytes) and only those
        messages are parsed."""
        summary, fd = self._summary, self._file.fileno()
        ids = {cid for cid, ch in summary.channels.items() if ch.topic in topics}
        heap: list[tuple[int, int, int, Any]] = []
        for ci in summary.chunk_indexes:
            if ids.intersection(ci.message_index_offsets):
                heap.append((ci.message_start_time, ci.chunk_start_offset, -1, ci))
        # chunks leave the heap in key order: a thread reads and decompresses them ahead (zstd
        # without the GIL), at most _AHEAD chunks in memory; two threads for a sparse read (the
        # pose pass: 1.8 s instead of 4.3 s on 2 cores), where the cores are otherwise idle,
        # one for a read of most of the log (two cost a fifth more CPU time there)
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        sparse = 4 * sum(counts.get(c, 0) for c in ids) < sum(counts.values())
        order = iter(sorted(heap, key=lambda h: h[:2]))
        pool = ThreadPoolExecutor(2 if sparse else 1, thread_name_prefix="trailmap-chunks")
        self._pools.add(pool)
        ahead: dict[int, Any] = {}

        def submit() -> None:
            for _, at, _, ci in order:
                ahead[at] = pool.submit(self._chunk_entries, fd, ci, ids)
                if len(ahead) >= _AHEAD:
                    return

        heapq.heapify(heap)
        try:
            submit()
            while heap:
                log_time, chunk_at, at, item = heapq.heappop(heap)
                if at >= 0:
                    yield self._channels[item[0]], log_time, item[1]
                    continue
                entries = ahead.pop(chunk_at).result()
                submit()
                for t, o, cid, data in entries:
                    heapq.heappush(heap, (t, chunk_at, o, (cid, data)))
        finally:
            # no join here: an abandoned read is closed by the garbage collector, which may
            # run inside threading's own bookkeeping with a lock held that a join takes again
            # (a deadlock, Python 3.11); close() joins the threads
            pool.shutdown(wait=False, cancel_futures=True)

    def _chunk_entries(self, fd: int, ci: Any, ids: set[int]
                       ) -> list[tuple[int, int, int, bytes]]:
        """(log time, offset, channel, data) of the messages of channels ``ids`` in chunk
        ``ci``, read through its message indexes (``fd``: read with pread, thread-safe)."""
        import struct

        import numpy as np

        block = os.pread(fd, ci.message_index_length, min(ci.message_index_offsets.values()))
        entries = []
        for cid in ids.intersection(ci.message_index_offsets):
            raw = _index_entries(ci, block, cid)
            if raw is None:
                raise DamagedLogError(f"{self.paths[0]}: a message index is not where the "
                                      "chunk index says; run again with --recover")
            pairs = np.frombuffer(raw, "<u8").reshape(-1, 2)
            entries.extend((int(t), int(o), cid) for t, o in pairs)
        if not entries:
            return []
        records = self._chunk_prefix(fd, ci, max(o for _, o, _ in entries))
        out = []
        for t, o, cid in entries:
            if o + 31 > len(records) or records[o] != 0x05:
                raise DamagedLogError(f"{self.paths[0]}: a message is not where its index "
                                      "says; run again with --recover")
            (length,) = struct.unpack_from("<Q", records, o + 1)
            channel, stamp = struct.unpack_from("<H4xQ", records, o + 9)
            if channel != cid or stamp != t or o + 9 + length > len(records):
                raise DamagedLogError(f"{self.paths[0]}: a message does not match its index "
                                      "entry; run again with --recover")
            out.append((t, o, cid, bytes(records[o + 31:o + 9 + length])))
        return out

    @staticmethod
    def _chunk_prefix(fd: int, ci: Any, last: int) -> memoryview:
        """A chunk's uncompressed records from the start through the record at offset
        ``last`` (at least)."""
        import struct

        raw = os.pread(fd, ci.chunk_length, ci.chunk_start_offset)
        (n,) = struct.unpack_from("<I", raw, 37)
        at = 41 + n + 8  # past the compression name and the records' length
        data = memoryview(raw)[at:at + ci.compressed_size]
        if ci.compression == "":
            return data
        if ci.compression != "zstd":
            import lz4.frame

            return memoryview(lz4.frame.decompress(bytes(data)))
        import zstandard

        dctx = zstandard.ZstdDecompressor()
        if 2 * last >= ci.uncompressed_size:  # most of it: in one call
            return memoryview(dctx.decompress(data, max_output_size=ci.uncompressed_size))
        out = bytearray()
        with dctx.stream_reader(data, read_across_frames=False) as r:
            for need in (last + 9, None):  # the last record's header, then its body
                if need is None:
                    if len(out) < last + 9:
                        break
                    need = last + 9 + struct.unpack_from("<Q", out, last + 1)[0]
                while len(out) < need:
                    piece = r.read(need - len(out))
                    if not piece:
                        break
                    out += piece
        return memoryview(out)

    def _iter(self, topics: set[str]) -> Iterator[Message]:
        for ch, log_time, data in self._records(topics):
            msg = self._decode(ch, log_time, data)
            if msg is not None:
                yield msg

    def _iter_raw(self, topics: set[str]) -> Iterator[tuple[str, int, bytes]]:
        for ch, log_time, data in self._records(topics):
            yield ch.topic, log_time, data

    def _decode(self, ch: _Channel, log_time: int, data: bytes) -> Message | None:
        assert ch.decode is not None
        try:
            return Message(ch.topic, ch.msgtype, log_time, ch.decode(data))
        except Exception as exc:
            self.report.add_corrupt(ch.topic, exc)
            return None

    def close(self) -> None:
        """Close the log, once the read-ahead threads of every read are done with it."""
        for pool in list(self._pools):
            pool.shutdown(wait=True, cancel_futures=True)
            self._pools.discard(pool)
        self._file.close()


_PIECE = 64 * 1024


def _index_entries(ci: Any, block: bytes, cid: int) -> bytes | None:
    """The (log time u64, offset u64) entries of channel ``cid``'s MessageIndex record in the
    message index ``block`` read after chunk ``ci``; None when the record is not where the
    chunk index says or is cut."""
    import struct

    at = ci.message_index_offsets[cid] - min(ci.message_index_offsets.values())
    if at < 0 or at + 15 > len(block) or block[at] != 0x07:
        return None
    (n_bytes,) = struct.unpack_from("<I", block, at + 11)
    entries = block[at + 15:at + 15 + n_bytes]
    return entries if len(entries) == n_bytes and n_bytes % 16 == 0 else None

_AHEAD = 4  # chunks read and decompressed ahead of the one being parsed


def _decompress_prefix(compression: str, data: bytes) -> bytes:
    """As much of a chunk's records as decompresses, fed piece by piece: a cut or damaged
    stream gives its readable prefix (nothing after the first error). ``compression`` as MCAP
    ("", zstd, lz4) or ROS1 bags (none, bz2, lz4) name it."""
    if compression in ("", "none"):
        return data
    if compression == "bz2":
        import bz2

        dec: Any = bz2.BZ2Decompressor()
    elif compression == "zstd":
        import zstandard

        dec = zstandard.ZstdDecompressor().decompressobj()
    elif compression == "lz4":
        import lz4.frame

        dec = lz4.frame.LZ4FrameDecompressor()
    else:
        return b""
    out = bytearray()
    for i in range(0, len(data), _PIECE):
        try:
            out += dec.decompress(data[i : i + _PIECE])
        except Exception:
            break
    return bytes(out)


def _whole_records(data: bytes) -> list[Any]:
    """The MCAP records (opcode u8, length u64, body) of ``data`` up to the first incomplete or
    unparsable one."""
    import io
    import struct

    from mcap.stream_reader import StreamReader

    end = 0
    while end + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, end)
        if opcode == 0 or end + 9 + length > len(data):
            break
        end += 9 + length
    out: list[Any] = []
    try:
        for rec in StreamReader(io.BytesIO(data[:end]), skip_magic=True).records:
            out.append(rec)
    except Exception:
        pass  # a bad record: keep those before it
    return out


def _cut_chunk_records(path: Path, pos: int) -> list[Any]:
    """Whole records of a Chunk record cut off at the end of the file at byte ``pos``."""
    import struct

    with path.open("rb") as f:
        f.seek(pos)
        data = f.read()
    # opcode, record length, start/end time, uncompressed size, crc, compression, records
    if len(data) < 1 + 8 + 8 + 8 + 8 + 4 + 4 or data[0] != 0x06:
        return []
    off = 1 + 8 + 8 + 8 + 8 + 4
    (n,) = struct.unpack_from("<I", data, off)
    off += 4
    compression = data[off : off + n].decode(errors="replace")
    off += n + 8
    if off > len(data):
        return []
    return _whole_records(_decompress_prefix(compression, data[off:]))


def _merge_info(prev: TopicInfo | None, info: TopicInfo) -> TopicInfo:
    """One topic seen twice (several channels or logs): counts add up, the first type and
    encoding stay, and it is decodable only when both are."""
    if prev is None:
        return info
    return replace(
        prev,
        count=prev.count + info.count,
        decodable=prev.decodable and info.decodable,
        reason=prev.reason or info.reason,
    )


def _topic_table(channels: dict[int, _Channel], counts: Counter[int]) -> dict[str, TopicInfo]:
    topics: dict[str, TopicInfo] = {}
    for cid, ch in sorted(channels.items()):
        info = TopicInfo(
            ch.topic, ch.msgtype, counts.get(cid, 0), ch.encoding, ch.decode is not None, ch.reason
        )
        topics[ch.topic] = _merge_info(topics.get(ch.topic), info)
    return topics


# --------------------------------------------------------------------------------------------
# ROS1 .bag and ROS2 bag folders


class BagLogReader(LogReader):
    """ROS1 ``.bag`` files (one or split) or ROS2 bag folders, via rosbags' AnyReader."""

    def __init__(self, paths: Sequence[Path], fmt: LogFormat) -> None:
        super().__init__()
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.paths = tuple(paths)
        self.format = fmt
        default = get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.LATEST)
        add_tf_types(default)
        try:
            self._reader = AnyReader(list(paths), default_typestore=default)
            self._reader.open()
        except Exception as exc:
            raise InputError(_bag_error(self.paths, fmt, exc)) from None
        store = self._reader.typestore
        self._connections: dict[str, list[Any]] = {}
        topics: dict[str, TopicInfo] = {}
        for conn in self._reader.connections:
            self._connections.setdefault(conn.topic, []).append(conn)
        for name, conns in sorted(self._connections.items()):
            msgtype = conns[0].msgtype
            if msgtype not in store.fielddefs:
                _borrow_type(store, default, msgtype)
            ok = msgtype in store.fielddefs
            enc = "ros1" if fmt == "ros1" else "cdr"
            count = sum(max(c.msgcount, 0) for c in conns)
            reason = "" if ok else "unknown type, no message definition"
            topics[name] = TopicInfo(name, msgtype, count, enc, ok, reason)
        self.topics = topics
        has_msgs = self._reader.message_count > 0
        self.start_ns = self._reader.start_time if has_msgs else None
        self.end_ns = self._reader.end_time - 1 if has_msgs else None  # AnyReader: last + 1

    def _iter(self, topics: set[str]) -> Iterator[Message]:
        conns = [c for t in sorted(topics) for c in self._connections[t]]
        deser = self._reader.deserialize
        try:
            for conn, log_time, raw in self._reader.messages(connections=conns):
                try:
                    yield Message(conn.topic, conn.msgtype, log_time, deser(raw, conn.msgtype))
                except Exception as exc:
                    self.report.add_corrupt(conn.topic, exc)
        except InputError:
            raise
        except Exception as exc:
            raise DamagedLogError(f"{self.name} is damaged ({type(exc).__name__}: {exc})") from None

    def _iter_raw(self, topics: set[str]) -> Iterator[tuple[str, int, bytes]]:
        conns = [c for t in sorted(topics) for c in self._connections[t]]
        try:
            for conn, log_time, raw in self._reader.messages(connections=conns):
                yield conn.topic, log_time, bytes(raw)
        except Exception as exc:
            raise DamagedLogError(f"{self.name} is damaged ({type(exc).__name__}: {exc})") from None

    def topic_span(self, topic: str) -> tuple[int, int] | None:
        if self.format != "ros1":
            return None
        times = []
        for conn in self._connections.get(topic, []):
            index = getattr(conn.owner, "indexes", {}).get(conn.id)
            if index:
                times += [index[0].time, index[-1].time]
        return (min(times), max(times)) if times else None

    def close(self) -> None:
        self._reader.close()


def _borrow_type(store: Any, default: Any, msgtype: str) -> None:
    """Register ``msgtype`` (and what it nests) from ``default`` into ``store`` if known there."""
    if msgtype not in default.fielddefs:
        return
    wanted: dict[str, Any] = {}
    todo = [msgtype]
    while todo:
        name = todo.pop()
        if name in wanted or name in store.fielddefs or name not in default.fielddefs:
            continue
        wanted[name] = default.fielddefs[name]
        todo.extend(_nested_types(default.fielddefs[name][1]))
    try:
        store.register(wanted)
    except Exception:
        return


def _nested_types(fields: Iterable[tuple[str, Any]]) -> list[str]:
    """Message type names a typestore field list nests (directly or as array elements)."""
    from rosbags.typesys.base import Nodetype

    out = []
    for _name, (node, arg) in fields:
        if node == Nodetype.NAME:
            out.append(arg)
        elif node in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            (sub_node, sub_arg), _n = arg
            if sub_node == Nodetype.NAME:
                out.append(sub_arg)
    return out


def _bag_error(paths: Sequence[Path], fmt: LogFormat, exc: Exception) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    where = paths[0] if len(paths) == 1 else f"{paths[0]} (+{len(paths) - 1} more)"
    if fmt == "ros1" and "index" in text.lower():
        return (
            f"{where} is not indexed (recording interrupted?); run again with --recover to "
            f"read its chunks, or run `rosbag reindex` on it ({text})"
        )
    kind = "ROS1 bag" if fmt == "ros1" else "ROS2 bag"
    return f"{where} is not a readable {kind} ({text})"


@dataclass(frozen=True)
class _Ros1Schema:
    name: str
    data: bytes
    encoding: str = "ros1msg"


def _ros1_header(data: bytes) -> dict[str, bytes]:
    """Fields of a ROS1 bag record header (u32 length + ``name=value`` each)."""
    import struct

    out: dict[str, bytes] = {}
    pos = 0
    while pos + 4 <= len(data):
        (size,) = struct.unpack_from("<I", data, pos)
        pos += 4
        name, sep, value = data[pos : pos + size].partition(b"=")
        if not sep or pos + size > len(data):
            raise ValueError("bad header field")
        out[name.decode()] = value
        pos += size
    return out


def _ros1_records(data: bytes) -> Iterator[tuple[dict[str, bytes], bytes]]:
    """(header, data) of the whole records in ``data``, up to the first incomplete one."""
    import struct

    pos = 0
    while pos + 4 <= len(data):
        (hlen,) = struct.unpack_from("<I", data, pos)
        if pos + 8 + hlen > len(data):
            return
        try:
            head = _ros1_header(data[pos + 4 : pos + 4 + hlen])
        except ValueError:
            return
        (dlen,) = struct.unpack_from("<I", data, pos + 4 + hlen)
        end = pos + 8 + hlen + dlen
        if end > len(data):
            return
        yield head, data[pos + 8 + hlen : end]
        pos = end


class Ros1RecoveryReader(LogReader):
    """A ROS1 ``.bag`` whose index is missing or cut (recording interrupted), read linearly.

    Chunks are read in file order; a chunk cut by the end of the file gives the whole
    records of its readable prefix. Connections come from the connection records inside the
    chunks; message definitions from those records. What was lost lands in ``report``.
    """

    format: LogFormat = "ros1"

    def __init__(self, path: Path) -> None:
        super().__init__()
        self.paths = (path,)
        self._size = path.stat().st_size
        self._types = _TypeResolver()
        self._conns: dict[int, _Channel] = {}
        self._passed = False
        self.report.notes.append(
            f"{path.name}: index missing or cut, read linearly (`rosbag reindex` rebuilds it)"
        )
        counts: Counter[int] = Counter()
        spans: dict[int, tuple[int, int]] = {}
        for cid, t, _raw in self._records():
            counts[cid] += 1
            lo, hi = spans.get(cid, (t, t))
            spans[cid] = (min(lo, t), max(hi, t))
        self._spans = spans
        self.start_ns = min((lo for lo, _ in spans.values()), default=None)
        self.end_ns = max((hi for _, hi in spans.values()), default=None)
        self.topics = _topic_table(self._conns, counts)

    def _connection(self, head: dict[str, bytes], data: bytes) -> None:
        import struct

        (cid,) = struct.unpack("<I", head["conn"])
        if cid in self._conns:
            return
        topic = head.get("topic", b"").decode()
        fields = _ros1_header(data)
        name = fields.get("type", b"?").decode()
        schema = _Ros1Schema(name, fields.get("message_definition", b""))
        self._conns[cid] = self._types.channel(topic, "ros1", schema)

    def _records(self) -> Iterator[tuple[int, int, bytes]]:
        """(connection id, log time ns, raw message) in file order."""
        import struct

        first = not self._passed
        self._passed = True
        with self.paths[0].open("rb") as f:
            if not f.read(13).startswith(ROSBAG_MAGIC):
                raise InputError(f"{self.paths[0]} is not a ROS1 bag (bad magic bytes)")
            while True:
                pos = f.tell()
                raw = f.read(4)
                if not raw:
                    return
                cut = len(raw) < 4
                if not cut:
                    (hlen,) = struct.unpack("<I", raw)
                    head_raw = f.read(hlen)
                    size_raw = f.read(4)
                    cut = len(head_raw) < hlen or len(size_raw) < 4
                if cut:
                    self._lost(pos, first)
                    return
                try:
                    head = _ros1_header(head_raw)
                except ValueError:
                    self._lost(pos, first)
                    return
                (dlen,) = struct.unpack("<I", size_raw)
                data = f.read(dlen)
                op = head.get("op", b"\x00")[0]
                if op == 0x05:  # chunk
                    comp = head.get("compression", b"none").decode()
                    whole = len(data) == dlen
                    if not whole:
                        self._lost(pos, first)
                    inner = _decompress_prefix(comp, data)
                    for h, d in _ros1_records(inner):
                        hop = h.get("op", b"\x00")[0]
                        if hop == 0x07:
                            self._connection(h, d)
                        elif hop == 0x02:
                            (cid,) = struct.unpack("<I", h["conn"])
                            sec, nsec = struct.unpack("<II", h["time"])
                            if first and not whole and cid in self._conns:
                                self.report.recovered[self._conns[cid].topic] += 1
                            yield cid, sec * 1_000_000_000 + nsec, d
                    if not whole:
                        return
                elif len(data) < dlen:
                    self._lost(pos, first)
                    return
                elif op == 0x07:
                    self._connection(head, data)
                elif op == 0x02:
                    (cid,) = struct.unpack("<I", head["conn"])
                    sec, nsec = struct.unpack("<II", head["time"])
                    yield cid, sec * 1_000_000_000 + nsec, data

    def _iter_raw(self, topics: set[str]) -> Iterator[tuple[str, int, bytes]]:
        for cid, log_time, data in self._records():
            ch = self._conns.get(cid)
            if ch is not None and ch.topic in topics:
                yield ch.topic, log_time, data

    def _lost(self, pos: int, first: bool) -> None:
        if first:
            self.report.truncated = True
            self.report.bytes_lost = max(self.report.bytes_lost, self._size - pos)

    def topic_span(self, topic: str) -> tuple[int, int] | None:
        found = [self._spans[c] for c, ch in self._conns.items() if ch.topic == topic]
        return (min(a for a, _ in found), max(b for _, b in found)) if found else None

    def _iter(self, topics: set[str]) -> Iterator[Message]:
        for cid, t, raw in self._records():
            ch = self._conns.get(cid)
            if ch is None or ch.topic not in topics or ch.decode is None:
                continue
            try:
                yield Message(ch.topic, ch.msgtype, t, ch.decode(raw))
            except Exception as exc:
                self.report.add_corrupt(ch.topic, exc)

    def close(self) -> None:
        return


class MergedLogReader(LogReader):
    """Several logs read as one, merged by log time."""

    def __init__(self, readers: Sequence[LogReader]) -> None:
        super().__init__()
        self._readers = list(readers)
        self.paths = tuple(p for r in readers for p in r.paths)
        fmts = {r.format for r in readers}
        self.format = fmts.pop() if len(fmts) == 1 else "mcap"
        topics: dict[str, TopicInfo] = {}
        for r in readers:
            for name, info in r.topics.items():
                topics[name] = _merge_info(topics.get(name), info)
        self.topics = topics
        starts = [r.start_ns for r in readers if r.start_ns is not None]
        ends = [r.end_ns for r in readers if r.end_ns is not None]
        self.start_ns = min(starts) if starts else None
        self.end_ns = max(ends) if ends else None
        for r in readers:  # one shared report from here on
            self.report.corrupt.update(r.report.corrupt)
            for k, v in r.report.first_error.items():
                self.report.first_error.setdefault(k, v)
            self.report.truncated |= r.report.truncated
            self.report.bytes_lost += r.report.bytes_lost
            self.report.damaged_chunks += r.report.damaged_chunks
            self.report.notes.extend(r.report.notes)
            self.report.recovered.update(r.report.recovered)
            self.report.lost.update(r.report.lost)
            r.report = self.report

    def topic_span(self, topic: str) -> tuple[int, int] | None:
        spans = [s for r in self._readers if topic in r.topics and (s := r.topic_span(topic))]
        return (min(a for a, _ in spans), max(b for _, b in spans)) if spans else None

    def _iter(self, topics: set[str]) -> Iterator[Message]:
        gens = [r._iter(topics & set(r.topics)) for r in self._readers if topics & set(r.topics)]
        yield from heapq.merge(*gens, key=lambda m: m.log_time_ns)

    def _iter_raw(self, topics: set[str]) -> Iterator[tuple[str, int, bytes]]:
        gens = [r._iter_raw(topics & set(r.topics)) for r in self._readers
                if topics & set(r.topics)]
        yield from heapq.merge(*gens, key=lambda m: m[1])

    def close(self) -> None:
        for r in self._readers:
            r.close()


# --------------------------------------------------------------------------------------------
# Format detection


def _magic(path: Path, n: int = 16) -> bytes:
    with path.open("rb") as f:
        return f.read(n)


def detect_format(path: Path | str) -> tuple[LogFormat, list[Path]]:
    """Guess a log's format from its path; returns the format and the files/folders to open.

    A folder is a ROS2 bag when it holds ``metadata.yaml``, else a set of ``.bag`` files, else a
    set of ``.mcap`` files (e.g. a ROS2 recording that never wrote its metadata).
    """
    p = Path(path).expanduser()
    if not p.exists():
        raise InputError(f"log not found: {p} (check the path)")
    if p.is_dir():
        if (p / "metadata.yaml").is_file():
            return "ros2", [p]
        bags = sorted(p.glob("*.bag"))
        if bags:
            return "ros1", bags
        mcaps = sorted(p.glob("*.mcap"))
        if mcaps:
            return "mcap", mcaps
        if any(p.glob("*.db3")):  # rosbag2 sqlite storage without its metadata.yaml
            return "ros2", [p]
        raise InputError(
            f"{p} is a folder without metadata.yaml, .bag, .mcap or .db3 files: pass a log file "
            "or a ROS2 bag folder"
        )
    if p.name == "metadata.yaml":
        return "ros2", [p.parent]
    head = _magic(p)
    if head.startswith(MCAP_MAGIC):
        return "mcap", [p]
    if head.startswith(ROSBAG_MAGIC):
        if p.suffix != ".bag":
            raise InputError(f"{p} is a ROS1 bag without the .bag suffix: rename it to *.bag")
        return "ros1", [p]
    if head.startswith(SQLITE_MAGIC) or p.suffix == ".db3":
        raise InputError(f"{p} is one file of a ROS2 bag: pass its folder {p.parent} instead")
    if p.suffix in (".mcap", ".bag"):
        kind = "an MCAP" if p.suffix == ".mcap" else "a ROS1 bag"
        raise InputError(f"{p} is not {kind} file (bad magic bytes): is it damaged or renamed?")
    raise InputError(
        f"{p} is not a robot log: expected an .mcap file, a ROS1 .bag or a ROS2 bag folder"
    )


class Ros2SqliteRecoveryReader(LogReader):
    """A rosbag2 sqlite3 storage file (``*.db3``) read with the standard library's sqlite3, for
    ``recover=True``: its metadata.yaml is not needed, and the rows are read in stored order up
    to the first damaged page (a file cut by an interrupted recording); what was lost lands in
    ``report``. Types come from rosbags' default (ROS2) typestore."""

    format: LogFormat = "ros2"

    def __init__(self, path: Path) -> None:
        import sqlite3

        super().__init__()
        self.paths = (path,)
        self._types = _TypeResolver()
        self._copy: Path | None = None
        try:
            self._db = sqlite3.connect(f"file:{path}?mode=ro&immutable=1", uri=True)
            rows = self._topics()
        except sqlite3.DatabaseError:
            rows = self._open_cut_copy(path)
        self._conns = {int(tid): self._types.channel(name, "cdr" if ser == "cdr" else ser,
                                                     _Ros1Schema(type_, b"", "ros2msg"))
                       for tid, name, type_, ser in rows}
        counts: Counter[int] = Counter()
        lo = hi = None
        for tid, t, _ in self._rows("SELECT topic_id, timestamp, NULL FROM messages", True):
            counts[tid] += 1
            lo = t if lo is None else min(lo, t)
            hi = t if hi is None else max(hi, t)
        self.start_ns, self.end_ns = lo, hi
        self.topics = _topic_table(self._conns, counts)

    def _topics(self) -> list[tuple]:
        return self._db.execute(
            "SELECT id, name, type, serialization_format FROM topics").fetchall()

    def _open_cut_copy(self, path: Path) -> list[tuple]:
        """A file cut short (its header still counts the pages it had) is read from a copy
        trimmed to whole pages with the page count in its header set to what is there."""
        import shutil
        import sqlite3
        import struct
        import tempfile

        self._db.close()
        size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(100)
        if len(head) < 100 or not head.startswith(SQLITE_MAGIC):
            raise InputError(f"{path} is not a readable rosbag2 sqlite file (bad header)")
        page = struct.unpack(">H", head[16:18])[0]
        page = 65536 if page == 1 else page
        pages = size // page
        fd, name = tempfile.mkstemp(prefix="trailmap-recover-", suffix=".db3")
        os.close(fd)
        self._copy = Path(name)
        shutil.copyfile(path, self._copy)
        with self._copy.open("r+b") as f:
            f.truncate(pages * page)
            f.seek(28)
            f.write(struct.pack(">I", pages))
        try:
            self._db = sqlite3.connect(f"file:{self._copy}?mode=ro&immutable=1", uri=True)
            rows = self._topics()
        except sqlite3.DatabaseError as exc:
            self.close()
            raise InputError(f"{path} is not a readable rosbag2 sqlite file ({exc})") from None
        self.report.truncated = True
        self.report.bytes_lost = max(0, struct.unpack(">I", head[28:32])[0] * page - size)
        self.report.notes.append(
            f"{path.name}: sqlite storage cut at {size} bytes; read what its pages hold")
        return rows

    def _rows(self, query: str, first: bool = False) -> Iterator[tuple[int, int, bytes]]:
        import sqlite3

        try:
            for tid, t, data in self._db.execute(query):
                yield int(tid), int(t), data
        except sqlite3.DatabaseError as exc:
            if first:
                self.report.truncated = True
                self.report.notes.append(
                    f"{self.paths[0].name}: sqlite storage damaged ({exc}); the rows before the "
                    "damage were read")

    def _iter_raw(self, topics: set[str]) -> Iterator[tuple[str, int, bytes]]:
        for tid, t, data in self._rows("SELECT topic_id, timestamp, data FROM messages"):
            ch = self._conns.get(tid)
            if ch is not None and ch.topic in topics:
                yield ch.topic, t, bytes(data)

    def _iter(self, topics: set[str]) -> Iterator[Message]:
        for tid, t, data in self._rows("SELECT topic_id, timestamp, data FROM messages"):
            ch = self._conns.get(tid)
            if ch is None or ch.topic not in topics or ch.decode is None:
                continue
            try:
                yield Message(ch.topic, ch.msgtype, t, ch.decode(bytes(data)))
            except Exception as exc:
                self.report.add_corrupt(ch.topic, exc)

    def close(self) -> None:
        self._db.close()
        if self._copy is not None:
            self._copy.unlink(missing_ok=True)


def _ros2_recovering(folders: Sequence[Path]) -> list[LogReader]:
    """rosbag2 folders for ``recover=True``: their storage files read directly (MCAP with
    :class:`McapLogReader`'s recovery, sqlite3 with :class:`Ros2SqliteRecoveryReader`), so a
    missing or damaged metadata.yaml or a cut storage file loses only what is unreadable."""
    out: list[LogReader] = []
    for folder in folders:
        files = sorted(folder.glob("*.mcap")) + sorted(folder.glob("*.db3"))
        if not files:
            raise InputError(f"{folder}: no .mcap or .db3 storage file in this rosbag2 folder")
        for f in files:
            out.append(McapLogReader(f, recover=True) if f.suffix == ".mcap"
                       else Ros2SqliteRecoveryReader(f))
    return out


def _ros1_recovering(paths: Sequence[Path]) -> list[LogReader]:
    """ROS1 bags for ``recover=True``: indexed ones through rosbags, the others linearly."""
    out: list[LogReader] = []
    indexed: list[Path] = []
    for p in paths:
        try:
            BagLogReader([p], "ros1").close()
            indexed.append(p)
        except InputError:
            out.append(Ros1RecoveryReader(p))
    if indexed:
        out.insert(0, BagLogReader(indexed, "ros1"))
    return out


def open_log(paths: Path | str | Sequence[Path | str], *, recover: bool = False) -> LogReader:
    """Open one log, or several merged by log time (e.g. split bags, several MCAP files).

    ``recover=True`` reads what is readable of a truncated or damaged MCAP (every whole message
    of a cut or damaged chunk included), of a ROS1 bag whose index is missing or cut and of a
    rosbag2 folder (its MCAP or sqlite3 storage read directly), and reports the loss in
    ``reader.report``. Raises :class:`InputError` for missing or
    unreadable inputs.
    """
    items = [paths] if isinstance(paths, str | Path) else list(paths)
    if not items:
        raise InputError("no log given: pass an .mcap file, a .bag file or a ROS2 bag folder")
    groups: dict[LogFormat, list[Path]] = {}
    for item in items:
        fmt, found = detect_format(item)
        groups.setdefault(fmt, []).extend(found)
    readers: list[LogReader] = []
    try:
        for fmt, found in groups.items():
            if fmt == "mcap":
                for p in found:
                    readers.append(McapLogReader(p, recover=recover))
            elif fmt == "ros1" and recover:
                readers.extend(_ros1_recovering(found))
            elif fmt == "ros2" and recover:
                readers.extend(_ros2_recovering(found))
            else:
                readers.append(BagLogReader(found, fmt))
    except BaseException:
        for r in readers:
            r.close()
        raise
    return readers[0] if len(readers) == 1 else MergedLogReader(readers)
