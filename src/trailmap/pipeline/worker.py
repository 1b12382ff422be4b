"""The camera branch's work in a process of its own: segmentation and the semantic cloud.

In one process the two sensor branches share one interpreter lock: the terrain analyser's
numpy glue and the segmenter's Python and OpenCV glue take turns, so build-map used about 1.4
of 2 cores. :class:`PerceptionWorker` runs :func:`~trailmap.perception.stage.perceive_frame`
in a child process (``spawn``: no forked torch or thread state) with its own segmenter, built
from the same parameters; each frame goes over a pipe and its semantic cloud comes back, so
the results are those of the in-process call. The child ignores Ctrl-C (the parent stops it)
and ends itself when the parent is gone.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import numpy as np

from trailmap.errors import TrailmapError

__all__ = ["PerceptionWorker"]

_STATE: dict[str, Any] = {}


def _start(segmenter_params: Any, t_base_camera: np.ndarray, cloud_params: Any) -> None:
    import signal

    from trailmap.perception.segmenter import make_segmenter

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops us
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()
    _STATE.update(segmenter=make_segmenter(segmenter_params), camera=t_base_camera,
                  params=cloud_params)


def _exit_with_parent(parent: int, period_s: float = 0.5) -> None:
    """End the child when the build process is gone (killed, or ended by a signal it does
    not handle): an orphan is adopted by another process, so its parent id changes."""
    while os.getppid() == parent:
        time.sleep(period_s)
    os._exit(1)


def _perceive(frame: Any, t_map_base: np.ndarray) -> tuple[Any, float]:
    from trailmap.perception.stage import perceive_frame

    c0 = time.process_time()
    cloud = perceive_frame(frame, t_map_base, _STATE["segmenter"], _STATE["camera"],
                           _STATE["params"]).cloud
    return cloud, time.process_time() - c0


class PerceptionWorker:
    """``perceive(frame, T_map_base)`` -> SemanticCloud (map frame), computed in a child
    process. ``cpu_seconds``: the child's CPU in those calls. Use as a context manager (or
    call :meth:`close`)."""

    def __init__(self, segmenter_params: Any, t_base_camera: np.ndarray, cloud_params: Any,
                 *, keep_labels: bool = False) -> None:
        self._pool = ProcessPoolExecutor(
            max_workers=1, mp_context=multiprocessing.get_context("spawn"),
            initializer=_start, initargs=(segmenter_params, np.asarray(t_base_camera),
                                          cloud_params),
        )
        self._keep_labels = keep_labels  # the label image is sent only to the labels backend
        self.cpu_seconds = 0.0

    def perceive(self, frame: Any, t_map_base: np.ndarray) -> Any:
        if not self._keep_labels and frame.labels is not None:
            frame = dataclasses.replace(frame, labels=None)
        try:
            cloud, cpu = self._pool.submit(_perceive, frame, np.asarray(t_map_base)).result()
        except BrokenProcessPool:
            raise TrailmapError("the perception worker process stopped (killed, or out of "
                                "memory?); run build-map again: it resumes from the cache"
                                ) from None
        self.cpu_seconds += cpu
        return cloud

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> PerceptionWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
