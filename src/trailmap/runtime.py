"""Process-level tuning for the numpy-heavy stages, and a stage run in a process of its own.

The stages allocate many large temporary arrays per scan or frame (several MB each). glibc
serves those with fresh ``mmap`` pages by default, so every scan pays for page faults on memory
it just freed. Raising the mmap and trim thresholds makes such blocks come back from the heap
instead (about 1 ms per HDL-32E scan of terrain analysis, measured with bench/bench_terrain.py).
As each heap keeps what was freed in it, a process's threads share at most two heaps (glibc
would give each busy thread one of its own).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
from collections.abc import Callable, Iterator
from typing import Any

from trailmap.errors import TrailmapError

_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
_MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's largest allowed value on 64-bit
_TRIM_THRESHOLD = 512 * 1024 * 1024
_ARENA_MAX = 2  # heaps shared by the threads: each keeps the blocks freed in it
_tuned = False


@functools.cache
def _libc_function(name: str) -> Callable[..., int] | None:
    """The C library's function ``name`` (None where there is no such C library or function)."""
    lib = ctypes.util.find_library("c")
    if not lib:
        return None
    try:
        return getattr(ctypes.CDLL(lib), name)
    except (OSError, AttributeError):
        return None


def tune_allocator() -> bool:
    """Keep large freed blocks in the heap for reuse, in at most two heaps for all threads
    (glibc only; a no-op elsewhere). Call before the threads start."""
    global _tuned
    if _tuned:
        return True
    mallopt = _libc_function("mallopt")
    if mallopt is None:
        return False
    ok = bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD))
    ok &= bool(mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD))
    ok &= bool(mallopt(_M_TOP_PAD, 64 * 1024 * 1024))
    ok &= bool(mallopt(_M_ARENA_MAX, _ARENA_MAX))
    _tuned = ok
    return ok


def release_free_memory() -> bool:
    """Give the heap's free pages back to the system (glibc's ``malloc_trim``; a no-op
    elsewhere). For the end of a phase: what :func:`tune_allocator` keeps for reuse would
    otherwise stay resident while the next phase allocates memory of its own."""
    trim = _libc_function("malloc_trim")
    if trim is None:
        return False
    trim(0)
    return True


def name_thread(name: str) -> bool:
    """Name the calling thread for the system, as ``top -H``, ``ps -L`` and
    /proc/PID/task/TID/comm show it (Linux ``prctl(PR_SET_NAME)``; a no-op elsewhere):
    ``name`` without the ``trailmap-`` of the Python thread names, cut to the 15 bytes the
    system keeps. Named at the start of each of the pipeline's threads and stage processes
    (there the process's own name). Returns whether it was set."""
    import sys

    prctl = _libc_function("prctl") if sys.platform.startswith("linux") else None
    if prctl is None:
        return False
    short = name.removeprefix("trailmap-").encode()[:15]
    return prctl(15, ctypes.c_char_p(short), 0, 0, 0) == 0  # PR_SET_NAME = 15


_DEFERRED_SIGNALS = ("SIGINT", "SIGTERM")
_deferral = {"depth": 0, "pending": [], "previous": {}}


def _record_signal(signum: int, frame: Any) -> None:
    _deferral["pending"].append(signum)


