"""Atomic file writes: a temporary file next to the target, then ``os.replace``, so a reader
never sees a half-written file and an interrupted run leaves the old one (or none)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["atomic_write_bytes", "write_json"]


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
