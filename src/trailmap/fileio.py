"""Atomic file writes: a temporary file next to the target, then ``os.replace``, so a reader
never sees a half-written file and an interrupted run leaves the old one (or none)."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from trailmap.errors import InputError

__all__ = [
    "atomic_write_bytes",
    "check_output",
    "strict_json",
    "swap_folder_into_place",
    "write_json",
]


def check_output(
    path: str | os.PathLike,
    kind: str,
    *,
    folder: bool,
    same_kind: Callable[[Path], bool],
    overwrite: bool = False,
    option: str = "--out",
) -> Path:
    """Check an output path before any work starts; InputError (one line) when it may not be
    written. A command never deletes or replaces what it did not make: an existing path is
    replaced only when it is a trailmap ``kind`` output (``same_kind(path)``; an empty folder
    always may be filled) and ``overwrite`` is set. The nearest existing parent must be a
    writable folder. Returns the path."""
    path = Path(path)
    if path.exists() or path.is_symlink():
        if path.is_symlink():
            raise InputError(f"{path}: is a symbolic link; give the real path with {option}")
        if folder and not path.is_dir():
            raise InputError(f"{path}: exists and is a file, not a {kind} folder "
                             f"(choose another {option})")
        if not folder and path.is_dir():
            raise InputError(f"{path}: exists and is a folder, not a {kind} "
                             f"(choose another {option})")
        empty = folder and not any(path.iterdir())
        if not empty:
            if not same_kind(path):
                raise InputError(f"{path}: exists and is not a trailmap {kind}; trailmap "
                                 f"replaces only its own outputs (choose another {option})")
            if not overwrite:
                raise InputError(f"{path}: exists (pass --overwrite to replace this {kind}, "
                                 f"or choose another {option})")
    probe = path.parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"{path}: {probe} is a file, not a folder (choose another {option})")
    if not _can_create_in(probe):
        raise InputError(f"{path}: {probe} is not writable (choose another {option})")
    return path


def _can_create_in(folder: Path) -> bool:
    """Whether a file can be created in ``folder`` (tried: permission bits say nothing to root,
    nor about read-only or special file systems)."""
    import tempfile

    try:
        with tempfile.TemporaryFile(dir=folder, prefix=".trailmap-probe-"):
            return True
    except OSError:
        return False


def strict_json(value: Any) -> Any:
    """``value`` as strict-JSON-ready data: every non-finite float becomes None (JSON has no
    NaN or Infinity), numpy scalars and arrays become Python numbers and lists, tuples lists."""
    if isinstance(value, dict):
        return {str(k): strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, str | bytes):  # numpy
        return strict_json(value.tolist())
    if isinstance(value, bool) or value is None or isinstance(value, int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (the folder must exist); returns the path. On a
    failure nothing is left behind, and an OSError without a file name (a full disk) gets
    ``path``'s."""
    target = Path(path)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.partial")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, target)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.filename is None:
            raise OSError(exc.errno, exc.strerror, str(target)) from None
        raise
    return target


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Write ``data`` as strict JSON (:func:`strict_json`: null for NaN/Infinity; indent 1, a
    final newline) to ``path`` atomically; returns the path."""
    text = json.dumps(strict_json(data), indent=1, allow_nan=False) + "\n"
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
