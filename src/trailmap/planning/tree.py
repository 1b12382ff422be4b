"""The RRT* tree, its growing spatial index and the T-proportional sampler (map frame, m)."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from trailmap.planning import kernels
from trailmap.planning.prepared import KD_OPTIONS

_KD_REBUILD_MIN = 256
_GRID_MAX_CELLS = 1 << 22


class GrowingIndex:
    """Nearest / radius queries over a growing point set. Nearest: a k-d tree over the points
    present at the last rebuild plus a scan of the ones added since (rebuilt geometrically).
    Radius queries up to ``cell_m`` (the RRT* radius never exceeds the step): a horizontal
    grid of cells of ``cell_m`` (at least; coarser for a grid of over 4M cells) over the
    bounds ``lo_xy`` .. ``hi_xy`` of the points it will hold, whose 3 x 3 cells around the
    query hold every point within ``cell_m``."""

    def __init__(self, capacity: int, cell_m: float, lo_xy, hi_xy) -> None:
        cap = max(capacity, 16)
        self.pts = np.empty((cap, 3))
        self.nxt = np.empty(cap, dtype=np.intp)
        self.found = np.empty(cap, dtype=np.intp)  # the radius query's scratch space
        self.n = 0
        self.kd: cKDTree | None = None
        self.n_built = 0
        lo, hi = np.asarray(lo_xy, dtype=float), np.asarray(hi_xy, dtype=float)
        area = float(np.prod(hi - lo + cell_m))
        self.cell = max(float(cell_m), math.sqrt(area / _GRID_MAX_CELLS))
        self.inv_cell = 1.0 / self.cell
        self.ix0 = math.floor(lo[0] * self.inv_cell)
        self.iy0 = math.floor(lo[1] * self.inv_cell)
        self.ncx = math.floor(hi[0] * self.inv_cell) - self.ix0 + 1
        self.ncy = math.floor(hi[1] * self.inv_cell) - self.iy0 + 1
        self.head = np.full(self.ncx * self.ncy, -1, dtype=np.intp)
        self.tail = np.empty(self.ncx * self.ncy, dtype=np.intp)

    def add(self, p: np.ndarray) -> None:
        if self.n == len(self.pts):
            self.pts = np.concatenate([self.pts, np.empty_like(self.pts)])
            self.nxt = np.concatenate([self.nxt, np.empty_like(self.nxt)])
            self.found = np.empty_like(self.nxt)
        self.pts[self.n] = p
        kernels.grid_add(self.head, self.tail, self.nxt, self.ncx, self.ix0, self.iy0,
                         self.inv_cell, float(p[0]), float(p[1]), self.n)
        self.n += 1
        if self.n - self.n_built >= max(_KD_REBUILD_MIN, self.n_built // 16):
            self.kd = cKDTree(self.pts[: self.n], **KD_OPTIONS)
            self.n_built = self.n

    def nearest(self, q: np.ndarray) -> tuple[int, float]:
        best_i, best_d = -1, math.inf
        if self.kd is not None:
            d, i = self.kd.query(q)
            best_i, best_d = int(i), float(d)
        if self.n > self.n_built:
            j, dj = kernels.nearest_in(self.pts, self.n_built, self.n, q)
            if dj < best_d:
                best_i, best_d = j, dj
        return best_i, best_d

    @property
    def grid(self) -> tuple:
        """The grid and the points as the kernels take them (``kernels.grid_within``)."""
        return (self.head, self.nxt, self.found, self.ncx, self.ncy, self.ix0, self.iy0,
                self.inv_cell, self.pts)

    def within(self, q: np.ndarray, radius: float) -> np.ndarray:
        """Ids of the points within ``radius`` (at most ``cell_m``) of ``q``."""
        return kernels.grid_within(*self.grid, q, radius)


# --------------------------------------------------------------------------------------------
# the planner


class RrtTree:
    """Vertex arrays of the RRT* tree (cost, parent, T, map index, child lists) with subtree
    cost propagation on rewiring."""

    def __init__(self, capacity: int) -> None:
        cap = max(capacity, 16)
        self.cost = np.empty(cap)
        self.parent = np.empty(cap, dtype=np.intp)
        self.tval = np.empty(cap)
        self.midx = np.empty(cap, dtype=np.int64)
        self.first = np.empty(cap, dtype=np.intp)  # first child, -1: none
        self.next = np.empty(cap, dtype=np.intp)  # next / previous sibling
        self.prev = np.empty(cap, dtype=np.intp)
        self.n = 0

    def add(self, map_index: int, t: float, parent: int, cost: float) -> int:
        if self.n == len(self.cost):
            for name in ("cost", "parent", "tval", "midx", "first", "next", "prev"):
                a = getattr(self, name)
                setattr(self, name, np.concatenate([a, np.empty_like(a)]))
        i = self.n
        self.cost[i] = cost
        self.tval[i] = t
        self.midx[i] = map_index
        self.first[i] = -1
        if parent >= 0:
            kernels.tree_link(self.parent, self.first, self.next, self.prev, i, parent)
        else:
            self.parent[i] = -1
        self.n += 1
        return i

    @property
    def links(self) -> tuple:
        """Parents, child lists and costs as the kernels take them (``kernels.tree_reparent``)."""
        return self.parent, self.first, self.next, self.prev, self.cost

    def reparent(self, u: int, new_parent: int, new_cost: float) -> None:
        kernels.tree_reparent(*self.links, u, new_parent, new_cost)

    def rewire_through(self, x: int, ids: np.ndarray, new_cost: np.ndarray,
                       better: np.ndarray) -> bool:
        """Reparent ``ids[better]`` to ``x`` at ``new_cost`` where still cheaper."""
        return kernels.rewire_through(*self.links, x, ids, new_cost, better)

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


_FIRST_BATCH = 256  # samples in the first batch after a pool changes


class Sampler:
    """Map-point indices drawn with probability proportional to ``weights`` (T on usable
    points, 0 elsewhere) from a pool (all points, or the informed set), in vectorised batches;
    with probability ``tube_bias`` from a second pool (the tube around the best path), with
    probability ``trail_bias`` from the trail points within the pool, again proportional to T
    in each; with probability ``goal_bias`` the goal index. After a pool changes, batches start
    at ``_FIRST_BATCH`` samples and double up to ``batch`` (pools change often early on)."""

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
        self._restart()

    def _restart(self) -> None:
        """Drop the drawn batch; the next ones start small again."""
        self.buf: list[int] = []
        self.pos = 0
        self.next_batch = min(_FIRST_BATCH, self.batch)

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
        self._restart()

    def _draw(self, cdf, idx, n):
        u = self.rng.random(n) * float(cdf[-1])
        out = np.searchsorted(cdf, u, side="right")
        np.minimum(out, len(cdf) - 1, out=out)
        return out if idx is None else idx[out]

    def next(self) -> int:
        if self.pos >= len(self.buf):
            n = self.next_batch
            self.next_batch = min(2 * n, self.batch)
            idx = self._draw(self.cdf, self.idx, n)
            if self.tube_bias > 0:
                tube = self.rng.random(n) < self.tube_bias
                idx[tube] = self._draw(self.tube_cdf, self.tube_idx, int(tube.sum()))
            if self.trail_bias > 0 and self.trail_idx is not None:
                tr = self.rng.random(n) < self.trail_bias
                idx[tr] = self._draw(self.trail_cdf, self.trail_idx, int(tr.sum()))
            if self.bias > 0:
                idx[self.rng.random(n) < self.bias] = self.goal
            self.buf = idx.tolist()
            self.pos = 0
        i = self.buf[self.pos]
        self.pos += 1
        return i

