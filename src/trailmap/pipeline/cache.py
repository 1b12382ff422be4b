"""The content-keyed stage cache: each stage's output per log, stored in checksummed chunks.

Layout (one folder per entry, ``<root>/<stage>/<key>/``)::

    info.json                    stage, log, inputs; written when the entry is started (with a
                                 checksum of its own content)
    chunk-00000.<digest>.npz     items 0 .. n-1 of the stage's output (numpy arrays, no pickle)
    chunk-00001.<digest>.npz     ...
    state-00001.<digest>.npz     a stateful stage's state after chunk 1 (resume point; only the
                                 newest is kept, removed when the entry completes)
    manifest.json                written last: the entry is complete (chunk list, item count,
                                 the stage's report), with a checksum of its own content

Memos of a log (``<root>/logs/``: its topic digests, its trajectory) carry the SHA-256 of
their bytes in the name as well (:mod:`trailmap.pipeline.memo`); one that does not match
is removed and recomputed. A running build holds ``<root>/.lock`` shared; ``prune`` takes it
exclusively, so it never removes what a build is writing. A process that writes an entry holds
its writer lock, ``<root>/locks/<stage>.<key>.lock`` (``flock``, exclusive): two processes (on
one machine, or on several sharing the cache folder) that build the same log wait for each
other instead of writing one entry together, and the second reads what the first wrote.
``prune`` removes only what the cache made: an entry folder is recognised by its key-named
folder and its own info.json or manifest (or, when those are damaged, by holding nothing but
the cache's files), and symbolic links are removed as links, never followed.

``key`` is a BLAKE2b digest (hashlib, 128 bits) of everything the stage's output depends on:
the log's identity (digests of the topics the stage reads), the exact config section, the
model's fingerprint and a per-stage code version (see :mod:`trailmap.pipeline.keys`).
``digest`` is the first 64 bits of the SHA-256 of the chunk file's bytes: a flipped byte or a
truncated file is detected when the chunk is read, reported, and the stage recomputed from the
last good chunk. Every file is written to a temporary name and renamed into place, so a killed
process leaves whole chunks only; a rerun continues after the last complete chunk.

The format is deliberately small (numpy's ``.npz`` for arrays, JSON for metadata, ``hashlib``
for digests): no pickle is ever loaded, entries can be inspected with numpy alone, and the
whole store is plain files that ``trailmap cache`` lists and prunes.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import math
import os
import re
import shutil
import tempfile
import time
import weakref
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trailmap.errors import DamagedLogError, InputError
from trailmap.fileio import atomic_write_bytes
from trailmap.pipeline.memo import digest_bytes, memo_versions, npz_bytes

__all__ = [
    "CACHE_ENV",
    "CacheCorruption",
    "CacheEntry",
    "EntryInfo",
    "StageCache",
]

CACHE_ENV = "TRAILMAP_CACHE_DIR"
CACHE_DIR_NAME = ".trailmap-cache"
_CHUNK_RE = re.compile(r"^chunk-(\d{5})\.([0-9a-f]{16})\.npz$")
_STATE_RE = re.compile(r"^state-(\d{5})\.([0-9a-f]{16})\.npz$")
_MANIFEST = "manifest.json"
_INFO = "info.json"
_LOCK = ".lock"
_LOCKS = "locks"  # <root>/locks/<stage>.<key>.lock: an entry's writer lock
_STAGE_RE = re.compile(r"^[a-z][a-z_]*$")
_KEY_RE = re.compile(r"^[0-9a-f]{32}$")
_PARTIAL_RE = re.compile(r"^\..+\.\d+\.partial$")  # atomic_write_bytes' temporary name
# a memo: <32 hex>[.<kind>].<digest>.<json|npz> (without the digest: written before memos had one)
_MEMO_RE = re.compile(r"^[0-9a-f]{32}(\.[a-z]+)?(\.[0-9a-f]{16})?\.(json|npz)$")


class CacheCorruption(Exception):
    """A cache file whose content does not match its checksum (or cannot be parsed)."""

    def __init__(self, path: Path, why: str) -> None:
        super().__init__(f"{path}: {why}")
        self.path = path
        self.why = why


def _read_npz(path: Path, digest: str) -> dict[str, np.ndarray]:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CacheCorruption(path, f"unreadable ({exc.strerror})") from None
    if digest_bytes(data) != digest:
        raise CacheCorruption(path, "checksum mismatch")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as exc:  # a matching digest with unparsable content: written broken
        raise CacheCorruption(path, f"not a readable chunk ({type(exc).__name__})") from None


def _json_checksum(body: Mapping[str, Any]) -> str:
    text = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return digest_bytes(text.encode())


def _is_cache_file(name: str) -> bool:
    """Whether ``name`` is the name of a file an entry folder holds."""
    return (name in (_INFO, _MANIFEST) or bool(_CHUNK_RE.match(name) or _STATE_RE.match(name)
                                               or _PARTIAL_RE.match(name)))


@dataclass(frozen=True)
class EntryInfo:
    """One cache entry as ``trailmap cache`` lists it; ``log_s``: the log's duration (s; None
    for an entry written before it was kept, or not made from a log)."""

    stage: str
    key: str
    log: str
    complete: bool
    items: int
    chunks: int
    size_bytes: int
    created: float
    path: Path
    log_s: float | None = None

    @property
    def bytes_per_log_minute(self) -> float | None:
        """The entry's size per minute of its log (None without a known duration)."""
        return self.size_bytes * 60.0 / self.log_s if self.log_s else None

    @property
    def age_s(self) -> float:
        return max(0.0, time.time() - self.created)


