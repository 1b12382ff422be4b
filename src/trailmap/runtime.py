"""Process-level tuning for the numpy-heavy stages.

The stages allocate many large temporary arrays per scan or frame (several MB each). glibc
serves those with fresh ``mmap`` pages by default, so every scan pays for page faults on memory
it just freed. Raising the mmap and trim thresholds makes such blocks come back from the heap
instead (about 1 ms per HDL-32E scan of terrain analysis, measured with bench/bench_terrain.py).
"""

from __future__ import annotations

import ctypes
import ctypes.util

_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's largest allowed value on 64-bit
_TRIM_THRESHOLD = 512 * 1024 * 1024
_tuned = False


def tune_allocator() -> bool:
    """Keep large freed blocks in the heap for reuse (glibc only; a no-op elsewhere)."""
    global _tuned
    if _tuned:
        return True
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    ok = bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD))
    ok &= bool(mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD))
    ok &= bool(mallopt(_M_TOP_PAD, 64 * 1024 * 1024))
    _tuned = ok
    return ok


def die_with_parent() -> bool:
    """Make this (worker) process end when its parent does, even when the parent is killed
    with SIGKILL and cannot stop it (Linux ``prctl(PR_SET_PDEATHSIG, SIGKILL)``; a no-op
    elsewhere). Returns whether it was set."""
    import signal

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) == 0  # PR_SET_PDEATHSIG = 1
    except (AttributeError, OSError):
        return False
