"""Edge costs (paper form) and the vectorised edge check on a prepared map (map frame, m)."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from trailmap.planning import kernels
from trailmap.planning.follower import segment_offsets
from trailmap.planning.params import PlannerParams
from trailmap.planning.prepared import PreparedMap
from trailmap.planning.results import PlanningError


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
    usable planning points, or, in the continuous refinement of the path
    (``continuous_refine``), positions on the mapped ground at the height of their
    horizontally nearest planning point. Pass one to :func:`plan_on_map` to replace the default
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
        self.gap_r2 = self.gap_radius * self.gap_radius
        self.step = 0.25 * pmap.max_gap_m
        self.need_clear = self.hw + 0.5 * self.step
        r = pmap.raster
        if self.segment:
            if r is None:
                raise PlanningError("the prepared map has no edge raster: prepare it again")
            self.h, self.inv_h, self.shape = r.h, 1.0 / r.h, r.shape
            self.origin = np.ascontiguousarray(r.origin, dtype=np.float64)
            self.points = np.ascontiguousarray(pmap.points, dtype=np.float64)
            # the kernel takes empty arrays for "none": no obstacles, no nearest-point table
            self.clear_ok = (
                np.zeros(0, dtype=bool) if r.clear_lb is None else r.clear_lb >= self.need_clear
            )
            self.cov_lo = np.ascontiguousarray(r.cov_lo, dtype=np.float64)
            self.cov_hi = np.ascontiguousarray(r.cov_hi, dtype=np.float64)
            self.near_point = (
                np.zeros(0, dtype=np.intp) if r.near_point is None
                else np.ascontiguousarray(r.near_point, dtype=np.intp)
            )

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
        a = np.ascontiguousarray(a, dtype=np.float64)
        b = np.ascontiguousarray(b, dtype=np.float64)
        l_max, unclear, far_row, far_q = kernels.raster_check(
            a, b, self.step, self.origin, self.inv_h, self.shape[1], self.shape[0],
            self.clear_ok, self.cov_lo, self.cov_hi, self.near_point, self.points,
            self.gap_r2, on_map, obstacles, gaps,
        )
        if unclear.any():
            rows = np.flatnonzero(unclear)
            valid[rows[self._exact_obstacle(a, b[rows] - a, l_max)]] = False
        if len(far_row):
            keep = valid[far_row]
            r, q = far_row[keep], far_q[keep]
            if len(r):
                dist, _ = self.pmap.kd.query(q, distance_upper_bound=self.gap_radius)
                valid[r[~np.isfinite(dist)]] = False
        return valid

    def check(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Validity of the single edge a -> b."""
        return bool(self.check_from(np.asarray(a, float), np.asarray(b, float)[None, :])[0])

