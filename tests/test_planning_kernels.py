"""The search's compiled parts against plain numpy: the growing index and the tree's rewiring."""

from __future__ import annotations

import numpy as np
import pytest

from trailmap.planning.edges import edge_costs
from trailmap.planning.tree import GrowingIndex, RrtTree


def test_growing_index_radius_and_nearest_match_brute_force():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-40, 60, (3000, 2)), rng.normal(0, 0.5, 3000)]
    index = GrowingIndex(16, 2.5, pts[:, :2].min(axis=0), pts[:, :2].max(axis=0))
    for n, p in enumerate(pts, start=1):
        index.add(p)  # grows past its capacity and rebuilds its k-d tree on the way
        if n % 97:
            continue
        q = pts[rng.integers(n)] + np.r_[rng.normal(0, 2, 2), 0.0]
        d = np.linalg.norm(pts[:n] - q, axis=1)
        for radius in (0.3, 1.0, 2.5):
            assert sorted(index.within(q, radius).tolist()) == np.flatnonzero(d <= radius).tolist()
        i, dist = index.nearest(q)
        assert dist == d.min() and d[i] == d.min()


def test_growing_index_coarsens_its_grid_for_a_huge_area():
    lo, hi = np.array([0.0, 0.0]), np.array([20_000.0, 20_000.0])
    index = GrowingIndex(64, 0.5, lo, hi)
    assert index.ncx * index.ncy <= (1 << 22) + 2 * index.ncx + 1 and index.cell > 0.5
    rng = np.random.default_rng(1)
    pts = np.c_[rng.uniform(0, 30, (500, 2)), np.zeros(500)]
    for p in pts:
        index.add(p)
    q = np.array([15.0, 15.0, 0.0])
    d = np.linalg.norm(pts - q, axis=1)
    assert sorted(index.within(q, 0.5).tolist()) == np.flatnonzero(d <= 0.5).tolist()


def test_rewiring_keeps_every_cost_the_parent_cost_plus_the_edge():
    """Random trees, random rewiring (never under a descendant): each vertex's cost stays its
    parent's cost plus the edge cost, through every subtree moved."""
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 20, (400, 3))
    t = rng.uniform(0.2, 1.0, 400)
    tree = RrtTree(8)

    def edge(u, v):
        return float(edge_costs(np.linalg.norm(pts[u] - pts[v]), t[u], t[v], 1.5))

    tree.add(0, t[0], -1, 0.0)
    for v in range(1, 400):
        par = int(rng.integers(v))
        tree.add(v, t[v], par, tree.cost[par] + edge(par, v))
    moved = 0
    for _ in range(600):
        u, p = (int(x) for x in rng.integers(1, 400, 2))
        anc = p
        while anc >= 0 and anc != u:
            anc = int(tree.parent[anc])
        if anc == u:
            continue  # p lies under u
        tree.reparent(u, p, tree.cost[p] + edge(p, u))
        moved += 1
    child = np.arange(1, 400)
    want = tree.cost[tree.parent[child]] + [edge(int(tree.parent[c]), c) for c in child]
    np.testing.assert_allclose(tree.cost[child], want, rtol=1e-12, atol=1e-9)
    kids = {v: [] for v in range(400)}
    for c in child:
        kids[int(tree.parent[c])].append(int(c))
    for v in range(400):  # the child lists agree with the parents
        listed, c = [], tree.first[v]
        while c >= 0:
            listed.append(int(c))
            c = tree.next[c]
        assert sorted(listed) == sorted(kids[v])
    assert moved > 300


def test_growing_index_refuses_a_point_outside_its_bounds():
    index = GrowingIndex(16, 1.0, np.array([0.0, 0.0]), np.array([10.0, 10.0]))
    index.add(np.array([10.0, 10.0, 0.0]))  # the far corner is inside
    with pytest.raises(IndexError, match="outside"):
        index.add(np.array([10.0, 11.5, 0.0]))
