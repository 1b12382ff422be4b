"""Continuous refinement of an RRT* path below the map-point lattice (map frame, metres).

The search's vertices are map points; the best path it finds is then refined with vertices
anywhere on the mapped ground. A state is a horizontal position (x, y) *lifted* to its nearest
planning point (horizontally): it takes that point's height and traversability and is usable
when that point is usable and lies within ``max_gap_m / 2`` (the map supports it there). Edges
keep the search's rules: at most ``step_m`` long, the paper's edge cost on the lifted
end points, and the same edge check.

Two moves alternate until neither lowers the cost or the deadline comes:

* **shortcut**: the cheapest subsequence of the path's vertices (dynamic programming over all
  pairs within the step whose edge is valid), which drops detours and needless vertices;
* **vertex moves**: every interior vertex, in two interleaved halves, tries positions around
  it (eight directions at a shrinking radius, and towards the chord of its neighbours) and
  takes the cheapest whose two edges are valid.

Costs never rise: a move or shortcut is taken only when it lowers the cost.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from trailmap.planning.edges import edge_costs

__all__ = ["RefinedPath", "refine_path"]

_DIRS = np.array(
    [[math.cos(a), math.sin(a)] for a in np.arange(8) * (math.pi / 4.0)], dtype=np.float64
)
_CHORD = np.array([0.25, 0.5, 1.0])  # fractions of the way to the neighbours' chord
_SHORTCUT_BACK = 64  # earlier vertices a vertex may connect to in the shortcut
_TRY = 3  # cheapest candidates per vertex whose edges are checked
_MIN_RADIUS = 0.02  # m: smallest move radius tried


@dataclass(frozen=True)
class RefinedPath:
    """A refined path: ``points`` (K, 3), ``traversability`` (K,) and ``near`` (K,) (the
    planning point each vertex lifts to), its ``cost`` and the number of accepted moves."""

    points: np.ndarray
    traversability: np.ndarray
    near: np.ndarray
    cost: float
    moves: int


class _Lift:
    """(x, y) -> nearest planning point: height, traversability, usable (see module)."""

    def __init__(self, pmap) -> None:
        self.kd_xy = pmap.kd_xy
        self.pts = pmap.points
        self.t = pmap.traversability
        self.usable = pmap.usable
        self.reach = 0.5 * pmap.max_gap_m

    def __call__(self, xy: np.ndarray):
        d, j = self.kd_xy.query(xy)
        j = np.asarray(j, dtype=np.intp)
        ok = (np.asarray(d) <= self.reach) & self.usable[j]
        p = np.concatenate([xy, self.pts[j, 2:3]], axis=-1)
        return p, self.t[j], j, ok


def _edge_cost(a, b, ta, tb, weight, form):
    return edge_costs(np.linalg.norm(b - a, axis=-1), ta, tb, weight, form)


def _shortcut(pts, tv, near, check, step, weight, form):
    """Cheapest subsequence (first and last kept) with valid edges of at most ``step``."""
    k = len(pts)
    best = np.full(k, np.inf)
    prev = np.full(k, -1, dtype=np.intp)
    best[0] = 0.0
    for j in range(1, k):
        lo = max(0, j - _SHORTCUT_BACK)
        cand = np.arange(lo, j)
        d = np.linalg.norm(pts[cand] - pts[j], axis=1)
        keep = d <= step + 1e-9
        keep[-1] = True  # the path's own edge
        cand, d = cand[keep], d[keep]
        c = best[cand] + edge_costs(d, tv[cand], tv[j], weight, form)
        order = np.argsort(c)
        cand, c = cand[order], c[order]
        own = cand == j - 1
        if own[0]:
            best[j], prev[j] = c[0], j - 1
            continue
        upto = int(np.flatnonzero(own)[0]) + 1  # cheaper than the path's own edge
        ok = np.ones(upto, dtype=bool)
        ok[:-1] = check(pts[j], pts[cand[: upto - 1]])
        i = int(np.flatnonzero(ok)[0])
        best[j], prev[j] = c[i], cand[i]
    keep = [k - 1]
    while keep[-1] > 0:
        keep.append(int(prev[keep[-1]]))
    keep = np.asarray(keep[::-1], dtype=np.intp)
    return pts[keep], tv[keep], near[keep]


def refine_path(
    pmap,
    check: Callable[[np.ndarray, np.ndarray], np.ndarray],
    path_indices: np.ndarray,
    step_m: float,
    weight: float,
    form: str = "paper",
    *,
    deadline: float = math.inf,
    max_rounds: int = 12,
) -> RefinedPath:
    """Refine the path through the planning points ``path_indices`` (see the module).

    ``check(a, b)`` is the search's edge validity (point (3,), points (k, 3) -> (k,) bools);
    ``deadline`` a ``time.perf_counter()`` reading after which no further round starts (a
    round is a shortcut and one sweep of vertex moves). Deterministic for given inputs.
    """
    idx = np.asarray(path_indices, dtype=np.intp)
    pts = pmap.points[idx].copy()
    tv = pmap.traversability[idx].copy()
    near = idx.copy()
    lift = _Lift(pmap)
    pts, tv, near = _shortcut(pts, tv, near, check, step_m, weight, form)
    radius = 0.5 * pmap.spacing_m
    moves = 0
    for _ in range(max_rounds):
        if len(pts) <= 2 or radius < _MIN_RADIUS or time.perf_counter() >= deadline:
            break
        moved = 0
        for half in (1, 2):
            moved += _move_half(pts, tv, near, half, radius, lift, check, step_m, weight, form)
        moves += moved
        if moved:
            pts, tv, near = _shortcut(pts, tv, near, check, step_m, weight, form)
        else:
            radius *= 0.5
    seg = _edge_cost(pts[:-1], pts[1:], tv[:-1], tv[1:], weight, form)
    return RefinedPath(pts, tv, near, float(seg.sum()) if len(seg) else 0.0, moves)


def _move_half(pts, tv, near, first, radius, lift, check, step, weight, form) -> int:
    """Move the interior vertices first, first + 2, ... (their neighbours stay put)."""
    js = np.arange(first, len(pts) - 1, 2)
    if not len(js):
        return 0
    a, b = pts[js - 1], pts[js + 1]
    ta, tb = tv[js - 1], tv[js + 1]
    here = pts[js, :2]
    chord = b[:, :2] - a[:, :2]
    l2 = np.maximum(np.einsum("ij,ij->i", chord, chord), 1e-12)
    s = np.clip(np.einsum("ij,ij->i", here - a[:, :2], chord) / l2, 0.0, 1.0)
    foot = a[:, :2] + s[:, None] * chord
    cand = np.concatenate(
        [
            here[:, None, :] + radius * _DIRS[None, :, :],
            here[:, None, :] + _CHORD[None, :, None] * (foot - here)[:, None, :],
        ],
        axis=1,
    )  # (n, C, 2)
    q, tq, jq, ok = lift(cand)
    da = np.linalg.norm(q - a[:, None, :], axis=-1)
    db = np.linalg.norm(q - b[:, None, :], axis=-1)
    ok &= (da <= step + 1e-9) & (db <= step + 1e-9)
    c_new = edge_costs(da, ta[:, None], tq, weight, form)
    c_new = c_new + edge_costs(db, tq, tb[:, None], weight, form)
    c_old = _edge_cost(a, pts[js], ta, tv[js], weight, form) + _edge_cost(
        pts[js], b, tv[js], tb, weight, form
    )
    gain = np.where(ok, c_old[:, None] - c_new, -np.inf)
    moved = 0
    for r in np.flatnonzero(gain.max(axis=1) > 1e-9).tolist():
        order = np.argsort(-gain[r], kind="stable")[:_TRY]
        order = order[gain[r, order] > 1e-9]
        qs = q[r, order]
        valid = check(a[r], qs)
        if valid.any():
            valid[valid] = check(b[r], qs[valid])
        if not valid.any():
            continue
        i = order[int(np.argmax(valid))]
        j = int(js[r])
        pts[j], tv[j], near[j] = q[r, i], tq[r, i], jq[r, i]
        moved += 1
    return moved
