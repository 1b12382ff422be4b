"""Memos of a log under the cache root (``<root>/logs/``: its topic digests, its trajectory):
one file per value, ``<stem>.<digest>.<suffix>``, the digest (first 64 bits of SHA-256) of its
bytes in its name. A version that does not match its name is removed and the value recomputed;
a memo is an optimisation only, so one that cannot be written is left out."""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import re
import stat
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from trailmap.fileio import atomic_write_bytes

__all__ = [
    "digest_bytes",
    "load_npz_memo",
    "memo_versions",
    "npz_bytes",
    "read_memo",
    "save_npz_memo",
    "write_memo",
]


def digest_bytes(data: bytes, size: int = 8) -> str:
    """Hex digest of ``data`` (the first ``size`` bytes of its SHA-256: the hash that CPUs
    accelerate, 2-3x BLAKE2b's speed here on the cache's gigabytes per minute of log)."""
    return hashlib.sha256(data).hexdigest()[:2 * size]


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """``arrays`` as the bytes of an uncompressed ``.npz`` file."""
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    return buf.getvalue()


def _memo_name(path: Path, digest: str) -> Path:
    return path.with_name(f"{path.stem}.{digest}{path.suffix}")


def memo_versions(path: Path) -> list[Path]:
    """The digest-named files of memo ``path`` (``<stem>.<digest>.<suffix>``) present."""
    pattern = re.compile(re.escape(path.stem) + r"\.([0-9a-f]{16})" + re.escape(path.suffix) + "$")
    try:
        return [path.with_name(e.name) for e in os.scandir(path.parent) if pattern.match(e.name)]
    except OSError:
        return []


def write_memo(path: str | os.PathLike, data: bytes) -> Path | None:
    """Store ``data`` as memo ``path`` (written ``<stem>.<digest>.<suffix>``, atomically; other
    versions removed); returns the file, or None when it could not be written (a memo is an
    optimisation only)."""
    path = Path(path)
    target = _memo_name(path, digest_bytes(data))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(target, data)
    except OSError:
        return None
    for old in memo_versions(path):
        if old != target:
            old.unlink(missing_ok=True)
    return target


def read_memo(path: str | os.PathLike) -> bytes | None:
    """The bytes of memo ``path`` when a version of it verifies; a damaged one is removed (so
    the caller recomputes and rewrites it). None when there is none."""
    path = Path(path)
    for p in memo_versions(path):
        digest = p.name[len(path.stem) + 1:-len(path.suffix) or None][:16]
        try:
            if stat.S_ISREG(os.lstat(p).st_mode):
                data = p.read_bytes()
                if digest_bytes(data) == digest:
                    return data
        except OSError:
            continue
        with contextlib.suppress(OSError):
            p.unlink()
    return None


def save_npz_memo(path: str | os.PathLike, arrays: Mapping[str, np.ndarray]) -> Path | None:
    """:func:`write_memo` of ``arrays`` as an ``.npz``."""
    return write_memo(path, npz_bytes(arrays))


def load_npz_memo(path: str | os.PathLike) -> dict[str, np.ndarray] | None:
    """The arrays of a verified ``.npz`` memo (None when absent, damaged or unparsable)."""
    data = read_memo(path)
    if data is None:
        return None
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception:  # a verified file that numpy cannot read: recomputed
        return None
