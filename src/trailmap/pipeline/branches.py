"""The threads of the local executor: a :class:`Branch` feeds one stage from a thread of its
own (the camera and the LiDAR branch of build-map side by side), and a :class:`Join` runs fusion
and registration of a cold build beside the branches."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from trailmap.mapping.fusion import pair_keyframes
from trailmap.mapping.registration import Registration, RegistrationStage
from trailmap.pipeline.chunked import ChunkedRun
from trailmap.pipeline.context import RunContext
from trailmap.pipeline.opened_log import OpenedLog
from trailmap.pipeline.progress import StageProgress
from trailmap.pipeline.stage_runs import (
    fusion_run,
    registration_finish,
    registration_run,
    without_cloud,
)
from trailmap.records import TerrainResult
from trailmap.runtime import StageProcess, name_thread

__all__ = ["Branch", "Join"]


class Branch:
    """One stage fed from its own thread: the camera branch (segmentation, semantic cloud) and
    the LiDAR branch (deskew, terrain analysis) of build-map run side by side, both cores busy
    (torch and OpenCV release the GIL in their kernels; the terrain stage itself runs in a
    process of its own, a :class:`StageProcess`, as much of its numpy work holds the GIL in
    short steps that the other threads would stall). Items arrive in log order
    through a bounded queue, so the stage sees exactly the sequence of a serial run and its
    results are identical. With ``decodes`` the items are encoded sensor frames: a run that
    decodes them itself (perception: only its keyframes) is fed them as they are; for any other
    a thread of its own decodes them ahead of the stage (the LiDAR branch: the next scan is
    decoded while the terrain process analyses the one before), and a corrupt one is not fed.
    An error in the branch stops the read at the next item. ``seconds`` / ``cpu_seconds``: the
    wall and CPU time of feeding the stage; ``decode_cpu_seconds``: of decoding ahead."""

    _END = object()

    def __init__(self, stage: str, run: ChunkedRun, progress: StageProgress,
                 depth: int = 8, *, decodes: bool = False) -> None:
        import queue

        self.stage, self.run, self.progress = stage, run, progress
        self.seconds = self.cpu_seconds = 0.0  # wall and this thread's CPU in the stage
        self.decode_cpu_seconds = 0.0  # the decoding thread's CPU
        self.error: BaseException | None = None
        self.stopping = False
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._inbox = self._queue  # what the stage's thread takes its items from
        self._decoder = None
        if decodes and not run.decodes:
            self._inbox = queue.Queue(maxsize=2)  # decoded ahead, one or two items
            self._decoder = threading.Thread(target=self._decode, daemon=True,
                                             name=f"trailmap-{stage}-decode")
            self._decoder.start()
        self._thread = threading.Thread(target=self._work, name=f"trailmap-{stage}", daemon=True)
        self._thread.start()

    def _decode(self) -> None:
        """Decode the items ahead of the stage (None: corrupt, counted in the read's report)."""
        name_thread(threading.current_thread().name)
        while True:
            item = self._queue.get()
            if item is self._END:
                self._inbox.put(self._END)
                return
            if self.error is not None or self.stopping:
                continue  # drain
            try:
                c0 = time.thread_time()
                frame = item.decode()
                self.decode_cpu_seconds += time.thread_time() - c0
                self._inbox.put(frame)
            except BaseException as exc:  # re-raised in the reading thread
                self.error = exc

    def _work(self) -> None:
        name_thread(threading.current_thread().name)
        while True:
            item = self._inbox.get()
            if item is self._END:
                return
            if self.error is not None or self.stopping or item is None:
                continue  # drain, or a corrupt item (not fed)
            try:
                t0, c0 = time.perf_counter(), time.thread_time()
                self.run.feed(item)
                self.seconds += time.perf_counter() - t0
                self.cpu_seconds += time.thread_time() - c0
                self.progress.advance(self.stage)
            except BaseException as exc:  # re-raised in the reading thread
                self.error = exc

    def put(self, item: Any) -> None:
        self.raise_error()
        self._queue.put(item)

    def raise_error(self) -> None:
        if self.error is not None:
            raise self.error

    def close(self) -> None:
        """Let the branch finish its queue (or drop it when the read was interrupted)."""
        import sys

        self.stopping = sys.exc_info()[0] is not None
        self._queue.put(self._END)
        if self._decoder is not None:
            self._decoder.join()
        self._thread.join()


class Join:
    """Fusion and registration of a cold build, beside the sensor branches: each semantic
    cloud and terrain result a branch computes is also handed here and turned into the form
    the cache gives back (encoded and decoded, so the results are those of a build that reads
    them from the cache). A fusion thread pairs them in stamp order (``pair_keyframes``) and
    fuses each pair; every terrain result also goes to a registration thread (a
    :class:`Branch`) whose stage runs in a process of its own (Open3D's normal estimation
    and voxel grid hold the GIL for their whole call). Both stages write their cache entries
    as they go, so a killed build resumes from them as from any other.

    The queues from the branches are bounded well above how far one branch can run ahead of
    the other (the reader feeds both in log order through queues of 8), so the fusion thread,
    waiting for the other stream, never blocks a branch; after an error or the end of its
    pairs it drains both queues to their end."""

    _END = object()

    def __init__(self, ctx: RunContext, keys: dict[str, str], lg: OpenedLog,
                 depth: int = 64, worker: StageProcess | None = None) -> None:
        import queue

        self.ctx, self.keys, self.lg = ctx, keys, lg
        self.attached = False
        self.error: BaseException | None = None
        self.stopping = False
        self.dropped: dict[str, int] = {}
        self.fusion_summary: dict[str, Any] = {}
        self._frames: queue.Queue = queue.Queue(maxsize=depth)
        self._clouds: queue.Queue = queue.Queue(maxsize=depth)
        self._ended: set[int] = set()
        self._thread = None
        self._registration: Branch | None = None
        self._reg_run: ChunkedRun | None = None
        # each item through the cache codec, as a later run reads it (in the fusion thread)
        self._frame_roundtrip: Callable[[Any], Any] | None = None
        self._cloud_roundtrip: Callable[[Any], Any] | None = None
        # registration in a process of its own (``worker``: one of start_worker's, started
        # earlier), off the GIL that the LiDAR branch needs; see StageProcess
        self._worker: StageProcess | None = worker or self.start_worker(ctx)

    @staticmethod
    def start_worker(ctx: RunContext) -> StageProcess:
        """Start the process of the registration stage of ``ctx``'s config (it imports and
        builds the stage while the caller goes on)."""
        return StageProcess("trailmap-registration",
                            preload=("trailmap.mapping.registration",)
                            ).build(RegistrationStage, ctx.config.mapping.registration)

    def attach(self, runs: dict[str, ChunkedRun]) -> None:
        """Tap the perception and terrain runs' outputs and start the threads."""
        ctx, log_name, graph = self.ctx, self.lg.reader.name, self.ctx.graph
        cost = ctx.config.terrain.cost
        log_s = self.lg.reader.duration_s
        f_entry, chunks, names = ctx.entry("fusion", self.keys["fusion"], log_name, log_s)
        self._feed, self._finish = fusion_run(ctx, f_entry, chunks, names)
        r_entry, chunks, names = ctx.entry("registration", self.keys["registration"],
                                           log_name, log_s)
        self._reg_entry = r_entry
        self._reg_run = registration_run(ctx, r_entry, chunks, names, self._worker)
        info = self.lg.reader.topics.get(self.lg.roles["rgb"])
        ctx.progress.start("fusion", info.count if info else None, graph["fusion"].unit)
        ctx.progress.start("registration", None, graph["registration"].unit)
        self._registration = Branch("registration", self._reg_run, ctx.progress, depth=256)
        perception, terrain = graph["perception"].codec, graph["terrain"].codec

        def tap(run: ChunkedRun, out: Any, view: Callable[[Any], Any] | None = None) -> None:
            compute = run.compute

            def computed(item: Any) -> Any:
                result = compute(item)
                if result is not None:
                    out.put(result if view is None else view(result))
                return result

            run.compute = computed

        def roundtrip_terrain(r: TerrainResult) -> TerrainResult:
            if terrain.as_stored is not None:
                return terrain.as_stored(r, cost)
            return terrain.decode(terrain.encode([r]), cost)[0]

        tap(runs["perception"], self._frames)
        tap(runs["terrain"], self._clouds)
        slim = ctx.config.mapping.registration.source == "scan"
        # every scan, as the cache will give it (without its terrain cloud where registration
        # reads the scan sample: the queue holds no clouds)
        tap(runs["terrain"], self._registration, without_cloud if slim else None)
        if not slim:
            register = self._reg_run.compute
            self._reg_run.compute = lambda r: register(roundtrip_terrain(r))
        # else registration reads the stamp, the sensor pose and the scan sample, which the
        # cache stores as they are (int64, float64, float32): the roundtrip (most of its
        # cost the terrain cloud) would give them back unchanged
        self._frame_roundtrip = lambda c: perception.decode(perception.encode([c]))[0]
        self._cloud_roundtrip = roundtrip_terrain
        self._thread = threading.Thread(target=self._work, name="trailmap-fusion", daemon=True)
        self._thread.start()
        self.attached = True

    def _stream(self, q, roundtrip: Callable[[Any], Any] | None = None) -> Iterator[Any]:
        while True:
            item = q.get()
            if item is self._END:
                self._ended.add(id(q))
                return
            yield item if roundtrip is None else roundtrip(item)

    def _work(self) -> None:
        name_thread(threading.current_thread().name)
        max_dt = self.ctx.config.mapping.association.max_pair_dt_s
        roundtrip = self._cloud_roundtrip
        last: tuple[Any, Any] = (None, None)  # the last cloud paired, as the cache gives it
        try:
            # clouds are paired by stamp as computed and only the paired ones roundtripped
            # (with keyframes, 3 in 10 of them)
            for frame, cloud in pair_keyframes(self._stream(self._frames, self._frame_roundtrip),
                                               self._stream(self._clouds), max_dt,
                                               self.dropped):
                if self.stopping:
                    break
                if last[0] is not cloud:
                    last = (cloud, roundtrip(cloud))
                self._feed((frame, last[1]))
        except BaseException as exc:  # re-raised in the reading thread
            self.error = exc
        for q in (self._frames, self._clouds):
            if id(q) not in self._ended:
                for _ in self._stream(q):
                    pass

    def close(self) -> None:
        """The branches are done (or stopped): end both streams and wait for the threads."""
        import sys

        if not self.attached:
            return
        self.stopping = sys.exc_info()[0] is not None
        self._frames.put(self._END)
        self._clouds.put(self._END)
        self._thread.join()
        self._registration.close()
        self.release()

    def release(self) -> None:
        """End the registration worker (idempotent; also when the join never attached)."""
        if self._worker is not None:
            self.ctx.close_worker("registration", self._worker)
            self._worker = None

    def raise_error(self) -> None:
        if self.error is not None:
            raise self.error
        self._registration.raise_error()

    def finish(self) -> None:
        """Store what is left and the summaries (after :meth:`close`, without error)."""
        self.raise_error()
        self.fusion_summary = self._finish(self.dropped)
        self._regs = registration_finish(self.ctx, self._reg_run, self._reg_entry)

    def registrations(self) -> dict[int, Registration]:
        return self._regs
