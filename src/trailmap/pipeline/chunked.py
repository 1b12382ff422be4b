"""Chunked stage runs: a stage's items fed one by one, its outputs written to its cache entry
in chunks as it goes, its state snapshotted after each chunk (stateful stages), so that an
interrupted run resumes after the last complete chunk with the same results."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from trailmap.errors import ConfigKeyError
from trailmap.io import EncodedRGBDFrame, EncodedScan
from trailmap.pipeline.cache import CacheEntry
from trailmap.runtime import name_thread

__all__ = ["ChunkedRun", "feed_decoded", "resume_point"]


class ChunkedRun:
    """Feeds items to a stage's ``compute`` and stores its outputs in chunks of the entry.

    The first ``skip`` items that ``counts`` (a cheap test of whether ``compute`` would return
    a result) are already in the cache: they are passed over without computing. ``state``
    (stateful stages) is snapshotted after each chunk so that a resumed run can continue.
    ``summary`` values may be callables, evaluated at :meth:`finish`. ``chunk_items``: the
    stage's chunk size for a new entry (a resumed one keeps its own). ``background``: encode
    and write each chunk (and the state snapshot taken with it, in that order) in a thread of
    its own while the next chunk's items are computed, one chunk at a time (for a codec whose
    encoding costs more than a copy; an error there is raised at the next chunk or at
    :meth:`finish`). ``decodes``: ``compute`` and ``counts`` take the encoded sensor frames
    and decode those they use (:func:`feed_decoded` passes them on as they are).
    """

    def __init__(self, entry: CacheEntry, stage: str, chunks: int, names: list[str],
                 compute: Callable[[Any], Any], counts: Callable[[Any], bool],
                 encode: Callable[[list], dict], *, chunk_items: int,
                 state: Callable[[], dict[str, np.ndarray]] | None = None,
                 summary: dict[str, Any] | None = None, background: bool = False,
                 decodes: bool = False) -> None:
        self.entry, self.stage, self.decodes = entry, stage, decodes
        self.size = int(entry.info_json().get("chunk_items") or chunk_items)
        self.skip = chunks * self.size
        self.names = list(names)
        self.items = self.skip
        self.compute, self.counts, self.encode, self.state = compute, counts, encode, state
        self.summary = dict(summary or {})
        self.buf: list[Any] = []
        self._writer = (ThreadPoolExecutor(1, f"trailmap-{stage}-store", name_thread,
                                           (f"trailmap-{stage}-store",))
                        if background else None)
        self._pending: Future | None = None

    def feed(self, item: Any) -> None:
        if self.skip:
            if self.counts(item):
                self.skip -= 1
            return
        out = self.compute(item)
        if out is None:
            return
        self.buf.append(out)
        self.items += 1
        if len(self.buf) >= self.size:
            self._flush()

    def _flush(self) -> None:
        if not self.buf:
            return
        self._wait()
        index = len(self.names)
        buf, self.buf = self.buf, []
        state = None if self.state is None else self.state()
        self.names.append("")  # named when written
        if self._writer is None:
            self._store(index, buf, state)
        else:
            self._pending = self._writer.submit(self._store, index, buf, state)

    def _store(self, index: int, buf: list, state: dict[str, np.ndarray] | None) -> None:
        self.names[index] = self.entry.write_chunk(index, self.encode(buf))
        if state is not None:
            self.entry.write_state(index, state)

    def _wait(self) -> None:
        """Wait for the chunk being written in the background (raising its error)."""
        pending, self._pending = self._pending, None
        if pending is not None:
            pending.result()

    def close(self) -> None:
        """Wait for a chunk being written and end the writing thread (idempotent)."""
        try:
            self._wait()
        finally:
            if self._writer is not None:
                self._writer.shutdown()
                self._writer = None

    def finish(self, extra: dict[str, Any]) -> dict[str, Any]:
        if self.skip:
            raise ConfigKeyError(
                f"the {self.stage} cache entry holds more items than this log gives; "
                f"rerun with {{force}} {self.stage}"
            )
        self.close()
        if self.buf:
            index = len(self.names)
            self.names.append(self.entry.write_chunk(index, self.encode(self.buf)))
            self.buf = []
        summary = {k: (v() if callable(v) else v) for k, v in self.summary.items()}
        summary.update(extra)
        self.entry.finish(self.names, self.items, summary)
        return self.entry.summary


def resume_point(entry: CacheEntry, chunks: int, names: list[str]
                  ) -> tuple[int, list[str], dict[str, np.ndarray] | None]:
    """Where a stateful stage continues: (chunks kept, their names, the state snapshot after
    the last of them, or None to start over)."""
    snapshot = entry.latest_state() if chunks else None
    if snapshot is not None and snapshot[0] >= chunks:
        snapshot = None
    if chunks and snapshot is None:
        entry.truncate(0)  # no snapshot to continue from: start over
        return 0, [], None
    if snapshot is not None and snapshot[0] < chunks - 1:  # killed between chunk and snapshot
        chunks = snapshot[0] + 1
        names = names[:chunks]
        entry.truncate(chunks)
    return chunks, names, None if snapshot is None else snapshot[1]


def feed_decoded(run: ChunkedRun, item: EncodedRGBDFrame | EncodedScan) -> bool:
    """Decode ``item`` here (in the thread of the stage that uses it) and feed it to ``run``;
    False when it was corrupt (counted in the reading's report, not fed). A run that
    ``decodes`` is fed the item as it is."""
    if run.decodes:
        run.feed(item)
        return True
    frame = item.decode()
    if frame is None:
        return False
    run.feed(frame)
    return True