class CacheEntry:
    """The stored output of one stage for one key; see the module docstring for the files."""

    def __init__(self, path: Path, stage: str, key: str,
                 on_create: Callable[[Path], None] | None = None) -> None:
        self.path = path
        self.stage = stage
        self.key = key
        self._on_create = on_create  # told of the folder before :meth:`start` creates it
        self._manifest: dict[str, Any] | None = None

    # ------------------------------------------------------------------------- reading
    @property
    def manifest(self) -> dict[str, Any] | None:
        """The manifest of a complete entry (None while incomplete or when it is damaged)."""
        if self._manifest is None:
            p = self.path / _MANIFEST
            try:
                body = json.loads(p.read_text())
            except (OSError, ValueError):
                return None
            if not isinstance(body, dict) or body.pop("checksum", None) != _json_checksum(body):
                return None
            self._manifest = body
        return self._manifest

    @property
    def complete(self) -> bool:
        return self.manifest is not None

    @property
    def manifest_damaged(self) -> bool:
        """A manifest file exists but does not verify."""
        return (self.path / _MANIFEST).exists() and self.manifest is None

    @property
    def summary(self) -> dict[str, Any]:
        """The stage's report stored with a complete entry ({} while incomplete)."""
        m = self.manifest
        return dict(m.get("summary", {})) if m else {}

    def info_json(self) -> dict[str, Any]:
        """info.json as written by :meth:`start` ({} when absent, unreadable or damaged; one
        written before info.json had a checksum is taken as it is)."""
        try:
            data = json.loads((self.path / _INFO).read_text())
        except (OSError, ValueError):
            return {}
        if not isinstance(data, dict):
            return {}
        checksum = data.pop("checksum", None)
        return data if checksum in (None, _json_checksum(data)) else {}

    def is_own(self) -> bool:
        """Whether this folder is an entry the cache made: its verified info.json or manifest
        names this stage and key, or (both damaged) it holds only the cache's own files."""
        for body in (self.manifest, self.info_json()):
            if body and body.get("stage") == self.stage and body.get("key") == self.key:
                return True
        try:
            names = [(e.name, e.is_file(follow_symlinks=False)) for e in os.scandir(self.path)]
        except OSError:
            return False
        return bool(names) and all(is_file and _is_cache_file(name) for name, is_file in names)

    def chunk_files(self) -> list[tuple[int, Path, str]]:
        """(index, path, digest) of the chunk files present, by index."""
        out = []
        if self.path.is_dir():
            for p in self.path.iterdir():
                m = _CHUNK_RE.match(p.name)
                if m:
                    out.append((int(m.group(1)), p, m.group(2)))
        return sorted(out)

    def good_prefix(self) -> tuple[int, list[tuple[Path, str]], CacheCorruption | None]:
        """How many leading chunks are present and verify: (count, their files, the first
        problem found or None). Reads and hashes every chunk of that prefix."""
        files = self.chunk_files()
        good: list[tuple[Path, str]] = []
        for expect, (i, p, d) in enumerate(files):
            if i != expect:
                break
            try:
                data = p.read_bytes()
            except OSError as exc:
                return len(good), good, CacheCorruption(p, f"unreadable ({exc.strerror})")
            if digest_bytes(data) != d:
                return len(good), good, CacheCorruption(p, "checksum mismatch")
            good.append((p, d))
        return len(good), good, None

    def load_chunk(self, path: Path, digest: str) -> dict[str, np.ndarray]:
        return _read_npz(path, digest)

    def iter_chunks(self) -> Iterator[dict[str, np.ndarray]]:
        """The chunks of a complete entry in order, each verified as it is read."""
        m = self.manifest
        if m is None:
            raise CacheCorruption(self.path / _MANIFEST, "entry is not complete")
        for name in m["chunks"]:
            mm = _CHUNK_RE.match(name)
            if mm is None:
                raise CacheCorruption(self.path / name, "bad chunk name in the manifest")
            yield _read_npz(self.path / name, mm.group(2))

    def latest_state(self) -> tuple[int, dict[str, np.ndarray]] | None:
        """(chunk index, arrays) of the newest verified state snapshot, or None."""
        states = []
        if self.path.is_dir():
            for p in self.path.iterdir():
                m = _STATE_RE.match(p.name)
                if m:
                    states.append((int(m.group(1)), p, m.group(2)))
        for i, p, d in sorted(states, reverse=True):
            try:
                return i, _read_npz(p, d)
            except CacheCorruption:
                continue
        return None

    # ------------------------------------------------------------------------- writing
    def start(self, info: Mapping[str, Any]) -> None:
        """Create the entry folder and its info.json (kept if it exists: a resumed entry)."""
        if self._on_create is not None:
            self._on_create(self.path)
        self.path.mkdir(parents=True, exist_ok=True)
        p = self.path / _INFO
        if not p.exists():
            body = json.loads(json.dumps(
                {"stage": self.stage, "key": self.key, "created": time.time(), **info},
                default=str))
            body["checksum"] = _json_checksum(body)
            atomic_write_bytes(p, (json.dumps(body, indent=1) + "\n").encode())

    def write_chunk(self, index: int, arrays: Mapping[str, np.ndarray]) -> str:
        """Write chunk ``index`` atomically; returns its file name."""
        data = npz_bytes(arrays)
        name = f"chunk-{index:05d}.{digest_bytes(data)}.npz"
        for i, p, _d in self.chunk_files():  # a recomputed chunk replaces a damaged one
            if i == index and p.name != name:
                p.unlink(missing_ok=True)
        atomic_write_bytes(self.path / name, data)
        return name

    def write_state(self, index: int, arrays: Mapping[str, np.ndarray]) -> None:
        """Snapshot a stateful stage after chunk ``index``; older snapshots are removed."""
        data = npz_bytes(arrays)
        name = f"state-{index:05d}.{digest_bytes(data)}.npz"
        atomic_write_bytes(self.path / name, data)
        for p in self.path.iterdir():
            if _STATE_RE.match(p.name) and p.name != name:
                p.unlink(missing_ok=True)

    def truncate(self, count: int) -> None:
        """Drop chunks from index ``count`` on (and snapshots past them, and the manifest)."""
        (self.path / _MANIFEST).unlink(missing_ok=True)
        self._manifest = None
        for i, p, _d in self.chunk_files():
            if i >= count:
                p.unlink(missing_ok=True)
        if self.path.is_dir():
            for p in self.path.iterdir():
                m = _STATE_RE.match(p.name)
                if m and int(m.group(1)) >= count:
                    p.unlink(missing_ok=True)

    def finish(self, chunks: list[str], items: int, summary: Mapping[str, Any]) -> None:
        """Mark the entry complete: write the manifest, remove state snapshots."""
        body = {
            "stage": self.stage,
            "key": self.key,
            "items": int(items),
            "chunks": list(chunks),
            "summary": dict(summary),
            "finished": time.time(),
        }
        body["checksum"] = _json_checksum(body)
        atomic_write_bytes(self.path / _MANIFEST, (json.dumps(body, indent=1) + "\n").encode())
        self._manifest = None
        for p in self.path.iterdir():
            if _STATE_RE.match(p.name):
                p.unlink(missing_ok=True)

    def clear(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)
        self._manifest = None

    def remove_own_files(self) -> int:
        """Remove the cache's files of this entry (symbolic links as links) and then the folder
        if nothing else is in it; returns the bytes removed. Anything else is left."""
        size = 0
        try:
            items = list(os.scandir(self.path))
        except OSError:
            return 0
        for e in items:
            if _is_cache_file(e.name) and (e.is_file(follow_symlinks=False)
                                           or e.is_symlink()):
                try:
                    size += e.stat(follow_symlinks=False).st_size
                    os.unlink(e.path)
                except FileNotFoundError:
                    pass
        with contextlib.suppress(OSError):  # not empty: something the cache did not make
            self.path.rmdir()
        self._manifest = None
        return size

    def info(self) -> EntryInfo:
        meta = self.info_json()
        files = ([p for p in self.path.iterdir() if p.is_file() and not p.is_symlink()]
                 if self.path.is_dir() else [])
        m = self.manifest
        created = meta.get("created")
        if not isinstance(created, int | float):
            created = min((p.stat().st_mtime for p in files), default=time.time())
        return EntryInfo(
            stage=self.stage,
            key=self.key,
            log=str(meta.get("log", "?")),
            complete=m is not None,
            items=int(m["items"]) if m else 0,
            chunks=len(self.chunk_files()),
            size_bytes=sum(p.stat().st_size for p in files),
            created=float(created),
            path=self.path,
            log_s=float(log_s) if isinstance(log_s := meta.get("log_s"), int | float) else None,
        )


