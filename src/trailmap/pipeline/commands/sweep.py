"""``trailmap sweep-weights``: the paper's Table I study on one map, as one command.

For each weight w and run k: plan at w with seed ``seed + k`` (an iteration limit, no time
limit, so a run's result does not depend on the machine or on the number of jobs), drive the
plan with the follower model and measure it (:mod:`trailmap.evaluation.sweep`). The map comes
from the pipeline (its cache) when a log is given, so a sweep never re-runs segmentation,
terrain analysis or ICP; the prepared planning map of each w is cached too. Runs go to a task
pool (:mod:`trailmap.pipeline.pools`: local worker processes, ``jobs``, or a Ray cluster); a
sweep over several recordings sends all their runs as one set of tasks. The outputs are written
by :mod:`trailmap.pipeline.sweep_folder`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from trailmap.errors import ConfigKeyError, InputError, TrailmapError
from trailmap.evaluation.ground_truth import find_truth, route_polyline
from trailmap.evaluation.sweep import DriveJudge, SweepRun, drive_metrics
from trailmap.io.mapfile import load_map
from trailmap.pipeline import outputs
from trailmap.pipeline.cache import StageCache
from trailmap.pipeline.commands.build_map import build_map
from trailmap.pipeline.context import RunContext
from trailmap.pipeline.executor import Executor
from trailmap.pipeline.pools import LocalPool, TaskPool
from trailmap.pipeline.stage_runs import prepared_map
from trailmap.pipeline.sweep_folder import SweepResult, write_sweep_folder, write_sweeps_folder
from trailmap.types import TraversabilityMap

__all__ = ["SweepSpec", "run_sweeps", "sweep"]


def check_weights(weights: Sequence[float]) -> None:
    """A ConfigKeyError of ``sweep.weights`` unless there is at least one and each lies in
    [0, 1]."""
    bad = [w for w in weights if not (math.isfinite(w) and 0.0 <= w <= 1.0)]
    if bad:
        raise ConfigKeyError(f"{{sweep.weights}} {bad[0]:g}: every weight must lie in [0, 1]")
    if not weights:
        raise ConfigKeyError("{sweep.weights}: give at least one weight, e.g. 0,0.5,1")


@dataclass(frozen=True)
class SweepSpec:
    """What to sweep: weights in [0, 1], runs per weight, first seed, the route's name (for the
    tables) and its start and goal (map frame, m), planner iterations per run."""

    weights: tuple[float, ...]
    runs: int
    seed: int
    route: str
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    iterations: int

    def __post_init__(self) -> None:
        check_weights(self.weights)
        if self.runs < 1:
            raise ConfigKeyError("{sweep.runs} must be at least 1")


_STATE: dict[str, Any] = {}


def _init_worker(maps: dict[str, tuple[TraversabilityMap, Any]], config,
                 cache_root: str | None) -> None:
    """A sweep worker (this process, a local process or a Ray worker): the maps of the sweep
    (by recording name, each with its truth raster or None), the config and the cache."""
    _STATE["maps"] = maps
    _STATE["ctx"] = RunContext(config, StageCache(cache_root))
    _STATE["judges"] = {}


def _judge(name: str) -> DriveJudge:
    if name not in _STATE["judges"]:
        tmap, truth = _STATE["maps"][name]
        half = _STATE["ctx"].config.planner.robot_half_width_m
        _STATE["judges"][name] = DriveJudge(tmap.points, tmap.labels, tmap.traversability(0.0),
                                            truth, half)  # obstacles: T(w=0) = 1 - Cg = 0
    return _STATE["judges"][name]


def _one_run(task: tuple[str, str, float, int, int, tuple, tuple]) -> SweepRun:
    from trailmap.planning.stage import run_plan

    name, route, w, k, seed, start, goal = task
    ctx = _STATE["ctx"]
    tmap = _STATE["maps"][name][0]
    cfg = ctx.config
    planner = cfg.planner.model_copy(update={"seed": seed})
    # every run says what it is judged on, a failed one too (the tables take it from any run)
    base = SweepRun(route=route, weight=w, run=k, seed=seed, truth=_judge(name).kind)
    try:
        outcome = run_plan(tmap, goal, start, w, planner=planner, waypoints=cfg.waypoints,
                           follower=cfg.follower, prepare=partial(prepared_map, ctx))
    except TrailmapError as exc:
        return replace(base, error=str(exc).splitlines()[0])
    p = outcome.plan
    fol = outcome.schedule.follower
    straight = float(np.linalg.norm(p.goal - p.start))
    if not p.reached:
        return replace(base, error=f"goal not reached ({p.distance_to_goal_m:.1f} m short, "
                       f"{p.stop_reason})", plan_time_s=p.timing.total_s)
    m = drive_metrics(_judge(name), fol.positions)
    return replace(
        base, reached=True, time_s=float(fol.total_time_s), plan_time_s=p.timing.total_s,
        cost=float(p.cost), straight_line_m=straight,
        path_xy=np.round(fol.positions[:, :2], 3).tolist(), **m,
    )


def _sweep_config(config, iterations: int):
    """The config of the runs: ``iterations`` samples, no time limit (repeatable)."""
    cfg = config.with_options(planner__max_iterations=iterations)
    return cfg.model_copy(update={"planner": cfg.planner.model_copy(
        update={"time_budget_s": None})})


def _tasks(name: str, spec: SweepSpec) -> list[tuple]:
    return [(name, spec.route, float(w), k, spec.seed + k, spec.start, spec.goal)
            for w in spec.weights for k in range(spec.runs)]


def run_sweeps(
    items: Sequence[tuple[str, TraversabilityMap, Any, SweepSpec]],
    config,
    *,
    pool: TaskPool | None = None,
    cache_root: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, list[SweepRun]]:
    """Every (w, run) of each (name, map, truth raster or None, spec) of ``items``, as one set
    of tasks on ``pool`` (default: this process); the runs of each name in task order,
    whatever the pool."""
    iterations = {spec.iterations for *_rest, spec in items}
    if len(iterations) != 1:
        raise ConfigKeyError("{sweep.iterations}: one value for every recording of a sweep")
    cfg = _sweep_config(config, iterations.pop())
    maps = {name: (tmap, truth) for name, tmap, truth, _spec in items}
    tasks = [t for name, _m, _t, spec in items for t in _tasks(name, spec)]
    done = 0

    def arrived(_i: int, _run: SweepRun) -> None:
        nonlocal done
        done += 1
        if progress:
            progress(done, len(tasks))

    pool = pool or LocalPool(1)
    runs = pool.map(_one_run, tasks, setup=_init_worker, setup_args=(maps, cfg, cache_root),
                    on_result=arrived)
    out: dict[str, list[SweepRun]] = {name: [] for name, *_rest in items}
    for task, run in zip(tasks, runs, strict=True):
        out[task[0]].append(run)
    return out


def sweep(
    ctx: RunContext,
    log_or_map: str | Path | Sequence[str | Path],
    out_dir: str | Path,
    *,
    weights: Sequence[float] | None = None,
    runs: int | None = None,
    route: str | None = None,
    start=None,
    goal=None,
    seed: int | None = None,
    iterations: int | None = None,
    jobs: int = 1,
    pool: TaskPool | None = None,
    progress: Callable[[int, int], None] | None = None,
    recover: bool = False,
    executor: Executor | None = None,
) -> SweepResult:
    """The weight study (``trailmap sweep-weights``) on a map folder, or on a log whose map
    the pipeline builds (from its cache), or on several of them. ``route`` names a route of
    the recording's world (start and goal its ends), else ``start`` and ``goal`` (map frame,
    m). With a recording with ground truth the runs are judged on it. ``weights``, ``runs``,
    ``iterations`` (None: the config's ``sweep`` section) and ``seed`` (None:
    ``planner.seed``). The runs go to ``pool`` (default: ``jobs`` local processes). With one
    recording ``out_dir`` is its sweep folder; with several it holds one sweep folder per
    recording and the combined table (see :mod:`trailmap.pipeline.sweep_folder`). Returns a
    :class:`~trailmap.pipeline.sweep_folder.SweepResult` (the combined one for several)."""
    cfg = ctx.config
    outputs.check_output_folder(out_dir, "sweep", ctx.overwrite)
    spec_weights = tuple(float(w) for w in (cfg.sweep.weights if weights is None else weights))
    check_weights(spec_weights)  # before any work
    many = not isinstance(log_or_map, str | Path)
    paths = [Path(p) for p in (log_or_map if many else [log_or_map])]
    if not paths:
        raise InputError("give a recording or a map folder")
    for path in paths:
        if not path.exists():
            raise InputError(f"{path}: not found (give a recording or a map folder)")
    if route is None and (start is None or goal is None):
        raise ConfigKeyError("give {sweep.route} NAME, or {sweep.start} X Y Z and "
                             "{sweep.goal} X Y Z")
    items = []
    names = outputs.folder_names(paths, reserved=("sweep.csv", "sweep.json", "table.md"))
    for name, path in zip(names, paths, strict=True):
        tmap, truth = _map_of(ctx, path, recover, executor)
        s0, g0 = route_ends(truth, route, tmap) if route is not None else (start, goal)
        spec = SweepSpec(spec_weights, int(cfg.sweep.runs if runs is None else runs),
                         int(cfg.planner.seed if seed is None else seed),
                         route or "custom", tuple(map(float, s0)), tuple(map(float, g0)),
                         int(cfg.sweep.iterations if iterations is None else iterations))
        items.append((name, path, tmap, truth, spec))
    root = None if ctx.cache.ephemeral else str(ctx.cache.root)
    pool = pool or LocalPool(jobs)
    results = run_sweeps([(n, m, None if t is None else t.raster, s)
                          for n, _p, m, t, s in items], cfg,
                         pool=pool, cache_root=root, progress=progress)
    counters = {k: asdict(v) for k, v in ctx.counters.items()}
    extra = {"counters": counters, "jobs": pool.workers, "executor": pool.label}
    if not many:
        name, path, tmap, _truth, spec = items[0]
        return write_sweep_folder(Path(out_dir), results[name], tmap, spec, cfg,
                                  {"log_or_map": str(path), **extra}, ctx.overwrite)
    return write_sweeps_folder(Path(out_dir), [(n, str(p), m, s, results[n])
                                               for n, p, m, _t, s in items], cfg, extra,
                               ctx.overwrite)


def _map_of(ctx: RunContext, path: Path, recover: bool, executor: Executor | None):
    """The map of a map folder, or of a recording (built or from the cache), with the
    recording's ground truth (None for a map folder or a recording without)."""
    if (path.is_dir() and (path / "map.npz").is_file()) or path.suffix == ".npz":
        return load_map(path), None
    tmap = build_map(ctx, path, None, recover=recover, executor=executor).map
    return tmap, find_truth(path)


