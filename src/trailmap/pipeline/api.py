"""The Python API: :class:`Pipeline`, one object per run of one or more commands, over a
:class:`~trailmap.pipeline.context.RunContext` and the command modules of
:mod:`trailmap.pipeline.commands`."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable
from pathlib import Path

from trailmap.config import PipelineConfig
from trailmap.pipeline.cache import StageCache
from trailmap.pipeline.commands import batch as _batch
from trailmap.pipeline.commands import build_map as _build
from trailmap.pipeline.commands import plan as _plan
from trailmap.pipeline.commands import sweep as _sweep
from trailmap.pipeline.commands import terrain as _terrain
from trailmap.pipeline.context import RunContext
from trailmap.pipeline.executor import Executor
from trailmap.pipeline.graph import GRAPH, StageGraph
from trailmap.pipeline.progress import StageProgress
from trailmap.pipeline.stage_runs import prepared_map

__all__ = ["Pipeline"]


def _command(fn: Callable, *, takes_executor: bool = False) -> Callable:
    """``fn(ctx, ...)`` as a method of :class:`Pipeline` (its context, and its executor for a
    command that runs the stage graph)."""

    @functools.wraps(fn)
    def method(self: Pipeline, *args, **kwargs):
        if takes_executor:
            kwargs.setdefault("executor", self.executor)
        return fn(self.ctx, *args, **kwargs)

    return method


class Pipeline:
    """Runs trailmap's stages with a stage cache.

    ``config``: the pipeline config (default: the shipped ``default``); ``cache``: a
    :class:`StageCache`, a folder, or None for a throwaway cache (nothing kept);
    ``force``: stages to recompute (with everything downstream) even when cached;
    ``progress``: a :class:`StageProgress` sink; ``chunk_items``: items per cache chunk for
    the chunked stages (default: each stage's declared size; ``$TRAILMAP_CHUNK_ITEMS``);
    a resumed entry keeps the chunk size it was started with. ``overwrite``: replace an
    existing output of the same kind (without it, an existing non-empty output is refused
    before any work; something that is not a trailmap output is always refused).
    ``parallel``: run the camera and the LiDAR branch of build-map in two threads and, in a
    cold build, fusion and registration beside them; results identical to the serial order,
    ``parallel=False``. ``executor``: what runs the stage graph (default: a
    :class:`~trailmap.pipeline.executor.LocalExecutor` per command); ``graph``: the stages
    (default: :data:`~trailmap.pipeline.graph.GRAPH`).

    Example (the Python API)::

        from trailmap.pipeline import Pipeline
        result = Pipeline(cache=".trailmap-cache").build_map("run.mcap", "out/map")
        print(result.report["map_points"], result.counters["perception"])
    """

    def __init__(
        self,
        config: PipelineConfig | None = None,
        *,
        cache: StageCache | str | Path | None = None,
        force: Iterable[str] = (),
        progress: StageProgress | None = None,
        chunk_items: int | None = None,
        overwrite: bool = False,
        parallel: bool = True,
        executor: Executor | None = None,
        graph: StageGraph = GRAPH,
    ) -> None:
        from trailmap.config import load_config

        config = config if config is not None else load_config()
        cache = cache if isinstance(cache, StageCache) else StageCache(cache)
        self.ctx = RunContext(config, cache, progress or StageProgress(), graph,
                              graph.expand_force(force), chunk_items, overwrite, parallel)
        self.executor = executor

    # the run's state, as attributes of the API
    config = property(lambda self: self.ctx.config)
    cache = property(lambda self: self.ctx.cache)
    force = property(lambda self: self.ctx.force)
    progress = property(lambda self: self.ctx.progress)
    counters = property(lambda self: self.ctx.counters)
    notes = property(lambda self: self.ctx.notes)
    overwrite = property(lambda self: self.ctx.overwrite)
    parallel = property(lambda self: self.ctx.parallel)
    chunk_items = property(lambda self: self.ctx.chunk_items)
    worker_peak_rss_kb = property(lambda self: self.ctx.worker_peak_rss_kb)

    def close(self) -> None:
        """Remove a throwaway cache."""
        self.cache.close()

    def __enter__(self) -> Pipeline:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        self.cache.__exit__(exc_type, exc, tb)  # a damaged log's entries are discarded

    def stage_seconds(self) -> dict[str, float]:
        """Exclusive wall seconds per stage of the runs so far."""
        return self.ctx.stage_seconds()

    def stage_cpu_seconds(self) -> dict[str, float]:
        """CPU seconds per stage (see :meth:`RunContext.stage_cpu_seconds`)."""
        return self.ctx.stage_cpu_seconds()

    # one method per command: the command's function over this run's context
    build_map = _command(_build.build_map, takes_executor=True)
    terrain = _command(_terrain.terrain, takes_executor=True)
    plan = _command(_plan.plan)
    sweep = _command(_sweep.sweep, takes_executor=True)

    def batch(self, logs, out_dir, **kwargs):
        """``trailmap batch``: a map folder per log in ``out_dir`` with this pipeline's
        config, sharing its cache folder (keywords: ``pool``, ``cpus_per_log``, ``recover``,
        ``on_row``; see :func:`trailmap.pipeline.commands.batch.batch`)."""
        root = None if self.cache.ephemeral else self.cache.root
        return _batch.batch(self.ctx.config, logs, out_dir, cache_root=root, **kwargs)

    def prepared_map(self, points, traversability, params, labels):
        """The planner's prepared map through the cache (stage ``planning``)."""
        return prepared_map(self.ctx, points, traversability, params, labels)