class StageCache:
    """A folder of stage entries. ``root=None`` makes a throwaway cache in a temporary folder
    (``--no-cache``): the same code path, nothing kept after :meth:`close`."""

    def __init__(self, root: str | os.PathLike | None) -> None:
        self.ephemeral = root is None
        self.root = Path(tempfile.mkdtemp(prefix="trailmap-nocache-")) if root is None else Path(
            root
        )
        self._created: list[Path] = []  # what this process created: see discard_created
        self._lock_fd: int | None = None  # <root>/.lock, held shared while this cache is used
        # a throwaway cache goes at close, or when the object is collected / the process exits
        self._cleanup = (weakref.finalize(self, shutil.rmtree, self.root, ignore_errors=True)
                         if self.ephemeral else None)

    @staticmethod
    def default_root(output: str | os.PathLike | None = None) -> Path:
        """``$TRAILMAP_CACHE_DIR`` if set, else ``.trailmap-cache/`` beside ``output`` (the
        command's output path), else in the current folder."""
        env = os.environ.get(CACHE_ENV)
        if env:
            return Path(env)
        base = Path(output).resolve().parent if output is not None else Path.cwd()
        return base / CACHE_DIR_NAME

    def entry(self, stage: str, key: str) -> CacheEntry:
        self._hold(create=False)
        return CacheEntry(self.root / stage / key, stage, key, self._creating)

    def _creating(self, path: Path) -> None:
        """An entry folder is about to be created: remember it, hold the lock."""
        self._track(path)
        self._hold(create=True)

    def memo_path(self, name: str) -> Path:
        """``logs/<name>`` under the root: a memo of a log (its digests, its trajectory), read
        and written with :func:`read_memo` / :func:`write_memo`."""
        self._hold(create=False)
        path = self.root / "logs" / name
        self._track(path)
        return path

    def _hold(self, create: bool) -> None:
        """Hold ``<root>/.lock`` shared from now on (``prune`` waits for no build), creating
        it (and the root) only with ``create``: a run that writes nothing leaves no trace."""
        if self._lock_fd is not None or self.ephemeral:
            return
        import fcntl

        flags = os.O_RDWR | os.O_NOFOLLOW
        try:
            if create:
                self._track(self.root / _LOCK)
                self.root.mkdir(parents=True, exist_ok=True)
                flags |= os.O_CREAT
            fd = os.open(self.root / _LOCK, flags, 0o644)
        except OSError:
            return  # absent (nothing written yet), or the writes that follow say what is wrong
        fcntl.flock(fd, fcntl.LOCK_SH)
        self._lock_fd = fd

    @contextlib.contextmanager
    def exclusive(self) -> Iterator[None]:
        """Hold ``<root>/.lock`` exclusively (InputError at once when a build holds it)."""
        import fcntl

        fd = os.open(self.root / _LOCK, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                    raise
                raise InputError(f"{self.root}: a trailmap build is using this cache (prune "
                                 "when it has finished)") from None
            yield
        finally:
            os.close(fd)

    @contextlib.contextmanager
    def writing(self, stage: str, key: str,
                on_wait: Callable[[], None] | None = None) -> Iterator[None]:
        """Hold the writer lock of the entry ``stage``/``key`` (see the module docstring),
        waiting for the process that holds it; ``on_wait`` is called first when one does. A
        throwaway cache is this process's own: no lock."""
        if self.ephemeral:
            yield
            return
        import fcntl

        self._hold(create=True)
        folder = self.root / _LOCKS
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / f"{stage}.{key}.lock", os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW,
                     0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                if on_wait is not None:
                    on_wait()
                fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)

    def _track(self, path: Path) -> None:
        """Remember the outermost missing folder or file on the way to ``path`` (about to be
        created)."""
        new = None
        while not path.exists() and path != path.parent:
            new, path = path, path.parent
        if new is not None and new not in self._created:
            self._created.append(new)

    def discard_created(self) -> None:
        """Remove every entry, memo and folder this cache object created: the run that made
        them read a damaged log, so nothing in them can be reused (a repaired or ``--recover``
        read of it has other digests). Entries that existed before are left as they are."""
        for path in reversed(self._created):
            if path.name == _LOCK:
                continue
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
                for memo in memo_versions(path):
                    memo.unlink(missing_ok=True)
        self._created = [p for p in self._created if p.name == _LOCK]

    @staticmethod
    def _dirs(folder: Path, name_re: re.Pattern) -> list[Path]:
        """The real sub-folders of ``folder`` (symbolic links never followed) named by
        ``name_re``."""
        try:
            found = [Path(e.path) for e in os.scandir(folder)
                     if name_re.match(e.name) and e.is_dir(follow_symlinks=False)]
        except OSError:
            return []
        return sorted(found)

    def entries(self) -> list[CacheEntry]:
        """The entries the cache made (:meth:`CacheEntry.is_own`), by stage and key."""
        if self.root.is_symlink() or not self.root.is_dir():
            return []
        out = []
        for stage_dir in self._dirs(self.root, _STAGE_RE):
            for d in self._dirs(stage_dir, _KEY_RE):
                e = CacheEntry(d, stage_dir.name, d.name)
                if e.is_own():
                    out.append(e)
        return out

    def holds_log(self, stage: str, log_name: str) -> bool:
        """Whether a complete entry of ``stage`` was written for a log of this display name
        (a hint for what to prepare: a run reads the entry of its key)."""
        if self.ephemeral or self.root.is_symlink():
            return False
        for d in self._dirs(self.root / stage, _KEY_RE):
            entry = CacheEntry(d, stage, d.name)
            if entry.info_json().get("log") == log_name and entry.complete:
                return True
        return False

    def memos(self) -> list[Path]:
        """The memo files under ``logs/`` (regular files named like a memo)."""
        folder = self.root / "logs"
        if folder.is_symlink() or not folder.is_dir():
            return []
        return sorted(Path(e.path) for e in os.scandir(folder)
                      if _MEMO_RE.match(e.name) and e.is_file(follow_symlinks=False))

    def prune(
        self, *, older_than_s: float | None = None, stage: str | None = None,
        incomplete_only: bool = False,
    ) -> tuple[int, int]:
        """Remove the entries that match every given filter (and, with no stage or
        incomplete filter, the memos older than ``older_than_s``); returns (entries, bytes).
        Only what the cache made is removed (see the module docstring); InputError while a
        build uses the cache."""
        if older_than_s is not None and not (math.isfinite(older_than_s) and older_than_s >= 0):
            raise InputError(f"older than {older_than_s} s: give a finite age, 0 or more")
        n = size = 0
        if not self.entries() and not self.memos():
            return n, size  # nothing of the cache's here: not even a lock file is made
        with self.exclusive():
            for e in self.entries():
                info = e.info()
                if stage is not None and info.stage != stage:
                    continue
                if older_than_s is not None and info.age_s < older_than_s:
                    continue
                if incomplete_only and info.complete:
                    continue
                size += e.remove_own_files()
                (self.root / _LOCKS / f"{info.stage}.{info.key}.lock").unlink(missing_ok=True)
                n += 1
            if stage is None and not incomplete_only:
                now = time.time()
                for p in self.memos():
                    st = p.stat()
                    if older_than_s is None or now - st.st_mtime >= older_than_s:
                        p.unlink(missing_ok=True)
                        size += st.st_size
            for folder in [*self._dirs(self.root, _STAGE_RE)]:  # locks/ too, when empty
                with contextlib.suppress(OSError):  # only an empty one
                    folder.rmdir()
        return n, size

    def __enter__(self) -> StageCache:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        """Close; after a damaged log's run, first discard what it created (nothing computed
        from a damaged log is kept, :meth:`discard_created`)."""
        if isinstance(exc, DamagedLogError):
            self.discard_created()
        self.close()

    def close(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None
        if self._cleanup is not None:
            self._cleanup()
