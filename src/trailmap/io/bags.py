"""ROS1 ``.bag`` files and ROS2 bag folders read with rosbags' AnyReader."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from trailmap.errors import DamagedLogError, InputError
from trailmap.io.logbase import LogFormat, LogReader, Message, TopicInfo
from trailmap.io.typestore import add_tf_types, borrow_type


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
                borrow_type(store, default, msgtype)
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
            raise DamagedLogError(_damaged(self.name, exc)) from None

    def _iter_raw(self, topics: set[str]) -> Iterator[tuple[str, int, bytes]]:
        conns = [c for t in sorted(topics) for c in self._connections[t]]
        try:
            for conn, log_time, raw in self._reader.messages(connections=conns):
                yield conn.topic, log_time, bytes(raw)
        except Exception as exc:
            raise DamagedLogError(_damaged(self.name, exc)) from None

    def parts(self) -> list[tuple[str, int | None, int | None, dict[str, str]]]:
        out = []
        for path, sub in zip(self.paths, self._reader.readers, strict=True):
            if sub.message_count:
                types = {c.topic: c.msgtype for c in sub.connections if c.msgcount}
                out.append((Path(path).name, sub.start_time, sub.end_time - 1, types))
        return out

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



def _bag_error(paths: Sequence[Path], fmt: LogFormat, exc: Exception) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    where = paths[0] if len(paths) == 1 else f"{paths[0]} (+{len(paths) - 1} more)"
    if fmt == "ros1" and "index" in text.lower():
        return (
            f"{where} is not indexed (recording interrupted?); run again with --recover to "
            f"read its chunks, or run `rosbag reindex` on it ({text})"
        )
    if fmt == "ros2":
        return (f"{where} is not a readable ROS2 bag ({text}); if its recording was cut or its "
                "storage damaged, run again with --recover to read its storage files directly")
    return f"{where} is not a readable ROS1 bag ({text})"


def _damaged(name: str, exc: Exception) -> str:
    text = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else ""
    return (f"{name} is damaged ({type(exc).__name__}: {text}); run again with --recover to "
            "read its readable part")
