"""Traversability-biased RRT* on a point map (paper §III-D), map frame, metres.

The map is a set of points (N, 3) with traversability T in [0, 1] (0 non-traversable, 1 best),
computed by the caller for the chosen semantic weight w: T(w) = 1 - (w * Cs + (1 - w) * Cg).
Candidates are drawn from the map points with probability proportional to T; T = 0 points are
never vertices. Edge cost (paper form)::

    c(x) = c(parent) + d(parent, x) + W / ((T(parent) + T(x)) / 2)   unless T(parent) = T(x) = 1

Two fixed departures from a literal reading (both switchable in :class:`PlannerParams`): far
samples are steered towards instead of discarded, and edges are checked along their length
(obstacles within the robot's half-width, unmapped gaps) instead of at their nodes only.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from trailmap.errors import TrailmapError
from trailmap.planning.follower import segment_offsets
from trailmap.planning.params import PlannerParams

__all__ = [
    "EdgeChecker",
    "EmptyMapError",
    "GoalInObstacleError",
    "GoalOffMapError",
    "PlanResult",
    "PlanTiming",
    "PlanningError",
    "PlanningMap",
    "StartInObstacleError",
    "StartOffMapError",
    "edge_costs",
    "plan_on_map",
    "plan_path",
    "prepare_map",
    "rrt_radius_gamma",
    "voxel_downsample",
]

_ZETA = {1: 2.0, 2: math.pi, 3: 4.0 * math.pi / 3.0}  # volume of the unit d-ball
_KD_REBUILD_MIN = 256
_RASTER_MAX_CELLS = 4_000_000  # edge-check raster size cap (coarser cells beyond)
_LAZY_MIN = 6  # neighbourhoods up to this size are checked in one batch
_LAZY_FIRST = 4  # otherwise: the cheapest parents first, plus possible rewires


# --------------------------------------------------------------------------------------------
# errors


class PlanningError(TrailmapError):
    """A planning request that cannot be served as given (map, start or goal)."""


class EmptyMapError(PlanningError):
    """The map has no points, or none that the robot may drive on."""


class StartOffMapError(PlanningError):
    """No map point lies within the snap tolerance of the start."""


class StartInObstacleError(PlanningError):
    """The start lies in an obstacle: no usable map point within the snap tolerance."""


class GoalOffMapError(PlanningError):
    """No map point lies within the snap tolerance of the goal."""


class GoalInObstacleError(PlanningError):
    """The goal lies in an obstacle: no usable map point within the snap tolerance."""


# --------------------------------------------------------------------------------------------
# results


@dataclass(frozen=True)
class PlanTiming:
    """Wall-clock seconds spent preparing the map (downsampling, k-d trees) and searching."""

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
    vertex. ``cost_history`` lists (seconds since the search
    began, iteration, best cost) at every improvement of the cost to the goal.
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


@dataclass(frozen=True)
class PlanningMap:
    """The map the search runs on (map frame, metres) with its k-d trees.

    ``usable`` marks points that may be vertices: T above the obstacle threshold and, with the
    segment check, no obstacle point within the robot's half-width (in the vertical corridor).
    The obstacle points (T <= threshold) are those of the full-resolution input map, indexed
    horizontally by ``obstacle_kd``; ``kd`` indexes the points in 3-D, ``kd_xy`` horizontally.
    ``free_measure`` is the usable area (m^2, or volume for d = 3) for the RRT* radius.
    """

    points: np.ndarray
    traversability: np.ndarray
    labels: np.ndarray | None
    usable: np.ndarray
    kd: cKDTree
    kd_xy: cKDTree
    obstacle_xy: np.ndarray
    obstacle_z: np.ndarray
    obstacle_kd: cKDTree | None
    free_measure: float

    def __len__(self) -> int:
        return len(self.points)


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
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    m = len(counts)
    centroid = np.stack(
        [np.bincount(inverse, weights=points[:, i], minlength=m) for i in range(3)], axis=1
    )
    centroid /= counts[:, None]
    order = np.lexsort((traversability, inverse))  # by voxel, then ascending T
    first = np.ones(len(order), dtype=bool)
    first[1:] = inverse[order][1:] != inverse[order][:-1]
    rep = order[first]  # the min-T point of each voxel, voxels in ascending order
    t_min = traversability[rep].astype(np.float64)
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


def prepare_map(
    points: np.ndarray,
    traversability: np.ndarray,
    params: PlannerParams,
    labels: np.ndarray | None = None,
) -> PlanningMap:
    """Validate, voxel-downsample and index the map for planning (map frame, metres)."""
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
    kd = cKDTree(pts)
    obst_kd = cKDTree(obst_xy) if len(obst_xy) else None
    if params.edge_check == "segment" and obst_kd is not None:
        k = min(16, len(obst_xy))
        d, j = obst_kd.query(pts[:, :2], k=k, distance_upper_bound=params.robot_half_width_m)
        d = d.reshape(len(pts), k)
        j = j.reshape(len(pts), k)
        found = np.isfinite(d)
        zpad = np.append(obst_z, np.nan)
        dz = zpad[j] - pts[:, 2:3]
        near = found & (dz >= -params.corridor_below_m) & (dz <= params.corridor_above_m)
        usable &= ~near.any(axis=1)
    cell = params.voxel_size_m if params.voxel_size_m > 0 else 0.25
    dim = params.rrt_dimension
    cells = np.floor(pts[usable, :dim] / cell).astype(np.int64)
    measure = len(np.unique(cells, axis=0)) * cell**dim
    return PlanningMap(
        points=pts,
        traversability=t,
        labels=lab,
        usable=usable,
        kd=kd,
        kd_xy=cKDTree(pts[:, :2]),
        obstacle_xy=obst_xy,
        obstacle_z=obst_z,
        obstacle_kd=obst_kd,
        free_measure=float(measure),
    )


def rrt_radius_gamma(free_measure: float, dim: int, rewire_factor: float) -> float:
    """RRT* gamma (m): rewire_factor * (2 (1 + 1/d))^(1/d) * (mu_free / zeta_d)^(1/d)."""
    return rewire_factor * (2.0 * (1.0 + 1.0 / dim) * free_measure / _ZETA[dim]) ** (1.0 / dim)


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


class EdgeChecker:
    """Vectorised edge validity on a :class:`PlanningMap` (map frame, metres).

    'segment': an edge is valid when no obstacle point lies within the robot's half-width of it
    (horizontal distance, inside the vertical corridor around the edge) and every point sampled
    along it every ``max_gap_m / 4`` lies within ``max_gap_m / 2`` of a map point (no unmapped
    gap). 'nodes': always valid (the end nodes are usable map points by construction).

    Exact answers, fast: a horizontal raster holds, per cell, a lower bound on the distance to
    the nearest obstacle and a height interval that is certainly within reach of a map point.
    Samples the raster clears need no k-d tree query; only the rest are queried exactly.
    """

    def __init__(self, pmap: PlanningMap, params: PlannerParams) -> None:
        self.pmap = pmap
        self.segment = params.edge_check == "segment"
        self.hw = params.robot_half_width_m
        self.below = params.corridor_below_m
        self.above = params.corridor_above_m
        self.gap_radius = 0.5 * params.max_gap_m
        self.step = 0.25 * params.max_gap_m
        if self.segment:
            self._build_raster(params)

    def _build_raster(self, params: PlannerParams) -> None:
        pts = self.pmap.points
        lo_xy = pts[:, :2].min(axis=0)
        extent = pts[:, :2].max(axis=0) - lo_xy
        h = 0.5 * min(self.gap_radius, self.hw)
        h = max(h, math.sqrt(float(extent[0] + 1) * float(extent[1] + 1) / _RASTER_MAX_CELLS))
        nx, ny = (np.ceil(extent / h).astype(int) + 1).tolist()
        self.h, self.inv_h, self.origin, self.shape = h, 1.0 / h, lo_xy, (ny, nx)
        half_diag = h * math.sqrt(0.5)
        gx = lo_xy[0] + (np.arange(nx) + 0.5) * h
        gy = lo_xy[1] + (np.arange(ny) + 0.5) * h
        centres = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
        # obstacle clearance lower bound (horizontal, any height: conservative)
        self.need_clear = self.hw + 0.5 * self.step
        if self.pmap.obstacle_kd is not None:
            d, _ = self.pmap.obstacle_kd.query(
                centres, distance_upper_bound=self.need_clear + half_diag + 1e-6
            )
            self.clear_ok = (d - half_diag) >= self.need_clear  # flat, row-major (ny, nx)
        else:
            self.clear_ok = None
        # heights certainly within gap_radius of a map point
        d, j = self.pmap.kd_xy.query(centres, distance_upper_bound=self.gap_radius - half_diag)
        ok = np.isfinite(d)
        r_xy = np.where(ok, d + half_diag, self.gap_radius)
        hz = np.sqrt(np.maximum(self.gap_radius**2 - r_xy**2, 0.0))
        z = np.where(ok, pts[np.minimum(j, len(pts) - 1), 2], 0.0)
        self.cov_lo = np.where(ok, z - hz, np.inf)
        self.cov_hi = np.where(ok, z + hz, -np.inf)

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

    def check_from(self, a: np.ndarray, b: np.ndarray, *, on_map: bool = False) -> np.ndarray:
        """Validity (k,) of the k edges from point ``a`` (3,) to each row of ``b`` (k, 3).

        ``on_map=True`` promises that all end points lie within the map's horizontal bounds
        (true for edges between map points), which skips the bounds test.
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
        flat = g[..., 1] * nx + g[..., 0]
        if self.clear_ok is not None:
            fast = self.clear_ok[flat]
            if inside is not None:
                fast &= inside
            fast = fast.all(axis=1)
            if not fast.all():
                rows = np.flatnonzero(~fast)
                valid[rows[self._exact_obstacle(a, seg[rows], l_max)]] = False
        z = samples[..., 2]
        sure = (z >= self.cov_lo[flat]) & (z <= self.cov_hi[flat])
        if inside is not None:
            sure &= inside
        sure[~valid] = True
        if not sure.all():
            r, c = np.nonzero(~sure)
            dist, _ = self.pmap.kd.query(samples[r, c], distance_upper_bound=self.gap_radius)
            valid[r[~np.isfinite(dist)]] = False
        return valid

    def check(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Validity of the single edge a -> b."""
        return bool(self.check_from(np.asarray(a, float), np.asarray(b, float)[None, :])[0])


# --------------------------------------------------------------------------------------------
# snapping


def _snap(pmap: PlanningMap, query, tol: float, what: str) -> tuple[int, float]:
    q = np.asarray(query, dtype=np.float64).ravel()
    if q.shape not in ((2,), (3,)) or not np.isfinite(q).all():
        raise PlanningError(f"{what} must be finite (x, y) or (x, y, z) in the map frame")
    pts = pmap.points[:, : len(q)]
    tree = pmap.kd if len(q) == 3 else pmap.kd_xy
    near = np.asarray(tree.query_ball_point(q, tol), dtype=np.intp)
    where = "(" + ", ".join(f"{v:.2f}" for v in q) + ")"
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
    ok = near[pmap.usable[near]]
    if len(ok) == 0:
        err = GoalInObstacleError if what == "goal" else StartInObstacleError
        raise err(
            f"{what} {where} is inside an obstacle: no traversable map point with room for the "
            f"robot within {tol} m; move the {what} or raise snap_tolerance_m"
        )
    d = np.linalg.norm(pts[ok] - q, axis=1)
    j = int(np.argmin(d))
    return int(ok[j]), float(d[j])


# --------------------------------------------------------------------------------------------
# the growing tree's spatial index


class _GrowingIndex:
    """Nearest / radius queries over a growing point set: a k-d tree over the points present at
    the last rebuild plus brute force over the ones added since (rebuilt geometrically)."""

    def __init__(self, capacity: int) -> None:
        self.pts = np.empty((max(capacity, 16), 3))
        self.n = 0
        self.kd: cKDTree | None = None
        self.n_built = 0

    def add(self, p: np.ndarray) -> None:
        if self.n == len(self.pts):
            self.pts = np.concatenate([self.pts, np.empty_like(self.pts)])
        self.pts[self.n] = p
        self.n += 1
        if self.n - self.n_built >= max(_KD_REBUILD_MIN, self.n_built // 16):
            self.kd = cKDTree(self.pts[: self.n])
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
        """Ids of the points within ``radius`` of ``q`` (any order)."""
        parts = []
        if self.kd is not None and radius > 0:
            found = self.kd.query_ball_point(q, radius, return_sorted=False)
            if found:
                parts.append(np.asarray(found, dtype=np.intp))
        if self.n > self.n_built:
            r = self.pts[self.n_built : self.n] - q
            d2 = np.einsum("ij,ij->i", r, r)
            parts.append(np.flatnonzero(d2 <= radius * radius) + self.n_built)
        if not parts:
            return np.empty(0, dtype=np.intp)
        return parts[0] if len(parts) == 1 else np.concatenate(parts)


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


class _Sampler:
    """Map-point indices drawn with probability proportional to T (usable points only), in
    vectorised batches; with probability ``goal_bias`` the goal index instead."""

    def __init__(self, weights: np.ndarray, goal: int, bias: float, batch: int, rng) -> None:
        self.cdf = np.cumsum(weights)
        self.total = float(self.cdf[-1])
        self.goal = goal
        self.bias = bias
        self.batch = batch
        self.rng = rng
        self.buf: list[int] = []
        self.pos = 0

    def next(self) -> int:
        if self.pos >= len(self.buf):
            u = self.rng.random(self.batch) * self.total
            idx = np.searchsorted(self.cdf, u, side="right")
            np.minimum(idx, len(self.cdf) - 1, out=idx)
            if self.bias > 0:
                idx[self.rng.random(self.batch) < self.bias] = self.goal
            self.buf = idx.tolist()
            self.pos = 0
        i = self.buf[self.pos]
        self.pos += 1
        return i


def plan_path(
    points: np.ndarray,
    traversability: np.ndarray,
    start,
    goal,
    params: PlannerParams | None = None,
    labels: np.ndarray | None = None,
) -> PlanResult:
    """Plan from ``start`` to ``goal`` with traversability-biased RRT* (map frame, metres).

    ``points`` (N, 3) and ``traversability`` (N,) in [0, 1] describe the map; ``labels`` (N,) are
    carried along for rendering and statistics. ``start`` and ``goal`` are (x, y) or (x, y, z) and
    snap to the nearest usable map point within ``params.snap_tolerance_m``. Raises a
    :class:`PlanningError` subclass (one-line message) for an empty map, a start or goal off the
    map or inside an obstacle. An unreachable goal returns the best partial path (tree vertex
    closest to the goal) with ``reached=False``. Deterministic for a given seed when stopped by
    iteration count or convergence; a time budget stops wherever the clock says.
    """
    params = params or PlannerParams()
    t_begin = time.perf_counter()
    pmap = prepare_map(points, traversability, params, labels)
    checker = EdgeChecker(pmap, params)
    return plan_on_map(pmap, start, goal, params, checker, _t_begin=t_begin)


def plan_on_map(
    pmap: PlanningMap,
    start,
    goal,
    params: PlannerParams,
    checker: EdgeChecker | None = None,
    *,
    _t_begin: float | None = None,
) -> PlanResult:
    """:func:`plan_path` on an already prepared map (reuse it across seeds or start/goal pairs).

    ``pmap`` must come from :func:`prepare_map` with the same ``params`` (voxel size, obstacle
    threshold, robot corridor); ``checker`` is built from them when not given.
    """
    t_begin = time.perf_counter() if _t_begin is None else _t_begin
    if checker is None:
        checker = EdgeChecker(pmap, params)
    s_idx, s_snap = _snap(pmap, start, params.snap_tolerance_m, "start")
    g_idx, g_snap = _snap(pmap, goal, params.snap_tolerance_m, "goal")
    t_search = time.perf_counter()
    search = _Search(pmap, checker, params, s_idx, g_idx)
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
    )


class _Search:
    """One RRT* run; see :func:`plan_path`."""

    def __init__(
        self,
        pmap: PlanningMap,
        checker: EdgeChecker,
        params: PlannerParams,
        start_index: int,
        goal_index: int,
    ) -> None:
        self.pmap = pmap
        self.checker = checker
        self.p = params
        self.start_index = start_index
        self.goal_index = goal_index
        cap = min(len(pmap), (params.max_iterations or 100_000) + 2)
        self.tree = _Tree(cap)
        self.index = _GrowingIndex(cap)
        self.in_tree = np.zeros(len(pmap), dtype=bool)
        self.goal_vertex = -1
        self.iterations = 0
        self.history: list[tuple[float, int, float]] = []
        self.first_solution_s: float | None = None
        self.stop_reason = ""
        gamma = params.gamma_m or rrt_radius_gamma(
            pmap.free_measure, params.rrt_dimension, params.rewire_factor
        )
        self.gamma = gamma

    def _add(self, map_index: int, parent: int, cost: float) -> int:
        t = float(self.pmap.traversability[map_index])
        v = self.tree.add(map_index, t, parent, cost)
        self.index.add(self.pmap.points[map_index])
        self.in_tree[map_index] = True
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
        check = self.checker.check_from
        weight, form = p.traversability_weight, p.cost_form
        step = p.step_m
        # steer a little short of the step so that snapping rarely lands beyond it
        reach = step - min(0.5 * (p.voxel_size_m or 0.1), 0.1 * step)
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
            return

        rng = np.random.default_rng(p.seed)
        weights = np.where(usable, tmap, 0.0)
        sampler = _Sampler(weights, g_idx, p.goal_bias, p.sample_batch, rng)
        max_it = p.max_iterations or math.inf
        deadline = t0 + p.time_budget_s if p.time_budget_s is not None else math.inf
        window = p.convergence_window
        stall = p.stall_iterations or math.inf
        rel_tol = p.convergence_rel_tol
        ref_cost, ref_iter = math.inf, 0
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
            if window is not None and best < math.inf and it - ref_iter >= window:
                self.stop_reason = "converged"
                break
            if it - last_add >= stall:
                self.stop_reason = "stalled"
                break
            it += 1
            q_idx = sampler.next()
            if in_tree[q_idx]:
                continue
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
                maybe = np.flatnonzero(through[first[0]] + ec < c_n - 1e-9)
                sel = np.union1d(first, maybe)
            batch = cand_pts[sel]
            if goal_row:
                batch = np.vstack([batch, goal_pt])
            res = check(q, batch, on_map=True)
            valid = np.zeros(k, dtype=bool)
            valid[sel] = res[: len(sel)]
            goal_ok = goal_row and bool(res[-1])
            if len(sel) < k and not valid[first].any():
                rest = np.setdiff1d(np.arange(k), sel, assume_unique=True)
                valid[rest] = check(q, cand_pts[rest], on_map=True)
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
                    best = c_now
                    el = time.perf_counter() - t0
                    if self.first_solution_s is None:
                        self.first_solution_s = el
                    self.history.append((el, it, best))
                    if best < ref_cost * (1.0 - rel_tol):
                        ref_cost, ref_iter = best, it
        self.iterations = it
