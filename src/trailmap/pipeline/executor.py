"""Executors run the stage graph of a command; :class:`LocalExecutor` is the one shipped.

The interface (:class:`Executor`) has two calls. ``prepare(ctx, stages)`` comes before the log
is opened, so that slow set-up (a model's load, a worker's imports) overlaps the log's index
and trajectory reads. ``run(ctx, log, keys, stages, deskew=)`` then produces the outputs of
``stages`` (a prefix of :data:`~trailmap.pipeline.graph.GRAPH`'s sensor-to-map stages:
``("terrain",)`` for ``trailmap terrain``, all of perception ... map for ``build-map``) for
the keys it is given, reading and writing the stage cache of ``ctx`` (holding the writer
locks of those stages' entries, :meth:`RunContext.writing`, while it may write them) and
counting in ``ctx.counters``; it returns a :class:`GraphOutputs`. An executor decides only
where and in which order the stage runs of :mod:`trailmap.pipeline.stage_runs` are fed: the keys
(:mod:`~trailmap.pipeline.keys`), the declarations (:mod:`~trailmap.pipeline.graph`), the
codecs and the stages themselves are not its business, and the cache entries it writes are
the same whichever executor wrote them (so another executor, e.g. one that sends the chunks
of a stage to a cluster, resumes from what the local one left, and the reverse).

The local executor is a build's threads and processes on this machine: one pass over the log
by a reading thread, the camera and the LiDAR branch side by side in a thread each
(:class:`~trailmap.pipeline.branches.Branch`), the terrain stage in a process of its own
(:class:`~trailmap.runtime.StageProcess`), and in a cold build fusion and registration beside
them (:class:`~trailmap.pipeline.branches.Join`, registration in a process of its own); with
``ctx.parallel`` false everything runs in the caller's thread in log order, with identical
results.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Collection, Iterable, Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

from trailmap.io import (
    EncodedScan,
    RGBDReport,
    ScanReport,
    iter_lidar_scans,
    iter_rgbd_frames,
    iter_sensor_frames,
)
from trailmap.mapping.registration import Registration
from trailmap.pipeline.branches import Branch, Join
from trailmap.pipeline.chunked import ChunkedRun, feed_decoded
from trailmap.pipeline.context import RunContext
from trailmap.pipeline.opened_log import OpenedLog
from trailmap.pipeline.stage_runs import (
    fusion_from_cache,
    global_map,
    perception_run,
    registration_from_cache,
    terrain_run,
)
from trailmap.runtime import StageProcess, name_thread, release_free_memory
from trailmap.types import TraversabilityMap

__all__ = ["Executor", "GraphOutputs", "LocalExecutor"]


@dataclass
class GraphOutputs:
    """What a run of the graph gives a command: each sensor stage's summary (its report),
    and for a build the fusion summary, every scan's registration (by stamp), the map at the
    config's w with its build figures, and whether fusion and registration ran beside the
    sensor branches (a cold parallel build)."""

    summaries: dict[str, dict[str, Any]] = field(default_factory=dict)
    fusion: dict[str, Any] | None = None
    registrations: dict[int, Registration] | None = None
    map: TraversabilityMap | None = None
    map_stats: dict[str, Any] | None = None
    fusion_beside_branches: bool = False


class Executor(Protocol):
    """Runs the stage graph for a command (see the module docstring)."""

    def prepare(self, ctx: RunContext, stages: Collection[str],
                log_name: str | None = None) -> None:
        """Before the log (display name ``log_name``) is opened: start what may overlap its
        opening."""

    def run(self, ctx: RunContext, log: OpenedLog, keys: Mapping[str, str],
            stages: Collection[str], *, deskew: bool | None = None) -> GraphOutputs:
        """The outputs of ``stages`` for ``keys`` (from the cache where complete)."""
        ...


class LocalExecutor:
    """Today's threads and stage processes on this machine (see the module docstring)."""

    def __init__(self) -> None:
        self.ctx: RunContext | None = None
        self._segmenter: Any = None  # a loaded segmenter, or the Future of its load
        self._workers: dict[str, StageProcess] = {}  # started early, built when used

    def prepare(self, ctx: RunContext, stages: Collection[str],
                log_name: str | None = None) -> None:
        """Start loading the segmenter (perception) beside the log's opening, when parallel
        and the cache holds no complete perception entry of a log named ``log_name`` (else
        the run loads it if its perception entry is incomplete: a rebuild from the cache
        would otherwise import torch and load the model for nothing, beside its own work).
        Beside the LiDAR branch's thread torch and OpenCV get one intra-op thread unless
        ``segmenter.num_threads`` says otherwise."""
        self.ctx = ctx
        if ("perception" in stages and ctx.parallel
                and not (log_name and ctx.cache.holds_log("perception", log_name))):
            self._start_segmenter_load()

    def _start_segmenter_load(self) -> None:
        """Load the segmenter: in a thread of its own when parallel (a Future), else here."""
        from trailmap.perception.segmenter import make_segmenter

        ctx = self.ctx
        seg = ctx.config.segmenter
        if ctx.parallel and seg.num_threads is None:
            seg = seg.model_copy(update={"num_threads": 1})
        if ctx.parallel:
            pool = ThreadPoolExecutor(1, "trailmap-load", name_thread, ("trailmap-load",))
            self._segmenter = pool.submit(make_segmenter, seg)
            pool.shutdown(wait=False)  # the thread ends when the model is loaded
        else:
            self._segmenter = make_segmenter(seg)

    def _segmenter_ready(self, lg: OpenedLog) -> None:
        """The segmenter loaded (started now if :meth:`prepare` did not), the trajectory read
        while a load in its thread finishes."""
        if self._segmenter is None:
            self._start_segmenter_load()
        if isinstance(self._segmenter, Future):
            self._load_segmenter(lg)

    def run(self, ctx: RunContext, log: OpenedLog, keys: Mapping[str, str],
            stages: Collection[str], *, deskew: bool | None = None) -> GraphOutputs:
        """The outputs of ``stages``, holding the writer locks of their entries (a build of
        the same log in another process waits, then reads what this one wrote); a segmenter
        that perception will need is loaded first, so that a bad model fails before the
        cache is touched."""
        self.ctx = ctx
        keys = dict(keys)
        self._start_workers(keys, stages)
        try:
            if "perception" in stages and ctx.done("perception", keys["perception"]) is None:
                self._segmenter_ready(log)
            with ctx.writing(keys, stages):
                return self._run(log, keys, stages, deskew)
        finally:
            self._close_workers()

    def _start_workers(self, keys: dict[str, str], stages: Collection[str]) -> None:
        """Start the processes of the terrain and registration stages that a cold parallel
        build will use, so that their imports overlap the model's load and the trajectory's
        read (the critical path starts with the first scan's analysis). Decided from the
        cache before its writer locks are taken: a process that turns out not to be needed
        (another build wrote the entries meanwhile) is ended unused."""
        ctx = self.ctx
        if not ctx.parallel or "fusion" not in stages:
            return
        if not any(ctx.done(s, keys[s]) for s in ("perception", "terrain") if s in stages):
            self._start_terrain_worker()
        if self._join_wanted(keys):
            self._workers["registration"] = Join.start_worker(ctx)

    def _start_terrain_worker(self) -> None:
        """Start the LiDAR branch's process (the terrain stage; built when used), unless one
        was started already."""
        if "terrain" not in self._workers:
            self._workers["terrain"] = StageProcess("trailmap-terrain",
                                                    preload=("trailmap.terrain.stage",))

    def _close_workers(self) -> None:
        """End the stage processes still held (their figures go to the run's)."""
        for stage, worker in self._workers.items():
            self.ctx.close_worker(stage, worker)
        self._workers.clear()

    def _load_segmenter(self, lg: OpenedLog) -> None:
        """Wait for the segmenter's load, reading the trajectory meanwhile (its memo is held
        until the model is known to load, so a bad model leaves nothing in the cache)."""
        lg.hold_memo = True
        _ = lg.trajectory
        self._segmenter = self._segmenter.result()
        lg.save_memo()

    def _run(self, log: OpenedLog, keys: dict[str, str], stages: Collection[str],
             deskew: bool | None) -> GraphOutputs:
        ctx = self.ctx
        sensor = tuple(s for s in ("perception", "terrain") if s in stages)
        out = GraphOutputs()
        self._verify_reads(keys, stages)
        if "fusion" not in stages:
            out.summaries = self._run_sensor_stages(log, keys, sensor, deskew)
            return out
        if ctx.parallel and not any(ctx.done(s, keys[s]) for s in sensor):
            self._start_terrain_worker()  # (a damaged entry discarded by the verification)
        # a cold build fuses and registers beside the sensor branches (see Join)
        join = self._join(keys, log) if ctx.parallel else None
        try:
            out.summaries = self._run_sensor_stages(log, keys, sensor, deskew, join=join)
        finally:
            if join is not None:
                join.release()
            self._close_workers()
        name, log_s = log.reader.name, log.reader.duration_s
        if join is not None and join.attached:
            out.fusion, out.registrations = join.fusion_summary, join.registrations()
            out.fusion_beside_branches = True
        else:
            p_entry = ctx.cache.entry("perception", keys["perception"])
            t_entry = ctx.cache.entry("terrain", keys["terrain"])
            out.fusion = fusion_from_cache(ctx, keys["fusion"], p_entry, t_entry, name,
                                           log_s)
            out.registrations = registration_from_cache(ctx, keys["registration"], t_entry,
                                                        name, log_s)
        # the per-scan and per-frame temporaries are freed: their heap pages go back before
        # the map and the outputs allocate theirs (a long drive's end of build would
        # otherwise set the build's peak memory)
        release_free_memory()
        if "map" in stages:
            out.map, out.map_stats = global_map(ctx, keys["map"], keys["fusion"],
                                                out.registrations, out.summaries, name, log_s)
        return out

    # ------------------------------------------------------------------------- cache
    def _verify_reads(self, keys: dict[str, str], stages: Iterable[str]) -> None:
        """Verify the upstream entries that the downstream stages of this run will read."""
        ctx = self.ctx
        if "fusion" not in stages:
            for stage in stages:
                ctx.verify(stage, keys[stage])
            return
        if ctx.done("fusion", keys["fusion"]) is None:
            ctx.verify("perception", keys["perception"])
            ctx.verify("terrain", keys["terrain"])
            return
        if ctx.done("registration", keys["registration"]) is None:
            ctx.verify("terrain", keys["terrain"])

    def _join(self, keys: dict[str, str], lg: OpenedLog) -> Join | None:
        """The fusion and registration of a cold build, to run beside the sensor branches; None
        when either has anything in the cache (then they run after, from the cache)."""
        if not self._join_wanted(keys):
            return None
        return Join(self.ctx, keys, lg, worker=self._workers.pop("registration", None))

    def _join_wanted(self, keys: dict[str, str]) -> bool:
        """Whether fusion and registration both start from nothing (see :meth:`_join`)."""
        for stage in ("fusion", "registration"):
            entry = self.ctx.cache.entry(stage, keys[stage])
            if stage not in self.ctx.force and (entry.complete or entry.chunk_files()):
                return False
        return True

    # -------------------------------------------------------------------- sensor stages
    def _run_sensor_stages(self, lg: OpenedLog, keys: dict[str, str], want: Iterable[str],
                           deskew: bool | None, join: Join | None = None
                           ) -> dict[str, dict[str, Any]]:
        """Run perception and/or terrain (those in ``want`` whose entries are incomplete) in
        one pass over the log; returns each stage's summary (its report). ``join``: fusion and
        registration to run beside the branches when both start from nothing (then
        ``join.attached``)."""
        graph = self.ctx.graph
        summaries: dict[str, dict[str, Any]] = {}
        pending = []
        for stage in want:
            entry = self.ctx.cache.entry(stage, keys[stage])
            if stage not in self.ctx.force and entry.complete:
                summaries[stage] = entry.summary
                n = int(entry.manifest["items"])
                self.ctx.counters[stage].cached += n
                self.ctx.progress.cached(stage, n, graph[stage].unit)
            else:
                pending.append(stage)
        if not pending:
            return summaries
        if "perception" in pending:
            self._segmenter_ready(lg)
        todo = {stage: self.ctx.entry(stage, keys[stage], lg.reader.name, lg.reader.duration_s)
                for stage in pending}
        trajectory = lg.trajectory
        runs: dict[str, ChunkedRun] = {}
        if "perception" in todo:
            runs["perception"] = perception_run(self.ctx, lg, *todo["perception"],
                                                self._segmenter)
        # side by side, the terrain stage runs in a process of its own (off the GIL; run()
        # started it and ends it)
        worker = self._workers.get("terrain") if len(todo) == 2 else None
        if "terrain" in todo:
            runs["terrain"] = terrain_run(self.ctx, lg, *todo["terrain"], deskew=deskew,
                                             worker=worker)
        rgbd_report, scan_report = RGBDReport(), ScanReport()
        # the reading thread reads, pairs and orders; each branch decodes what it uses
        if len(runs) == 2:
            stream: Iterator = iter_sensor_frames(
                lg.reader, lg.roles, trajectory=trajectory, rgbd_report=rgbd_report,
                scan_report=scan_report, decode=False,
            )
        elif "perception" in runs:
            stream = iter_rgbd_frames(lg.reader, lg.roles, trajectory=trajectory,
                                      report=rgbd_report, decode=False)
        else:
            stream = iter_lidar_scans(lg.reader, lg.roles, trajectory=trajectory,
                                      report=scan_report, decode=False)
        for stage, run in runs.items():
            topic = lg.roles["rgb" if stage == "perception" else "lidar"]
            info = lg.reader.topics.get(topic)
            self.ctx.progress.start(stage, info.count if info else None, graph[stage].unit)
            if run.skip:
                self.ctx.counters[stage].cached += run.skip
                self.ctx.progress.cached(stage, run.skip, graph[stage].unit + " resumed")
        t_read = time.perf_counter()
        try:
            busy = self._read_into(runs, stream, join)
        finally:
            # an interrupted read is ended here, not left to the garbage collector (whose
            # finalizers must not join threads)
            stream.close()
        self.ctx.clock.seconds["read"] += time.perf_counter() - t_read - busy
        extra = {"pose_lines": lg.pose_lines, "read_lines": lg.reader.report.lines(),
                 "start_pose": trajectory.transforms_at([trajectory.start_ns])[0].tolist(),
                 "start_ns": trajectory.start_ns}
        if "perception" in runs:
            extra_p = {**extra, "rgbd": dataclasses.asdict(rgbd_report)}
            summaries["perception"] = runs["perception"].finish(extra_p)
        if "terrain" in runs:
            extra_t = {**extra, "scans": dataclasses.asdict(scan_report)}
            summaries["terrain"] = runs["terrain"].finish(extra_t)
        for stage in runs:
            self.ctx.progress.done(stage)
        if join is not None and join.attached:
            join.finish()
        return summaries

    def _read_into(self, runs: dict[str, ChunkedRun], stream: Iterator,
                   join: Join | None) -> float:
        """Feed the sensor frames of ``stream`` to the runs: side by side in a branch thread
        each (parallel, both stages), else here in log order. Returns the seconds spent
        waiting for the stages (not reading)."""
        busy = 0.0
        if self.ctx.parallel and len(runs) == 2:  # the camera and the LiDAR branch side by side
            if join is not None and not any(run.skip for run in runs.values()):
                join.attach(runs)
            branches = {stage: Branch(stage, run, self.ctx.progress, decodes=True)
                        for stage, run in runs.items()}
            try:
                for item in stream:
                    t0 = time.perf_counter()
                    branches["terrain" if isinstance(item, EncodedScan) else "perception"].put(item)
                    busy += time.perf_counter() - t0  # waiting for a branch to take it
            finally:
                for b in branches.values():
                    b.close()
                if join is not None:
                    join.close()
            for stage, b in branches.items():
                b.raise_error()
                self.ctx.clock.seconds[stage] += b.seconds
                self.ctx.clock.cpu[stage] += b.cpu_seconds + b.decode_cpu_seconds
                if b.decode_cpu_seconds:  # decoded ahead, in a thread of its own
                    self.ctx.clock.cpu[f"{stage} decoding"] += b.decode_cpu_seconds
            if join is not None and join.attached:
                join.raise_error()
        else:
            for item in stream:
                stage = "terrain" if isinstance(item, EncodedScan) else "perception"
                t0, c0 = time.perf_counter(), time.thread_time()
                decoded = feed_decoded(runs[stage], item)
                dt = time.perf_counter() - t0
                busy += dt
                self.ctx.clock.seconds[stage] += dt
                self.ctx.clock.cpu[stage] += time.thread_time() - c0
                if decoded:
                    self.ctx.progress.advance(stage)
        return busy
