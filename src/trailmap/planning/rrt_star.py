"""Traversability-biased RRT* on a point map (paper §III-D), map frame, metres.

The map is a set of points (N, 3) with traversability T in [0, 1] (0 non-traversable, 1 best),
computed by the caller for the chosen semantic weight w: T(w) = 1 - (w * Cs + (1 - w) * Cg).
Candidates are drawn from the map points with probability proportional to T; T = 0 points are
never vertices. Edge cost (paper form)::

    c(x) = c(parent) + d(parent, x) + W / ((T(parent) + T(x)) / 2)   unless T(parent) = T(x) = 1

Two fixed departures from a literal reading (both switchable in :class:`PlannerParams`): far
samples are steered towards instead of discarded, and edges are checked along their length
(obstacles within the clearance, unmapped gaps) instead of at their nodes only.

Use: :func:`prepare_map` once per map and settings (a :class:`PreparedMap`, which serialises to
a dict of numpy arrays for a cache), then :func:`plan_on_map` per start / goal / seed, with an
``on_improve(cost, path, t)`` callback for the anytime cost and an optional edge validator
(:class:`EdgeValidator`); :func:`plan_path` does both in one call, preparation inside the time
budget.

The RRT* neighbourhood. A new vertex looks for parents and rewires within
``r(n) = min(gamma * (log n / n)^(1/d), step_m)`` with ``gamma = rewire_factor * (2 (1 + 1/d)
mu_free / zeta_d)^(1/d)`` (Karaman & Frazzoli 2011, d = 2 for a terrain surface). ``mu_free`` is
the *measured* measure of the set the search samples: the area the planning points cover
(occupied cells of twice the measured point spacing) times the usable share of those points.
It therefore does not depend on how the map was voxelised: a 1 m survey grid and a 0.25 m voxel
map of the same ground give the same radius. Once a path exists the samples come from the
informed ellipsoid only (still proportional to T there), see :attr:`PlannerParams.informed`.

Sampling departs from a literal reading in two shares, each drawn proportional to T inside its
own set: once a path exists, ``trail_bias`` of the samples come from the trail (the points of
highest T) and ``path_bias`` of the rest from a tube around the best path. Until then the
samples explore the whole map.
:meth:`PlannerParams.paper_literal` turns the trail share off.

The best path is refined below the map-point lattice (:mod:`trailmap.planning.refine`,
``continuous_refine``): its vertices may leave the map points for positions on the mapped
ground, on the same cost and checks. The search stops on convergence once the cost has not
fallen for a window that shrinks to a few samples per point of the informed set when the tree
covers that set (see ``convergence_pool_factor``). The parts live in :mod:`.prepared`,
:mod:`.edges`, :mod:`.snap`, :mod:`.tree`, :mod:`.search` and :mod:`.refine`; this module holds
the entry points. docs/planner.md describes the planner and its benchmark.
"""

from __future__ import annotations

import time

import numpy as np

from trailmap.planning.edges import EdgeChecker, EdgeValidator, edge_costs
from trailmap.planning.params import PlannerParams
from trailmap.planning.prepared import (
    EdgeRaster,
    PreparedMap,
    covered_area,
    derived_clearance,
    derived_max_gap,
    measure_spacing,
    prep_key,
    prepare_map,
    prepared_map_key,
    rrt_radius_gamma,
    voxel_downsample,
)
from trailmap.planning.results import (
    EmptyMapError,
    GoalInObstacleError,
    GoalOffMapError,
    NoValidEdgeError,
    PlanningError,
    PlanResult,
    PlanTiming,
    StartInObstacleError,
    StartOffMapError,
)
from trailmap.planning.search import ImproveCallback, RrtSearch
from trailmap.planning.snap import probe_start, snap_to_map
from trailmap.planning.tree import GrowingIndex, RrtTree, Sampler, trail_points

PlanningMap = PreparedMap  # the former name

__all__ = [
    "EdgeChecker",
    "EdgeRaster",
    "EdgeValidator",
    "EmptyMapError",
    "GoalInObstacleError",
    "GoalOffMapError",
    "GrowingIndex",
    "ImproveCallback",
    "NoValidEdgeError",
    "PlanResult",
    "PlanTiming",
    "PlanningError",
    "PlanningMap",
    "PreparedMap",
    "RrtTree",
    "Sampler",
    "StartInObstacleError",
    "StartOffMapError",
    "covered_area",
    "derived_clearance",
    "derived_max_gap",
    "edge_costs",
    "measure_spacing",
    "plan_on_map",
    "plan_path",
    "prepare_map",
    "prepared_map_key",
    "rrt_radius_gamma",
    "trail_points",
    "voxel_downsample",
]


