"""Compiled hot loops of the RRT* search (numba; map frame, metres).

Each kernel does what a chain of small numpy calls did per search iteration, with the same
floating-point operations in the same order, so plans are unchanged: the growing index's radius
query and nearest-vertex scan, the candidate edges' lengths and costs, the raster stage of the
edge check and the subtree cost propagation of rewiring. The callers are
:class:`~trailmap.planning.tree.GrowingIndex`, :class:`~trailmap.planning.tree.RrtTree`,
:class:`~trailmap.planning.edges.EdgeChecker` and :mod:`trailmap.planning.search`. Compiled
code is cached on disk beside this module (or in numba's user cache where that is read-only),
so only the first run on a machine compiles.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from trailmap.kernels import sq_norm

_JIT = {"cache": True, "nogil": True}

COST_PAPER = 0  # d + W / mean(T), d alone when both ends have T = 1
COST_PER_METRE = 1  # d * (1 + W * (1 / mean(T) - 1))


@numba.njit(**_JIT)
def edge_cost(d: float, t_a: float, t_b: float, weight: float, form: int) -> float:
    """The edge cost of one edge of length ``d`` (m) between T = ``t_a`` and ``t_b``."""
    mean_t = max(0.5 * (t_a + t_b), 1e-9)
    if form == COST_PAPER:
        if t_a >= 1.0 and t_b >= 1.0:
            return d
        return d + weight / mean_t
    return d * (1.0 + weight * (1.0 / mean_t - 1.0))


@numba.njit(**_JIT)
def candidate_costs(pts, ids, q, tval, cost, t_q, weight, form):
    """Edges from the tree vertices ``ids`` to ``q`` (3,): their end points (k, 3), lengths
    (k,), edge costs (k,) and the costs through them (vertex cost + edge cost)."""
    k = ids.shape[0]
    cand = np.empty((k, 3))
    dist = np.empty(k)
    ec = np.empty(k)
    through = np.empty(k)
    for i in range(k):
        v = ids[i]
        x, y, z = pts[v, 0], pts[v, 1], pts[v, 2]
        cand[i, 0], cand[i, 1], cand[i, 2] = x, y, z
        dx, dy, dz = x - q[0], y - q[1], z - q[2]
        d = math.sqrt(sq_norm(dx, dy, dz))
        dist[i] = d
        c = edge_cost(d, tval[v], t_q, weight, form)
        ec[i] = c
        through[i] = cost[v] + c
    return cand, dist, ec, through


# --------------------------------------------------------------------------------------------
# the growing index


@numba.njit(**_JIT)
def grid_add(head, tail, nxt, ncx, ix0, iy0, inv_cell, x, y, i):
    """Append point ``i`` at (``x``, ``y``) to its cell's list (insertion order kept)."""
    cx = math.floor(x * inv_cell) - ix0
    cy = math.floor(y * inv_cell) - iy0
    if cx < 0 or cx >= ncx or cy < 0 or cy * ncx + cx >= head.shape[0]:
        raise IndexError("a point outside the growing index's bounds")
    c = cy * ncx + cx
    nxt[i] = -1
    if head[c] < 0:
        head[c] = i
    else:
        nxt[tail[c]] = i
    tail[c] = i


@numba.njit(**_JIT)
def grid_within(head, nxt, found, ncx, ncy, ix0, iy0, inv_cell, pts, q, radius):
    """Ids of the points within ``radius`` (at most one cell) of ``q``: the 3 x 3 cells
    around it, column by column, each in insertion order (``found``: scratch space for as
    many ids as the index holds)."""
    ix = math.floor(q[0] * inv_cell) - ix0
    iy = math.floor(q[1] * inv_cell) - iy0
    r2 = radius * radius
    m = 0
    for cx in range(max(ix - 1, 0), min(ix + 2, ncx)):
        for cy in range(max(iy - 1, 0), min(iy + 2, ncy)):
            i = head[cy * ncx + cx]
            while i >= 0:
                dx, dy, dz = pts[i, 0] - q[0], pts[i, 1] - q[1], pts[i, 2] - q[2]
                if sq_norm(dx, dy, dz) <= r2:
                    found[m] = i
                    m += 1
                i = nxt[i]
    return found[:m].copy()


@numba.njit(**_JIT)
def nearest_in(pts, lo, hi, q):
    """The first point of ``pts[lo:hi]`` nearest to ``q`` and its distance."""
    best_i, best_d2 = -1, np.inf
    for i in range(lo, hi):
        dx, dy, dz = pts[i, 0] - q[0], pts[i, 1] - q[1], pts[i, 2] - q[2]
        d2 = sq_norm(dx, dy, dz)
        if d2 < best_d2:
            best_i, best_d2 = i, d2
    return best_i, math.sqrt(best_d2)


