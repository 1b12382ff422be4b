"""Errors and results of the RRT* planner (map frame, metres, seconds)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from trailmap.errors import TrailmapError

# --------------------------------------------------------------------------------------------
# errors


class PlanningError(TrailmapError):
    """A planning request that cannot be served as given (map, start or goal)."""


class EmptyMapError(PlanningError):
    """The map has no points, or none that the robot may drive on."""


class StartOffMapError(PlanningError):
    """No map point lies within the snap tolerance of the start."""


class StartInObstacleError(PlanningError):
    """The start lies on an obstacle (T = 0) or has no usable map point within the tolerance."""


class GoalOffMapError(PlanningError):
    """No map point lies within the snap tolerance of the goal."""


class GoalInObstacleError(PlanningError):
    """The goal lies on an obstacle (T = 0) or has no usable map point within the tolerance."""


class NoValidEdgeError(PlanningError):
    """No edge out of the start passes the edge check: the tree could never grow."""


# --------------------------------------------------------------------------------------------
# results


@dataclass(frozen=True)
class PlanTiming:
    """Wall-clock seconds spent preparing (map preparation when :func:`plan_path` did it, start
    and goal snapping) and searching; ``total_s`` is what the time budget bounds."""

    prepare_s: float
    search_s: float
    total_s: float
    first_solution_s: float | None


@dataclass(frozen=True)
class PlanResult:
    """An RRT* plan in the ``map`` frame (metres).

    ``path`` (K, 3) runs from the snapped start to the snapped goal, or, when ``reached`` is
    False, to the tree vertex closest to the goal (the best partial path). ``path_indices`` index
    the planning map (``map_points``, the voxel-downsampled copy the search ran on): the path's
    vertices themselves, or, for a path refined below the lattice (``continuous_refine``), the
    planning points they lift to (horizontally nearest; the vertex has its height and T;
    ``cost`` is then the refined path's). The tree (always on planning points) is
    ``tree_vertices`` (M, 3) with ``tree_parents`` (M,) (-1 at the root, vertex 0 = start) and
    ``tree_indices`` (M,) into the planning map, ``tree_costs`` (M,) the cost-to-come of each
    vertex. ``cost_history`` lists (seconds since the search began, iteration, best cost) at
    every improvement of the cost to the goal. ``radius_gamma_m`` is the RRT* gamma used.
    """

    path: np.ndarray
    path_indices: np.ndarray
    cost: float
    reached: bool
    iterations: int
    cost_history: tuple[tuple[float, int, float], ...]
    tree_vertices: np.ndarray
    tree_parents: np.ndarray
    tree_indices: np.ndarray
    tree_costs: np.ndarray
    map_points: np.ndarray
    map_traversability: np.ndarray
    map_labels: np.ndarray | None
    start: np.ndarray
    goal: np.ndarray
    start_index: int
    goal_index: int
    start_snap_m: float
    goal_snap_m: float
    distance_to_goal_m: float
    stop_reason: str
    timing: PlanTiming
    radius_gamma_m: float = math.nan

    @property
    def path_length_m(self) -> float:
        """Length of the path polyline (m)."""
        if len(self.path) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.path, axis=0), axis=1).sum())

    @property
    def path_traversability(self) -> np.ndarray:
        """T at the path's vertices (K,)."""
        return self.map_traversability[self.path_indices]

    def tree_edges(self) -> np.ndarray:
        """(M - 1, 2, 3) tree edges as (parent, child) point pairs."""
        child = np.flatnonzero(self.tree_parents >= 0)
        return np.stack(
            [self.tree_vertices[self.tree_parents[child]], self.tree_vertices[child]], axis=1
        )

