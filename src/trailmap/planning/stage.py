"""The planning stage: a traversability map and a goal in, a plan out (typed values only).

:func:`run_plan` computes T(w) on the map, runs the traversability-biased RRT*
(:func:`~trailmap.planning.rrt_star.plan_path`), cuts the path into waypoints for FALCO and
schedules them receding-horizon with the Husky follower model
(:func:`~trailmap.planning.waypoints.plan_waypoints`). Its files (plan.mcap, plan.png,
plan.json) are written by the pipeline (:mod:`trailmap.pipeline.outputs`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from trailmap.classes import TrailClass
from trailmap.errors import InputError
from trailmap.planning.follower import resample_path
from trailmap.planning.params import FollowerParams, PlannerParams, WaypointParams
from trailmap.planning.rrt_star import (
    EmptyMapError,
    ImproveCallback,
    PlanningError,
    PlanResult,
    PreparedMap,
    plan_on_map,
    prepare_map,
)
from trailmap.planning.waypoints import WaypointSchedule, plan_waypoints
from trailmap.types import TraversabilityMap

__all__ = [
    "ON_TRAIL_CLASSES",
    "GoalUnreachableError",
    "PlanOutcome",
    "on_trail_fraction",
    "run_plan",
    "unreachable_message",
]

ON_TRAIL_CLASSES = (int(TrailClass.TRAIL), int(TrailClass.ROUGH_TRAIL))


class GoalUnreachableError(PlanningError):
    """The search ended without reaching the goal; the best partial path was written."""

    exit_code = 3


@dataclass(frozen=True)
class PlanOutcome:
    """A plan on a traversability map, map frame, metres, seconds.

    ``plan`` is the RRT* result (on the voxel-downsampled planning map), ``schedule`` the
    waypoints with their send times and the follower's drive, ``weight`` the semantic weight w
    and ``planner`` the RRT* settings used. ``start_query`` / ``goal_query`` are what
    was asked for (before snapping; ``plan.start`` / ``plan.goal`` are the snapped points).
    ``on_trail_fraction`` is the share of the path length whose nearest map point is trail or
    rough trail. ``stamp_ns`` is the plan's start time: send times are relative to it.
    """

    plan: PlanResult
    schedule: WaypointSchedule
    weight: float
    start_query: np.ndarray
    goal_query: np.ndarray
    on_trail_fraction: float
    stamp_ns: int
    planner: PlannerParams
    frame_id: str = "map"

    @property
    def length_m(self) -> float:
        """Length of the dense path (m)."""
        return self.plan.path_length_m

    @property
    def time_s(self) -> float:
        """The follower model's estimated driving time for the path (s)."""
        return self.schedule.total_time_s

    @property
    def cost(self) -> float:
        return self.plan.cost

    @property
    def iterations(self) -> int:
        return self.plan.iterations

    @property
    def send_stamps_ns(self) -> np.ndarray:
        """header.stamp (ns) of each ``/way_point`` message: plan start + send time, strictly
        increasing (ties broken by 1 ns)."""
        t = self.stamp_ns + np.round(self.schedule.send_times_s * 1e9).astype(np.int64)
        # a tie-break of +1 ns per repeat keeps the order and stays within 1 us of the schedule
        return np.maximum.accumulate(t - np.arange(len(t))) + np.arange(len(t))

    def summary(self) -> dict[str, Any]:
        """The plan's numbers as plain JSON-ready values."""
        p = self.plan
        return {
            "reached": bool(p.reached),
            "weight": float(self.weight),
            "length_m": self.length_m,
            "on_trail_fraction": self.on_trail_fraction,
            "estimated_time_s": self.time_s,
            "cost": self.cost,
            "iterations": self.iterations,
            "stop_reason": p.stop_reason,
            "first_solution_s": p.timing.first_solution_s,
            "plan_time_s": p.timing.total_s,
            "distance_to_goal_m": p.distance_to_goal_m,
            "start_query": self.start_query.tolist(),
            "goal_query": self.goal_query.tolist(),
            "start": p.start.tolist(),
            "goal": p.goal.tolist(),
            "seed": self.planner.seed,
            "stamp_ns": int(self.stamp_ns),
            "frame_id": self.frame_id,
            "waypoints": self.schedule.points.tolist(),
            "send_times_s": self.schedule.send_times_s.tolist(),
        }


_ON_TRAIL_DS_M = 0.1  # resampling step of the path for on_trail_fraction (m)


