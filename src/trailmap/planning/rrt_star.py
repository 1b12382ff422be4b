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
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from trailmap.errors import TrailmapError
from trailmap.planning.follower import segment_offsets
from trailmap.planning.params import PlannerParams

__all__ = [
    "EdgeChecker",
    "EdgeValidator",
    "EmptyMapError",
    "GoalInObstacleError",
    "GoalOffMapError",
    "ImproveCallback",
    "NoValidEdgeError",
    "PlanResult",
    "PlanTiming",
    "PlanningError",
    "PlanningMap",
    "PreparedMap",
    "StartInObstacleError",
    "StartOffMapError",
    "edge_costs",
    "plan_on_map",
    "plan_path",
    "prepare_map",
    "prepared_map_key",
    "rrt_radius_gamma",
    "trail_points",
    "voxel_downsample",
]

_ZETA = {2: math.pi, 3: 4.0 * math.pi / 3.0}  # volume of the unit d-ball
_KD_REBUILD_MIN = 256
_RASTER_MAX_CELLS = 4_000_000  # edge-check raster size cap (coarser cells beyond)
_LAZY_MIN = 6  # neighbourhoods up to this size are checked in one batch
_LAZY_FIRST = 4  # otherwise: the cheapest parents first, plus possible rewires
_SPACING_SAMPLE = 20_000  # points used to measure the point spacing
_INFORMED_REBUILD = 0.02  # rebuild the informed sample set after a 2 % cost fall
_START_PROBE = 256  # edges out of the start tried before the search (clear error if none)
_KD = {"balanced_tree": False, "compact_nodes": False}  # 2x faster builds, same answers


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
    the planning map (``map_points``, the voxel-downsampled copy the search ran on). The tree is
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


# --------------------------------------------------------------------------------------------
# map preparation


def _prep_key(params: PlannerParams) -> dict:
    """The settings a :class:`PreparedMap` depends on (a prepared map serves only these)."""
    return {
        "voxel_size_m": params.voxel_size_m,
        "obstacle_threshold": params.obstacle_threshold,
        "edge_check": params.edge_check,
        "robot_half_width_m": params.robot_half_width_m,
        "clearance_m": params.clearance_m,
        "corridor_below_m": params.corridor_below_m,
        "corridor_above_m": params.corridor_above_m,
        "max_gap_m": params.max_gap_m,
        "rrt_dimension": params.rrt_dimension,
    }


