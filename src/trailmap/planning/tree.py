"""The RRT* tree, its growing spatial index and the T-proportional sampler (map frame, m)."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from trailmap.planning.prepared import KD_OPTIONS

_KD_REBUILD_MIN = 256


class GrowingIndex:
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
            self.kd = cKDTree(self.pts[: self.n], **KD_OPTIONS)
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


class RrtTree:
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


class Sampler:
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