# --------------------------------------------------------------------------------------------
# the tree


@numba.njit(**_JIT)
def tree_link(parent, first, nxt, prv, u, p):
    """Make ``u`` a child of ``p`` in the child lists (first child, next / previous sibling)."""
    parent[u] = p
    prv[u] = -1
    f = first[p]
    nxt[u] = f
    if f >= 0:
        prv[f] = u
    first[p] = u


@numba.njit(**_JIT)
def tree_reparent(parent, first, nxt, prv, cost, u, new_parent, new_cost):
    """Give vertex ``u`` the parent ``new_parent`` at cost ``new_cost``; its whole subtree gets
    cheaper by the same amount."""
    old = parent[u]
    a, b = prv[u], nxt[u]
    if a >= 0:
        nxt[a] = b
    else:
        first[old] = b
    if b >= 0:
        prv[b] = a
    tree_link(parent, first, nxt, prv, u, new_parent)
    delta = cost[u] - new_cost
    cost[u] = new_cost
    stack = [first[u]]
    while stack:
        c = stack.pop()
        while c >= 0:
            cost[c] -= delta
            stack.append(first[c])
            c = nxt[c]


@numba.njit(**_JIT)
def rewire_through(parent, first, nxt, prv, cost, x, ids, new_cost, better):
    """Rewire the vertices ``ids[better]`` through ``x`` at ``new_cost`` where that is still
    cheaper (an earlier rewire in the same call may have lowered a vertex already). True if
    any changed."""
    changed = False
    for j in range(ids.shape[0]):
        if better[j]:
            u = ids[j]
            c = new_cost[j]
            if c < cost[u] - 1e-9:
                tree_reparent(parent, first, nxt, prv, cost, u, x, c)
                changed = True
    return changed


@numba.njit(**_JIT)
def rewire_candidates(head, nxt, found, ncx, ncy, ix0, iy0, inv_cell, pts, q, radius, v, tval,
                      cost, weight, form):
    """The neighbours of vertex ``v`` at ``q`` within ``radius`` (v left out) that an edge to
    ``v`` could make cheaper, as a cheaper parent of ``v`` or as a child of ``v``: their ids,
    end points, edge costs, costs through them and the rows worth checking."""
    nbrs = grid_within(head, nxt, found, ncx, ncy, ix0, iy0, inv_cell, pts, q, radius)
    keep = 0
    for i in range(nbrs.shape[0]):
        if nbrs[i] != v:
            nbrs[keep] = nbrs[i]
            keep += 1
    nbrs = nbrs[:keep]
    cand, _, ec, through = candidate_costs(pts, nbrs, q, tval, cost, tval[v], weight, form)
    cv = cost[v]
    low = np.inf
    for i in range(keep):
        if through[i] < low:
            low = through[i]
    # the new cost of v is at least min(through): the neighbours it could then improve
    low = min(cv, low)
    ask = np.empty(keep, dtype=np.intp)
    n_ask = 0
    for i in range(keep):
        if through[i] < cv - 1e-9 or low + ec[i] < cost[nbrs[i]] - 1e-9:
            ask[n_ask] = i
            n_ask += 1
    return nbrs, cand, ec, through, ask[:n_ask]


@numba.njit(**_JIT)
def rewire_apply(parent, first, nxt, prv, cost, v, nbrs, ec, through, ask, ok):
    """After the edge check (``ok`` for the rows ``ask``): give ``v`` its cheapest valid
    cheaper parent, then rewire the neighbours that ``v`` makes cheaper. True if any changed."""
    k = nbrs.shape[0]
    valid = np.zeros(k, dtype=np.bool_)
    for i in range(ask.shape[0]):
        valid[ask[i]] = ok[i]
    cv = cost[v]
    j, best = -1, np.inf
    for i in range(k):
        if valid[i] and through[i] < cv - 1e-9 and through[i] < best:
            j, best = i, through[i]
    changed = False
    if j >= 0:  # a cheaper valid parent (never a descendant of v)
        tree_reparent(parent, first, nxt, prv, cost, v, nbrs[j], best)
        changed = True
    new_cost = cost[v] + ec
    better = np.zeros(k, dtype=np.bool_)
    for i in range(k):
        better[i] = valid[i] and new_cost[i] < cost[nbrs[i]] - 1e-9
    return rewire_through(parent, first, nxt, prv, cost, v, nbrs, new_cost, better) or changed


# --------------------------------------------------------------------------------------------
# the edge check


