"""The context of one pipeline run: what every command and stage run shares (config, stage
cache, progress sink, counters, notes, the stages to recompute, the clock), and the cache entry
operations on it that every stage run uses (reset when forced, verified prefix, damage
reports)."""

from __future__ import annotations

import os
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trailmap.config import PipelineConfig
from trailmap.pipeline.cache import CacheEntry, StageCache
from trailmap.pipeline.graph import GRAPH, StageGraph
from trailmap.pipeline.progress import StageProgress
from trailmap.runtime import StageProcess, WorkerError

__all__ = ["CHUNK_ENV", "Clock", "RunContext", "StageCounter"]

CHUNK_ENV = "TRAILMAP_CHUNK_ITEMS"


@dataclass
class StageCounter:
    """Work of one stage in one run: items computed, items taken from the cache, damaged cache
    chunks found (and recomputed)."""

    computed: int = 0
    cached: int = 0
    damaged: int = 0


class Clock:
    """Exclusive wall time per stage, and the CPU time of the sensor stages' threads and of
    the stages' own processes (s)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)
        # CPU seconds of a part of a stage, read from the stage before its process ends:
        # {figure name: (stage, read)}
        self.parts: dict[str, tuple[str, Callable[[], float]]] = {}

    def read_parts(self, stage: str | None = None) -> None:
        """Add the parts of ``stage`` (None: of every stage) to :attr:`cpu`, once."""
        for name, (of, read) in list(self.parts.items()):
            if stage is None or of == stage:
                del self.parts[name]
                try:
                    self.cpu[name] += read()
                except (OSError, WorkerError):  # a figure: its process is gone
                    pass

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t0


@dataclass
class RunContext:
    """One run's shared state. ``force``: stages to recompute (already expanded with their
    downstream stages, :meth:`StageGraph.expand_force`); ``chunk_items``: items per cache
    chunk for every chunked stage (None: each stage's declared size); ``parallel``: run the
    branches side by side (the local executor's choice)."""

    config: PipelineConfig
    cache: StageCache
    progress: StageProgress = field(default_factory=StageProgress)
    graph: StageGraph = GRAPH
    force: set[str] = field(default_factory=set)
    chunk_items: int | None = None
    overwrite: bool = False
    parallel: bool = True
    counters: dict[str, StageCounter] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    clock: Clock = field(default_factory=Clock)
    worker_peak_rss_kb: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in self.graph.names:
            self.counters.setdefault(name, StageCounter())
        if self.chunk_items is None:
            env = os.environ.get(CHUNK_ENV)
            self.chunk_items = int(env) if env and env.isdigit() else None

    # ------------------------------------------------------------------------ notes
    def note(self, line: str) -> None:
        """A one-line notice: kept for the report and shown by the progress sink."""
        self.notes.append(line)
        self.progress.note(line)

    def damaged(self, stage: str, path: Path, why: str) -> None:
        self.counters[stage].damaged += 1
        self.note(f"cache: {stage} entry damaged ({path.name}: {why}); recomputing it")

    # ---------------------------------------------------------------------- entries
    def entry(self, stage: str, key: str, log_name: str, log_s: float | None = None
              ) -> tuple[CacheEntry, int, list[str]]:
        """The entry of ``stage``/``key`` to write: reset when forced; else its verified chunk
        prefix. ``log_s``: the log's duration (s, kept in the entry's info for the sizes per
        log-minute that ``trailmap cache`` shows). Returns (entry, chunks to keep, their file
        names)."""
        entry = self.cache.entry(stage, key)
        if stage in self.force:
            entry.clear()
        if entry.manifest_damaged:
            self.damaged(stage, entry.path / "manifest.json", "checksum mismatch")
            entry.truncate(0)
        count, good, problem = entry.good_prefix()
        if problem is not None:
            self.damaged(stage, problem.path, problem.why)
            entry.truncate(count)
        size = self.chunk_items or self.graph[stage].chunk_items
        info: dict[str, Any] = {"log": log_name, "chunk_items": size}
        if log_s is not None:
            info["log_s"] = round(float(log_s), 3)
        entry.start(info)
        return entry, count, [p.name for p, _d in good]

    @contextmanager
    def writing(self, keys: dict[str, str], stages: Iterable[str]) -> Iterator[None]:
        """Hold the writer locks of the entries of ``stages`` (in the graph's order, so that
        processes building the same log never wait for each other in a cycle) while a run
        may write them; a wait for another process is said in the notes."""
        with ExitStack() as stack:
            for stage in (s for s in self.graph.names if s in set(stages)):
                stack.enter_context(self.cache.writing(
                    stage, keys[stage], on_wait=lambda s=stage: self.note(
                        f"cache: another process is writing this log's {s} entry; waiting "
                        "for it (then reading what it wrote)")))
            yield

    def done(self, stage: str, key: str) -> CacheEntry | None:
        """The complete entry of ``stage``/``key`` that this run may read (None: none, or the
        stage is forced)."""
        entry = self.cache.entry(stage, key)
        return entry if stage not in self.force and entry.complete else None

    def verify(self, stage: str, key: str) -> None:
        """Check every chunk of a complete entry that this run will read; a damaged one is
        reported and the entry cut back to its good chunks (so the stage recomputes)."""
        entry = self.done(stage, key)
        if entry is None:
            return
        chunks = len(entry.manifest["chunks"])
        count, _good, problem = entry.good_prefix()
        if problem is not None or count != chunks:
            path, why = (problem.path, problem.why) if problem else (entry.path, "chunk missing")
            self.damaged(stage, path, why)
            entry.truncate(count)

    def take_cached(self, stage: str, entry: CacheEntry) -> None:
        """Count a complete entry's items as taken from the cache."""
        n = int(entry.manifest["items"])
        self.counters[stage].cached += n
        self.progress.cached(stage, n, self.graph[stage].unit)

    @staticmethod
    def read_entry(entry: CacheEntry, decode: Callable[[dict], list]) -> Iterator[Any]:
        """Every item of ``entry``, chunk by chunk."""
        for arrays in entry.iter_chunks():
            yield from decode(arrays)

    # ------------------------------------------------------------------ stage processes
    def close_worker(self, stage: str, worker: StageProcess) -> None:
        """End a stage's process; its CPU time and peak memory go to the run's figures, and
        a stage that had to run in the build's own process is said in the notes."""
        self.clock.read_parts(stage)
        worker.close()
        self.clock.cpu[stage] += worker.cpu_seconds
        self.clock.cpu[f"{stage} process"] += worker.cpu_seconds
        self.worker_peak_rss_kb[stage] = worker.peak_rss_kb
        if worker.fallback_reason:
            self.note(f"the {stage} stage ran in the build's own process "
                      f"({worker.fallback_reason})")

    # ------------------------------------------------------------------------ figures
    def stage_seconds(self) -> dict[str, float]:
        """Exclusive wall seconds per stage (and per read / write / truth step)."""
        return {k: round(v, 3) for k, v in self.clock.seconds.items()}

    def stage_cpu_seconds(self) -> dict[str, float]:
        """CPU seconds of the thread that ran perception / terrain, per stage (the time of
        torch's or OpenCV's own pool threads, if more than one, is not in it), with those of
        the terrain and registration stages' own processes (a parallel cold build's; those
        alone also as ``terrain process`` and ``registration process``) and of the thread that
        decodes the scans ahead of the terrain stage (alone also as ``terrain decoding``), and
        ``terrain analyser``: the terrain analyser's own share of the terrain stage."""
        self.clock.read_parts()  # of the stages that ran in this process
        return {k: round(v, 3) for k, v in self.clock.cpu.items()}

