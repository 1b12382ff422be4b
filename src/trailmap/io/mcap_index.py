"""The indexed read of a standalone MCAP file: messages of some topics through the chunk and
message indexes (chunks read ahead and decompressed in threads, each only as far as needed),
and per-topic digests from the index alone. A mixin of :class:`McapLogReader`."""

from __future__ import annotations

import heapq
import os
from collections import Counter
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import IO, Any

from trailmap.errors import DamagedLogError
from trailmap.io.typestore import _Channel

_AHEAD = 4  # chunks read and decompressed ahead of the one being parsed


class _IndexedRead:
    """Index-driven reads of :class:`McapLogReader` (``self._summary``, ``self._file``,
    ``self._channels``, ``self._pools``, ``self.paths`` are the reader's)."""

    _summary: Any
    _file: IO[bytes]
    _channels: dict[int, _Channel]
    _pools: set[ThreadPoolExecutor]
    paths: tuple[Any, ...]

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
