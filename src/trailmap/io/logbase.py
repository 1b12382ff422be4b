"""The log reader interface every format implements (:class:`LogReader`), the values it
gives (:class:`TopicInfo`, :class:`Message`, :class:`ReadReport`) and the reader that merges
several logs by log time. Times are integer nanoseconds; ``log_time_ns`` is the recorder's
receive time."""

from __future__ import annotations

import heapq
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

from trailmap.errors import InputError
from trailmap.io.typestore import LogFormat

if TYPE_CHECKING:
    from pathlib import Path

    from trailmap.io.typestore import ChannelInfo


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
    """What could not be read: corrupt messages per topic, truncation (bytes after the last
    whole chunk), damaged chunks (dropped whole: their bytes and messages per topic), whole
    messages recovered from a cut chunk, and messages the summary counts that were not read."""

    corrupt: Counter[str] = field(default_factory=Counter)
    first_error: dict[str, str] = field(default_factory=dict)
    truncated: bool = False
    bytes_lost: int = 0
    damaged_chunks: int = 0
    damaged_bytes: int = 0
    notes: list[str] = field(default_factory=list)
    recovered: Counter[str] = field(default_factory=Counter)
    lost: Counter[str] = field(default_factory=Counter)
    dropped: Counter[str] = field(default_factory=Counter)

    def add_corrupt(self, topic: str, error: object) -> None:
        self.corrupt[topic] += 1
        self.first_error.setdefault(topic, str(error).splitlines()[0][:160] if error else "")

    @property
    def ok(self) -> bool:
        return not (self.corrupt or self.truncated or self.damaged_chunks or self.notes)

    def damage_line(self, verb: str) -> str:
        """One line on the damaged chunks (``verb``: what became of them)."""
        n = sum(self.dropped.values())
        what = (f"holding {n} message(s) ({_per_topic(self.dropped)})" if self.dropped
                else "their message counts not indexed")
        return (f"{self.damaged_chunks} damaged chunk(s) {verb}: {self.damaged_bytes} bytes "
                f"that do not match their CRC or do not decompress, {what}")

    def lines(self) -> list[str]:
        """One human-readable line per problem."""
        out = list(self.notes)
        if self.truncated:
            out.append(
                f"log is truncated: the last {self.bytes_lost} bytes hold no whole chunk "
                "(messages there are lost unless recovered below)"
            )
        if self.damaged_chunks:
            out.append(self.damage_line("left out"))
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


def display_name(paths: Sequence[Path]) -> str:
    """Short display name of a log of ``paths``: the first path's name, with the count of
    further paths."""
    first = paths[0].name or str(paths[0])
    return first if len(paths) == 1 else f"{first} (+{len(paths) - 1} more)"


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
        """Short display name of the log (:func:`display_name` of its paths)."""
        return display_name(self.paths)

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
                self.check_topic(topic)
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

    def check_topic(self, topic: str) -> None:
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
        """A digest (32 hex) per topic from the bytes the log stores, found through its index
        without decoding the messages; None when the format or the file has no index that can
        stand for its content (then the caller digests :meth:`raw_messages`)."""
        return None

    def parts(self) -> list[tuple[str, int | None, int | None, dict[str, str]]]:
        """(name, first and last log time ns, type of each topic) of each recording file this
        reader stands for, to check that logs given together are parts of one recording."""
        return [(self.name, self.start_ns, self.end_ns,
                 {t: i.msgtype for t, i in self.topics.items() if i.count})]

    def verify(self) -> None:
        """Check the whole log against the checksums its format stores where opening it did
        not (an indexed MCAP's chunks): damage is a :class:`DamagedLogError` saying what it
        holds (a ``recover`` read counts it in ``report`` instead)."""
        return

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
            self.report.damaged_bytes += r.report.damaged_bytes
            self.report.dropped.update(r.report.dropped)
            self.report.notes.extend(r.report.notes)
            self.report.recovered.update(r.report.recovered)
            self.report.lost.update(r.report.lost)
            r.report = self.report

    def verify(self) -> None:
        for r in self._readers:
            r.verify()

    def parts(self) -> list[tuple[str, int | None, int | None, dict[str, str]]]:
        return [p for r in self._readers for p in r.parts()]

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


def topic_table(channels: dict[int, ChannelInfo], counts: Counter[int]) -> dict[str, TopicInfo]:
    topics: dict[str, TopicInfo] = {}
    for cid, ch in sorted(channels.items()):
        info = TopicInfo(
            ch.topic, ch.msgtype, counts.get(cid, 0), ch.encoding, ch.decode is not None, ch.reason
        )
        topics[ch.topic] = _merge_info(topics.get(ch.topic), info)
    return topics
