"""Typed settings of the planning stage: RRT*, waypoint selection and the follower model.

All lengths are metres, times seconds, angles radians, in the ``map`` frame (REP-103/REP-105).
Defaults follow the paper (traversability-biased RRT* in R^3, one waypoint at a time to CMU's
FALCO local planner, Clearpath Husky A200) where it gives a number and are stated choices where
it does not.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from trailmap.settings import Settings


class _Frozen(Settings):
    """A settings model of this module (see :class:`trailmap.settings.Settings`)."""


class PlannerParams(_Frozen):
    """Traversability-biased RRT* (paper §III-D) with this project's departures.

    Departures from a literal reading (all switchable, see :meth:`paper_literal`):
    a sample farther than ``step_m`` from the tree is steered towards (extend by ``step_m`` and
    snap to the nearest map point) instead of being discarded, every edge is checked along its
    length (``edge_check="segment"``) rather than only at its two end nodes, a share of the
    samples comes from the trail (``trail_bias``), and the path is refined below the map-point
    lattice (``continuous_refine``). docs/planner.md describes them and the stop rule.
    """

    step_m: float = Field(2.0, gt=0, description="Step boundary: longest tree edge (m).")
    traversability_weight: float = Field(
        1.0, ge=0, description="W in the edge cost: c += W / mean(T) per edge (paper form)."
    )
    cost_form: Literal["paper", "per_metre"] = Field(
        "paper",
        description=(
            "'paper': d + W / ((T_a + T_b) / 2), no penalty when T_a = T_b = 1; "
            "'per_metre': d * (1 + W * (1 / mean(T) - 1)), a penalty that scales with length."
        ),
    )
    obstacle_threshold: float = Field(
        0.0, ge=0, lt=1, description="Map points with T <= this are obstacles, never vertices."
    )
    goal_bias: float = Field(0.05, ge=0, le=1, description="Probability a sample is the goal.")
    reject_far_samples: bool = Field(
        False,
        description=(
            "Paper-literal: discard a sample farther than step_m from the tree. "
            "False: steer towards it by step_m and snap to the nearest map point."
        ),
    )
    edge_check: Literal["segment", "nodes"] = Field(
        "segment",
        description=(
            "'segment': no obstacle within the clearance of the edge and no unmapped gap "
            "longer than max_gap_m along it; 'nodes' (paper-literal): only the end nodes."
        ),
    )
    robot_half_width_m: float = Field(
        0.35, gt=0, description="Half the robot's width (Husky A200: 0.67 m wide)."
    )
    clearance_m: float | None = Field(
        None,
        gt=0,
        description=(
            "Horizontal distance an edge keeps from every obstacle point (m). None: derived "
            "from the map, max(robot_half_width_m, 0.75 x the measured point spacing), so that "
            "an edge cannot slip between two neighbouring obstacle points of a coarse map."
        ),
    )
    corridor_below_m: float = Field(
        0.5, ge=0, description="Obstacle points down to this far below an edge count."
    )
    corridor_above_m: float = Field(
        1.0, ge=0, description="Obstacle points up to this far above an edge count (robot height)."
    )
    max_gap_m: float | None = Field(
        None,
        gt=0,
        description=(
            "Longest unmapped stretch allowed along an edge: a point of the edge farther than "
            "max_gap_m / 2 from every map point marks a gap. None: derived from the map, "
            "max(0.8, 2 x voxel_size_m, 2.5 x the measured point spacing); a value below about "
            "1.5 x the spacing makes edges fail between the map's own points."
        ),
    )
    voxel_size_m: float = Field(
        0.25,
        ge=0,
        description=(
            "Plan on a voxel-downsampled copy of the map (cell edge, m; 0 = use the map as is). "
            "A voxel keeps the centroid and the minimum T of its points (obstacles survive). "
            "It sets only the sample set's density: the RRT* radius comes from the measured "
            "area of that set, not from this value."
        ),
    )
    snap_tolerance_m: float = Field(
        1.0, gt=0, description="Start and goal snap to a traversable map point within this."
    )
    max_iterations: int | None = Field(
        100_000, ge=1, description="Stop after this many samples (None: no limit)."
    )
    time_budget_s: float | None = Field(
        10.0,
        gt=0,
        description=(
            "Stop after this much time, map preparation included (None: no limit); the "
            "clock is read every iteration, so the budget holds to a few milliseconds."
        ),
    )
    convergence_window: int | None = Field(
        20_000,
        ge=1,
        description=(
            "Stop once a path exists and its cost has not fallen by convergence_rel_tol "
            "for max(convergence_window, convergence_ratio x the iteration of the last such "
            "fall) iterations (None: never stop on convergence). The window grows with the "
            "search: RRT* improves roughly like n^(-1/d), so a plateau that lasts as long as "
            "the whole search before it is a sign of convergence, a short one is not."
        ),
    )
    convergence_ratio: float = Field(
        1.0, ge=0, description="Window growth with the search (see convergence_window)."
    )
    convergence_pool_factor: float = Field(
        3.0,
        ge=0,
        description=(
            "Once the tree covers the informed set (vertices hold convergence_coverage of its "
            "points' T, the measure the samples are drawn from), the window shrinks to "
            "this many samples per point of that set (at least convergence_min_window, at "
            "most convergence_window; still at least "
            "convergence_ratio x the iteration of the last fall): a tree that holds the whole "
            "set only rewires, and a plateau over several samples per point is its optimum. "
            "0: off (the fixed window only)."
        ),
    )
    convergence_coverage: float = Field(
        0.9,
        gt=0,
        le=1,
        description="Share of the informed set's T held by tree vertices that counts as covered.",
    )
    convergence_min_window: int = Field(
        1000, ge=1, description="Shortest window on a covered informed set (iterations)."
    )
    convergence_rel_tol: float = Field(1e-3, ge=0, description="Relative cost change (see above).")
    stall_iterations: int | None = Field(
        20_000,
        ge=1,
        description="Stop when no vertex was added for this many iterations (tree saturated).",
    )
    informed: bool = Field(
        True,
        description=(
            "Once a path of cost c exists, draw samples (still with probability proportional "
            "to T) only from map points x with |x - start| + |x - goal| <= c: no point outside "
            "that ellipsoid can be on a cheaper path, as every edge costs at least its length "
            "(informed RRT*, Gammell et al. 2014)."
        ),
    )
    path_bias: float = Field(
        0.5,
        ge=0,
        lt=1,
        description=(
            "Once a path exists, the share of samples drawn from the map points within "
            "path_tube_m of the best path (with probability proportional to T there as "
            "well); the rest come from the informed set. 0: off."
        ),
    )
    path_tube_m: float | None = Field(
        None, gt=0, description="Radius of that tube around the best path (m; None: step_m)."
    )
    trail_bias: float = Field(
        0.25,
        ge=0,
        lt=1,
        description=(
            "Once a path exists, the share of samples drawn (with probability proportional to "
            "T there as well) from the map's most traversable points in the informed set: "
            "those with T above the trail_quantile of the usable points' T (the trail). Drawn "
            "after the tube share, so the tube gets path_bias x (1 - trail_bias). A trail is "
            "a few per cent of the map but carries the cheapest paths; with samples only "
            "proportional to T, RRT* rarely finds a long trail before it settles on a shorter "
            "path across grass (bench/bench_planner.py: 3x fewer iterations to within 10 % "
            "of the best-known cost on a 200 m, 1 m map). Before the first path the samples "
            "explore the whole map, as without it. 0: off (the paper's sampling)."
        ),
    )
    trail_quantile: float = Field(
        0.85,
        gt=0,
        lt=1,
        description=(
            "The trail is the usable points with T above this quantile of their T (ties at "
            "the quantile count only when nothing lies above it)."
        ),
    )
    continuous_refine: bool = Field(
        True,
        description=(
            "Refine the best path below the map-point lattice: shortcuts, continuous "
            "vertex moves and a corridor search, each vertex taking the height and T of its "
            "nearest planning point, on the same edge cost, step boundary and edge check "
            "(:mod:`trailmap.planning.refine`). Run whenever the search's iteration count "
            "has doubled since the first solution or the last run, and on the final path; "
            "a cheaper refined path is the plan. False: vertices are map points only (the "
            "paper)."
        ),
    )
    refine_budget_share: float = Field(
        0.05,
        ge=0,
        lt=1,
        description=(
            "Most of time_budget_s kept for refining the final path: when the clock stops "
            "the search, it stops early by about three times the last in-search refinement's "
            "time, at most this share of the budget."
        ),
    )
    rewire_factor: float = Field(
        1.1, gt=0, description="Multiplies the RRT* gamma computed from the free-space measure."
    )
    gamma_m: float | None = Field(
        None, gt=0, description="RRT* gamma (m) overriding the computed one."
    )
    rrt_dimension: int = Field(
        2,
        ge=2,
        le=3,
        description=(
            "d in the RRT* radius gamma * (log n / n)^(1/d): the map is a terrain surface, so 2."
        ),
    )
    sample_batch: int = Field(
        4096,
        ge=1,
        description="Samples drawn per vectorised batch, at most (after the sample pool "
        "changes, batches start at 256 and double).",
    )
    seed: int = Field(0, description="Seed of the numpy Generator (same seed, same tree).")

    @model_validator(mode="after")
    def _check(self) -> PlannerParams:
        if (
            self.max_gap_m is not None
            and self.voxel_size_m > 0
            and self.max_gap_m < 2.0 * self.voxel_size_m
        ):
            raise ValueError(
                f"max_gap_m ({self.max_gap_m}) must be at least twice voxel_size_m "
                f"({self.voxel_size_m}), or every edge would see gaps between voxels"
            )
        if self.max_iterations is None and self.time_budget_s is None:
            if self.convergence_window is None:
                raise ValueError("set max_iterations, time_budget_s or convergence_window")
        return self

    @classmethod
    def paper_literal(cls, **overrides) -> PlannerParams:
        """The paper read literally: far samples discarded, edges checked at their nodes only,
        samples proportional to T without a trail share, vertices on map points only."""
        values = {
            "reject_far_samples": True,
            "edge_check": "nodes",
            "trail_bias": 0.0,
            "continuous_refine": False,
            **overrides,
        }
        return cls(**values)


class WaypointParams(_Frozen):
    """Waypoints for CMU's FALCO local planner, which takes one waypoint at a time.

    The path is cut into waypoints at most ``spacing_m`` apart; a waypoint comes earlier where
    the path bends so far that the straight line between two waypoints leaves it by more than
    ``max_deviation_m`` (denser in turns), but never closer than ``min_spacing_m``.
    """

    spacing_m: float = Field(4.0, gt=0, description="Waypoint spacing on straight stretches (m).")
    min_spacing_m: float = Field(1.5, gt=0, description="Closest spacing, in tight turns (m).")
    max_deviation_m: float = Field(
        0.3, gt=0, description="Largest offset of the path from a waypoint-to-waypoint chord (m)."
    )
    corner_angle_rad: float = Field(
        0.5, gt=0, description="A heading change sharper than this is a corner worth a waypoint."
    )
    send_ahead_m: float = Field(
        4.0,
        gt=0,
        description=(
            "Receding horizon: the next waypoint is sent while the current one is still this far "
            "ahead of the robot along the path (FALCO never waits for arrival)."
        ),
    )
    resample_m: float = Field(0.1, gt=0, description="Path resampling step for the search (m).")

    @model_validator(mode="after")
    def _check(self) -> WaypointParams:
        if self.min_spacing_m > self.spacing_m:
            raise ValueError("min_spacing_m must not exceed spacing_m")
        if self.resample_m > self.min_spacing_m / 2:
            raise ValueError("resample_m must be at most half of min_spacing_m")
        return self


class FollowerParams(_Frozen):
    """A kinematic model of the Husky A200 following the path (speed profile along it).

    Speed is the least of the top speed scaled down on low traversability, the turn-rate limit
    over the local curvature, and what the acceleration limits allow from the start (at rest) and
    towards the goal (stop).
    """

    max_speed_mps: float = Field(1.0, gt=0, description="Top speed (Husky A200: 1.0 m/s).")
    max_yaw_rate_rps: float = Field(1.0, gt=0, description="Turn-rate limit (rad/s).")
    max_accel_mps2: float = Field(0.5, gt=0, description="Acceleration / braking limit (m/s^2).")
    low_t_speed_factor: float = Field(
        0.5,
        gt=0,
        le=1,
        description="Speed at T = 0 as a fraction of max speed; linear in T up to 1 at T = 1.",
    )
    turn_smoothing_m: float = Field(
        1.0, gt=0, description="A path corner's heading change is spread over this length (m)."
    )
    ds_m: float = Field(0.1, gt=0, description="Integration step along the path (m).")
    initial_yaw_rad: float | None = Field(
        None, description="Robot yaw at the start (map frame); None: already facing the path."
    )
