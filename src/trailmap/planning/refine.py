"""Continuous refinement of an RRT* path below the map-point lattice (map frame, metres).

The search's vertices are map points; the best path it finds is then refined with vertices
anywhere on the mapped ground. A state is a horizontal position (x, y) *lifted* to its nearest
planning point (horizontally): it takes that point's height and traversability and is usable
when that point is usable and lies within ``max_gap_m / 2`` (the map supports it there). Edges
keep the search's rules: at most ``step_m`` long, the paper's edge cost on the lifted
end points, and the same edge check.

Three moves, until none lowers the cost or the deadline comes:

* **shortcut**: the cheapest subsequence of the path's vertices (dynamic programming over all
  pairs within the step whose edge is valid), which drops detours and needless vertices;
* **vertex moves**: every interior vertex, in two interleaved halves, tries positions around
  it (eight directions at a shrinking radius, and towards the chord of its neighbours) and
  takes the cheapest whose two edges are valid; each round of moves is followed by a shortcut;
* **corridor**: once the moves have settled, the cheapest path through candidate states
  around the path (stations along it, at most ``corridor_stations``, each with lateral
  offsets of up to four point spacings, joined forwards by valid edges within the step;
  dynamic programming in station order), then moves again. It re-threads the path where the
  best vertices lie farther apart than single moves reach (e.g. chords between trail points).

Costs never rise: a move, shortcut or corridor path is taken only when it lowers the cost.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from trailmap.planning.edges import edge_costs
from trailmap.planning.follower import resample_path

__all__ = ["RefinedPath", "refine_path"]

_DIRS = np.array(
    [[math.cos(a), math.sin(a)] for a in np.arange(8) * (math.pi / 4.0)], dtype=np.float64
)
_CHORD = np.array([0.25, 0.5, 1.0])  # fractions of the way to the neighbours' chord
_SHORTCUT_BACK = 64  # earlier vertices a vertex may connect to in the shortcut
_TRY = 3  # cheapest candidates per vertex whose edges are checked
_MIN_RADIUS = 0.02  # m: smallest move radius tried
_OFFSETS = np.array([-4.0, -2.0, -1.0, 0.0, 1.0, 2.0, 4.0])  # corridor offsets (x spacing)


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


def _corridor(pts, tv, near, lift, check, step, weight, form, spacing, deadline, stations):
    """Cheapest path through a corridor of candidate states around the path: stations every
    ``ds`` along it with lateral offsets, joined forwards by valid edges of at most ``step``
    (dynamic programming in station order; each state's edges checked in one call).
    None when the deadline passes first."""
    total = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    ds = max(spacing, 0.25 * step, total / stations)
    _, st = resample_path(pts, ds)
    m = len(st)
    tan = np.gradient(st[:, :2], axis=0)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
    nrm = np.c_[-tan[:, 1], tan[:, 0]]
    offs = _OFFSETS * spacing
    xy = (st[:, None, :2] + offs[None, :, None] * nrm[:, None, :]).reshape(-1, 2)
    station = np.repeat(np.arange(m), len(offs))
    q, tq, jq, ok = lift(xy)
    ends = (station == 0) | (station == m - 1)
    ok &= ~ends
    zero = int(np.flatnonzero(offs == 0.0)[0])
    for s_i, v in ((0, 0), (m - 1, -1)):  # the start and the goal stay as they are
        i = s_i * len(offs) + zero
        q[i], tq[i], jq[i], ok[i] = pts[v], tv[v], near[v], True
    keep = np.flatnonzero(ok)
    q, tq, jq, station = q[keep], tq[keep], jq[keep], station[keep]
    n = len(q)
    # every forward edge within the step, (u, v) with station[u] < station[v], grouped by v
    preds = cKDTree(q).query_ball_point(q, step + 1e-9)  # sorted per state
    counts = np.fromiter(map(len, preds), dtype=np.intp, count=n)
    v_of = np.repeat(np.arange(n), counts)
    u_of = np.fromiter(itertools.chain.from_iterable(preds), dtype=np.intp, count=len(v_of))
    fwd = station[u_of] < station[v_of]
    u_of, v_of = u_of[fwd], v_of[fwd]
    ec = edge_costs(np.linalg.norm(q[u_of] - q[v_of], axis=1), tq[u_of], tq[v_of], weight, form)
    # each state's edges checked in one call (validity does not depend on the costs)
    valid = np.zeros(len(u_of), dtype=bool)
    lo = np.searchsorted(v_of, np.arange(n + 1))
    for i, v in enumerate(np.flatnonzero(lo[1:] > lo[:-1]).tolist()):
        if i % 64 == 63 and time.perf_counter() >= deadline:
            return None
        a, b = lo[v], lo[v + 1]
        valid[a:b] = check(q[v], q[u_of[a:b]])
    u_of, v_of, ec = u_of[valid], v_of[valid], ec[valid]
    # dynamic programming, a station at a time: each state takes its cheapest valid edge
    # (the first of equal costs in index order)
    best = np.full(n, np.inf)
    prev = np.full(n, -1, dtype=np.intp)
    best[0] = 0.0
    cut = np.searchsorted(station[v_of], np.arange(m + 1))
    for s_i in range(1, m):
        a, b = cut[s_i], cut[s_i + 1]
        if a == b:
            continue
        u, v = u_of[a:b], v_of[a:b]
        c = best[u] + ec[a:b]
        order = np.lexsort((c, v))  # stable: by state, then cost, then index
        first = np.ones(len(order), dtype=bool)
        first[1:] = v[order[1:]] != v[order[:-1]]
        win = order[first]
        ok = np.isfinite(c[win])
        best[v[win[ok]]], prev[v[win[ok]]] = c[win[ok]], u[win[ok]]
    if not np.isfinite(best[-1]):
        return None
    path = [n - 1]
    while path[-1] > 0:
        path.append(int(prev[path[-1]]))
    path = np.asarray(path[::-1], dtype=np.intp)
    return q[path], tq[path], jq[path], float(best[-1])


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
    corridor: bool = True,
    corridor_stations: int = 600,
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
    args = (lift, check, step_m, weight, form)
    pts, tv, near = _shortcut(pts, tv, near, check, step_m, weight, form)
    pts, tv, near, moves = _polish(pts, tv, near, args, pmap.spacing_m, deadline, max_rounds)
    if corridor and corridor_stations > 1 and len(pts) > 2 and time.perf_counter() < deadline:
        got = _corridor(pts, tv, near, *args, pmap.spacing_m, deadline, corridor_stations)
        if got is not None and got[3] < _path_cost(pts, tv, weight, form) - 1e-9:
            pts, tv, near, more = _polish(*got[:3], args, pmap.spacing_m, deadline, max_rounds)
            moves += more
    return RefinedPath(pts, tv, near, _path_cost(pts, tv, weight, form), moves)


def _polish(pts, tv, near, args, spacing, deadline, max_rounds):
    """Vertex moves at a shrinking radius, each round of moves followed by a shortcut."""
    lift, check, step, weight, form = args
    radius = 0.5 * spacing
    moves = 0
    for _ in range(max_rounds):
        if len(pts) <= 2 or radius < _MIN_RADIUS or time.perf_counter() >= deadline:
            break
        moved = 0
        for half in (1, 2):
            moved += _move_half(pts, tv, near, half, radius, lift, check, step, weight, form)
        moves += moved
        if moved:
            pts, tv, near = _shortcut(pts, tv, near, check, step, weight, form)
        else:
            radius *= 0.5
    return pts, tv, near, moves


def _path_cost(pts, tv, weight, form) -> float:
    seg = _edge_cost(pts[:-1], pts[1:], tv[:-1], tv[1:], weight, form)
    return float(seg.sum()) if len(seg) else 0.0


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