@contextlib.contextmanager
def signals_deferred(names: tuple[str, ...] = _DEFERRED_SIGNALS) -> Iterator[None]:
    """The signals ``names`` (Ctrl-C and SIGTERM) held back while the block runs: one that
    arrives meanwhile goes to the handler that was in place once the block is done (or
    failed). Unlike a blocked signal mask this also holds back a signal that another thread of
    the process received. Nests (the outermost block's ``names`` apply); a no-op outside the
    main thread (handlers run there only)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _deferral["depth"] == 0:
        _deferral["previous"] = {
            sig: signal.signal(sig, _record_signal)
            for sig in (getattr(signal, name) for name in names)}
    _deferral["depth"] += 1
    try:
        yield
    finally:
        _deferral["depth"] -= 1
        if _deferral["depth"] == 0:
            _deliver_deferred()


def _deferring(call: Callable) -> Callable:
    """``call`` run with :func:`signals_deferred`."""

    @functools.wraps(call)
    def deferred(*args: Any, **kwargs: Any) -> Any:
        with signals_deferred():
            return call(*args, **kwargs)

    return deferred


def _deliver_deferred() -> None:
    """Put the handlers back and hand them the signals that came meanwhile."""
    import os
    import signal

    previous, pending = _deferral["previous"], _deferral["pending"]
    _deferral["previous"], _deferral["pending"] = {}, []
    for sig, handler in previous.items():
        signal.signal(sig, handler)
    for sig in dict.fromkeys(pending):
        handler = previous.get(sig)
        if callable(handler):
            handler(sig, None)
        elif handler == signal.SIG_DFL:
            os.kill(os.getpid(), sig)


def defer_signals_in_native_imports() -> None:
    """Let every extension module (Open3D, torch, scipy ...) finish its initialisation before a
    Ctrl-C or SIGTERM is acted on. An interrupt raised inside an extension's init leaves that
    library half set up: Open3D then counts its unreleased allocations as leaks when the process
    exits and ends it with exit code 1, whatever code the program exited with. Idempotent; the
    signal arrives as usual right after the import step that was running."""
    from importlib.machinery import ExtensionFileLoader

    if getattr(ExtensionFileLoader, "_trailmap_deferring", False):
        return
    ExtensionFileLoader.create_module = _deferring(ExtensionFileLoader.create_module)
    ExtensionFileLoader.exec_module = _deferring(ExtensionFileLoader.exec_module)
    ExtensionFileLoader._trailmap_deferring = True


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


class WorkerError(TrailmapError):
    """A :class:`StageProcess` whose process ended before answering (killed, out of memory)
    or did not answer in time: one line from the CLI, and a rerun continues from the cache."""

    exit_code = 1


START_TIMEOUT_S = 300.0
"""Seconds a stage's process may take to import and build its stage; a child not ready by
then is ended and the stage built in the calling process instead."""
CALL_TIMEOUT_S = 900.0
"""Seconds one call may go unanswered (a terrain scan takes tens of ms, a registration step
well under a second) before the child is taken as stuck: its threads' stacks are printed to
stderr, it is ended and the call raises :class:`WorkerError`."""


def peak_rss_kb() -> int:
    """This process's peak resident set (KiB) since it started its program: Linux's VmHWM.

    ``getrusage``'s ``ru_maxrss`` keeps, across ``exec``, the peak of the process it was forked
    from (a stage process started by a build would report the build's memory as its own); it
    is the answer only where ``/proc/self/status`` has no VmHWM line."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


class _NoAnswer(Exception):
    """The child did not answer in time (not an OSError, unlike the builtin TimeoutError)."""


class StageProcess:
    """A stateful stage object (``factory(*args)``, with ``process``, ``state`` and ``restore``)
    living in a process of its own, called from one thread of the pipeline.

    The calls are synchronous: the calling thread waits on the pipe without the GIL while the
    child computes, so a stage whose libraries hold the GIL (Open3D's normal estimation and
    voxel grids do) no longer stalls the pipeline's other threads. The child is a fresh
    interpreter (``python -c``, not ``multiprocessing``'s spawn, which would import the
    caller's ``__main__`` again), ignores Ctrl-C (the parent stops it) and dies with the
    parent. Arguments and results travel pickled between the two processes of one run
    (nothing is stored). An exception in the child is raised in the caller (as a RuntimeError
    naming it when it cannot be pickled). When the child cannot build the stage, it is built and
    run here instead, with the same results (``in_child`` then False). ``cpu_seconds``: the
    child's CPU time in its calls; ``peak_rss_kb``: its peak resident memory (after close).
    """

    def __init__(self, name: str = "trailmap-worker", preload: tuple[str, ...] = (), *,
                 start_timeout_s: float = START_TIMEOUT_S,
                 call_timeout_s: float = CALL_TIMEOUT_S) -> None:
        """Start the child, importing the ``preload`` modules while the caller goes on; the
        stage is built by :meth:`build`. No wait on the child is unbounded: a child that
        exits is noticed within a second, one that takes longer than the timeouts (seconds)
        is ended (see :data:`START_TIMEOUT_S`, :data:`CALL_TIMEOUT_S`)."""
        import os
        import socket
        import struct
        import subprocess
        import sys
        from multiprocessing.connection import Connection

        self.name = name
        self.start_timeout_s, self.call_timeout_s = start_timeout_s, call_timeout_s
        self.fallback_reason: str | None = None  # why the stage runs here, if it does
        self.cpu_seconds = 0.0
        self.peak_rss_kb = 0  # the child's, read when it is closed
        self._factory: Any = None
        self._args: tuple = ()
        self._local: Any = None
        self._ready: bool | None = None
        ours, theirs = socket.socketpair()
        # a send that a stuck child never reads fails after the call timeout (OSError)
        seconds = max(1, int(call_timeout_s))
        ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, struct.pack("ll", seconds, 0))
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        with theirs:
            self._process = subprocess.Popen(
                [sys.executable, "-c", "from trailmap.runtime import _serve; "
                 f"_serve({theirs.fileno()}, {tuple(preload)!r}, {name!r})"],
                pass_fds=(theirs.fileno(),), env=env, stdin=subprocess.DEVNULL)
        self._conn = Connection(ours.detach())

    def build(self, factory: Callable[..., Any], *args: Any) -> StageProcess:
        """Build the stage in the child as ``factory(*args)`` (both pickled); returns self."""
        self._factory, self._args = factory, args
        try:
            self._conn.send((factory, args))
        except OSError:
            pass  # the child is gone: in_child builds the stage here
        return self

    def _receive(self, timeout: float) -> Any:
        """The child's next message. EOFError when the child has ended without one (noticed
        from its exit too, should its end of the socket be held open elsewhere),
        :class:`_NoAnswer` after ``timeout`` seconds."""
        import time

        deadline = time.monotonic() + timeout
        while not self._conn.poll(0.25):
            if self._process.poll() is not None and not self._conn.poll(0):
                raise EOFError
            if time.monotonic() > deadline:
                raise _NoAnswer
        return self._conn.recv()

    def _end_stuck(self) -> None:
        """Print the stuck child's thread stacks (to stderr, by faulthandler) and end it."""
        import os
        import signal
        import time

        try:
            os.kill(self._process.pid, signal.SIGUSR1)
            time.sleep(0.5)
        except OSError:
            pass
        self._process.kill()
        self._process.wait()
        self._conn.close()

    @property
    def in_child(self) -> bool:
        """Whether the stage runs in the child (waits for it to start the first time)."""
        if self._ready is None:
            try:
                status, reason, _ = self._receive(self.start_timeout_s)
                self._ready = status == "ready"
                if not self._ready:
                    self.fallback_reason = f"the stage failed to build there: {reason}"
            except (EOFError, OSError):
                self._ready = False
                self.fallback_reason = (f"the process ended on start (exit code "
                                        f"{self._process.poll()})")
            except _NoAnswer:
                self._ready = False
                self.fallback_reason = (f"the process was not ready in "
                                        f"{self.start_timeout_s:.0f} s")
                self._end_stuck()
            if not self._ready:
                self.close()
                self._local = self._factory(*self._args)
        return self._ready

    def call(self, method: str, *args):
        """``getattr(stage, method)(*args)`` in the child (or here, see above); its result."""
        if not self.in_child:
            return getattr(self._local, method)(*args)
        if self._conn.closed:
            raise WorkerError(f"the {self.name} process was ended after an earlier failure")
        try:
            self._conn.send((method, args))
            status, value, cpu = self._receive(self.call_timeout_s)
        except (EOFError, OSError):
            code = self._process.poll()
            why = " (killed: out of memory?)" if code == -9 else ""
            raise WorkerError(f"the {self.name} process ended unexpectedly (exit code "
                              f"{code}{why}); a rerun continues from what is cached") from None
        except _NoAnswer:
            self._end_stuck()
            raise WorkerError(f"the {self.name} process did not answer {method} in "
                              f"{self.call_timeout_s:.0f} s and was ended (its stacks are "
                              "on stderr); a rerun continues from what is cached") from None
        self.cpu_seconds += cpu
        if status == "error":
            raise value
        return value

    def process(self, item):
        return self.call("process", item)

    def state(self):
        return self.call("state")

    def restore(self, state) -> None:
        self.call("restore", state)

    def attribute(self, name: str) -> Any:
        """The stage's attribute ``name`` (a copy, from the child)."""
        return self.call("__getattribute__", name)

    def set_attribute(self, name: str, value: Any) -> None:
        self.call("__setattr__", name, value)

    def close(self) -> None:
        """End the child (it finishes the call in progress, if any) and wait for it."""
        if self._conn.closed:
            return
        if self._ready is None:  # never used: nothing to finish
            self._conn.close()
            self._process.kill()
            self._process.wait()
            return
        try:
            if self._ready:
                self._conn.send(("_peak_rss_kb", ()))
                self.peak_rss_kb = int(self._receive(10.0)[1])
            self._conn.send(None)
        except (EOFError, OSError, _NoAnswer):
            pass
        self._conn.close()
        try:
            self._process.wait(10.0)
        except Exception:  # subprocess.TimeoutExpired
            self._process.kill()
            self._process.wait()