@dataclass(frozen=True, eq=False)
class EdgeRaster:
    """Horizontal raster (map frame) that lets most edge samples skip the k-d trees.

    Cell (row iy, column ix) covers ``origin + h * [ix, ix + 1) x [iy, iy + 1)``. ``clear_lb``
    (ny * nx,) is a lower bound (m) on the horizontal distance from any point of the cell to
    the nearest obstacle point (any height; ``None`` without obstacles); heights in
    ``[cov_lo, cov_hi]`` are certainly within ``max_gap_m / 2`` of a planning point.
    ``near_point`` (ny * nx,) is a planning point in the nearest occupied cell (the one whose
    height ``cov_lo`` / ``cov_hi`` are built on): a sample outside the interval is still
    covered when it lies within ``max_gap_m / 2`` of that point, which settles almost every
    sample without a k-d tree query (``None`` in maps prepared before it existed).
    """

    origin: np.ndarray
    h: float
    shape: tuple[int, int]
    clear_lb: np.ndarray | None
    cov_lo: np.ndarray
    cov_hi: np.ndarray
    near_point: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class PreparedMap:
    """The map the search runs on (map frame, metres), its k-d trees and edge-check raster.

    ``points`` (M, 3), ``traversability`` (M,), ``labels`` (M,) or None: the planning points
    (the voxel copy of the input when ``voxel_size_m`` > 0). ``usable`` (M,) marks points that
    may be vertices: T above the obstacle threshold and, with the segment check, no obstacle
    point within ``clearance_m`` (in the vertical corridor). The obstacle points (T <= threshold)
    are those of the full-resolution input, ``obstacle_xy`` (K, 2) and ``obstacle_z`` (K,).
    ``area_m2``: the area the planning points cover (see :func:`covered_area`); ``spacing_m``:
    their point spacing, ``sqrt(area_m2 / M)`` (the pitch of a grid with as many points);
    ``free_measure``: ``area_m2`` times the usable share (times the usable points' height range
    for d = 3), the RRT* free-space measure.
    ``max_gap_m`` and ``clearance_m`` are the thresholds in force (given or derived).
    ``settings`` records the :class:`PlannerParams` fields the preparation depends on.

    :meth:`to_arrays` / :meth:`from_arrays` turn it into a dict of numpy arrays and back (for a
    content-keyed cache, e.g. ``np.savez``); the k-d trees are rebuilt on loading.
    """

    points: np.ndarray
    traversability: np.ndarray
    labels: np.ndarray | None
    usable: np.ndarray
    obstacle_xy: np.ndarray
    obstacle_z: np.ndarray
    spacing_m: float
    area_m2: float
    free_measure: float
    max_gap_m: float
    clearance_m: float
    settings: dict
    raster: EdgeRaster | None
    prepare_s: float = 0.0
    kd: cKDTree | None = field(default=None, repr=False)
    kd_xy: cKDTree | None = field(default=None, repr=False)
    obstacle_kd: cKDTree | None = field(default=None, repr=False)

    def __post_init__(self) -> None:  # the k-d trees, unless given already built
        if self.kd is None:
            object.__setattr__(self, "kd", cKDTree(self.points, **_KD))
        if self.kd_xy is None:
            object.__setattr__(self, "kd_xy", cKDTree(self.points[:, :2], **_KD))
        if self.obstacle_kd is None and len(self.obstacle_xy):
            object.__setattr__(self, "obstacle_kd", cKDTree(self.obstacle_xy, **_KD))

    def __len__(self) -> int:
        return len(self.points)

    def matches(self, params: PlannerParams) -> bool:
        """Whether this map was prepared with ``params``' preparation settings."""
        return self.settings == _prep_key(params)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain numpy arrays (no object arrays: ``np.savez`` / ``np.load`` without pickle)."""
        out = {
            "points": self.points,
            "traversability": self.traversability,
            "usable": self.usable,
            "obstacle_xy": self.obstacle_xy,
            "obstacle_z": self.obstacle_z,
            "scalars": np.array(
                [
                    self.spacing_m,
                    self.area_m2,
                    self.free_measure,
                    self.max_gap_m,
                    self.clearance_m,
                    self.prepare_s,
                ]
            ),
            "settings": np.array(json.dumps(self.settings, sort_keys=True)),
        }
        if self.labels is not None:
            out["labels"] = self.labels
        r = self.raster
        if r is not None:
            out["raster_origin"] = r.origin
            out["raster_h_shape"] = np.array([r.h, r.shape[0], r.shape[1]])
            out["raster_cov_lo"] = r.cov_lo
            out["raster_cov_hi"] = r.cov_hi
            if r.near_point is not None:
                out["raster_near_point"] = r.near_point
            if r.clear_lb is not None:
                out["raster_clear_lb"] = r.clear_lb
        return out

    @classmethod
    def from_arrays(cls, arrays) -> PreparedMap:
        """Inverse of :meth:`to_arrays` (any mapping of the same keys, e.g. an ``NpzFile``)."""
        raster = None
        if "raster_origin" in arrays:
            hs = np.asarray(arrays["raster_h_shape"])
            raster = EdgeRaster(
                origin=np.asarray(arrays["raster_origin"], dtype=np.float64),
                h=float(hs[0]),
                shape=(int(hs[1]), int(hs[2])),
                clear_lb=(
                    np.asarray(arrays["raster_clear_lb"]) if "raster_clear_lb" in arrays else None
                ),
                cov_lo=np.asarray(arrays["raster_cov_lo"]),
                cov_hi=np.asarray(arrays["raster_cov_hi"]),
                near_point=(
                    np.asarray(arrays["raster_near_point"], dtype=np.intp)
                    if "raster_near_point" in arrays
                    else None
                ),
            )
        sc = np.asarray(arrays["scalars"], dtype=np.float64)
        return cls(
            points=np.asarray(arrays["points"], dtype=np.float64),
            traversability=np.asarray(arrays["traversability"], dtype=np.float64),
            labels=np.asarray(arrays["labels"]) if "labels" in arrays else None,
            usable=np.asarray(arrays["usable"], dtype=bool),
            obstacle_xy=np.asarray(arrays["obstacle_xy"], dtype=np.float64),
            obstacle_z=np.asarray(arrays["obstacle_z"], dtype=np.float64),
            spacing_m=float(sc[0]),
            area_m2=float(sc[1]),
            free_measure=float(sc[2]),
            max_gap_m=float(sc[3]),
            clearance_m=float(sc[4]),
            prepare_s=float(sc[5]),
            settings=json.loads(str(np.asarray(arrays["settings"]))),
            raster=raster,
        )


PlanningMap = PreparedMap  # the former name


def prepared_map_key(
    points: np.ndarray,
    traversability: np.ndarray,
    params: PlannerParams,
    labels: np.ndarray | None = None,
) -> str:
    """Content key (sha256 hex) of what :func:`prepare_map` would make of these inputs: the
    arrays' bytes and the preparation settings of ``params`` (not seed, step, budget or
    anything else that only the search reads). For caching :meth:`PreparedMap.to_arrays`."""
    h = hashlib.sha256()
    for a in (points, traversability, labels):
        if a is None:
            h.update(b"none")
            continue
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    h.update(json.dumps(_prep_key(params), sort_keys=True).encode())
    h.update(b"prepared-map-v2")
    return h.hexdigest()


def voxel_downsample(
    points: np.ndarray,
    traversability: np.ndarray,
    labels: np.ndarray | None,
    voxel_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Voxel grid of edge ``voxel_m``: centroid, minimum T and that point's label per voxel.

    Taking the minimum keeps obstacles (T = 0) from being averaged away into passable voxels.
    """
    keys = np.floor((points - points.min(axis=0)) / voxel_m).astype(np.int64)
    dims = keys.max(axis=0) + 1
    flat = keys[:, 0] + dims[0] * (keys[:, 1] + dims[1] * keys[:, 2])
    order = np.argsort(flat, kind="stable")  # by voxel
    fs = flat[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = fs[1:] != fs[:-1]
    starts = np.flatnonzero(first)
    group = np.cumsum(first) - 1  # voxel of each sorted point
    inverse = np.empty(len(order), dtype=np.intp)
    inverse[order] = group
    m = len(starts)
    counts = np.bincount(inverse, minlength=m)
    centroid = np.stack(
        [np.bincount(inverse, weights=points[:, i], minlength=m) for i in range(3)], axis=1
    )
    centroid /= counts[:, None]
    ts = traversability[order]
    t_min = np.minimum.reduceat(ts, starts).astype(np.float64)
    # the first point (in input order) of each voxel that has the minimum T
    at_min = np.flatnonzero(ts == t_min[group])
    keep = np.ones(len(at_min), dtype=bool)
    keep[1:] = group[at_min[1:]] != group[at_min[:-1]]
    rep = order[at_min[keep]]  # voxels in ascending order
    lab = None if labels is None else labels[rep]
    return centroid, t_min, lab


def _check_inputs(points, traversability, labels) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pts = np.asarray(points, dtype=np.float64)
    t = np.asarray(traversability, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise PlanningError(f"map points must be an (N, 3) array, got shape {pts.shape}")
    if len(pts) == 0:
        raise EmptyMapError("the map has no points: build the map first (trailmap build-map)")
    if t.shape != (len(pts),):
        raise PlanningError(
            f"traversability must have one value per map point ({len(pts)}), got {t.shape}"
        )
    if not np.isfinite(pts).all() or not np.isfinite(t).all():
        raise PlanningError("map points and traversability must be finite (no NaN / inf)")
    if t.min() < -1e-9 or t.max() > 1 + 1e-9:
        raise PlanningError(
            f"traversability must lie in [0, 1], got [{t.min():.3g}, {t.max():.3g}]"
        )
    t = np.clip(t, 0.0, 1.0)
    lab = None
    if labels is not None:
        lab = np.asarray(labels)
        if lab.shape != (len(pts),):
            raise PlanningError(
                f"labels must have one value per map point ({len(pts)}), got {lab.shape}"
            )
    return pts, t, lab


def measure_spacing(xy: np.ndarray, kd_xy: cKDTree | None = None) -> float:
    """Median horizontal nearest-neighbour distance (m) of the points ``xy`` (N, 2).

    Measured on up to 20 000 evenly strided points; coincident points are ignored.
    """
    n = len(xy)
    if n < 2:
        return 1.0
    kd_xy = kd_xy if kd_xy is not None else cKDTree(xy, **_KD)
    sub = xy[np.linspace(0, n - 1, min(n, _SPACING_SAMPLE)).astype(np.intp)]
    d, _ = kd_xy.query(sub, k=min(n, 4))
    d = d[:, 1:]
    d = np.where(d > 1e-9, d, np.inf).min(axis=1)
    d = d[np.isfinite(d)]
    return float(np.median(d)) if len(d) else 1.0


def covered_area(xy: np.ndarray, spacing: float) -> float:
    """Area (m^2) covered by the points ``xy`` (N, 2): occupied cells of edge 2 x ``spacing``.

    Cells twice the spacing wide are almost all occupied inside the mapped area, so the count
    does not depend on the density (a 1 m grid and a 0.25 m grid of the same ground agree to a
    few per cent, the rim of cells at the border).
    """
    c = 2.0 * spacing
    g = np.floor((xy - xy.min(axis=0)) / c).astype(np.int64)
    ny = int(g[:, 1].max()) + 1
    flat = g[:, 0] * ny + g[:, 1]
    cells = (int(g[:, 0].max()) + 1) * ny
    if cells <= 8 * len(flat):  # dense occupancy table, no sort
        occupied = np.count_nonzero(np.bincount(flat, minlength=cells))
    else:
        occupied = len(np.unique(flat))
    return float(occupied * c * c)


def rrt_radius_gamma(free_measure: float, dim: int, rewire_factor: float) -> float:
    """RRT* gamma (m): rewire_factor * (2 (1 + 1/d))^(1/d) * (mu_free / zeta_d)^(1/d)."""
    return rewire_factor * (2.0 * (1.0 + 1.0 / dim) * free_measure / _ZETA[dim]) ** (1.0 / dim)


def derived_max_gap(spacing: float, voxel_size_m: float) -> float:
    """Default ``max_gap_m`` (m) for a map of point spacing ``spacing`` (m)."""
    return max(0.8, 2.0 * voxel_size_m, 2.5 * spacing)


def derived_clearance(spacing: float, half_width: float) -> float:
    """Default clearance (m): the robot's half-width, or 0.75 x the spacing if that is more."""
    return max(half_width, 0.75 * spacing)


def prepare_map(
    points: np.ndarray,
    traversability: np.ndarray,
    params: PlannerParams | None = None,
    labels: np.ndarray | None = None,
) -> PreparedMap:
    """Validate, voxel-downsample, measure and index the map for planning (map frame, metres).

    Measures the point spacing, derives the gap and clearance thresholds not given in
    ``params``, marks the usable points, computes the free-space measure and builds the k-d
    trees and the edge-check raster. Vectorised throughout (numpy, scipy k-d trees and
    distance transforms).
    """
    params = params or PlannerParams()
    t0 = time.perf_counter()
    pts, t, lab = _check_inputs(points, traversability, labels)
    # obstacle points keep their full resolution: edges are checked against the real ones
    full_obstacle = t <= params.obstacle_threshold
    obst_xy = np.ascontiguousarray(pts[full_obstacle, :2])
    obst_z = pts[full_obstacle, 2].copy()
    if params.voxel_size_m > 0:
        pts, t, lab = voxel_downsample(pts, t, lab, params.voxel_size_m)
    usable = t > params.obstacle_threshold
    if not usable.any():
        raise EmptyMapError(
            f"no map point is traversable (all T <= {params.obstacle_threshold}): "
            "check the cost maps and the weight w"
        )
    kd_xy = cKDTree(pts[:, :2], **_KD)
    area = covered_area(pts[:, :2], measure_spacing(pts[:, :2], kd_xy))
    spacing = math.sqrt(area / len(pts))  # the grid pitch of an (irregular) point set
    max_gap = params.max_gap_m or derived_max_gap(spacing, params.voxel_size_m)
    clearance = params.clearance_m or derived_clearance(spacing, params.robot_half_width_m)
    raster = None
    okd = cKDTree(obst_xy, **_KD) if len(obst_xy) else None
    if params.edge_check == "segment":
        raster = _build_raster(pts, obst_xy, max_gap, clearance)
        if okd is not None:
            usable &= ~_near_obstacle(pts, okd, obst_z, raster, clearance, params)
    n_use = int(usable.sum())
    measure = area * n_use / len(pts)
    if params.rrt_dimension == 3:
        zu = pts[usable, 2]
        measure *= max(float(zu.max() - zu.min()), spacing)
    out = PreparedMap(
        points=pts,
        traversability=t,
        labels=lab,
        usable=usable,
        obstacle_xy=obst_xy,
        obstacle_z=obst_z,
        spacing_m=spacing,
        area_m2=area,
        free_measure=float(measure),
        max_gap_m=float(max_gap),
        clearance_m=float(clearance),
        settings=_prep_key(params),
        raster=raster,
        kd_xy=kd_xy,
        obstacle_kd=okd,
    )
    object.__setattr__(out, "prepare_s", time.perf_counter() - t0)
    return out


def _build_raster(pts: np.ndarray, obst_xy: np.ndarray, max_gap: float, clearance: float):
    """The :class:`EdgeRaster` of the planning points and obstacle points (distance maps)."""
    gap_radius = 0.5 * max_gap
    allxy = pts[:, :2] if not len(obst_xy) else np.vstack([pts[:, :2], obst_xy])
    lo_xy = allxy.min(axis=0)
    extent = allxy.max(axis=0) - lo_xy
    h = 0.5 * min(gap_radius, clearance)
    h = max(h, math.sqrt(float(extent[0] + 1) * float(extent[1] + 1) / _RASTER_MAX_CELLS))
    nx, ny = (np.floor(extent / h).astype(int) + 1).tolist()
    diag = h * math.sqrt(2.0)

    def cells(xy):
        g = np.floor((xy - lo_xy) / h).astype(np.intp)
        np.clip(g[:, 0], 0, nx - 1, out=g[:, 0])
        np.clip(g[:, 1], 0, ny - 1, out=g[:, 1])
        return g[:, 1] * nx + g[:, 0]

    clear_lb = None
    if len(obst_xy):
        occ = np.ones(ny * nx, dtype=bool)
        occ[cells(obst_xy)] = False
        # cell-centre distance to the nearest obstacle cell; any two points of the two cells
        # are at least that minus one cell diagonal apart
        d = ndimage.distance_transform_edt(occ.reshape(ny, nx)).ravel()
        clear_lb = (d * h - diag).astype(np.float32) - np.float32(1e-4)
    # heights certainly within gap_radius of a planning point: the nearest occupied cell's
    # point is at most (centre distance + one diagonal) away horizontally from the whole cell
    cell_point = np.full(ny * nx, -1, dtype=np.intp)
    cell_point[cells(pts[:, :2])] = np.arange(len(pts))  # one planning point per cell
    empty = cell_point < 0
    d, idx = ndimage.distance_transform_edt(empty.reshape(ny, nx), return_indices=True)
    r_xy = d.ravel() * h + diag
    near_point = cell_point[(idx[0] * nx + idx[1]).ravel()]
    hz = np.sqrt(np.maximum(gap_radius**2 - r_xy**2, 0.0))
    ok = r_xy < gap_radius
    z = pts[near_point, 2]
    cov_lo = np.where(ok, z - hz, np.inf)
    cov_hi = np.where(ok, z + hz, -np.inf)
    return EdgeRaster(lo_xy, float(h), (ny, nx), clear_lb, cov_lo, cov_hi, near_point)


def _near_obstacle(pts, okd: cKDTree, obst_z, raster: EdgeRaster, clearance: float, params):
    """(M,) points with an obstacle point within ``clearance`` horizontally, in the corridor."""
    out = np.zeros(len(pts), dtype=bool)
    g = np.floor((pts[:, :2] - raster.origin) / raster.h).astype(np.intp)
    ny, nx = raster.shape
    np.clip(g[:, 0], 0, nx - 1, out=g[:, 0])
    np.clip(g[:, 1], 0, ny - 1, out=g[:, 1])
    maybe = np.flatnonzero(raster.clear_lb[g[:, 1] * nx + g[:, 0]] < clearance)
    if not len(maybe):
        return out
    zpad = np.append(obst_z, np.nan)
    for kk in (16, 256):
        k = min(kk, okd.n)
        d, j = okd.query(pts[maybe, :2], k=k, distance_upper_bound=clearance)
        d = d.reshape(len(maybe), k)
        found = np.isfinite(d)
        dz = zpad[j.reshape(len(maybe), k)] - pts[maybe, 2:3]
        near = found & (dz >= -params.corridor_below_m) & (dz <= params.corridor_above_m)
        near = near.any(axis=1)
        out[maybe] = near
        # all k found and none in the corridor: more may hide beyond k; ask again with more
        maybe = maybe[~near & found[:, -1]]
        if not len(maybe) or k == okd.n:
            return out
    out[maybe] = True  # > 256 obstacle points within the clearance: counted as near
    return out


# --------------------------------------------------------------------------------------------
# costs and edge checks


def edge_costs(
    d: np.ndarray,
    t_a: np.ndarray,
    t_b: np.ndarray,
    weight: float,
    form: str = "paper",
) -> np.ndarray:
    """Edge costs for lengths ``d`` (m) between nodes with traversability ``t_a``, ``t_b``.

    'paper': d + W / mean(T), and d alone when both ends have T = 1.
    'per_metre': d * (1 + W * (1 / mean(T) - 1)).
    """
    d = np.asarray(d, dtype=np.float64)
    mean_t = np.maximum(0.5 * (np.asarray(t_a) + np.asarray(t_b)), 1e-9)
    if form == "paper":
        both_one = (np.asarray(t_a) >= 1.0) & (np.asarray(t_b) >= 1.0)
        return np.where(both_one, d, d + weight / mean_t)
    if form == "per_metre":
        return d * (1.0 + weight * (1.0 / mean_t - 1.0))
    raise ValueError(f"unknown cost form {form!r}")


class EdgeValidator(Protocol):
    """Anything that says which edges are valid: ``check_from(a, b)`` takes a point ``a`` (3,)
    and end points ``b`` (k, 3) (map frame, m) and returns (k,) bools. Both end points are
    usable planning points. Pass one to :func:`plan_on_map` to replace the default
    :class:`EdgeChecker`; to add a rule to it, call the default's ``check_from`` inside."""

    def check_from(self, a: np.ndarray, b: np.ndarray) -> np.ndarray: ...


class EdgeChecker:
    """Vectorised edge validity on a :class:`PreparedMap` (map frame, metres).

    'segment': an edge is valid when no obstacle point lies within ``pmap.clearance_m`` of it
    (horizontal distance, inside the vertical corridor around the edge) and every point sampled
    along it every ``max_gap_m / 4`` lies within ``max_gap_m / 2`` of a map point (no unmapped
    gap). 'nodes': always valid (the end nodes are usable map points by construction).

    Exact answers, fast: the map's :class:`EdgeRaster` holds, per cell, a lower bound on the
    distance to the nearest obstacle and a height interval that is certainly within reach of a
    map point. Samples the raster clears need no k-d tree query; only the rest are queried.
    All settings come from the prepared map (``params`` is accepted for compatibility only).
    """

    def __init__(self, pmap: PreparedMap, params: PlannerParams | None = None) -> None:
        self.pmap = pmap
        s = pmap.settings
        self.segment = s["edge_check"] == "segment"
        self.hw = pmap.clearance_m
        self.below = s["corridor_below_m"]
        self.above = s["corridor_above_m"]
        self.gap_radius = 0.5 * pmap.max_gap_m
        self.step = 0.25 * pmap.max_gap_m
        self.need_clear = self.hw + 0.5 * self.step
        r = pmap.raster
        if self.segment:
            if r is None:
                raise PlanningError("the prepared map has no edge raster: prepare it again")
            self.h, self.inv_h, self.origin, self.shape = r.h, 1.0 / r.h, r.origin, r.shape
            self.clear_ok = None if r.clear_lb is None else r.clear_lb >= self.need_clear
            self.cov_lo, self.cov_hi = r.cov_lo, r.cov_hi
            self.near_point = r.near_point
            self.cell_max = np.array([r.shape[1] - 1, r.shape[0] - 1], dtype=np.intp)

    def _exact_obstacle(self, a: np.ndarray, seg: np.ndarray, l_max: float) -> np.ndarray:
        """Rows of ``seg`` (edges from ``a``) with an obstacle point in the robot corridor."""
        cand = self.pmap.obstacle_kd.query_ball_point(a[:2], l_max + self.hw)
        if not cand:
            return np.zeros(len(seg), dtype=bool)
        idx = np.asarray(cand, dtype=np.intp)
        rel = self.pmap.obstacle_xy[idx] - a[:2]
        t, ex, ey = segment_offsets(rel, seg[:, :2])
        dz = (self.pmap.obstacle_z[idx] - a[2])[None, :] - t * seg[:, 2:3]
        hit = (ex * ex + ey * ey <= self.hw * self.hw) & (dz >= -self.below) & (dz <= self.above)
        return hit.any(axis=1)

    def check_from(
        self,
        a: np.ndarray,
        b: np.ndarray,
        *,
        on_map: bool = False,
        obstacles: bool = True,
        gaps: bool = True,
    ) -> np.ndarray:
        """Validity (k,) of the k edges from point ``a`` (3,) to each row of ``b`` (k, 3).

        ``on_map=True`` promises that all end points lie within the map's horizontal bounds
        (true for edges between map points), which skips the bounds test. ``obstacles`` /
        ``gaps`` False leave that half of the check out (for diagnostics).
        """
        k = len(b)
        valid = np.ones(k, dtype=bool)
        if not self.segment or k == 0:
            return valid
        seg = b - a
        l_max = math.sqrt(float(np.einsum("ij,ij->i", seg, seg).max()))
        ns = max(1, math.ceil(l_max / self.step))
        frac = np.arange(ns + 1, dtype=np.float64) / ns
        samples = a + frac[None, :, None] * seg[:, None, :]  # (k, ns + 1, 3)
        cell = (samples[..., :2] - self.origin) * self.inv_h
        ny, nx = self.shape
        inside = None
        if not on_map:
            inside = (cell[..., 0] >= 0) & (cell[..., 0] < nx) & (cell[..., 1] >= 0)
            inside &= cell[..., 1] < ny
            if inside.all():
                inside = None
            else:
                np.clip(cell[..., 0], 0, nx - 1, out=cell[..., 0])
                np.clip(cell[..., 1], 0, ny - 1, out=cell[..., 1])
        g = cell.astype(np.intp)  # truncation = floor for the non-negative cells
        np.minimum(g, self.cell_max, out=g)
        flat = g[..., 1] * nx + g[..., 0]
        if obstacles and self.clear_ok is not None:
            fast = self.clear_ok[flat]
            if inside is not None:
                fast &= inside
            fast = fast.all(axis=1)
            if not fast.all():
                rows = np.flatnonzero(~fast)
                valid[rows[self._exact_obstacle(a, seg[rows], l_max)]] = False
        if not gaps:
            return valid
        z = samples[..., 2]
        sure = (z >= self.cov_lo[flat]) & (z <= self.cov_hi[flat])
        if inside is not None:
            sure &= inside
        sure[~valid] = True
        if not sure.all():
            r, c = np.nonzero(~sure)
            q = samples[r, c]
            if self.near_point is not None:  # the point of the nearest occupied cell
                dq = q - self.pmap.points[self.near_point[flat[r, c]]]
                far = np.einsum("ij,ij->i", dq, dq) > self.gap_radius * self.gap_radius
                r, q = r[far], q[far]
            if len(r):
                dist, _ = self.pmap.kd.query(q, distance_upper_bound=self.gap_radius)
                valid[r[~np.isfinite(dist)]] = False
        return valid

    def check(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Validity of the single edge a -> b."""
        return bool(self.check_from(np.asarray(a, float), np.asarray(b, float)[None, :])[0])


# --------------------------------------------------------------------------------------------
# snapping


def _where(q: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:.2f}" for v in q) + ")"


def _snap(pmap: PreparedMap, query, tol: float, what: str) -> tuple[int, float]:
    q = np.asarray(query, dtype=np.float64).ravel()
    if q.shape not in ((2,), (3,)) or not np.isfinite(q).all():
        raise PlanningError(f"{what} must be finite (x, y) or (x, y, z) in the map frame")
    pts = pmap.points[:, : len(q)]
    tree = pmap.kd if len(q) == 3 else pmap.kd_xy
    near = np.asarray(tree.query_ball_point(q, tol), dtype=np.intp)
    where = _where(q)
    if len(near) == 0:
        err = GoalOffMapError if what == "goal" else StartOffMapError
        d, _ = tree.query(q)
        below = pmap.kd_xy.query_ball_point(q[:2], tol) if len(q) == 3 else []
        if len(below):  # mapped there, only at another height: say which z to give
            z = float(np.median(pmap.points[below, 2]))
            raise err(
                f"{what} {where} is off the map: no map point within {tol} m, but the map "
                f"surface at this (x, y) lies at z = {z:.2f} m ({z - q[2]:+.2f} m); give "
                f"that z"
            )
        raise err(
            f"{what} {where} is off the map: the nearest map point is {d:.2f} m away "
            f"(snap tolerance {tol} m); pick a {what} on the mapped area"
        )
    err = GoalInObstacleError if what == "goal" else StartInObstacleError
    d_near = np.linalg.norm(pts[near] - q, axis=1)
    free = pmap.traversability[near] > pmap.settings["obstacle_threshold"]
    d_free = d_near[free].min() if free.any() else math.inf
    d_obst = d_near[~free].min() if (~free).any() else math.inf
    if pmap.obstacle_kd is not None:  # the full-resolution obstacle points
        r = d_free if math.isfinite(d_free) else tol
        cand = np.asarray(pmap.obstacle_kd.query_ball_point(q[:2], r), dtype=np.intp)
        if len(cand):
            d2 = np.sum((pmap.obstacle_xy[cand] - q[:2]) ** 2, axis=1)
            if len(q) == 3:
                d2 = d2 + (pmap.obstacle_z[cand] - q[2]) ** 2
            d_obst = min(d_obst, float(np.sqrt(d2.min())))
    if d_obst < d_free:
        raise err(
            f"{what} {where} is inside an obstacle (T = 0): the nearest map point, "
            f"{d_obst:.2f} m away, is not traversable; move the {what} off the obstacle"
        )
    ok = near[pmap.usable[near]]
    if len(ok) == 0:
        raise err(
            f"{what} {where} is too close to an obstacle: no traversable map point with "
            f"{pmap.clearance_m:.2f} m clearance within {tol} m; move the {what} or raise "
            "snap_tolerance_m"
        )
    d = np.linalg.norm(pts[ok] - q, axis=1)
    j = int(np.argmin(d))
    return int(ok[j]), float(d[j])


def _probe_start(pmap: PreparedMap, validator, s_idx: int, params: PlannerParams) -> None:
    """Raise :class:`NoValidEdgeError` (saying why) if no edge out of the start is valid."""
    a = pmap.points[s_idx]
    nb = np.asarray(pmap.kd.query_ball_point(a, params.step_m), dtype=np.intp)
    nb = nb[pmap.usable[nb] & (nb != s_idx)]
    head = "no edge out of the start is valid"
    if len(nb) == 0:
        raise NoValidEdgeError(
            f"{head}: no usable map point within step_m {params.step_m:g} m of the start "
            f"{_where(a)}; raise step_m or move the start"
        )
    if len(nb) > _START_PROBE:
        nb = nb[np.linspace(0, len(nb) - 1, _START_PROBE).astype(np.intp)]
    b = pmap.points[nb]
    if not isinstance(validator, EdgeChecker):
        if np.asarray(validator.check_from(a, b), dtype=bool).any():
            return
        raise NoValidEdgeError(f"{head} under the given edge validator (start {_where(a)})")
    ok = validator.check_from(a, b, on_map=True)
    s = pmap.spacing_m
    g = pmap.max_gap_m
    gap_ok = validator.check_from(a, b, on_map=True, obstacles=False)
    if g < 1.5 * s and gap_ok.mean() < 0.5:
        # a gap threshold below the map's own spacing: say so even if some edges pass
        rel = "below" if g < s else "too close to"
        lead = (
            head
            if not ok.any()
            else (
                f"max_gap_m rejects {len(ok) - int(gap_ok.sum())} of the {len(ok)} edges out of "
                "the start"
            )
        )
        raise NoValidEdgeError(
            f"{lead}: max_gap_m {g:g} is {rel} the map's point spacing {s:.2f} m (edges "
            f"need about 1.5 x the spacing); leave max_gap_m unset to derive it "
            f"({derived_max_gap(s, pmap.settings['voxel_size_m']):.2f} m) or raise it"
        )
    if ok.any():
        return
    if not gap_ok.any():
        raise NoValidEdgeError(
            f"{head}: every edge crosses an unmapped gap wider than max_gap_m {g:g} m; "
            "move the start or raise max_gap_m"
        )
    raise NoValidEdgeError(
        f"{head}: every edge within step_m {params.step_m:g} m passes within clearance "
        f"{pmap.clearance_m:.2f} m of an obstacle point; move the start or raise step_m"
    )


# --------------------------------------------------------------------------------------------
# the growing tree's spatial index


class _GrowingIndex:
    """Nearest / radius queries over a growing point set. Nearest: a k-d tree over the points
    present at the last rebuild plus brute force over the ones added since (rebuilt
    geometrically). Radius queries up to ``cell_m`` (the RRT* radius never exceeds the step):
    a horizontal hash grid of cell ``cell_m`` (the 3 x 3 cells around the query hold every
    point within ``cell_m``), cheaper per query than a k-d tree call."""

    def __init__(self, capacity: int, cell_m: float) -> None:
        self.pts = np.empty((max(capacity, 16), 3))
        self.n = 0
        self.kd: cKDTree | None = None
        self.n_built = 0
        self.cell = float(cell_m)
        self.inv_cell = 1.0 / self.cell
        self.grid: dict[tuple[int, int], list[int]] = {}

    def add(self, p: np.ndarray) -> None:
        if self.n == len(self.pts):
            self.pts = np.concatenate([self.pts, np.empty_like(self.pts)])
        self.pts[self.n] = p
        key = (math.floor(p[0] * self.inv_cell), math.floor(p[1] * self.inv_cell))
        cell = self.grid.get(key)
        if cell is None:
            self.grid[key] = [self.n]
        else:
            cell.append(self.n)
        self.n += 1
        if self.n - self.n_built >= max(_KD_REBUILD_MIN, self.n_built // 16):
            self.kd = cKDTree(self.pts[: self.n], **_KD)
            self.n_built = self.n

    def nearest(self, q: np.ndarray) -> tuple[int, float]:
        best_i, best_d = -1, math.inf
        if self.kd is not None:
            d, i = self.kd.query(q)
            best_i, best_d = int(i), float(d)
        if self.n > self.n_built:
            r = self.pts[self.n_built : self.n] - q
            d2 = np.einsum("ij,ij->i", r, r)
            j = int(np.argmin(d2))
            dj = math.sqrt(d2[j])
            if dj < best_d:
                best_i, best_d = self.n_built + j, dj
        return best_i, best_d

    def within(self, q: np.ndarray, radius: float) -> np.ndarray:
        """Ids of the points within ``radius`` (at most ``cell_m``) of ``q`` (ascending)."""
        ix = math.floor(q[0] * self.inv_cell)
        iy = math.floor(q[1] * self.inv_cell)
        grid = self.grid
        ids: list[int] = []
        for cx in (ix - 1, ix, ix + 1):
            for cy in (iy - 1, iy, iy + 1):
                cell = grid.get((cx, cy))
                if cell is not None:
                    ids += cell
        if not ids:
            return np.empty(0, dtype=np.intp)
        cand = np.array(ids, dtype=np.intp)
        r = self.pts[cand] - q
        return cand[np.einsum("ij,ij->i", r, r) <= radius * radius]


# --------------------------------------------------------------------------------------------
# the planner


class _Tree:
    """Vertex arrays of the RRT* tree with subtree-cost propagation on rewiring."""

    def __init__(self, capacity: int) -> None:
        cap = max(capacity, 16)
        self.cost = np.empty(cap)
        self.parent = np.empty(cap, dtype=np.int64)
        self.tval = np.empty(cap)
        self.midx = np.empty(cap, dtype=np.int64)
        self.children: list[list[int]] = []
        self.n = 0

    def add(self, map_index: int, t: float, parent: int, cost: float) -> int:
        if self.n == len(self.cost):
            self.cost = np.concatenate([self.cost, np.empty_like(self.cost)])
            self.parent = np.concatenate([self.parent, np.empty_like(self.parent)])
            self.tval = np.concatenate([self.tval, np.empty_like(self.tval)])
            self.midx = np.concatenate([self.midx, np.empty_like(self.midx)])
        i = self.n
        self.cost[i] = cost
        self.parent[i] = parent
        self.tval[i] = t
        self.midx[i] = map_index
        self.children.append([])
        if parent >= 0:
            self.children[parent].append(i)
        self.n += 1
        return i

    def reparent(self, u: int, new_parent: int, new_cost: float) -> None:
        self.children[int(self.parent[u])].remove(u)
        self.parent[u] = new_parent
        self.children[new_parent].append(u)
        delta = self.cost[u] - new_cost
        self.cost[u] = new_cost
        children = self.children
        level = children[u]
        sub: list[int] = []
        while level:  # the whole subtree gets cheaper by the same amount
            sub.extend(level)
            level = [c for w in level for c in children[w]]
        if sub:
            self.cost[sub] -= delta

    def branch(self, v: int) -> np.ndarray:
        out = []
        while v >= 0:
            out.append(v)
            v = int(self.parent[v])
        return np.asarray(out[::-1], dtype=np.int64)


def trail_points(weights: np.ndarray, quantile: float) -> np.ndarray:
    """(M,) mask of the trail: points whose weight (T on usable points, 0 elsewhere) lies above
    the ``quantile`` of the positive weights; those at it when none lies above (a map of a
    few T values, e.g. T = 1 on 3 % of the points, has its trail exactly at T = 1)."""
    pos = weights[weights > 0]
    if not len(pos):
        return np.zeros(len(weights), dtype=bool)
    thr = float(np.quantile(pos, quantile))
    mask = weights > thr
    if not mask.any():
        mask = weights >= thr
    return mask


class _Sampler:
    """Map-point indices drawn with probability proportional to ``weights`` (T on usable
    points, 0 elsewhere) from a pool (all points, or the informed set), in vectorised batches;
    with probability ``tube_bias`` from a second pool (the tube around the best path), with
    probability ``trail_bias`` from the trail points within the pool, again proportional to T
    in each; with probability ``goal_bias`` the goal index."""

    def __init__(self, weights: np.ndarray, goal: int, bias: float, batch: int, rng) -> None:
        self.weights = weights
        self.goal = goal
        self.bias = bias
        self.batch = batch
        self.rng = rng
        self.tube_bias = 0.0
        self.tube_idx = None
        self.trail_bias = 0.0
        self.trail_mask: np.ndarray | None = None
        self.trail_idx: np.ndarray | None = None
        self.set_pool(None)

    @staticmethod
    def _cdf(weights, idx):
        return np.cumsum(weights if idx is None else weights[idx])

    def set_pool(self, idx: np.ndarray | None) -> None:
        """Sample from the points ``idx`` only (None: all points); drops the drawn batch."""
        self.idx = idx
        self.cdf = self._cdf(self.weights, idx)
        if self.trail_mask is not None:
            tr = np.flatnonzero(self.trail_mask) if idx is None else idx[self.trail_mask[idx]]
            self.trail_idx = tr if len(tr) else None
            if self.trail_idx is not None:
                self.trail_cdf = self._cdf(self.weights, tr)
        self.buf: list[int] = []
        self.pos = 0

    def set_trail(self, mask: np.ndarray, bias: float) -> None:
        """Draw a share ``bias`` of the samples from the points of ``mask`` (M,) that lie in
        the pool (now and after every :meth:`set_pool`); drops the drawn batch."""
        self.trail_mask = mask
        self.trail_bias = bias
        self.set_pool(self.idx)

    def set_tube(self, idx: np.ndarray, bias: float) -> None:
        """Draw a share ``bias`` of the samples from the points ``idx``; drops the batch."""
        self.tube_idx = idx
        self.tube_cdf = self._cdf(self.weights, idx)
        self.tube_bias = bias
        self.buf = []
        self.pos = 0

    def _draw(self, cdf, idx, n):
        u = self.rng.random(n) * float(cdf[-1])
        out = np.searchsorted(cdf, u, side="right")
        np.minimum(out, len(cdf) - 1, out=out)
        return out if idx is None else idx[out]

    def next(self) -> int:
        if self.pos >= len(self.buf):
            idx = self._draw(self.cdf, self.idx, self.batch)
            if self.tube_bias > 0:
                tube = self.rng.random(self.batch) < self.tube_bias
                idx[tube] = self._draw(self.tube_cdf, self.tube_idx, int(tube.sum()))
            if self.trail_bias > 0 and self.trail_idx is not None:
                tr = self.rng.random(self.batch) < self.trail_bias
                idx[tr] = self._draw(self.trail_cdf, self.trail_idx, int(tr.sum()))
            if self.bias > 0:
                idx[self.rng.random(self.batch) < self.bias] = self.goal
            self.buf = idx.tolist()
            self.pos = 0
        i = self.buf[self.pos]
        self.pos += 1
        return i


ImproveCallback = Callable[[float, np.ndarray, float], None]
"""``on_improve(cost, path, t)``: the new best cost, its path (K, 3) (map frame, m; a copy) and
the seconds since the planning call began (preparation included when :func:`plan_path` did
it). Called from inside the search, so its own time counts against the budget."""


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
        have, want = pmap.settings, _prep_key(params)
        diff = ", ".join(f"{k} {have[k]} -> {want[k]}" for k in want if have.get(k) != want[k])
        raise PlanningError(
            f"the prepared map was made with other settings ({diff}): prepare it "
            "again with these planner settings"
        )
    if validator is None:
        validator = EdgeChecker(pmap)
    s_idx, s_snap = _snap(pmap, start, params.snap_tolerance_m, "start")
    g_idx, g_snap = _snap(pmap, goal, params.snap_tolerance_m, "goal")
    if s_idx != g_idx:
        _probe_start(pmap, validator, s_idx, params)
    t_search = time.perf_counter()
    search = _Search(pmap, validator, params, s_idx, g_idx, on_improve, t_begin)
    search.run(t_search)
    t_end = time.perf_counter()
    tree = search.tree
    n = tree.n
    if search.goal_vertex >= 0:
        end, reached = search.goal_vertex, True
    else:
        d = np.linalg.norm(pmap.points[tree.midx[:n]] - pmap.points[g_idx], axis=1)
        end, reached = int(np.argmin(d)), False
    branch = tree.branch(end)
    path_idx = tree.midx[branch].copy()
    path = pmap.points[path_idx].copy()
    timing = PlanTiming(
        prepare_s=t_search - t_begin,
        search_s=t_end - t_search,
        total_s=t_end - t_begin,
        first_solution_s=search.first_solution_s,
    )
    return PlanResult(
        path=path,
        path_indices=path_idx,
        cost=float(tree.cost[end]),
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


class _Search:
    """One RRT* run; see :func:`plan_path`."""

    def __init__(
        self,
        pmap: PreparedMap,
        validator: EdgeValidator,
        params: PlannerParams,
        start_index: int,
        goal_index: int,
        on_improve: ImproveCallback | None,
        t_begin: float,
    ) -> None:
        self.pmap = pmap
        if isinstance(validator, EdgeChecker):
            self.check = lambda a, b: validator.check_from(a, b, on_map=True)
        else:
            self.check = lambda a, b: np.asarray(validator.check_from(a, b), dtype=bool)
        self.p = params
        self.start_index = start_index
        self.goal_index = goal_index
        self.on_improve = on_improve
        self.t_begin = t_begin
        cap = min(len(pmap), (params.max_iterations or 100_000) + 2)
        self.tree = _Tree(cap)
        self.index = _GrowingIndex(cap, params.step_m)
        self.in_tree = np.zeros(len(pmap), dtype=bool)
        self.vert_of = np.full(len(pmap), -1, dtype=np.int64)
        self.goal_vertex = -1
        self.iterations = 0
        self.history: list[tuple[float, int, float]] = []
        self.first_solution_s: float | None = None
        self.stop_reason = ""
        self.gamma = params.gamma_m or rrt_radius_gamma(
            pmap.free_measure, params.rrt_dimension, params.rewire_factor
        )

    def _covered_window(self, n_pool: int) -> float:
        """Convergence window (iterations) once the tree covers a sample pool of ``n_pool``
        points: convergence_pool_factor samples per point, within [convergence_min_window,
        convergence_window]; inf when that rule is off."""
        p = self.p
        if p.convergence_window is None or p.convergence_pool_factor <= 0:
            return math.inf
        w = max(p.convergence_min_window, p.convergence_pool_factor * n_pool)
        return min(p.convergence_window, w)

    def _covers(self, pool: np.ndarray) -> bool:
        """Whether the tree holds convergence_coverage of the pool's points."""
        need = self.p.convergence_coverage * len(pool)
        return int(np.count_nonzero(self.in_tree[pool])) >= need

    def _tube(self, kd_xy: cKDTree, radius: float, weights: np.ndarray) -> np.ndarray:
        """Map points within ``radius`` (horizontally) of the best path, with weight > 0."""
        path = self.pmap.points[self.tree.midx[self.tree.branch(self.goal_vertex)]]
        seg = np.diff(path, axis=0)
        n = np.maximum(np.ceil(np.linalg.norm(seg[:, :2], axis=1) / (0.5 * radius)), 1)
        n = n.astype(np.intp)
        frac = np.concatenate([np.arange(k) / k for k in n.tolist()])
        rows = np.repeat(np.arange(len(seg)), n)
        probe = np.vstack([path[rows, :2] + frac[:, None] * seg[rows, :2], path[-1:, :2]])
        hits = kd_xy.query_ball_point(probe, radius, return_sorted=False)
        idx = np.unique(np.concatenate([np.asarray(h, dtype=np.intp) for h in hits]))
        return idx[weights[idx] > 0]

    def _refine_path(self) -> None:
        """Rewire along the best path: each path vertex takes the cheapest earlier path vertex
        within the step as its parent when that edge is valid (a cascade RRT*'s local
        rewiring misses, as ancestors got cheaper after their descendants were wired)."""
        tree, p = self.tree, self.p
        br = tree.branch(self.goal_vertex)
        pts = self.pmap.points[tree.midx[br]]
        weight, form = p.traversability_weight, p.cost_form
        for j in range(2, len(br)):
            lo = max(0, j - 16)
            cand = np.arange(lo, j - 1)
            d = np.linalg.norm(pts[cand] - pts[j], axis=1)
            cand, d = cand[d <= p.step_m], d[d <= p.step_m]
            if not len(cand):
                continue
            v = int(br[j])
            c = tree.cost[br[cand]] + edge_costs(d, tree.tval[br[cand]], tree.tval[v], weight, form)
            better = c < tree.cost[v] - 1e-9
            if not better.any():
                continue
            cand, c = cand[better], c[better]
            ok = self.check(pts[j], pts[cand])
            if ok.any():
                i = int(np.argmin(np.where(ok, c, np.inf)))
                tree.reparent(v, int(br[cand[i]]), float(c[i]))

    def _rewire_at(self, map_index: int, gamma: float, inv_d: float) -> bool:
        """Re-choose the parent of the vertex at ``map_index`` among its neighbours and rewire
        the neighbours through it (no cycles: costs grow along every branch, so no
        descendant is a cheaper parent and no ancestor a cheaper child). True if it changed."""
        tree, p = self.tree, self.p
        v = int(self.vert_of[map_index])
        if v <= 0:
            return False
        q = self.pmap.points[map_index]
        n = tree.n
        radius = min(gamma * (math.log(n + 1) / (n + 1)) ** inv_d, p.step_m)
        nbrs = self.index.within(q, radius)
        nbrs = nbrs[nbrs != v]
        if not len(nbrs):
            return False
        cand = self.index.pts[nbrs]
        diff = cand - q
        dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        ec = edge_costs(dist, tree.tval[nbrs], tree.tval[v], p.traversability_weight, p.cost_form)
        c_n = tree.cost[nbrs]
        through = c_n + ec
        cv = float(tree.cost[v])
        lower = through < cv - 1e-9
        j_best = int(np.argmin(through))
        # the new cost of v is at least min(through): the neighbours it could then improve
        rewire = min(cv, float(through[j_best])) + ec < c_n - 1e-9
        ask = np.flatnonzero(lower | rewire)
        if not len(ask):
            return False
        valid = np.zeros(len(nbrs), dtype=bool)
        valid[ask] = self.check(q, cand[ask])
        changed = False
        t_par = np.where(valid & lower, through, np.inf)
        j = int(np.argmin(t_par))
        if math.isfinite(t_par[j]):  # a cheaper valid parent (never a descendant of v)
            tree.reparent(v, int(nbrs[j]), float(t_par[j]))
            changed = True
        new_cost = tree.cost[v] + ec
        better = valid & (new_cost < tree.cost[nbrs] - 1e-9)
        for u, c_u in zip(nbrs[better].tolist(), new_cost[better].tolist(), strict=True):
            if c_u < tree.cost[u] - 1e-9:
                tree.reparent(u, v, c_u)
                changed = True
        return changed

    def _add(self, map_index: int, parent: int, cost: float) -> int:
        t = float(self.pmap.traversability[map_index])
        v = self.tree.add(map_index, t, parent, cost)
        self.index.add(self.pmap.points[map_index])
        self.in_tree[map_index] = True
        self.vert_of[map_index] = v
        return v

    def run(self, t0: float) -> None:
        p = self.p
        pts = self.pmap.points
        tmap = self.pmap.traversability
        usable = self.pmap.usable
        kd = self.pmap.kd
        tree = self.tree
        index = self.index
        in_tree = self.in_tree
        check = self.check
        weight, form = p.traversability_weight, p.cost_form
        step = p.step_m
        # steer a little short of the step so that snapping rarely lands beyond it
        reach = step - min(0.5 * self.pmap.spacing_m, 0.1 * step)
        inv_d = 1.0 / p.rrt_dimension
        gamma = self.gamma
        g_idx = self.goal_index
        goal_pt = pts[g_idx]
        g_t = float(tmap[g_idx])

        self._add(self.start_index, -1, 0.0)
        if g_idx == self.start_index:
            self.goal_vertex = 0
            self.first_solution_s = 0.0
            self.history.append((0.0, 0, 0.0))
            self.stop_reason = "trivial"
            if self.on_improve is not None:
                self.on_improve(0.0, pts[[g_idx]].copy(), time.perf_counter() - self.t_begin)
            return

        rng = np.random.default_rng(p.seed)
        weights = np.where(usable, tmap, 0.0)
        sampler = _Sampler(weights, g_idx, p.goal_bias, p.sample_batch, rng)
        focal = None  # |x - start| + |x - goal| per map point, for the informed set
        informed_cost = math.inf
        tube_cost = math.inf
        tube_r = p.path_tube_m or step
        max_it = p.max_iterations or math.inf
        deadline = self.t_begin + p.time_budget_s if p.time_budget_s is not None else math.inf
        window = p.convergence_window
        ratio = p.convergence_ratio
        stall = p.stall_iterations or math.inf
        rel_tol = p.convergence_rel_tol
        ref_cost, ref_iter = math.inf, 0
        pool = np.flatnonzero(weights > 0)  # the points the samples come from
        cov_window = self._covered_window(len(pool))
        cov_next = 0  # iteration of the next coverage test
        last_add = 0
        best = math.inf
        it = 0
        while True:
            if it >= max_it:
                self.stop_reason = "iterations"
                break
            now = time.perf_counter()
            if now >= deadline:
                self.stop_reason = "time"
                break
            if window is not None and best < math.inf:
                still = it - ref_iter
                if still >= max(window, ratio * ref_iter):
                    self.stop_reason = "converged"
                    break
                if still >= max(cov_window, ratio * ref_iter) and it >= cov_next:
                    if self._covers(pool):
                        self.stop_reason = "converged"
                        break
                    cov_next = it + max(256, len(pool) // 4)
            if it - last_add >= stall:
                self.stop_reason = "stalled"
                break
            it += 1
            q_idx = sampler.next()
            if in_tree[q_idx]:
                # once a path exists, a sample on a vertex rewires there (parent and
                # neighbours): cost falls that RRT*'s rewiring of new vertices alone misses
                if best == math.inf or not self._rewire_at(q_idx, gamma, inv_d):
                    continue
            else:
                q = pts[q_idx]
                n = tree.n
                radius = min(gamma * (math.log(n + 1) / (n + 1)) ** inv_d, step)
                nbrs = index.within(q, radius)
                if len(nbrs) == 0:
                    near_v, near_d = index.nearest(q)
                    if near_d > step:
                        if p.reject_far_samples:
                            continue
                        base = index.pts[near_v]
                        _, s = kd.query(base + (q - base) * (reach / near_d))
                        s = int(s)
                        if not usable[s] or in_tree[s]:
                            continue
                        q_idx, q = s, pts[s]
                        nbrs = index.within(q, radius)
                        if near_v not in nbrs and math.dist(q, base) <= step:
                            nbrs = np.append(nbrs, near_v)
                        if len(nbrs) == 0:  # the snapped point fell beyond the step boundary
                            continue
                    else:
                        nbrs = np.array([near_v], dtype=np.intp)
                k = len(nbrs)
                cand_pts = index.pts[nbrs]
                diff = cand_pts - q
                dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
                t_q = float(tmap[q_idx])
                ec = edge_costs(dist, tree.tval[nbrs], t_q, weight, form)
                c_n = tree.cost[nbrs]
                through = c_n + ec
                goal_row = False
                if q_idx != g_idx:
                    gd = math.dist(q, goal_pt)
                    if gd <= step and (self.goal_vertex < 0 or self.goal_vertex not in nbrs):
                        goal_row = True
                # Lazy, batched edge checks: the cheapest few parents and every neighbour that
                # could be rewired through q go in one vectorised call; the rest only if needed.
                if k <= _LAZY_MIN:
                    sel = np.arange(k)
                    first = sel
                else:
                    order = np.argsort(through)
                    first = order[:_LAZY_FIRST]
                    pick = through[first[0]] + ec < c_n - 1e-9
                    pick[first] = True
                    sel = np.flatnonzero(pick)
                batch = cand_pts[sel]
                if goal_row:
                    batch = np.vstack([batch, goal_pt])
                res = check(q, batch)
                valid = np.zeros(k, dtype=bool)
                valid[sel] = res[: len(sel)]
                goal_ok = goal_row and bool(res[-1])
                if len(sel) < k and not valid[first].any():
                    rest = np.flatnonzero(~pick)
                    valid[rest] = check(q, cand_pts[rest])
                through = np.where(valid, through, np.inf)
                j = int(np.argmin(through))
                if not math.isfinite(through[j]):
                    continue
                parent = int(nbrs[j])
                x = self._add(q_idx, parent, float(through[j]))
                last_add = it
                if q_idx == g_idx:
                    self.goal_vertex = x
                # rewire the neighbourhood through x
                cx = tree.cost[x]
                new_cost = cx + ec
                better = valid & (new_cost < tree.cost[nbrs] - 1e-9)
                better[j] = False
                for u, c_u in zip(nbrs[better].tolist(), new_cost[better].tolist(), strict=True):
                    if c_u < tree.cost[u] - 1e-9:
                        tree.reparent(u, x, c_u)
                # connect to the goal when within the step boundary
                if goal_ok:
                    c_g = cx + float(edge_costs(gd, t_q, g_t, weight, form))
                    if self.goal_vertex < 0:
                        self.goal_vertex = self._add(g_idx, x, c_g)
                    elif c_g < tree.cost[self.goal_vertex] - 1e-9:
                        tree.reparent(self.goal_vertex, x, c_g)
            if self.goal_vertex >= 0:
                c_now = float(tree.cost[self.goal_vertex])
                if c_now < best - 1e-12:
                    retube = p.path_bias > 0 and c_now < tube_cost * (1.0 - _INFORMED_REBUILD)
                    if retube:  # rewire along the new path before reporting it
                        self._refine_path()
                        c_now = float(tree.cost[self.goal_vertex])
                    best = c_now
                    el = time.perf_counter() - t0
                    if self.first_solution_s is None:
                        self.first_solution_s = el
                    self.history.append((el, it, best))
                    if best < ref_cost * (1.0 - rel_tol):
                        ref_cost, ref_iter = best, it
                    if p.informed and best < informed_cost * (1.0 - _INFORMED_REBUILD):
                        if focal is None:
                            focal = np.linalg.norm(pts - pts[self.start_index], axis=1)
                            focal += np.linalg.norm(pts - goal_pt, axis=1)
                        informed = np.flatnonzero((focal <= best) & (weights > 0))
                        if len(informed):
                            sampler.set_pool(informed)
                            informed_cost = best
                            pool = informed
                            cov_window = self._covered_window(len(pool))
                    if p.trail_bias > 0 and sampler.trail_mask is None:  # from the first path
                        sampler.set_trail(trail_points(weights, p.trail_quantile), p.trail_bias)
                    if retube:
                        tube = self._tube(self.pmap.kd_xy, tube_r, weights)
                        if len(tube):
                            sampler.set_tube(tube, p.path_bias)
                            tube_cost = best
                    if self.on_improve is not None:
                        path = pts[tree.midx[tree.branch(self.goal_vertex)]]
                        self.on_improve(best, path, time.perf_counter() - self.t_begin)
        self.iterations = it
