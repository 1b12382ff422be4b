"""Atomic file writes: a temporary file next to the target, then ``os.replace``, so a reader
never sees a half-written file and an interrupted run leaves the old one (or none).

Command outputs (:func:`check_output` at the start, :func:`place_output` at the end) land
only where nothing else appeared: the check remembers what was at the output path (nothing, or
the files it may replace), and the final move is an atomic rename that fails when anything
appeared since (``renameat2`` with ``RENAME_NOREPLACE``), or an atomic exchange whose displaced
side is verified to be what the check saw (and exchanged back when it is not). Either way the
new output is then kept beside the target (``NAME.new``, ``STEM.new.SUFFIX``) and the command
says so; what appeared is left as it is. :func:`check_not_input` refuses an output that is (or
holds, or lies inside) one of the command's inputs.
"""

from __future__ import annotations

import json
import math
import os
import stat
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from trailmap.errors import InputError

__all__ = [
    "atomic_write_bytes",
    "check_not_input",
    "check_output",
    "forget_checks",
    "place_output",
    "strict_json",
    "swap_folder_into_place",
    "write_json",
]

_STAGING_EXTRA = 24
"""Bytes a staging or temporary name adds to an output's name (``.NAME.XXXXXXXX.partial``)."""

_ABSENT = ("absent",)
_seen: dict[str, tuple] = {}  # output path -> what check_output saw there (see place_output)


def _key(path: Path) -> str:
    return os.path.abspath(path)