@numba.njit(**_JIT)
def raster_check(a, b, step, origin, inv_h, nx, ny, clear_ok, cov_lo, cov_hi, near_point,
                 points, gap_r2, on_map, obstacles, gaps):
    """The raster stage of the segment check of the edges from ``a`` (3,) to the rows of ``b``
    (k, 3), sampled every ``step`` m. Returns the longest edge's length, the rows the raster
    cannot clear of obstacles (k,) and the samples it cannot settle as covered (their rows
    and positions); everything else is settled. ``clear_ok`` / ``near_point`` of length 0:
    absent. Outside the raster (``on_map`` False) a sample is settled neither way."""
    k = b.shape[0]
    l2max = 0.0
    for i in range(k):
        s0, s1, s2 = b[i, 0] - a[0], b[i, 1] - a[1], b[i, 2] - a[2]
        l2 = sq_norm(s0, s1, s2)
        if l2 > l2max:
            l2max = l2
    l_max = math.sqrt(l2max)
    ns = max(1, math.ceil(l_max / step))
    use_clear = obstacles and clear_ok.shape[0] > 0
    use_near = near_point.shape[0] > 0
    unclear = np.zeros(k, dtype=np.bool_)
    far_row = np.empty(k * (ns + 1), dtype=np.intp)
    far_q = np.empty((k * (ns + 1), 3))
    n_far = 0
    for i in range(k):
        s0, s1, s2 = b[i, 0] - a[0], b[i, 1] - a[1], b[i, 2] - a[2]
        for j in range(ns + 1):
            f = np.float64(j) / ns
            x, y, z = a[0] + f * s0, a[1] + f * s1, a[2] + f * s2
            cx, cy = (x - origin[0]) * inv_h, (y - origin[1]) * inv_h
            inside = True
            if not on_map:
                inside = cx >= 0 and cx < nx and cy >= 0 and cy < ny
                cx = min(max(cx, 0.0), nx - 1.0)
                cy = min(max(cy, 0.0), ny - 1.0)
            gx, gy = max(min(int(cx), nx - 1), 0), max(min(int(cy), ny - 1), 0)
            c = gy * nx + gx
            if use_clear and not (inside and clear_ok[c]):
                unclear[i] = True
            if not gaps or (inside and z >= cov_lo[c] and z <= cov_hi[c]):
                continue
            if use_near:
                p = near_point[c]
                dx, dy, dz = x - points[p, 0], y - points[p, 1], z - points[p, 2]
                if sq_norm(dx, dy, dz) <= gap_r2:
                    continue
            far_row[n_far] = i
            far_q[n_far, 0], far_q[n_far, 1], far_q[n_far, 2] = x, y, z
            n_far += 1
    return l_max, unclear, far_row[:n_far], far_q[:n_far]


def _warm() -> None:
    """Compile the kernels for the argument types the planner passes, or load them from the
    cache, on import: no search spends its time budget compiling."""
    pts = np.zeros((2, 3))
    q = pts[0]
    i1 = np.zeros(1, dtype=np.intp)
    f1 = np.zeros(1)
    candidate_costs(pts, i1, q, f1, f1, 1.0, 1.0, COST_PAPER)
    head, nxt = np.full(1, -1, dtype=np.intp), np.zeros(2, dtype=np.intp)
    grid_add(head, np.zeros(1, dtype=np.intp), nxt, 1, 0, 0, 1.0, 0.0, 0.0, 0)
    found = np.zeros(2, dtype=np.intp)
    grid_within(head, nxt, found, 1, 1, 0, 0, 1.0, pts, q, 1.0)
    nearest_in(pts, 0, 1, q)
    edge_cost(1.0, 1.0, 0.5, 1.0, COST_PAPER)
    tree = [np.full(2, -1, dtype=np.intp) for _ in range(4)]
    tree_link(*tree, 1, 0)
    tree_reparent(*tree, np.zeros(2), 1, 0, 0.0)
    rewire_through(*tree, np.zeros(2), 0, i1 + 1, f1, np.zeros(1, dtype=np.bool_))
    nbrs, _, ec, through, ask = rewire_candidates(head, nxt, found, 1, 1, 0, 0, 1.0, pts, q,
                                                  1.0, 0, f1, f1, 1.0, COST_PAPER)
    rewire_apply(*tree, np.zeros(2), 0, nbrs, ec, through, ask, np.zeros(0, dtype=np.bool_))
    flags = np.zeros(1, dtype=np.bool_)
    for on_map in (True, False):
        raster_check(q, pts, 1.0, np.zeros(2), 1.0, 1, 1, flags, f1, f1, i1, pts, 1.0, on_map,
                     True, True)


_warm()
