"""Standalone MCAP files read with the ``mcap`` library (``ros2`` or ``ros1`` profile),
payloads decoded with rosbags' typestores from the schema text stored in the file."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import IO, Any

from trailmap.errors import DamagedLogError, InputError
from trailmap.io.logbase import LogFormat, LogReader, Message, topic_table
from trailmap.io.mcap_index import IndexedRead
from trailmap.io.recovery import cut_chunk_records
from trailmap.io.typestore import ChannelInfo, TypeResolver

MCAP_MAGIC = b"\x89MCAP0\r\n"


class McapLogReader(IndexedRead, LogReader):
    """A standalone MCAP file read with the ``mcap`` library.

    Indexed files are read chunk by chunk in log-time order through the indexes; files
    without summary, and any file with ``recover=True``, are read linearly in file order.
    Every chunk read is checked against its CRC (of its uncompressed records): a mismatch is a
    :class:`DamagedLogError`, and with ``recover=True`` the damaged chunk is dropped whole and
    counted; a truncation stops the linear read (both reported).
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
        self._types = TypeResolver()
        self._channels: dict[int, ChannelInfo] = {}
        self._spans: dict[int, tuple[int, int]] = {}
        self._passed = False
        self._recover = recover
        self._summary_channels: dict[int, Any] | None = None
        try:
            self._reader = make_reader(self._file, validate_crcs=True)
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
            if summary is not None:
                self._summary_channels = dict(summary.channels)
            try:
                counts, start, end = self._scan()
            except BaseException:
                self._file.close()
                raise
            if summary is not None and summary.statistics is not None:
                claimed: Counter[str] = Counter()
                for cid, n in summary.statistics.channel_message_counts.items():
                    if (ch := summary.channels.get(cid)) is not None:
                        claimed[ch.topic] += n - counts.get(cid, 0)
                for topic, n in claimed.items():  # neither read nor in a dropped chunk
                    if n - self.report.dropped.get(topic, 0) > 0:
                        self.report.lost[topic] += n - self.report.dropped.get(topic, 0)
        self.start_ns, self.end_ns = start, end
        self.topics = topic_table(self._channels, counts)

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
        """Records in file order; channels/schemas registered on the way. Every chunk is
        checked against its CRC: a damaged one is a :class:`DamagedLogError`, or with
        ``recover`` dropped whole (its bytes and, from the message indexes after it, its
        messages per topic counted in ``report``). A truncation ends the pass after the whole
        records of the cut chunk (no CRC can be checked for them), reported as recovered."""
        from mcap.records import Channel, Chunk, MessageIndex, Schema
        from mcap.records import Message as McapMessage
        from mcap.stream_reader import StreamReader, breakup_chunk

        schemas: dict[int, Any] = {}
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
                        self.report.recovered[self._topic_of(r.channel_id)] += 1
                    yield r

        with self.paths[0].open("rb") as f:  # own handle: passes may interleave
            records = StreamReader(f, emit_chunks=True).records
            after_damage = False
            while True:
                pos = f.tell()
                try:
                    rec = next(records)
                except StopIteration:
                    return
                except Exception:
                    self.report.truncated = True
                    self.report.bytes_lost = max(self.report.bytes_lost, self._size - pos)
                    yield from unpack(cut_chunk_records(self.paths[0], pos), True)
                    return
                if isinstance(rec, MessageIndex):
                    if after_damage and first_pass:  # the index of a dropped chunk
                        self.report.dropped[self._topic_of(rec.channel_id)] += len(rec.records)
                    continue
                after_damage = False
                if isinstance(rec, Chunk):
                    try:
                        inner = breakup_chunk(rec, validate_crc=True)
                    except Exception as exc:
                        if not self._recover:
                            raise DamagedLogError(self._damage_message(pos, exc)) from None
                        after_damage = True
                        if first_pass:
                            self.report.damaged_chunks += 1
                            self.report.damaged_bytes += f.tell() - pos
                        continue
                    yield from unpack(inner, False)
                else:
                    yield from unpack([rec], False)

    def _topic_of(self, cid: int) -> str:
        """The topic of channel ``cid`` (from the summary when its Channel record is lost)."""
        ch = self._channels.get(cid) or (self._summary_channels or {}).get(cid)
        return ch.topic if ch is not None else f"channel {cid}"

    def _damage_message(self, pos: int, exc: object) -> str:
        why = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        where = f"the chunk at byte {pos}" if pos >= 0 else "a chunk"
        return (f"{self.paths[0]} is damaged ({where} does not match its CRC or does not "
                f"decompress: {why}); run again with --recover to drop the damaged chunk and "
                "read the rest")

    def _records(self, topics: set[str]) -> Iterator[tuple[ChannelInfo, int, bytes]]:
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
                raise DamagedLogError(self._damage_message(-1, exc)) from None
            return
        for rec in self._linear_records():
            if isinstance(rec, McapMessage):
                ch = self._channels.get(rec.channel_id)
                if ch is not None and ch.topic in topics:
                    yield ch, rec.log_time, rec.data


    def _iter(self, topics: set[str]) -> Iterator[Message]:
        for ch, log_time, data in self._records(topics):
            msg = self._decode(ch, log_time, data)
            if msg is not None:
                yield msg

    def _iter_raw(self, topics: set[str]) -> Iterator[tuple[str, int, bytes]]:
        for ch, log_time, data in self._records(topics):
            yield ch.topic, log_time, data

    def _decode(self, ch: ChannelInfo, log_time: int, data: bytes) -> Message | None:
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
