"""Continuous refinement of the RRT* path below the map-point lattice (map frame, metres)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from trailmap.planning import EdgeChecker, PlannerParams, plan_on_map, prepare_map
from trailmap.planning.edges import edge_costs
from trailmap.planning.refine import refine_path


def grid(size, spacing):
    xs = np.arange(0.0, size + 1e-9, spacing)
    gx, gy = np.meshgrid(xs, xs)
    xy = np.c_[gx.ravel(), gy.ravel()]
    return np.c_[xy, 0.03 * xy[:, 0]]


def field(size=14.0, spacing=0.5):
    """Grass (T = 0.6), a trail band (T = 1) and a rock (T = 0) across the diagonal."""
    pts = grid(size, spacing)
    x, y = pts[:, 0], pts[:, 1]
    t = np.where(np.abs(y - 0.3 * x - 3.0) < 0.8, 1.0, 0.6)
    t[np.hypot(x - 7.0, y - 7.5) < 2.0] = 0.0
    return pts, t


def params(**kw):
    base = {"max_iterations": 6000, "time_budget_s": None, "convergence_window": None, "seed": 4}
    return PlannerParams(**(base | kw))


def lattice_optimum(pmap, checker, start, goal, p):
    """Least cost over usable planning points joined by every valid edge up to the step."""
    nodes = np.flatnonzero(pmap.usable)
    pts = pmap.points[nodes]
    rows, cols, w = [], [], []
    for i, nb in enumerate(pmap.kd.query_ball_point(pts, p.step_m)):
        nb = np.asarray([j for j in nb if pmap.usable[j]], dtype=np.intp)
        nb = nb[nb != nodes[i]]
        if not len(nb):
            continue
        nb = nb[checker.check_from(pts[i], pmap.points[nb], on_map=True)]
        d = np.linalg.norm(pmap.points[nb] - pts[i], axis=1)
        t = pmap.traversability
        rows.append(np.full(len(nb), i))
        cols.append(np.searchsorted(nodes, nb))
        w.append(edge_costs(d, t[nodes[i]], t[nb], p.traversability_weight))
    graph = coo_matrix(
        (np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(len(nodes),) * 2
    ).tocsr()
    s = int(np.searchsorted(nodes, start))
    return float(dijkstra(graph, indices=s)[int(np.searchsorted(nodes, goal))])


@pytest.fixture(scope="module")
def runs():
    pts, t = field()
    p = params()
    pmap = prepare_map(pts, t, p)
    on = plan_on_map(pmap, (0.5, 0.5), (13.5, 13.5), p)
    off = plan_on_map(pmap, (0.5, 0.5), (13.5, 13.5), p.model_copy(
        update={"continuous_refine": False}))
    return pmap, p, on, off


def test_refined_path_is_cheaper_than_the_lattice_optimum(runs):
    pmap, p, on, off = runs
    assert on.reached and off.reached
    # the same search: the tree is the same, only the path differs
    np.testing.assert_array_equal(on.tree_parents, off.tree_parents)
    best = lattice_optimum(pmap, EdgeChecker(pmap), on.start_index, on.goal_index, p)
    assert off.cost >= best - 1e-9  # the lattice path cannot beat the lattice optimum
    assert on.cost < best  # the refined one does
    assert on.cost <= off.cost


def test_refined_path_keeps_the_rules_of_the_search(runs):
    pmap, p, on, _ = runs
    path = on.path
    np.testing.assert_allclose(path[0], on.start)
    np.testing.assert_allclose(path[-1], on.goal)
    assert not np.all(np.isin(path[:, :2], pmap.points[:, :2]).all(axis=1))  # off the points
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert seg.max() <= p.step_m + 1e-9
    # each vertex lifts to its horizontally nearest planning point: height, T, usable, support
    d, j = pmap.kd_xy.query(path[:, :2])
    np.testing.assert_array_equal(j, on.path_indices)
    np.testing.assert_allclose(path[:, 2], pmap.points[j, 2])
    assert pmap.usable[j].all() and np.all(d <= 0.5 * pmap.max_gap_m)
    # every edge passes the full check and the cost is the paper's sum over the edges
    checker = EdgeChecker(pmap)
    assert all(checker.check(a, b) for a, b in itertools.pairwise(path))
    t = on.path_traversability
    expect = edge_costs(seg, t[:-1], t[1:], p.traversability_weight).sum()
    assert on.cost == pytest.approx(expect, rel=1e-12)
    hist = np.array(on.cost_history)
    assert np.all(np.diff(hist[:, 2]) < 0) and hist[-1, 2] == pytest.approx(on.cost)


def test_refinement_is_deterministic_and_the_paper_reading_stays_on_the_points():
    pts, t = field()
    p = params(max_iterations=2500)
    a = plan_on_map(prepare_map(pts, t, p), (0.5, 0.5), (13.5, 13.5), p)
    b = plan_on_map(prepare_map(pts, t, p), (0.5, 0.5), (13.5, 13.5), p)
    np.testing.assert_array_equal(a.path, b.path)
    assert a.cost == b.cost and a.cost_history[-1][1:] == b.cost_history[-1][1:]
    lit = PlannerParams.paper_literal(max_iterations=2500, time_budget_s=None, seed=4)
    pmap = prepare_map(pts, t, lit)
    res = plan_on_map(pmap, (0.5, 0.5), (13.5, 13.5), lit)
    np.testing.assert_array_equal(res.path, pmap.points[res.path_indices])


def test_the_corridor_search_never_costs_more_and_keeps_the_rules(runs):
    pmap, p, _, off = runs
    checker = EdgeChecker(pmap)
    args = (pmap, checker.check_from, off.path_indices, p.step_m, p.traversability_weight)
    local = refine_path(*args, corridor=False)
    wide = refine_path(*args)
    assert wide.cost <= local.cost + 1e-9 and local.cost < off.cost
    path = wide.points
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).max() <= p.step_m + 1e-9
    assert all(checker.check(a, b) for a, b in itertools.pairwise(path))
    np.testing.assert_array_equal(pmap.kd_xy.query(path[:, :2])[1], wide.near)
