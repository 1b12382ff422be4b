"""planning: traversability-biased RRT* (:func:`prepare_map` -> :class:`PreparedMap`, then
:func:`plan_on_map` with an ``on_improve`` callback and a pluggable :class:`EdgeValidator`; or
:func:`plan_path` for both), waypoints for FALCO, the Husky follower model, plan
pictures, and the plan stage end to end (:func:`run_plan`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from trailmap.planning.follower import FollowerResult, follow_path
from trailmap.planning.params import FollowerParams, PlannerParams, WaypointParams
from trailmap.planning.prepared import PreparedMap, prepare_map, prepared_map_key
from trailmap.planning.results import (
    EmptyMapError,
    GoalInObstacleError,
    GoalOffMapError,
    NoValidEdgeError,
    PlanningError,
    PlanResult,
    StartInObstacleError,
    StartOffMapError,
)
from trailmap.planning.waypoints import (
    Waypoints,
    WaypointSchedule,
    plan_waypoints,
    schedule_waypoints,
    select_waypoints,
)

if TYPE_CHECKING:
    from trailmap.planning.rrt_star import (
        EdgeChecker,
        EdgeValidator,
        ImproveCallback,
        plan_on_map,
        plan_path,
    )
    from trailmap.planning.stage import (
        GoalUnreachableError,
        PlanOutcome,
        on_trail_fraction,
        run_plan,
        unreachable_message,
    )

# the end-to-end stage is imported on first use
_PIPELINE = frozenset(
    {"GoalUnreachableError", "PlanOutcome", "on_trail_fraction", "run_plan", "unreachable_message"}
)


# the search (compiled kernels: numba) is imported on first use too, so that reading a
# config does not load the compiler
_SEARCH = frozenset({"EdgeChecker", "EdgeValidator", "ImproveCallback", "plan_on_map", "plan_path"})


def __getattr__(name: str):
    if name in _SEARCH:
        from trailmap.planning import rrt_star

        return getattr(rrt_star, name)
    if name in _PIPELINE:
        from trailmap.planning import stage

        return getattr(stage, name)
    raise AttributeError(f"module 'trailmap.planning' has no attribute {name!r}")


__all__ = [
    "EdgeChecker",
    "EdgeValidator",
    "EmptyMapError",
    "FollowerParams",
    "FollowerResult",
    "GoalInObstacleError",
    "GoalOffMapError",
    "GoalUnreachableError",
    "ImproveCallback",
    "NoValidEdgeError",
    "PlanOutcome",
    "PlanResult",
    "PlannerParams",
    "PlanningError",
    "PreparedMap",
    "StartInObstacleError",
    "StartOffMapError",
    "WaypointParams",
    "WaypointSchedule",
    "Waypoints",
    "follow_path",
    "on_trail_fraction",
    "plan_on_map",
    "plan_path",
    "plan_waypoints",
    "prepare_map",
    "prepared_map_key",
    "run_plan",
    "schedule_waypoints",
    "select_waypoints",
    "unreachable_message",
]
