"""One RRT* search on a prepared map (see :mod:`trailmap.planning.rrt_star`)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from trailmap.planning import kernels
from trailmap.planning.edges import EdgeChecker, EdgeValidator, edge_costs
from trailmap.planning.params import PlannerParams
from trailmap.planning.prepared import PreparedMap, rrt_radius_gamma
from trailmap.planning.refine import RefinedPath, refine_path
from trailmap.planning.tree import GrowingIndex, RrtTree, Sampler, trail_points

_LAZY_MIN = 6  # neighbourhoods up to this size are checked in one batch
_LAZY_FIRST = 4  # otherwise: the cheapest parents first, plus possible rewires
_INFORMED_REBUILD = 0.02  # rebuild the informed sample set after a 2 % cost fall
_IN_SEARCH = (4, 120)  # refinement rounds and corridor stations on a path during the search
_FINAL = (12, 600)  # and on the final path
_COST_FORMS = {"paper": kernels.COST_PAPER, "per_metre": kernels.COST_PER_METRE}
_RESERVE_FACTOR = 3.0  # the final refinement is estimated at this many in-search ones
_RESERVE_EXTRA_S = 0.005

ImproveCallback = Callable[[float, np.ndarray, float], None]
"""``on_improve(cost, path, t)``: the new best cost, its path (K, 3) (map frame, m; a copy) and
the seconds since the planning call began (preparation included when :func:`plan_path` did
it). Called from inside the search, so its own time counts against the budget."""


class PathTube:
    """The map points near a path (horizontally, map frame, metres), by cells of a quarter of
    the tube radius (coarser on very large maps): the tube of a path (K, 3) holds the points of
    weight > 0 whose cell centre lies within ``radius`` of a probe, the path sampled every half
    radius; so within about a cell of ``radius`` of the path."""

    def __init__(self, xy: np.ndarray, radius: float, weights: np.ndarray) -> None:
        self.radius = radius
        self.lo = xy.min(axis=0)
        extent = xy.max(axis=0) - self.lo
        self.c = max(0.25 * radius, math.sqrt(float((extent[0] + 1) * (extent[1] + 1)) / 4e6))
        g = np.floor((xy - self.lo) / self.c).astype(np.int64)
        self.nx, self.ny = int(g[:, 0].max()) + 1, int(g[:, 1].max()) + 1
        self.cell = g[:, 1] * self.nx + g[:, 0]
        self.positive = weights > 0
        r = math.ceil(radius / self.c) + 1
        w = np.arange(-r, r + 1)
        self.window = np.stack(np.meshgrid(w, w, indexing="xy"), axis=-1).reshape(-1, 2)

    def __call__(self, path: np.ndarray) -> np.ndarray:
        """Indices of the map points in the tube of ``path`` (K, 3), ascending."""
        radius = self.radius
        seg = np.diff(path[:, :2], axis=0)
        n = np.maximum(np.ceil(np.linalg.norm(seg, axis=1) / (0.5 * radius)), 1).astype(np.intp)
        rows = np.repeat(np.arange(len(seg)), n)
        frac = (np.arange(len(rows)) - np.repeat(np.cumsum(n) - n, n)) / n[rows]
        probe = np.vstack([path[rows, :2] + frac[:, None] * seg[rows], path[-1:, :2]])
        pc = np.floor((probe - self.lo) / self.c).astype(np.int64)
        cells = pc[:, None, :] + self.window[None, :, :]  # (P, W, 2)
        centre = (cells + 0.5) * self.c + self.lo
        d = centre - probe[:, None, :]
        near = np.einsum("pwi,pwi->pw", d, d) <= radius * radius
        near[:, len(self.window) // 2] = True  # the probe's own cell (cells wider than r)
        near &= (cells >= 0).all(axis=-1) & (cells[..., 0] < self.nx) & (cells[..., 1] < self.ny)
        marked = cells[near]
        hit = np.zeros(self.nx * self.ny, dtype=bool)
        hit[marked[:, 1] * self.nx + marked[:, 0]] = True
        return np.flatnonzero(hit[self.cell] & self.positive)


def rewire_branch(tree: RrtTree, points: np.ndarray, branch: np.ndarray, check, p) -> None:
    """Rewire along a branch (the best path): each vertex takes the cheapest earlier vertex of
    the branch within the step as its parent when that edge is valid (a cascade RRT*'s local
    rewiring misses, as ancestors got cheaper after their descendants were wired)."""
    pts = points[tree.midx[branch]]
    weight, form = p.traversability_weight, p.cost_form
    for j in range(2, len(branch)):
        lo = max(0, j - 16)
        cand = np.arange(lo, j - 1)
        d = np.linalg.norm(pts[cand] - pts[j], axis=1)
        cand, d = cand[d <= p.step_m], d[d <= p.step_m]
        if not len(cand):
            continue
        v = int(branch[j])
        pc = branch[cand]
        c = tree.cost[pc] + edge_costs(d, tree.tval[pc], tree.tval[v], weight, form)
        better = c < tree.cost[v] - 1e-9
        if not better.any():
            continue
        cand, c = cand[better], c[better]
        ok = check(pts[j], pts[cand])
        if ok.any():
            i = int(np.argmin(np.where(ok, c, np.inf)))
            tree.reparent(v, int(branch[cand[i]]), float(c[i]))


class _Focus:
    """Where the samples come from once a path exists (the informed set, the trail and the
    tube around the best path, see :class:`PlannerParams`), and the convergence window that
    follows the size of the informed set and the tree's coverage of it."""

    def __init__(self, pmap: PreparedMap, p: PlannerParams, s_idx: int, g_idx: int, rng) -> None:
        self.pmap, self.p = pmap, p
        self.s_idx, self.g_idx = s_idx, g_idx
        self.weights = np.where(pmap.usable, pmap.traversability, 0.0)
        self.sampler = Sampler(self.weights, g_idx, p.goal_bias, p.sample_batch, rng)
        self.focal: np.ndarray | None = None  # |x - start| + |x - goal| per map point
        self.informed_cost = math.inf
        self.tube_cost = math.inf
        self.tube: PathTube | None = None  # made with the first path
        self.pool = np.flatnonzero(self.weights > 0)  # the points the samples come from
        self.window = self._covered_window()
        self.next_test = 0  # iteration of the next coverage test

    def _covered_window(self) -> float:
        """Convergence window (iterations) once the tree covers the pool: convergence_pool_factor
        samples per pool point, within [convergence_min_window, convergence_window]; inf when
        that rule is off."""
        p = self.p
        if p.convergence_window is None or p.convergence_pool_factor <= 0:
            return math.inf
        w = max(p.convergence_min_window, p.convergence_pool_factor * len(self.pool))
        return min(p.convergence_window, w)

    def covered(self, in_tree: np.ndarray, it: int) -> bool:
        """Whether the tree's vertices hold convergence_coverage of the pool's T (tested at
        most every quarter pool size of iterations)."""
        if it < self.next_test:
            return False
        w = self.weights[self.pool]  # coverage in the sampling measure (proportional to T)
        if float(w[in_tree[self.pool]].sum()) >= self.p.convergence_coverage * float(w.sum()):
            return True
        self.next_test = it + max(256, len(self.pool) // 4)
        return False

    def wants_tube(self, cost: float) -> bool:
        """Whether a path of ``cost`` is cheap enough to rebuild the tube around."""
        return self.p.path_bias > 0 and cost < self.tube_cost * (1.0 - _INFORMED_REBUILD)

    def update(self, best: float, path: np.ndarray | None) -> None:
        """A new best lattice cost ``best``; ``path`` (K, 3) to rebuild the tube around."""
        p, pts, sampler = self.p, self.pmap.points, self.sampler
        if p.informed and best < self.informed_cost * (1.0 - _INFORMED_REBUILD):
            if self.focal is None:
                self.focal = np.linalg.norm(pts - pts[self.s_idx], axis=1)
                self.focal += np.linalg.norm(pts - pts[self.g_idx], axis=1)
            informed = np.flatnonzero((self.focal <= best) & (self.weights > 0))
            if len(informed):
                sampler.set_pool(informed)
                self.informed_cost = best
                self.pool = informed
                self.window = self._covered_window()
        if p.trail_bias > 0 and sampler.trail_mask is None:  # from the first path
            sampler.set_trail(trail_points(self.weights, p.trail_quantile), p.trail_bias)
        if path is not None:
            if self.tube is None:
                self.tube = PathTube(pts[:, :2], p.path_tube_m or p.step_m, self.weights)
            tube = self.tube(path)
            if len(tube):
                sampler.set_tube(tube, p.path_bias)
                self.tube_cost = best


class RrtSearch:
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
        # refined vertices may lie off the planning points' bounding box
        self.check_off = lambda a, b: np.asarray(validator.check_from(a, b), dtype=bool)
        self.p = params
        self.start_index = start_index
        self.goal_index = goal_index
        self.on_improve = on_improve
        self.t_begin = t_begin
        cap = min(len(pmap), (params.max_iterations or 100_000) + 2)
        self.tree = RrtTree(cap)
        xy = pmap.points[:, :2]
        self.index = GrowingIndex(cap, params.step_m, xy.min(axis=0), xy.max(axis=0))
        self.form = _COST_FORMS[params.cost_form]
        self.in_tree = np.zeros(len(pmap), dtype=bool)
        self.vert_of = np.full(len(pmap), -1, dtype=np.int64)
        self.goal_vertex = -1
        self.iterations = 0
        self.history: list[tuple[float, int, float]] = []
        self.first_solution_s: float | None = None
        self.stop_reason = ""
        self.reported = math.inf  # the best cost reported (lattice or refined)
        self.refined: RefinedPath | None = None  # the cheapest refined path so far
        self.refined_branch: np.ndarray | None = None  # the lattice path it came from
        self.refine_next = 0  # iteration of the next in-search refinement (doubling)
        self.reserve = 0.0  # seconds of the time budget kept for the final refinement
        self.unrefined = False  # whether the best lattice path has changed since refined
        self.gamma = params.gamma_m or rrt_radius_gamma(
            pmap.free_measure, params.rrt_dimension, params.rewire_factor
        )

    def best_path(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The cheapest path found: points (K, 3), planning-point indices (K,), cost."""
        lattice = float(self.tree.cost[self.goal_vertex])
        r = self.refined
        if r is not None and r.cost < lattice:
            return r.points, r.near, r.cost
        idx = self.tree.midx[self.tree.branch(self.goal_vertex)]
        return self.pmap.points[idx], idx, lattice

    def report(self, el: float, it: int) -> None:
        """Record (and pass to ``on_improve``) the best cost if it fell."""
        path, _, cost = self.best_path()
        if cost >= self.reported - 1e-12:
            return
        self.reported = cost
        self.history.append((el, it, cost))
        if self.on_improve is not None:
            self.on_improve(cost, path.copy(), time.perf_counter() - self.t_begin)

    def refine(self, deadline: float, rounds: int, stations: int) -> None:
        """Refine the current best lattice path (unless done already); keep it if cheaper."""
        branch = self.tree.midx[self.tree.branch(self.goal_vertex)]
        self.unrefined = False
        if self.refined_branch is not None and np.array_equal(branch, self.refined_branch):
            return
        p = self.p
        t0 = time.perf_counter()
        r = refine_path(
            self.pmap, self.check_off, branch, p.step_m, p.traversability_weight, p.cost_form,
            deadline=deadline, max_rounds=rounds, corridor_stations=stations,
        )
        if p.time_budget_s is not None and rounds < _FINAL[0]:  # the final one's estimate
            took = time.perf_counter() - t0
            limit = p.refine_budget_share * p.time_budget_s
            self.reserve = min(limit, _RESERVE_FACTOR * took + _RESERVE_EXTRA_S)
        self.refined_branch = branch
        if self.refined is None or r.cost < self.refined.cost:
            self.refined = r

    def finish(self, t0: float) -> None:
        """Refine the final path within the time budget and report it if cheaper."""
        if not self.p.continuous_refine or self.goal_vertex < 0 or self.goal_vertex == 0:
            return
        b = self.p.time_budget_s
        self.refine(self.t_begin + b if b is not None else math.inf, *_FINAL)
        self.report(time.perf_counter() - t0, self.iterations)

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
        nbrs, cand, ec, through, ask = kernels.rewire_candidates(
            *self.index.grid, q, radius, v, tree.tval, tree.cost, p.traversability_weight,
            self.form,
        )
        if not len(ask):
            return False
        ok = np.ascontiguousarray(self.check(q, cand[ask]), dtype=np.bool_)
        return kernels.rewire_apply(*tree.links, v, nbrs, ec, through, ask, ok)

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
        weight, form = p.traversability_weight, self.form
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

        focus = _Focus(self.pmap, p, self.start_index, g_idx, np.random.default_rng(p.seed))
        sampler = focus.sampler
        max_it = p.max_iterations or math.inf
        deadline = math.inf  # the search stops self.reserve before it (final refinement)
        if p.time_budget_s is not None:
            deadline = self.t_begin + p.time_budget_s
        window = p.convergence_window
        ratio = p.convergence_ratio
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
            if now >= deadline - (self.reserve if self.unrefined else 0.0):
                self.stop_reason = "time"
                break
            if window is not None and best < math.inf:
                still = it - ref_iter
                if still >= max(window, ratio * ref_iter):
                    self.stop_reason = "converged"
                    break
                if still >= max(focus.window, ratio * ref_iter) and focus.covered(in_tree, it):
                    self.stop_reason = "converged"
                    break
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
                t_q = float(tmap[q_idx])
                cand_pts, _, ec, through = kernels.candidate_costs(
                    index.pts, nbrs, q, tree.tval, tree.cost, t_q, weight, form
                )
                c_n = tree.cost[nbrs]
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
                tree.rewire_through(x, nbrs, new_cost, better)
                # connect to the goal when within the step boundary
                if goal_ok:
                    c_g = cx + kernels.edge_cost(gd, t_q, g_t, weight, form)
                    if self.goal_vertex < 0:
                        self.goal_vertex = self._add(g_idx, x, c_g)
                    elif c_g < tree.cost[self.goal_vertex] - 1e-9:
                        tree.reparent(self.goal_vertex, x, c_g)
            if self.goal_vertex >= 0:
                c_now = float(tree.cost[self.goal_vertex])
                if c_now < best - 1e-12:
                    retube = focus.wants_tube(c_now)
                    if retube:  # rewire along the new path before reporting it
                        rewire_branch(tree, pts, tree.branch(self.goal_vertex), check, p)
                        c_now = float(tree.cost[self.goal_vertex])
                    best = c_now
                    el = time.perf_counter() - t0
                    if self.first_solution_s is None:  # refined once the search has doubled
                        self.first_solution_s = el
                        self.refine_next = 2 * it
                    self.unrefined = p.continuous_refine
                    if p.continuous_refine and it >= self.refine_next:
                        self.refine(deadline - self.reserve, *_IN_SEARCH)
                        self.refine_next = 2 * it
                    if best < ref_cost * (1.0 - rel_tol):
                        ref_cost, ref_iter = best, it
                    branch = pts[tree.midx[tree.branch(self.goal_vertex)]] if retube else None
                    focus.update(best, branch)
                    self.report(time.perf_counter() - t0, it)
        self.iterations = it
