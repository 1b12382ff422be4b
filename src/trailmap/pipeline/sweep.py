"""``trailmap sweep-weights``: the paper's Table I study on one map, as one command.

For each weight w and run k: plan at w with seed ``seed + k`` (an iteration limit, no time
limit, so a run's result does not depend on the machine or on ``--jobs``), drive the plan
with the follower model and measure it (:mod:`trailmap.evaluation.sweep`). The map comes from
the pipeline (its cache) when a log is given, so a sweep never re-runs segmentation, terrain
analysis or ICP; the prepared planning map of each w is cached too. Runs go to local worker
processes (``jobs``). Outputs (one folder, swapped into place as a whole): ``sweep.csv`` (one
row per run), ``table.md`` (Table I's layout), ``sweep.json`` (every figure, seeds, versions
and the config), ``metrics.png`` (each metric against w with error bars, the paper's values
beside ours where the route is one of its two) and ``paths.png`` (the map with every driven
path coloured by w).
"""

from __future__ import annotations

import csv
import io
import math
import os
import platform
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from trailmap import __version__
from trailmap.errors import InputError, TrailmapError
from trailmap.evaluation.plots import sweep_metrics_png
from trailmap.evaluation.sweep import (
    PAPER_TABLE_I,
    DriveJudge,
    SweepRun,
    SweepSummary,
    drive_metrics,
    markdown_table,
    summarise,
)
from trailmap.types import TraversabilityMap

__all__ = ["SweepResult", "SweepSpec", "run_sweep"]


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
        bad = [w for w in self.weights if not (math.isfinite(w) and 0.0 <= w <= 1.0)]
        if bad:
            raise InputError(f"--weights {bad[0]:g}: every weight must lie in [0, 1]")
        if not self.weights:
            raise InputError("--weights: give at least one weight, e.g. 0,0.25,0.5,0.75,1")
        if self.runs < 1:
            raise InputError("--runs must be at least 1")


@dataclass(frozen=True)
class SweepResult:
    runs: list[SweepRun]
    summaries: list[SweepSummary]
    table: str
    files: list[Path]


# ------------------------------------------------------------------------------ the workers
_STATE: dict[str, Any] = {}


def _init_pool_worker(*args) -> None:
    """A worker process of ``--jobs N``: ends with the sweep, then :func:`_init_worker`."""
    from trailmap.runtime import die_with_parent

    die_with_parent()
    _init_worker(*args)


def _init_worker(tmap: TraversabilityMap, config, truth, cache_root: str | None) -> None:
    from trailmap.pipeline.runner import Pipeline

    _STATE["map"] = tmap
    _STATE["pipe"] = Pipeline(config, cache=cache_root)
    half = config.planner.robot_half_width_m
    _STATE["judge"] = DriveJudge(tmap.points, tmap.labels, tmap.traversability(0.0),
                                 truth, half)  # obstacles of the map: T(w=0) = 1 - Cg = 0
    _STATE["prepared"] = {}


def _one_run(task: tuple[str, float, int, int, tuple, tuple]) -> SweepRun:
    from trailmap.planning.stage import run_plan

    route, w, k, seed, start, goal = task
    pipe = _STATE["pipe"]
    tmap = _STATE["map"]
    cfg = pipe.config
    planner = cfg.planner.model_copy(update={"seed": seed})
    base = SweepRun(route=route, weight=w, run=k, seed=seed)
    try:
        outcome = run_plan(tmap, goal, start, w, planner=planner, waypoints=cfg.waypoints,
                           follower=cfg.follower, prepare=pipe._prepared_map)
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


# ------------------------------------------------------------------------------ the outputs
def _csv(runs: Sequence[SweepRun]) -> str:
    buf = io.StringIO()
    rows = [r.row() for r in runs]
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


_W_COLOURS = [(150, 30, 30), (0, 120, 255), (160, 0, 160), (0, 0, 0), (200, 200, 0),
              (90, 90, 90)]  # BGR, one per weight (cycled)


def _png(path: Path, img: np.ndarray) -> None:
    import cv2

    from trailmap.fileio import atomic_write_bytes

    atomic_write_bytes(path, cv2.imencode(".png", img)[1].tobytes())


