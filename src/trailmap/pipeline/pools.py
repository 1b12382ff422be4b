"""Task pools: where the independent tasks of a command run (the logs of ``trailmap batch``,
the (w, run) pairs of ``trailmap sweep-weights``).

A pool runs one module-level function over a list of tasks and returns the results in task
order, whatever order they finish in. ``setup(*setup_args)`` runs once in each worker process
before its first task (e.g. to hold the map of a sweep); its arguments are sent to each worker
once. :class:`LocalPool` is this process (``jobs=1``) or ``jobs`` worker processes on this
machine; :class:`~trailmap.pipeline.ray_pool.RayPool` is a Ray cluster (``--executor ray``;
Ray is imported only there). A pool does not change what a task computes: the results are the
same with any pool and any number of workers.

This is not the stage graph's :class:`~trailmap.pipeline.executor.Executor` (which runs the
stages of one log); each task of a batch runs one log's graph with a local executor, wherever
the pool placed it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Protocol, TypeVar

__all__ = ["EXECUTORS", "LocalPool", "TaskPool", "open_pool"]

T = TypeVar("T")
R = TypeVar("R")
EXECUTORS = ("local", "ray")


class TaskPool(Protocol):
    """Runs independent tasks (see the module docstring)."""

    label: str  # where the tasks run, for reports: "2 local processes", "ray 127.0.0.1:6379 ..."
    workers: int  # tasks that can run at once

    def map(self, fn: Callable[[T], R], tasks: Sequence[T], *,
            setup: Callable[..., None] | None = None, setup_args: tuple = (),
            on_result: Callable[[int, R], None] | None = None,
            on_error: Callable[[int, BaseException], R] | None = None) -> list[R]:
        """``[fn(t) for t in tasks]``, run by the pool's workers; ``on_result(i, r)`` as each
        result arrives (in the order they finish). A task that raises, or whose worker dies
        (on Ray: after its retries), gives ``on_error(i, exc)`` as its result; without
        ``on_error`` the map raises."""
        ...

    def close(self) -> None:
        """Release the pool's workers or its connection."""


def _init_local_worker(setup: Callable[..., None] | None, args: tuple) -> None:
    """A local worker process: ends with its parent and leaves Ctrl-C to it (the parent ends
    the workers), then runs the pool's setup."""
    import signal

    from trailmap.runtime import die_with_parent

    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if setup is not None:
        setup(*args)


def _end_workers(ex: ProcessPoolExecutor) -> None:
    """Stop a pool at once (Ctrl-C, an error): cancel what has not started and end the
    running workers (what they wrote to the cache is whole chunks; a rerun continues)."""
    terminate = getattr(ex, "terminate_workers", None)  # Python >= 3.14
    if terminate is not None:
        terminate()
        return
    procs = list((getattr(ex, "_processes", None) or {}).values())  # shutdown forgets them
    ex.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()
    for proc in procs:
        proc.join(5.0)


class LocalPool:
    """This process (``jobs=1``: the tasks in order) or ``jobs`` worker processes here."""

    def __init__(self, jobs: int = 1) -> None:
        self.workers = max(1, int(jobs))
        self.label = ("this process" if self.workers == 1
                      else f"{self.workers} local processes")

    def map(self, fn, tasks, *, setup=None, setup_args=(), on_result=None, on_error=None):
        if self.workers == 1 or len(tasks) <= 1:
            if setup is not None:
                setup(*setup_args)
            out = []
            for i, task in enumerate(tasks):
                try:
                    out.append(fn(task))
                except Exception as exc:
                    if on_error is None:
                        raise
                    out.append(on_error(i, exc))
                if on_result is not None:
                    on_result(i, out[-1])
            return out
        results: list[Any] = [None] * len(tasks)
        ex = ProcessPoolExecutor(min(self.workers, len(tasks)), initializer=_init_local_worker,
                                 initargs=(setup, setup_args))
        try:
            futures = {ex.submit(fn, task): i for i, task in enumerate(tasks)}
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    results[i] = fut.result()
                except Exception as exc:  # the task raised, or its process died
                    if on_error is None:
                        raise
                    results[i] = on_error(i, exc)
                if on_result is not None:
                    on_result(i, results[i])
        except BaseException:
            _end_workers(ex)
            raise
        ex.shutdown()
        return results

    def close(self) -> None:
        pass


def open_pool(executor: str, jobs: int = 1, ray_address: str | None = None,
              cpus_per_task: float = 1.0) -> TaskPool:
    """The pool a command's ``--executor`` names: ``local`` (``jobs`` processes) or ``ray``
    (the cluster at ``ray_address``, connected and checked before any work; see
    :func:`trailmap.pipeline.ray_pool.RayPool`)."""
    if executor == "local":
        return LocalPool(jobs)
    if executor == "ray":
        from trailmap.pipeline.ray_pool import RayPool

        return RayPool(ray_address, cpus_per_task=cpus_per_task)
    from trailmap.errors import InputError

    raise InputError(f"--executor {executor}: choose one of {', '.join(EXECUTORS)}")
