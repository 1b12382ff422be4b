"""Cache keys: what a stage's output depends on, reduced to one digest.

- The log's identity is a BLAKE2b digest per topic (:func:`topic_digests`), so a stage's key
  changes when a topic it reads changes, and not when the file's name or its modification time
  does. An indexed MCAP file is digested from the bytes it stores (each chunk record holding the
  topic, as stored, and the topic's message index entries: no chunk is decompressed); other
  logs from the messages' log times and serialised bytes as a read gives them
  (every chunk checked against its CRC, a damaged one an error or, with ``--recover``, dropped),
  in a pass without decoding. A damaged file thus never keys like the intact one, and a run that
  finds damage keeps nothing it computed (``Pipeline.__exit__``). The result is memoised under
  the cache root by each file's (path, size, mtime, ctime, inode), the memo carrying the
  SHA-256 of its content in its name, so repeated runs on an unchanged file do not read it
  again and a changed file (its ctime changes even when its mtime is set back) or a damaged
  memo is never reused.
- A config section enters as its canonical JSON (:func:`stage_key` of a pydantic model dump).
- Each stage has a code version (its declaration in :mod:`trailmap.pipeline.graph`): a change
  in what a stage computes bumps it and invalidates that stage and everything after it, as
  every stage's key holds the keys of the stages it reads (:func:`graph_keys`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from trailmap.io import LogReader
from trailmap.pipeline.memo import read_memo, write_memo

if TYPE_CHECKING:
    from trailmap.config import PipelineConfig
    from trailmap.pipeline.graph import KeyInputs, StageGraph

__all__ = ["graph_keys", "stage_key", "topic_digests"]


def _canonical(value: Any) -> Any:
    if hasattr(value, "model_dump"):
        return _canonical(value.model_dump(mode="json"))
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, list | tuple):
        return [_canonical(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "tolist"):
        return value.tolist()
    return value


def stage_key(stage: str, version: int, **parts: Any) -> str:
    """Digest (32 hex) of a stage's name, code version and inputs (``parts``: config models,
    topic digests, upstream keys, plain values)."""
    body = json.dumps(
        {"stage": stage, "version": version, **_canonical(parts)},
        sort_keys=True, separators=(",", ":"), default=str,
    )
    return hashlib.blake2b(body.encode(), digest_size=16).hexdigest()


def graph_keys(graph: StageGraph, config: PipelineConfig, inputs: KeyInputs,
               stages: Iterable[str]) -> dict[str, str]:
    """The key of each of ``stages`` and of every stage upstream of them (graph order): its
    name, code version, declared key parts of ``config`` and ``inputs``, and the keys of the
    stages it reads. A content-keyed stage (no ``key_parts``) has no key here."""
    wanted = set(stages)
    for decl in reversed(graph.stages):
        if decl.name in wanted:
            wanted.update(decl.upstream)
    keys: dict[str, str] = {}
    for decl in graph.stages:
        if decl.name not in wanted or decl.key_parts is None:
            continue
        parts = {**decl.key_parts(config, inputs), **{u: keys[u] for u in decl.upstream}}
        keys[decl.name] = stage_key(decl.name, decl.version, **parts)
    return keys


def _stat_id(paths: Iterable[Path], recover: bool) -> str:
    h = hashlib.blake2b(digest_size=16)
    h.update(b"recover" if recover else b"strict")
    for p in paths:
        files = sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
        for f in files:
            st = f.stat()
            h.update(f"{f.resolve()}|{st.st_size}|{st.st_mtime_ns}|{st.st_ctime_ns}|{st.st_ino}\n"
                     .encode())
    return h.hexdigest()


def topic_digests(
    reader: LogReader, topics: Iterable[str], memo: Callable[[str], Path] | None, *,
    recover: bool = False, held: list[Callable[[], Any]] | None = None,
) -> dict[str, str]:
    """Digest (32 hex) of each topic's messages in ``reader``: from an indexed MCAP's stored
    chunks (:meth:`LogReader.index_digests`), else BLAKE2b of the log times and bytes read.

    Topics are hashed in one pass; digests are memoised at ``memo(name)``
    (``StageCache.memo_path``; None: not) by the log files' stat, and only missing topics are
    read. ``held``: a new memo is not written but its write appended there (the run writes it
    once nothing can fail before its cache is written, e.g. a bad model).
    """
    wanted = sorted(set(topics))
    memo_path = None
    known: dict[str, str] = {}
    if memo is not None:
        memo_path = memo(f"{_stat_id(reader.paths, recover)}.json")
        raw = read_memo(memo_path)
        try:
            data = json.loads(raw) if raw is not None else {}
        except ValueError:
            data = {}
        if isinstance(data, dict):
            known = {k: v for k, v in data.items() if isinstance(v, str)}
    missing = [t for t in wanted if t not in known]
    computed = bool(missing)
    if missing and (indexed := reader.index_digests(missing)) is not None:
        known.update(indexed)  # a read of the stored bytes, without decompressing
        missing = []
    if missing:
        hashes = {t: hashlib.blake2b(t.encode(), digest_size=16) for t in missing}
        for topic, log_time, data in reader.raw_messages(missing):
            h = hashes[topic]
            h.update(int(log_time).to_bytes(8, "little", signed=True))
            h.update(len(data).to_bytes(8, "little"))
            h.update(data)
        known.update({t: h.hexdigest() for t, h in hashes.items()})
    if computed and memo_path is not None:
        body = {**known, "_paths": [os.fspath(p) for p in reader.paths]}
        data = (json.dumps(body, indent=1) + "\n").encode()
        if held is None:
            write_memo(memo_path, data)
        else:
            held.append(functools.partial(write_memo, memo_path, data))
    return {t: known[t] for t in wanted}