def plan_path(
    points: np.ndarray,
    traversability: np.ndarray,
    start,
    goal,
    params: PlannerParams | None = None,
    labels: np.ndarray | None = None,
    *,
    on_improve: ImproveCallback | None = None,
    validator: EdgeValidator | None = None,
) -> PlanResult:
    """Plan from ``start`` to ``goal`` with traversability-biased RRT* (map frame, metres).

    ``points`` (N, 3) and ``traversability`` (N,) in [0, 1] describe the map; ``labels`` (N,) are
    carried along for rendering and statistics. ``start`` and ``goal`` are (x, y) or (x, y, z) and
    snap to the nearest usable map point within ``params.snap_tolerance_m``. Raises a
    :class:`PlanningError` subclass (one-line message) for an empty map, a start or goal off the
    map or on an obstacle, or no valid edge out of the start. An unreachable goal returns the
    best partial path (tree vertex closest to the goal) with ``reached=False``. The map
    preparation counts against ``params.time_budget_s``. Deterministic for a given seed when
    stopped by iteration count or convergence; a time budget stops wherever the clock says.
    """
    params = params or PlannerParams()
    t_begin = time.perf_counter()
    pmap = prepare_map(points, traversability, params, labels)
    return plan_on_map(
        pmap, start, goal, params, validator, on_improve=on_improve, started_at=t_begin
    )


def plan_on_map(
    pmap: PreparedMap,
    start,
    goal,
    params: PlannerParams | None = None,
    validator: EdgeValidator | None = None,
    *,
    on_improve: ImproveCallback | None = None,
    started_at: float | None = None,
) -> PlanResult:
    """:func:`plan_path` on an already prepared map (reuse it across seeds or start/goal pairs).

    ``pmap`` must come from :func:`prepare_map` (or :meth:`PreparedMap.from_arrays`) with the
    same preparation settings as ``params`` (voxel size, obstacle threshold, corridor, gap and
    clearance); the time budget starts with this call, or at ``started_at`` (a
    ``time.perf_counter()`` reading, e.g. taken before loading a cached map). ``validator``
    replaces the default
    :class:`EdgeChecker` (see :class:`EdgeValidator`); ``on_improve`` is called at every fall
    of the best cost (see :data:`ImproveCallback`).
    """
    t_begin = time.perf_counter() if started_at is None else started_at
    params = params or PlannerParams()
    if not pmap.matches(params):
        have, want = pmap.settings, prep_key(params)
        diff = ", ".join(f"{k} {have[k]} -> {want[k]}" for k in want if have.get(k) != want[k])
        raise PlanningError(
            f"the prepared map was made with other settings ({diff}): prepare it "
            "again with these planner settings"
        )
    if validator is None:
        validator = EdgeChecker(pmap)
    s_idx, s_snap = snap_to_map(pmap, start, params.snap_tolerance_m, "start")
    g_idx, g_snap = snap_to_map(pmap, goal, params.snap_tolerance_m, "goal")
    if s_idx != g_idx:
        probe_start(pmap, validator, s_idx, params)
    t_search = time.perf_counter()
    search = RrtSearch(pmap, validator, params, s_idx, g_idx, on_improve, t_begin)
    search.run(t_search)
    search.finish(t_search)
    t_end = time.perf_counter()
    tree = search.tree
    n = tree.n
    if search.goal_vertex >= 0:
        reached = True
        path, path_idx, cost = search.best_path()
        path, path_idx = path.copy(), np.asarray(path_idx, dtype=np.int64).copy()
    else:
        d = np.linalg.norm(pmap.points[tree.midx[:n]] - pmap.points[g_idx], axis=1)
        end, reached = int(np.argmin(d)), False
        path_idx = tree.midx[tree.branch(end)].copy()
        path = pmap.points[path_idx].copy()
        cost = float(tree.cost[end])
    timing = PlanTiming(
        prepare_s=t_search - t_begin,
        search_s=t_end - t_search,
        total_s=t_end - t_begin,
        first_solution_s=search.first_solution_s,
    )
    return PlanResult(
        path=path,
        path_indices=path_idx,
        cost=cost,
        reached=reached,
        iterations=search.iterations,
        cost_history=tuple(search.history),
        tree_vertices=pmap.points[tree.midx[:n]].copy(),
        tree_parents=tree.parent[:n].copy(),
        tree_indices=tree.midx[:n].copy(),
        tree_costs=tree.cost[:n].copy(),
        map_points=pmap.points,
        map_traversability=pmap.traversability,
        map_labels=pmap.labels,
        start=pmap.points[s_idx].copy(),
        goal=pmap.points[g_idx].copy(),
        start_index=s_idx,
        goal_index=g_idx,
        start_snap_m=s_snap,
        goal_snap_m=g_snap,
        distance_to_goal_m=float(np.linalg.norm(path[-1] - pmap.points[g_idx])),
        stop_reason=search.stop_reason,
        timing=timing,
        radius_gamma_m=search.gamma,
    )

