"""The indexed read of a standalone MCAP file: messages of some topics through the chunk and
message indexes (chunks read ahead and decompressed in threads, each only as far as needed),
and per-topic digests from the index alone. A mixin of :class:`McapLogReader`."""

from __future__ import annotations

import heapq
import os
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import IO, Any

from trailmap.errors import DamagedLogError
from trailmap.io.logbase import ReadReport
from trailmap.io.typestore import ChannelInfo
from trailmap.runtime import name_thread

_AHEAD = 4  # chunks read and decompressed ahead of the one being parsed


class IndexedRead:
    """Index-driven reads of :class:`McapLogReader` (``self._summary``, ``self._file``,
    ``self._channels``, ``self._pools``, ``self.paths`` are the reader's)."""

    _summary: Any
    _file: IO[bytes]
    _channels: dict[int, ChannelInfo]
    _pools: set[ThreadPoolExecutor]
    paths: tuple[Any, ...]
    _damage_message: Callable[[int, object], str]

    def index_digests(self, topics: Iterable[str]) -> dict[str, str] | None:
        """Per-topic digests of the bytes the file stores, without decompressing: each chunk record
        that holds a message of the topic (the CRC32 of its bytes as stored, so of what a read will
        decompress and check against the chunk's CRC, with the CRC its header claims) and the
        topic's message index entries (log time, offset in the chunk). A damaged or changed chunk
        changes the digest of every topic with a message in it, so a damaged file never keys like
        the intact one. None, for a full read instead, when the file is not indexed or the message
        indexes do not account for every message the statistics count."""
        import hashlib

        summary = self._summary
        if summary is None or summary.statistics is None:
            return None
        wanted = set(topics)
        ids = {cid: ch.topic for cid, ch in summary.channels.items() if ch.topic in wanted}
        hashes = {t: hashlib.blake2b(b"mcap-chunks\0" + t.encode(), digest_size=16)
                  for t in wanted}
        chunks = sorted((ci for ci in summary.chunk_indexes
                         if any(cid in ids for cid in ci.message_index_offsets)),
                        key=lambda c: c.chunk_start_offset)
        seen: Counter[int] = Counter()
        with (self.paths[0].open("rb") as f,
              ThreadPoolExecutor(2, "trailmap-digests", name_thread, ("trailmap-digests",))
              as pool):
            fd = f.fileno()  # own handle: the reader's may be mid-read
            for ci, digest in zip(chunks, pool.map(lambda c: _chunk_digest(fd, c), chunks),
                                  strict=True):
                if digest is None:
                    return None
                block = os.pread(fd, ci.message_index_length,
                                 min(ci.message_index_offsets.values()))
                for cid in sorted(c for c in ci.message_index_offsets if c in ids):
                    entries = _index_entries(ci, block, cid)
                    if entries is None:
                        return None
                    seen[cid] += len(entries) // 16
                    h = hashes[ids[cid]]
                    h.update(digest + len(entries).to_bytes(8, "little"))
                    h.update(entries)
        counts = summary.statistics.channel_message_counts
        if any(seen[cid] != counts.get(cid, 0) for cid in ids):
            return None
        return {t: h.hexdigest() for t, h in hashes.items()}

    def verify(self) -> None:
        """Check every chunk against its CRC (decompressing it, in two threads); damage is a
        :class:`DamagedLogError` that says how many chunks, bytes and messages per topic (from
        the message indexes) it holds."""
        summary = self._summary
        if summary is None:
            return
        found = ReadReport()
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        with (self.paths[0].open("rb") as f,
              ThreadPoolExecutor(2, "trailmap-verify", name_thread, ("trailmap-verify",))
              as pool):
            fd = f.fileno()
            for ci, ok in zip(chunks, pool.map(lambda c: self._chunk_ok(fd, c), chunks),
                              strict=True):
                if ok:
                    continue
                found.damaged_chunks += 1
                found.damaged_bytes += ci.chunk_length
                if not ci.message_index_offsets:
                    continue
                block = os.pread(fd, ci.message_index_length,
                                 min(ci.message_index_offsets.values()))
                for cid in ci.message_index_offsets:
                    entries = _index_entries(ci, block, cid)
                    ch = summary.channels.get(cid)
                    if entries is not None and ch is not None:
                        found.dropped[ch.topic] += len(entries) // 16
        if found.damaged_chunks:
            raise DamagedLogError(
                f"{self.paths[0]} is damaged ({found.damage_line('found')}); run again with "
                "--recover to read the rest")

    def _chunk_ok(self, fd: int, ci: Any) -> bool:
        try:
            self._chunk_records(fd, ci)
        except DamagedLogError:
            return False
        return True

    def _indexed_records(self, topics: set[str]) -> Iterator[tuple[ChannelInfo, int, bytes]]:
        """The messages of ``topics`` through the chunk and message indexes, in the order of
        ``iter_messages`` (log time, then chunk offset, then position in the chunk): every
        chunk holding one of them is decompressed and checked against its CRC, and only the
        messages of ``topics`` are parsed."""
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
        pool = ThreadPoolExecutor(2 if sparse else 1, "trailmap-chunks", name_thread,
                                  ("trailmap-chunks",))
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
        records = self._chunk_records(fd, ci)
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

    def _chunk_records(self, fd: int, ci: Any) -> memoryview:
        """A chunk's uncompressed records, checked against the CRC32 its header stores (0: the
        writer stored none); a mismatch or a stream that does not decompress to the size the
        index gives is a :class:`DamagedLogError`."""
        import struct
        import zlib

        raw = os.pread(fd, ci.chunk_length, ci.chunk_start_offset)
        try:
            crc, n = struct.unpack_from("<I", raw, 33)[0], struct.unpack_from("<I", raw, 37)[0]
            at = 41 + n + 8  # past the compression name and the records' length
            data = memoryview(raw)[at:at + ci.compressed_size]
            if len(data) != ci.compressed_size:
                raise ValueError("the chunk is shorter than its index says")
            if ci.compression == "":
                out: bytes | memoryview = data
            elif ci.compression == "zstd":
                import zstandard

                out = zstandard.ZstdDecompressor().decompress(
                    data, max_output_size=ci.uncompressed_size)
            elif ci.compression == "lz4":
                import lz4.frame

                out = lz4.frame.decompress(bytes(data))
            else:
                raise ValueError(f"unknown compression {ci.compression!r}")
            if len(out) != ci.uncompressed_size:
                raise ValueError("decompressed size differs from the index")
            if crc and zlib.crc32(out) != crc:
                raise ValueError("CRC mismatch")
        except DamagedLogError:
            raise
        except Exception as exc:
            raise DamagedLogError(self._damage_message(ci.chunk_start_offset, exc)) from None
        return memoryview(out)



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


def _chunk_digest(fd: int, ci: Any) -> bytes | None:
    """Chunk ``ci``'s record as stored, reduced to its length, the CRC32 of its uncompressed
    records its header gives and the CRC32 of its bytes as stored (a byte changed anywhere in
    it changes the last); None when it is not a whole Chunk record where the index says."""
    import zlib

    raw = os.pread(fd, ci.chunk_length, ci.chunk_start_offset)
    if len(raw) != ci.chunk_length or not raw or raw[0] != 0x06:
        return None
    return raw[33:37] + zlib.crc32(raw).to_bytes(4, "little") + len(raw).to_bytes(8, "little")
