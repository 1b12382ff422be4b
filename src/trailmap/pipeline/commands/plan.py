"""``trailmap plan``: a map folder and a goal -> the plan folder."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

from trailmap.io.mapfile import load_map, load_map_meta, map_folder
from trailmap.pipeline import outputs
from trailmap.pipeline.context import RunContext
from trailmap.pipeline.stage_runs import prepared_map

__all__ = ["plan"]


def plan(
    ctx: RunContext,
    map_dir: str | Path,
    goal,
    start=None,
    weight: float | None = None,
    out_dir: str | Path | None = None,
    *,
    progress_text: Callable[[str], None] | None = None,
    on_improve: Callable[[float, np.ndarray, float], None] | None = None,
):
    """Plan on a map folder with the config's planner, waypoint and follower settings;
    writes the plan folder (default: ``plan/`` beside the map folder). The prepared
    planning map (downsampled map, k-d trees, edge raster) is cached, keyed by the map's
    content at this w and the preparation settings, so repeated plans pay for it once.
    ``on_improve(cost, path, t)`` sees every improvement of the best cost. Returns
    (:class:`~trailmap.planning.stage.PlanOutcome`, the files written)."""
    from trailmap.planning.stage import run_plan

    cfg = ctx.config
    target = Path(out_dir) if out_dir is not None else map_folder(map_dir).parent / "plan"
    outputs.check_output_folder(target, "plan", ctx.overwrite)
    tmap = load_map(map_dir)
    stamp_ns = int(load_map_meta(map_dir).get("stamp_ns", 0) or 0)
    outcome = run_plan(tmap, goal, start, weight, planner=cfg.planner,
                       waypoints=cfg.waypoints, follower=cfg.follower, stamp_ns=stamp_ns,
                       progress=progress_text, on_improve=on_improve,
                       prepare=partial(prepared_map, ctx))
    if progress_text is not None:
        progress_text("writing outputs")
    paths = outputs.write_plan_folder(outcome, tmap, target, ctx.overwrite)
    return outcome, paths
