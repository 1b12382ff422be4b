"""Atomic file writes: a temporary file next to the target, then ``os.replace``, so a reader
never sees a half-written file and an interrupted run leaves the old one (or none)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["atomic_write_bytes", "swap_folder_into_place", "write_json"]


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (the folder must exist); returns the path."""
    target = Path(path)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, target)
    return target


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Write ``data`` as JSON (indent 1, a final newline; numpy scalars and other numbers as
    floats) to ``path`` atomically; returns the path."""
    text = json.dumps(data, indent=1, default=float) + "\n"
    return atomic_write_bytes(path, text.encode("utf-8"))


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one atomic step (Linux renameat2 RENAME_EXCHANGE); False when the
    system cannot (then the caller falls back to two renames)."""
    import ctypes

    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    return fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


def swap_folder_into_place(staged: str | os.PathLike, target: str | os.PathLike) -> None:
    """Move the finished folder ``staged`` to ``target`` (a sibling), replacing an existing
    ``target`` folder: with an atomic exchange where the system has one, so a reader (or an
    interruption) sees the old folder or the new one, never neither; the old one is removed
    afterwards."""
    import shutil
    import tempfile

    staged, target = Path(staged), Path(target)
    if not target.exists():
        os.rename(staged, target)
        return
    if _exchange(staged, target):
        shutil.rmtree(staged, ignore_errors=True)  # now holds the old folder
        return
    old = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".old", dir=target.parent))
    old.rmdir()
    os.rename(target, old)
    try:
        os.rename(staged, target)
    except BaseException:
        os.rename(old, target)
        raise
    shutil.rmtree(old, ignore_errors=True)