def route_ends(truth, route: str, tmap: TraversabilityMap, on_map_m: float = 0.5):
    """Start and goal (map frame = the recorded world's frame, m) of a route of the world the
    recording was made in: its first and last points that lie on the map (a map point within
    ``on_map_m``: the robot's own start is usually not mapped, the camera sees from 0.5 m
    ahead), at the map's height there."""
    if truth is None:
        raise ConfigKeyError(f"{{sweep.route}} {route}: only a recording with ground truth (a "
                             "simulator recording) names routes; give {sweep.start} X Y Z and "
                             "{sweep.goal} X Y Z")
    xy = route_polyline(truth, route)
    tree = cKDTree(np.asarray(tmap.points)[:, :2])
    dist, idx = tree.query(xy)
    on_map = np.flatnonzero(dist <= on_map_m)
    if len(on_map) < 2:
        raise ConfigKeyError(f"{{sweep.route}} {route}: the route does not run over this map "
                             f"(no map point within {on_map_m} m of it); give {{sweep.start}} "
                             "X Y Z and {sweep.goal} X Y Z")
    ends = []
    for k in (on_map[0], on_map[-1]):
        ends.append((float(xy[k][0]), float(xy[k][1]), float(tmap.points[idx[k], 2])))
    return ends[0], ends[1]
