"""Reading what is readable of damaged logs: decompressing a chunk's readable prefix, the
whole records of a cut MCAP chunk, a ROS1 bag without index read linearly, and a rosbag2
sqlite3 file read directly (a cut one from a copy trimmed to whole pages)."""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from trailmap.errors import InputError
from trailmap.io.logbase import LogFormat, LogReader, Message, topic_table
from trailmap.io.typestore import ChannelInfo, Ros1Schema, TypeResolver

ROSBAG_MAGIC = b"#ROSBAG V2.0"
SQLITE_MAGIC = b"SQLite format 3\x00"

_PIECE = 64 * 1024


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


def cut_chunk_records(path: Path, pos: int) -> list[Any]:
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
        self._types = TypeResolver()
        self._conns: dict[int, ChannelInfo] = {}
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
        self.topics = topic_table(self._conns, counts)

    def _connection(self, head: dict[str, bytes], data: bytes) -> None:
        import struct

        (cid,) = struct.unpack("<I", head["conn"])
        if cid in self._conns:
            return
        topic = head.get("topic", b"").decode()
        fields = _ros1_header(data)
        name = fields.get("type", b"?").decode()
        schema = Ros1Schema(name, fields.get("message_definition", b""))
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
        self._types = TypeResolver()
        self._copy: Path | None = None
        try:
            self._db = sqlite3.connect(f"file:{path}?mode=ro&immutable=1", uri=True)
            rows = self._topics()
        except sqlite3.DatabaseError:
            rows = self._open_cut_copy(path)
        self._conns = {int(tid): self._types.channel(name, "cdr" if ser == "cdr" else ser,
                                                     Ros1Schema(type_, b"", "ros2msg"))
                       for tid, name, type_, ser in rows}
        counts: Counter[int] = Counter()
        lo = hi = None
        for tid, t, _ in self._rows(False, True):
            counts[tid] += 1
            lo = t if lo is None else min(lo, t)
            hi = t if hi is None else max(hi, t)
        self.start_ns, self.end_ns = lo, hi
        self.topics = topic_table(self._conns, counts)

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

    def _rows(self, with_data: bool, first: bool = False) -> Iterator[tuple[int, int, Any]]:
        """(topic id, timestamp ns, data or None) of the rows in stored (id) order, up to the
        first row that cannot be read. sqlite3's cursor reads one row ahead, so a failing read
        would hide the good row before it: after a failure the rows from the last one given
        are fetched one by one until one fails."""
        import sqlite3

        cols = "id, topic_id, timestamp, " + ("data" if with_data else "NULL")
        last = None
        try:
            for rid, tid, t, data in self._db.execute(f"SELECT {cols} FROM messages ORDER BY id"):
                last = rid
                yield int(tid), int(t), data
            return
        except sqlite3.DatabaseError as exc:
            error = exc
        while True:
            try:
                row = self._db.execute(
                    f"SELECT {cols} FROM messages WHERE id > ? ORDER BY id LIMIT 1",
                    (-(2**63) if last is None else last,)).fetchone()
            except sqlite3.DatabaseError:
                break
            if row is None:
                return
            last = row[0]
            yield int(row[1]), int(row[2]), row[3]
        if first:
            self.report.truncated = True
            self.report.notes.append(
                f"{self.paths[0].name}: sqlite storage damaged ({error}); the rows before the "
                "damage were read")

    def _iter_raw(self, topics: set[str]) -> Iterator[tuple[str, int, bytes]]:
        for tid, t, data in self._rows(True):
            ch = self._conns.get(tid)
            if ch is not None and ch.topic in topics:
                yield ch.topic, t, bytes(data)

    def _iter(self, topics: set[str]) -> Iterator[Message]:
        for tid, t, data in self._rows(True):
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