def _colour(i: int) -> tuple[int, int, int]:
    return _W_COLOURS[i % len(_W_COLOURS)]


def _paths_png(path: Path, tmap: TraversabilityMap, runs: Sequence[SweepRun],
               spec: SweepSpec) -> None:
    """Top-down map (T at the map's w) with every driven path coloured by its w, a legend
    band above it and the map's scale bar below."""
    import cv2

    from trailmap.planning.render import render_plan_png

    pts = np.asarray(tmap.points)
    ends = np.array([spec.start, spec.goal], np.float64)
    allxy = np.concatenate([pts[:, :2], ends[:, :2]])
    margin, max_side = 2.0, 4000
    extent = float(np.ptp(allxy, axis=0).max())
    res = min(0.1, max(0.02, extent / 800.0))  # as the map pictures: small maps, finer pixels
    img = render_plan_png(None, pts, traversability=tmap.traversability(),
                          colour_by="traversability", start=ends[0], goal=ends[1],
                          resolution_m=res, margin_m=margin, max_side_px=max_side)
    lo = allxy.min(axis=0) - margin
    hi = allxy.max(axis=0) + margin
    res = max(res, float((hi - lo).max()) / max_side)
    h = int(math.ceil((hi[1] - lo[1]) / res)) + 1
    order = {w: i for i, w in enumerate(spec.weights)}
    for r in runs:
        if r.path_xy:
            xy = np.asarray(r.path_xy)
            q = np.stack([(xy[:, 0] - lo[0]) / res, (h - 1) - (xy[:, 1] - lo[1]) / res], 1)
            cv2.polylines(img, [np.round(q).astype(np.int32)], False,
                          _colour(order[r.weight]), 2, cv2.LINE_AA)
    band = np.full((22 * len(spec.weights) + 34, max(img.shape[1], 260), 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(band, f"driven paths, route {spec.route}", (10, 20), font, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    for i, w in enumerate(spec.weights):
        y = 40 + 22 * i
        cv2.line(band, (10, y), (44, y), _colour(i), 3)
        cv2.putText(band, f"w = {w:g}", (52, y + 5), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if img.shape[1] < band.shape[1]:
        img = np.pad(img, ((0, 0), (0, band.shape[1] - img.shape[1]), (0, 0)),
                     constant_values=255)
    _png(path, np.vstack([band, img]))


def write_sweep_folder(out_dir: Path, runs: list[SweepRun], tmap: TraversabilityMap, spec,
                       config, extra: dict[str, Any], overwrite: bool = False) -> SweepResult:
    """Write the sweep folder (see the module docstring) in one atomic swap."""
    from trailmap.fileio import write_json
    from trailmap.pipeline import outputs

    summaries = summarise(runs)
    table = markdown_table(summaries)
    names = ["sweep.csv", "table.md", "sweep.json", "metrics.png", "paths.png"]

    def write(tmp: Path) -> None:
        (tmp / "sweep.csv").write_text(_csv(runs))
        truth = runs[0].truth if runs and runs[0].truth else "map labels"
        (tmp / "table.md").write_text(
            f"# weight sweep: route {spec.route}, {spec.runs} runs per w (judged on {truth})"
            f"\n\n{table}")
        write_json(tmp / "sweep.json", outputs.strict_json({
            "trailmap_version": __version__, "python": platform.python_version(),
            "spec": asdict(spec), "runs": [r.row() for r in runs],
            "summaries": [asdict(s) for s in summaries],
            "config": config.model_dump(mode="json"), **extra,
        }))
        (tmp / "metrics.png").write_bytes(
            sweep_metrics_png(summaries, spec.route, PAPER_TABLE_I.get(spec.route)))
        _paths_png(tmp / "paths.png", tmap, runs, spec)

    outputs.write_staged(out_dir, "sweep", write, overwrite)
    return SweepResult(runs, summaries, table, [out_dir / n for n in names])


def cpu_jobs(jobs: int | None) -> int:
    return max(1, jobs if jobs else (os.cpu_count() or 1))