def _exit_now() -> None:
    """End this process now, its output flushed (the parent has what it needs from it)."""
    import os
    import sys

    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, OSError, ValueError):
            pass
    os._exit(0)


def _serve(fd: int, preload: tuple[str, ...] = (), name: str = "") -> None:
    """The child's loop (named ``name`` for the system): import ``preload``, build the stage,
    then answer (method, args) until None or EOF."""
    import faulthandler
    import importlib
    import pickle
    import signal
    import time
    from multiprocessing.connection import Connection

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # the parent's "you are stuck"
    die_with_parent()
    tune_allocator()
    if name:
        name_thread(name)
    conn = Connection(fd)
    try:
        for module in preload:
            importlib.import_module(module)
        factory, args = conn.recv()
        stage = factory(*args)
    except (EOFError, OSError):
        return
    except BaseException as exc:  # said to the parent, which runs the stage itself
        conn.send(("failed", repr(exc), 0.0))
        return
    conn.send(("ready", None, 0.0))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:  # the parent's close: the interpreter's teardown of the stage's
            _exit_now()  # arrays and libraries would hold up the end of the build
        method, margs = msg
        c0 = time.process_time()
        try:
            if method == "_peak_rss_kb":  # the child's own peak resident set (KiB)
                out = ("ok", peak_rss_kb())
            else:
                out = ("ok", getattr(stage, method)(*margs))
        except BaseException as exc:
            try:
                pickle.loads(pickle.dumps(exc))
                out = ("error", exc)
            except Exception:
                out = ("error", RuntimeError(f"{type(exc).__name__}: {exc}"))
        conn.send((*out, time.process_time() - c0))
