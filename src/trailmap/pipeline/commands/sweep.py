"""``trailmap sweep-weights``: the paper's Table I study on one map, as one command.

For each weight w and run k: plan at w with seed ``seed + k`` (an iteration limit, no time
limit, so a run's result does not depend on the machine or on the number of jobs), drive the
plan with the follower model and measure it (:mod:`trailmap.evaluation.sweep`). The map comes
from the pipeline (its cache) when a log is given, so a sweep never re-runs segmentation,
terrain analysis or ICP; the prepared planning map of each w is cached too. Runs go to local
worker processes (``jobs``); the outputs are written by :mod:`trailmap.pipeline.sweep_folder`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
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
from trailmap.pipeline.stage_runs import prepared_map
from trailmap.pipeline.sweep_folder import SweepResult, write_sweep_folder
from trailmap.types import TraversabilityMap

__all__ = ["SweepSpec", "run_sweep", "sweep"]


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


def _init_pool_worker(*args) -> None:
    """A worker process of ``--jobs N``: ends with the sweep, then :func:`_init_worker`."""
    from trailmap.runtime import die_with_parent

    die_with_parent()
    _init_worker(*args)


def _init_worker(tmap: TraversabilityMap, config, truth, cache_root: str | None) -> None:
    _STATE["map"] = tmap
    _STATE["ctx"] = RunContext(config, StageCache(cache_root))
    half = config.planner.robot_half_width_m
    _STATE["judge"] = DriveJudge(tmap.points, tmap.labels, tmap.traversability(0.0),
                                 truth, half)  # obstacles of the map: T(w=0) = 1 - Cg = 0
    _STATE["prepared"] = {}


def _one_run(task: tuple[str, float, int, int, tuple, tuple]) -> SweepRun:
    from trailmap.planning.stage import run_plan

    route, w, k, seed, start, goal = task
    ctx = _STATE["ctx"]
    tmap = _STATE["map"]
    cfg = ctx.config
    planner = cfg.planner.model_copy(update={"seed": seed})
    base = SweepRun(route=route, weight=w, run=k, seed=seed)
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
    m = drive_metrics(_STATE["judge"], fol.positions)
    return replace(
        base, reached=True, time_s=float(fol.total_time_s), plan_time_s=p.timing.total_s,
        cost=float(p.cost), straight_line_m=straight,
        path_xy=np.round(fol.positions[:, :2], 3).tolist(), **m,
    )


def run_sweep(
    tmap: TraversabilityMap,
    config,
    spec: SweepSpec,
    *,
    truth=None,
    jobs: int = 1,
    cache_root: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[SweepRun]:
    """Every (w, run) of ``spec`` on ``tmap``; the order of the result is the task order,
    whatever ``jobs`` is."""
    cfg = config.with_options(planner__max_iterations=spec.iterations)
    cfg = cfg.model_copy(update={"planner": cfg.planner.model_copy(
        update={"time_budget_s": None})})
    tasks = [(spec.route, float(w), k, spec.seed + k, spec.start, spec.goal)
             for w in spec.weights for k in range(spec.runs)]
    out: list[SweepRun] = []
    if jobs <= 1:
        _init_worker(tmap, cfg, truth, cache_root)
        for i, t in enumerate(tasks, 1):
            out.append(_one_run(t))
            if progress:
                progress(i, len(tasks))
        return out
    with ProcessPoolExecutor(jobs, initializer=_init_pool_worker,
                             initargs=(tmap, cfg, truth, cache_root)) as ex:
        for i, r in enumerate(ex.map(_one_run, tasks), 1):
            out.append(r)
            if progress:
                progress(i, len(tasks))
    return out


def sweep(
    ctx: RunContext,
    log_or_map: str | Path,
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
    progress: Callable[[int, int], None] | None = None,
    recover: bool = False,
    executor: Executor | None = None,
) -> SweepResult:
    """The weight study (``trailmap sweep-weights``) on a map folder, or on a log whose map
    the pipeline builds (from its cache). ``route`` names a route of the recording's
    world (start and goal its ends), else ``start`` and ``goal`` (map frame, m). With a
    recording with ground truth the runs are judged on it. ``weights``, ``runs``,
    ``iterations`` (None: the config's ``sweep`` section) and ``seed`` (None:
    ``planner.seed``). Returns a :class:`~trailmap.pipeline.sweep_folder.SweepResult`."""
    cfg = ctx.config
    outputs.check_output_folder(out_dir, "sweep", ctx.overwrite)
    spec_weights = tuple(float(w) for w in (cfg.sweep.weights if weights is None else weights))
    check_weights(spec_weights)  # before any work
    path = Path(log_or_map)
    if not path.exists():
        raise InputError(f"{path}: not found (give a recording or a map folder)")
    truth = None
    if (path.is_dir() and (path / "map.npz").is_file()) or path.suffix == ".npz":
        tmap = load_map(path)
    else:
        tmap = build_map(ctx, path, None, recover=recover, executor=executor).map
        truth = find_truth(path)
    if route is not None:
        start, goal = route_ends(truth, route, tmap)
    elif start is None or goal is None:
        raise ConfigKeyError("give {sweep.route} NAME, or {sweep.start} X Y Z and "
                             "{sweep.goal} X Y Z")
    spec = SweepSpec(spec_weights, int(cfg.sweep.runs if runs is None else runs),
                     int(cfg.planner.seed if seed is None else seed),
                     route or "custom", tuple(map(float, start)), tuple(map(float, goal)),
                     int(cfg.sweep.iterations if iterations is None else iterations))
    root = None if ctx.cache.ephemeral else str(ctx.cache.root)
    results = run_sweep(tmap, cfg, spec, truth=None if truth is None else truth.raster,
                        jobs=jobs, cache_root=root, progress=progress)
    counters = {k: asdict(v) for k, v in ctx.counters.items()}
    return write_sweep_folder(Path(out_dir), results, tmap, spec, cfg,
                              {"log_or_map": str(path), "counters": counters, "jobs": jobs},
                              ctx.overwrite)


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