def on_trail_fraction(path: np.ndarray, map_points: np.ndarray, labels: np.ndarray) -> float:
    """Share (0..1) of the length of ``path`` (K, 3) whose nearest map point is labelled trail
    or rough trail; the path is resampled every 0.1 m and each piece judged at its middle. A
    path of zero length counts by its one point."""
    tree = cKDTree(np.asarray(map_points, dtype=np.float64))
    on_trail = np.isin(np.asarray(labels), ON_TRAIL_CLASSES)
    path = np.asarray(path, dtype=np.float64)
    arc, pts = resample_path(path, _ON_TRAIL_DS_M)
    if len(arc) < 2:
        _, i = tree.query(pts[0])
        return float(on_trail[int(i)])
    mids = 0.5 * (pts[1:] + pts[:-1])
    seg = np.diff(arc)
    _, idx = tree.query(mids)
    return float(seg[on_trail[idx]].sum() / seg.sum())


def run_plan(
    tmap: TraversabilityMap,
    goal,
    start=None,
    weight: float | None = None,
    *,
    planner: PlannerParams | None = None,
    waypoints: WaypointParams | None = None,
    follower: FollowerParams | None = None,
    stamp_ns: int = 0,
    progress: Callable[[str], None] | None = None,
    on_improve: ImproveCallback | None = None,
    prepare: Callable[..., PreparedMap] | None = None,
) -> PlanOutcome:
    """Plan from ``start`` to ``goal`` ((3,), map frame, metres) on ``tmap``.

    ``start`` defaults to the translation of the map's ``start`` pose (the recording's first
    pose); both snap to the nearest traversable map point within the planner's tolerance.
    ``weight`` overrides the map's w (T(w) is recomputed from Cs and Cg; nothing is rebuilt).
    ``stamp_ns`` is the plan's start time for the outputs; ``on_improve(cost, path, t)`` is
    called at every fall of the best cost; ``prepare(points, traversability, params, labels)``
    replaces :func:`~trailmap.planning.rrt_star.prepare_map` (e.g. a cached one); its time
    counts against the planner's time budget.
    An unreachable goal is not an error here: the outcome then holds the best partial path with
    ``plan.reached`` False. Raises a one-line :class:`PlanningError` for an empty map, a start or
    goal off the map or in an obstacle, or a bad weight.
    """
    say = progress or (lambda _msg: None)
    planner = planner or PlannerParams()
    waypoints = waypoints or WaypointParams()
    follower = follower or FollowerParams()
    w = tmap.weight if weight is None else float(weight)
    if not (math.isfinite(w) and 0.0 <= w <= 1.0):
        raise PlanningError(f"weight w must lie in [0, 1], got {w}")
    if len(tmap) == 0:
        raise EmptyMapError("the map has no points: nothing to plan on; rebuild the map")
    if start is None:
        if tmap.start is None:
            raise InputError("the map has no start pose: give the start with --start X Y Z")
        start = np.asarray(tmap.start, dtype=np.float64)[:3, 3]
    start_q = _point3(start, "start")
    goal_q = _point3(goal, "goal")
    t_begin = time.perf_counter()
    t = tmap.traversability(w)
    say(f"preparing the planning map (w = {w:g})")
    pmap = (prepare or prepare_map)(tmap.points, t, planner, tmap.labels)
    say(f"planning (RRT*, w = {w:g})")
    plan = plan_on_map(pmap, start_q, goal_q, planner, on_improve=on_improve,
                       started_at=t_begin)
    say("waypoints")
    schedule = plan_waypoints(plan.path, plan.path_traversability, waypoints, follower)
    share = on_trail_fraction(plan.path, tmap.points, tmap.labels)
    return PlanOutcome(
        plan=plan,
        schedule=schedule,
        weight=w,
        start_query=start_q,
        goal_query=goal_q,
        on_trail_fraction=share,
        stamp_ns=int(stamp_ns),
        planner=planner,
        frame_id=tmap.frame_id,
    )


def _point3(value, what: str) -> np.ndarray:
    q = np.asarray(value, dtype=np.float64).ravel()
    if q.shape != (3,) or not np.isfinite(q).all():
        raise PlanningError(f"{what} must be three finite numbers x y z (map frame, metres)")
    return q


def unreachable_message(outcome: PlanOutcome) -> str:
    """One line telling the user that (and why, as far as known) the goal was not reached."""
    p = outcome.plan
    g = ", ".join(f"{v:.2f}" for v in p.goal)
    if p.stop_reason == "stalled":
        why = "the tree stopped growing, so the goal is likely cut off by obstacles or gaps"
        hint = "pick a goal on the start's side or check the map"
    else:
        why = f"the search stopped ({p.stop_reason}) before reaching it"
        hint = "raise --iterations / --time-budget, or pick another goal"
    return (
        f"goal ({g}) not reached: {why}; the best partial path ends "
        f"{p.distance_to_goal_m:.2f} m from it and was written anyway; {hint}"
    )