def _state(path: Path) -> tuple:
    """What is at ``path``, to tell later whether anything changed: nothing, or the file
    (device, inode, size, mtime), or the folder and every entry below it (symbolic links not
    followed)."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return _ABSENT
    if not stat.S_ISDIR(st.st_mode):
        return ("file", st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
    below = []
    for root, dirs, files in os.walk(path):
        for name in dirs + files:
            p = os.path.join(root, name)
            try:
                s = os.lstat(p)
            except FileNotFoundError:
                continue
            below.append((os.path.relpath(p, path), s.st_ino, s.st_size, s.st_mtime_ns))
    return ("folder", st.st_dev, st.st_ino, tuple(sorted(below)))


def forget_checks(path: str | os.PathLike | None = None) -> None:
    """Forget what :func:`check_output` saw at ``path`` (its output was abandoned), or
    everywhere (None: a new command starts)."""
    if path is None:
        _seen.clear()
    else:
        _seen.pop(_key(Path(path)), None)


def _changed_since_check(path: Path, option: str) -> None:
    """InputError when ``path`` is not what an earlier check of this command saw."""
    seen = _seen.get(_key(path))
    if seen is not None and _state(path) != seen:
        _seen.pop(_key(path), None)
        raise InputError(f"{path}: changed since this command started (something else "
                         f"appeared there; it was left as it is; choose another {option} or "
                         "run again)")


def check_not_input(outputs: Iterable[str | os.PathLike | None],
                    inputs: Iterable[str | os.PathLike | None], option: str = "--out") -> None:
    """InputError when an output path is an input path (the same file, by resolved path or
    inode), lies inside an input folder, or is a folder holding an input: an output never
    replaces or changes what the command reads."""
    ins = []
    for p in inputs:
        if p is None:
            continue
        p = Path(p)
        try:
            st = os.stat(p)
        except OSError:
            st = None
        ins.append((p, Path(os.path.realpath(p)), st))
    for o in outputs:
        if o is None:
            continue
        o = Path(o)
        real = Path(os.path.realpath(o))
        try:
            ost = os.stat(o)
        except OSError:
            ost = None
        for p, preal, st in ins:
            same = real == preal or (ost is not None and st is not None
                                     and (ost.st_dev, ost.st_ino) == (st.st_dev, st.st_ino))
            if same:
                raise InputError(f"{o}: is the input {p}; an output never replaces what the "
                                 f"command reads (choose another {option})")
            if preal.is_relative_to(real):
                raise InputError(f"{o}: holds the input {p}; an output never replaces what the "
                                 f"command reads (choose another {option})")
            if st is not None and stat.S_ISDIR(st.st_mode) and real.is_relative_to(preal):
                raise InputError(f"{o}: lies inside the input folder {p}; an output never "
                                 f"changes what the command reads (choose another {option})")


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
    writable folder, and the name short enough for its staging name. What is at the path is
    remembered for :func:`place_output`; a second check in the same command refuses a path
    that changed since the first. Returns the path."""
    path = Path(path)
    _changed_since_check(path, option)
    if path.exists() or path.is_symlink():
        if path.is_symlink():
            raise InputError(f"{path}: is a symbolic link; give the real path with {option}")
        if folder and not path.is_dir():
            what = kind if kind.endswith("folder") else f"{kind} folder"
            raise InputError(f"{path}: exists and is a file, not a {what} "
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
    try:
        name_max = os.pathconf(probe, "PC_NAME_MAX")
        path_max = os.pathconf(probe, "PC_PATH_MAX")
    except (OSError, ValueError):
        name_max, path_max = 255, 4096
    if len(os.fsencode(path.name)) + _STAGING_EXTRA > name_max:
        raise InputError(f"{path}: the name is too long (at most "
                         f"{name_max - _STAGING_EXTRA} bytes here; choose a shorter {option})")
    if len(os.fsencode(os.path.abspath(path))) + _STAGING_EXTRA >= path_max:
        raise InputError(f"{path}: the path is too long (choose a shorter {option})")
    _seen.setdefault(_key(path), _state(path))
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


def _rename_noreplace(src: Path, dst: Path) -> bool:
    """Rename ``src`` to ``dst`` in one step unless ``dst`` exists (False then): Linux
    renameat2 RENAME_NOREPLACE, else a hard link (files) or a checked rename (folders)."""
    import ctypes
    import errno

    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        fn = None
    if fn is not None:
        at_fdcwd, rename_noreplace = -100, 1
        if fn(at_fdcwd, os.fsencode(src), at_fdcwd, os.fsencode(dst), rename_noreplace) == 0:
            return True
        err = ctypes.get_errno()
        if err == errno.EEXIST:
            return False
        if err not in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
            raise OSError(err, os.strerror(err), str(dst))
    if src.is_dir():
        if os.path.lexists(dst):
            return False
        os.rename(src, dst)
        return True
    try:
        os.link(src, dst)
    except FileExistsError:
        return False
    os.unlink(src)
    return True


def _remove(path: Path) -> None:
    import shutil

    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _keep_beside(staged: Path, target: Path, kind: str) -> InputError:
    """Move ``staged`` to a free sibling of ``target`` (``NAME.new``, ``NAME.new2``, … before
    a file's suffix) and return the error that says where it is."""
    stem, suffix = (target.name, "") if staged.is_dir() else (target.stem, target.suffix)
    for n in range(1, 1000):
        kept = target.with_name(f"{stem}.new{n if n > 1 else ''}{suffix}")
        if _rename_noreplace(staged, kept):
            return InputError(f"{target}: something else appeared there while this command ran "
                              f"and was left as it is; the new {kind} is {kept} (move it "
                              "into place yourself)")
    return InputError(f"{target}: something else appeared there while this command ran; the "
                      f"new {kind} is at {staged}")


def place_output(staged: str | os.PathLike, target: str | os.PathLike,
                 kind: str = "output") -> Path:
    """Move the finished ``staged`` file or folder to ``target`` (a sibling) in one step,
    replacing what :func:`check_output` saw there (nothing, when it did not check: what is
    there now). When anything else is at ``target`` by then, it is left as it is, the new
    output is kept beside it and an InputError says where. An atomic exchange where the system
    has one, so a reader (or an interruption) sees the old output or the new one; the old one
    is removed afterwards. Returns ``target``."""
    staged, target = Path(staged), Path(target)
    seen = _seen.pop(_key(target), None)
    if seen is None:
        seen = _state(target)
    if seen == _ABSENT:
        if not _rename_noreplace(staged, target):
            raise _keep_beside(staged, target, kind)
        return target
    if _state(target) != seen:
        raise _keep_beside(staged, target, kind)
    if _exchange(staged, target):
        if _state(staged) != seen:  # changed in the instant before the exchange: undo it
            _exchange(staged, target)
            raise _keep_beside(staged, target, kind)
        _remove(staged)  # now holds the old output
        return target
    import tempfile

    old = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".old", dir=target.parent))
    old.rmdir()
    os.rename(target, old)
    if _state(old) != seen:  # changed in the instant before the rename: put it back
        if not _rename_noreplace(old, target):
            raise InputError(f"{target}: something else appeared there while this command "
                             f"ran; what was there is now {old}, the new {kind} {staged}")
        raise _keep_beside(staged, target, kind)
    try:
        os.rename(staged, target)
    except BaseException:
        os.rename(old, target)
        raise
    _remove(old)
    return target


def swap_folder_into_place(staged: str | os.PathLike, target: str | os.PathLike,
                           kind: str = "folder") -> None:
    """Move the finished folder ``staged`` to ``target``: :func:`place_output`."""
    place_output(staged, target, kind)
