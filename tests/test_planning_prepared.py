"""The prepared planning map, the RRT* radius, derived thresholds, callbacks and validators."""

from __future__ import annotations

import math

import numpy as np
import pytest

from trailmap.planning import (
    EdgeChecker,
    NoValidEdgeError,
    PlannerParams,
    PlanningError,
    PreparedMap,
    StartInObstacleError,
    plan_on_map,
    plan_path,
    prepare_map,
    prepared_map_key,
)
from trailmap.planning.rrt_star import edge_costs, measure_spacing, rrt_radius_gamma


def grid(size, spacing, jitter=0.0, seed=0):
    """Points (N, 3) every ``spacing`` m on [0, size]^2 (z = gentle slope), optionally jittered."""
    xs = np.arange(0.0, size + 1e-9, spacing)
    gx, gy = np.meshgrid(xs, xs)
    xy = np.c_[gx.ravel(), gy.ravel()]
    if jitter:
        xy = xy + np.random.default_rng(seed).uniform(-jitter, jitter, xy.shape) * spacing
    return np.c_[xy, 0.02 * xy[:, 0]]


def field_t(pts):
    """Grass (0.6), a trail along y = x (1.0) and two rocks (0)."""
    x, y = pts[:, 0], pts[:, 1]
    t = np.where(np.abs(x - y) < 2.0, 1.0, 0.6)
    for cx, cy, r in ((12.0, 28.0, 4.0), (30.0, 14.0, 3.0)):
        t[np.hypot(x - cx, y - cy) < r] = 0.0
    return t


def params(**kw):
    base = {"max_iterations": 1500, "time_budget_s": None, "convergence_window": None, "seed": 3}
    base.update(kw)
    return PlannerParams(**base)


def test_radius_same_on_1m_and_025m_maps_of_the_same_area():
    gammas = []
    for spacing, jitter, voxel in ((1.0, 0.3, 0.25), (0.25, 0.3, 0.25), (0.25, 0.0, 0.5)):
        pts = grid(40.0, spacing, jitter)
        pm = prepare_map(pts, field_t(pts), params(voxel_size_m=voxel))
        assert 0.85 * 1600 < pm.area_m2 < 1.15 * 1600  # the 40 m x 40 m it covers
        gammas.append(rrt_radius_gamma(pm.free_measure, 2, 1.1))
    assert max(gammas) / min(gammas) < 1.10
    # and the search uses it
    pts = grid(40.0, 1.0, 0.3)
    res = plan_path(pts, field_t(pts), (2, 2), (38, 38), params(max_iterations=50))
    assert res.radius_gamma_m == pytest.approx(gammas[0])


def test_spacing_measured_and_thresholds_derived_from_it():
    pts = grid(30.0, 1.0)
    assert measure_spacing(pts[:, :2]) == pytest.approx(1.0)
    t = field_t(pts)
    pm = prepare_map(pts, t, params())
    assert pm.spacing_m == pytest.approx(1.0, rel=0.05)  # sqrt(area per point)
    assert pm.max_gap_m == pytest.approx(2.5 * pm.spacing_m)
    assert pm.clearance_m == pytest.approx(0.75 * pm.spacing_m)
    dense = grid(30.0, 0.1)
    pd = prepare_map(dense, field_t(dense), params())  # planned on 0.25 m voxels
    assert pd.max_gap_m == pytest.approx(0.8) and pd.clearance_m == pytest.approx(0.35)
    # the 1 m map plans with the defaults; a given value wins over the derived one
    res = plan_path(pts, t, (2, 2), (28, 28), params(max_iterations=3000))
    assert res.reached
    assert prepare_map(pts, t, params(max_gap_m=3.0, clearance_m=0.5)).max_gap_m == 3.0


def test_every_edge_invalid_says_which_setting():
    pts = grid(30.0, 1.0, jitter=0.3)  # a 1 m survey grid
    t = field_t(pts)
    with pytest.raises(NoValidEdgeError) as ei:
        plan_path(pts, t, (2, 2), (28, 28), params(max_gap_m=0.8))
    msg = str(ei.value)
    assert "max_gap_m 0.8 is below the map's" in msg
    assert msg.startswith(("no edge out of the start is valid", "max_gap_m rejects"))
    spacing = prepare_map(pts, t, params()).spacing_m
    assert f"point spacing {spacing:.2f} m" in msg and "\n" not in msg
    assert plan_path(pts, t, (2, 2), (28, 28), params()).reached  # the derived gap works
    # a start walled in by a thin ring of obstacles: the obstacles are named instead
    pts = grid(30.0, 0.5)
    r = np.hypot(pts[:, 0] - 15, pts[:, 1] - 15)
    t2 = np.where((r >= 0.7) & (r < 1.2), 0.0, 0.8)
    with pytest.raises(NoValidEdgeError, match=r"within clearance 0.60 m of an obstacle point"):
        plan_path(pts, t2, (15, 15), (28, 28), params(step_m=2.0, clearance_m=0.6))


def test_start_or_goal_on_obstacle_is_reported_not_snapped():
    pts = grid(40.0, 0.5)
    t = field_t(pts)
    with pytest.raises(StartInObstacleError, match=r"^start \(12.00, 27.00\) is inside an obs"):
        plan_path(pts, t, (12.0, 27.0), (38, 38), params())
    with pytest.raises(
        PlanningError, match=r"^goal \(30.00, 15.00\) is inside an obstacle \(T = 0"
    ):
        plan_path(pts, t, (2, 2), (30.0, 15.0), params())


def test_on_improve_costs_never_increase_and_match_the_paths():
    pts = grid(40.0, 0.5, 0.3)
    t = field_t(pts)
    p = params(max_iterations=3000)
    seen = []
    res = plan_path(pts, t, (2, 2), (38, 38), p, on_improve=lambda c, q, s: seen.append((c, q, s)))
    assert res.reached and len(seen) >= 3
    costs = np.array([c for c, _, _ in seen])
    assert np.all(np.diff(costs) < 0)
    assert np.all(np.diff([s for _, _, s in seen]) >= 0)
    assert costs[-1] == pytest.approx(res.cost)
    np.testing.assert_array_equal(seen[-1][1], res.path)
    pm = prepare_map(pts, t, p)
    for c, path, _ in seen:  # each reported path has the reported cost
        _, ti = pm.kd.query(path)
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        expect = edge_costs(seg, t_of(pm, ti[:-1]), t_of(pm, ti[1:]), p.traversability_weight)
        assert expect.sum() == pytest.approx(c, rel=1e-9)
        np.testing.assert_allclose(path[0], res.start)


def t_of(pm, idx):
    return pm.traversability[idx]


def test_fixed_seed_iteration_stop_identical_also_through_the_arrays(tmp_path):
    pts = grid(40.0, 0.5, 0.3)
    t = field_t(pts)
    p = params(max_iterations=2000)
    r1 = plan_path(pts, t, (2, 2), (38, 38), p)
    pm = prepare_map(pts, t, p)
    np.savez(tmp_path / "map.npz", **pm.to_arrays())
    with np.load(tmp_path / "map.npz", allow_pickle=False) as z:
        pm2 = PreparedMap.from_arrays(z)
    r2 = plan_on_map(pm2, (2, 2), (38, 38), p)
    assert r1.reached and r1.stop_reason == r2.stop_reason == "iterations"
    np.testing.assert_array_equal(r1.path, r2.path)
    np.testing.assert_array_equal(r1.tree_parents, r2.tree_parents)
    np.testing.assert_array_equal(r1.tree_indices, r2.tree_indices)
    assert r1.cost == r2.cost and r1.cost_history[-1][1:] == r2.cost_history[-1][1:]
    assert pm2.spacing_m == pm.spacing_m and pm2.settings == pm.settings
    np.testing.assert_array_equal(pm2.raster.cov_lo, pm.raster.cov_lo)
    r3 = plan_on_map(pm2, (2, 2), (38, 38), p.model_copy(update={"seed": 4}))
    assert not np.array_equal(r1.tree_indices, r3.tree_indices)


def test_prepared_map_refuses_other_settings():
    pts = grid(20.0, 0.5)
    pm = prepare_map(pts, np.full(len(pts), 0.8), params())
    with pytest.raises(PlanningError, match=r"other settings \(voxel_size_m 0.25 -> 0.5\)"):
        plan_on_map(pm, (2, 2), (18, 18), params(voxel_size_m=0.5))


class Fence:
    """The default check plus a fence the map does not show: no edge may cross x = 20.25
    where y < 25 (map frame)."""

    def __init__(self, pm):
        self.default = EdgeChecker(pm)

    def check_from(self, a, b):
        ok = self.default.check_from(a, b)
        crosses = (a[0] - 20.25) * (b[:, 0] - 20.25) < 0
        f = (20.25 - a[0]) / np.where(crosses, b[:, 0] - a[0], 1.0)
        y = a[1] + f * (b[:, 1] - a[1])
        return ok & ~(crosses & (y < 25.0))


def test_pluggable_edge_validator_is_obeyed():
    pts = grid(40.0, 0.5)
    t = np.full(len(pts), 0.8)
    p = params(max_iterations=2500)
    pm = prepare_map(pts, t, p)
    free = plan_on_map(pm, (5, 5), (35, 5), p)
    assert free.reached and free.path[:, 1].max() < 15.0  # straight across without the fence
    res = plan_on_map(pm, (5, 5), (35, 5), p, Fence(pm))
    assert res.reached
    a, b = res.path[:-1], res.path[1:]
    cross = (a[:, 0] - 20.25) * (b[:, 0] - 20.25) < 0
    assert cross.any()
    y = a[cross, 1] + (20.25 - a[cross, 0]) / (b[cross, 0] - a[cross, 0]) * (b - a)[cross, 1]
    assert np.all(y >= 25.0)
    tree = res.tree_edges()  # no tree edge crosses the fence either
    assert Fence(pm).check_from(tree[0, 0], tree[:, 1]).shape == (len(tree),)
    ta, tb = tree[:, 0], tree[:, 1]
    tc = (ta[:, 0] - 20.25) * (tb[:, 0] - 20.25) < 0
    ty = ta[tc, 1] + (20.25 - ta[tc, 0]) / (tb[tc, 0] - ta[tc, 0]) * (tb - ta)[tc, 1]
    assert np.all(ty >= 25.0)


def test_convergence_window_grows_with_the_search():
    pts = grid(40.0, 0.5)
    t = field_t(pts)
    p = params(max_iterations=60_000, convergence_window=300, convergence_rel_tol=1e-3,
               continuous_refine=False)
    res = plan_path(pts, t, (2, 2), (38, 38), p)
    assert res.stop_reason == "converged"
    ref_cost, ref_iter = np.inf, 0  # replay the rule on the history
    for _, it, c in res.cost_history:
        if c < ref_cost * (1 - 1e-3):
            ref_cost, ref_iter = c, it
    assert res.iterations == ref_iter + max(300, ref_iter)


def test_a_covered_small_map_stops_soon_at_the_cost_of_the_fixed_window():
    pts = grid(16.0, 0.5)
    t = np.where(np.hypot(pts[:, 0] - 9.0, pts[:, 1] - 7.0) < 2.5, 0.0, 0.6)  # grass, a rock
    base = params(max_iterations=60_000, convergence_window=20_000, continuous_refine=False)
    pmap = prepare_map(pts, t, base)
    fixed = plan_on_map(pmap, (1, 1), (15, 15), base.model_copy(
        update={"convergence_pool_factor": 0.0}))
    quick = plan_on_map(pmap, (1, 1), (15, 15), base)
    assert fixed.stop_reason == quick.stop_reason == "converged"
    last = quick.cost_history[-1][1]
    assert fixed.iterations >= 20_000 and quick.iterations < fixed.iterations / 2
    assert quick.iterations - last >= base.convergence_min_window
    steps = [h[1:] for h in quick.cost_history]  # (iteration, cost): the same search
    assert quick.cost == fixed.cost and steps == [h[1:] for h in fixed.cost_history][
        : len(steps)]
    assert fixed.cost_history[-1][1] < quick.iterations  # nothing cheaper came later
    # it stopped with the tree holding most points of the informed set
    focal = np.linalg.norm(pmap.points - quick.start, axis=1)
    focal += np.linalg.norm(pmap.points - quick.goal, axis=1)
    informed = np.flatnonzero(pmap.usable & (focal <= quick.cost))
    w = pmap.traversability[informed]  # the share of the sampling measure (T) in the tree
    share = w[np.isin(informed, quick.tree_indices)].sum() / w.sum()
    assert share >= base.convergence_coverage


@pytest.mark.parametrize("refine", [False, True])
def test_time_budget_counts_preparation_and_is_used_up(refine):
    pts = grid(40.0, 0.25)
    t = field_t(pts)
    p = PlannerParams(
        max_iterations=None, convergence_window=None, time_budget_s=0.6, continuous_refine=refine
    )
    res = plan_path(pts, t, (2, 2), (38, 38), p)
    assert res.stop_reason == "time"
    assert res.timing.prepare_s > 0
    assert res.timing.total_s == pytest.approx(res.timing.prepare_s + res.timing.search_s)
    # not early (the search leaves the refinement its share); the 5 % figure is in the bench
    share = p.refine_budget_share if refine else 0.0
    assert 0.6 * (1.0 - share) <= res.timing.total_s < 1.6


def test_prepared_map_key_follows_content_and_preparation_settings():
    pts = grid(10.0, 0.5)
    t = np.full(len(pts), 0.8)
    key = prepared_map_key(pts, t, params())
    assert key == prepared_map_key(pts.copy(), t.copy(), params(seed=9, step_m=3.0))
    t2 = t.copy()
    t2[5] = 0.7  # another weight w gives another T
    assert key != prepared_map_key(pts, t2, params())
    assert key != prepared_map_key(pts, t, params(voxel_size_m=0.5))
    assert key != prepared_map_key(pts, t, params(), labels=np.zeros(len(pts), np.uint8))


def test_trail_points_are_the_top_quantile_or_the_ties_at_it():
    from trailmap.planning.rrt_star import trail_points

    w = np.r_[np.zeros(5), np.full(90, 0.55), np.full(5, 1.0)]  # a map of three T values
    assert np.array_equal(trail_points(w, 0.85), w == 1.0)
    w = np.r_[0.0, np.linspace(0.1, 1.0, 100)]  # continuous T: the top 15 % of usable points
    m = trail_points(w, 0.85)
    assert m.sum() == 15 and w[m].min() > w[~m].max()
    assert trail_points(np.full(10, 0.7), 0.85).all()  # all tied: all are the trail
    assert not trail_points(np.zeros(4), 0.85).any()


def test_trail_share_of_samples_and_only_inside_the_pool():
    from trailmap.planning.rrt_star import Sampler, trail_points

    rng = np.random.default_rng(0)
    w = np.r_[np.full(970, 0.55), np.full(30, 1.0)]  # trail: 3 % of the points
    trail = trail_points(w, 0.85)
    s = Sampler(w, goal=0, bias=0.0, batch=4096, rng=rng)
    plain = np.array([s.next() for _ in range(20000)])
    s.set_trail(trail, 0.25)
    biased = np.array([s.next() for _ in range(20000)])
    p_plain = 30 / (30 + 970 * 0.55)  # proportional to T: 5.3 %
    assert abs(trail[plain].mean() - p_plain) < 0.01
    assert abs(trail[biased].mean() - (0.25 + 0.75 * p_plain)) < 0.015
    pool = np.r_[np.arange(500), np.arange(985, 1000)]  # an informed set holding half the trail
    s.set_pool(pool)
    inside = np.array([s.next() for _ in range(20000)])
    assert np.isin(inside, pool).all()
    assert abs(trail[inside].mean() - (0.25 + 0.75 * 15 / (15 + 500 * 0.55))) < 0.015


def test_trail_share_finds_the_trail_route_sooner():
    """A trail (T = 1) that detours 22 m up and back around a grass field (T = 0.55): about
    127 along the trail against about 155 straight across the grass (step 5 m, W = 2). With the
    trail share the search settles on the trail in fewer samples (same seeds, iteration stop)."""
    xs, ys = np.arange(0.0, 100.01, 1.0), np.arange(0.0, 40.01, 1.0)
    gx, gy = np.meshgrid(xs, ys)
    xy = np.c_[gx.ravel(), gy.ravel()] + np.random.default_rng(0).uniform(-0.3, 0.3, (gx.size, 2))
    pts = np.c_[xy, np.zeros(len(xy))]
    x, y = pts[:, 0], pts[:, 1]
    trail = (np.abs(x - 5) < 1.5) | (np.abs(x - 95) < 1.5)
    trail = (trail & (y < 26.5)) | ((np.abs(y - 25) < 1.5) & (x > 3.5) & (x < 96.5))
    t = np.where(trail, 1.0, 0.55)
    costs = {}
    for share in (0.0, 0.25):
        p = params(max_iterations=1200, step_m=5.0, traversability_weight=2.0, trail_bias=share,
                   continuous_refine=False)  # the search's own paths
        pm = prepare_map(pts, t, p)
        seeds = [p.model_copy(update={"seed": s}) for s in range(7)]
        runs = [plan_on_map(pm, (5, 3), (95, 3), q) for q in seeds]
        assert all(r.reached for r in runs)
        costs[share] = float(np.median([r.cost for r in runs]))
    assert costs[0.25] < 135.0  # the trail route
    assert costs[0.25] < 0.92 * costs[0.0]


def test_edge_check_near_point_stage_gives_the_k_d_tree_answers():
    import dataclasses

    pts = grid(50.0, 1.0, 0.35, seed=2)
    keep = np.hypot(pts[:, 0] - 25, pts[:, 1] - 25) > 6  # an unmapped hole: gaps to find
    pts = pts[keep]
    t = field_t(pts)
    pm = prepare_map(pts, t, params(voxel_size_m=0.0))
    assert pm.raster.near_point is not None
    fast = EdgeChecker(pm)
    slow_map = dataclasses.replace(pm, raster=dataclasses.replace(pm.raster, near_point=None))
    slow = EdgeChecker(slow_map)
    rng = np.random.default_rng(1)
    use = np.flatnonzero(pm.usable)
    n_invalid = 0
    for _ in range(300):
        a = pm.points[rng.choice(use)]
        b = pm.points[rng.choice(use, 12)]
        got = fast.check_from(a, b, on_map=True, obstacles=False)
        np.testing.assert_array_equal(got, slow.check_from(a, b, on_map=True, obstacles=False))
        n_invalid += int((~got).sum())
    assert n_invalid > 50  # the hole rejected edges: the comparison covered both answers


def test_path_tube_holds_the_points_within_the_radius_of_the_path():
    """The tube, made by cells of a quarter radius: every positive-weight point within the
    radius less a cell diagonal of the path is in it, none beyond the radius plus one."""
    from trailmap.planning.search import PathTube

    rng = np.random.default_rng(3)
    xy = rng.uniform([-40.0, 10.0], [60.0, 70.0], (20000, 2))  # off the origin, irregular
    w = np.where(rng.random(len(xy)) < 0.1, 0.0, rng.uniform(0.1, 1.0, len(xy)))
    path = np.array([[-30.0, 20.0, 0.0], [0.0, 25.0, 1.0], [10.0, 60.0, 2.0], [50.0, 62.0, 0.0]])
    radius = 4.0
    tube = PathTube(xy, radius, w)
    got = tube(path)
    # exact horizontal distance of every point to the polyline
    a, b = path[:-1, None, :2], path[1:, None, :2]
    ab = b - a
    s = np.clip(np.einsum("kni,kni->kn", xy[None] - a, ab) / np.einsum("kni,kni->kn", ab, ab), 0, 1)
    dist = np.linalg.norm(xy[None] - (a + s[..., None] * ab), axis=-1).min(axis=0)
    slack = tube.c * math.sqrt(2.0)
    assert np.all(np.diff(got) > 0) and np.all(w[got] > 0)
    assert dist[got].max() <= radius + slack
    must = np.flatnonzero((dist <= radius - slack) & (w > 0))
    assert len(must) > 500 and np.isin(must, got).all()


def test_sampler_batches_grow_after_a_pool_change_and_draw_the_same_shares():
    from trailmap.planning.rrt_star import Sampler

    w = np.r_[np.full(900, 0.5), np.full(100, 1.0)]
    s = Sampler(w, goal=0, bias=0.0, batch=4096, rng=np.random.default_rng(0))
    sizes = []
    for _ in range(6):
        s.pos = len(s.buf)  # use the batch up
        s.next()
        sizes.append(len(s.buf))
    assert sizes == [256, 512, 1024, 2048, 4096, 4096]
    s.set_tube(np.arange(900, 1000), 0.5)
    s.next()
    assert len(s.buf) == 256
    draws = np.array([s.next() for _ in range(30000)])
    p_high = 0.5 + 0.5 * 100 / (100 + 900 * 0.5)  # the tube share, then proportional to T
    assert abs((draws >= 900).mean() - p_high) < 0.01


def test_path_tube_on_a_huge_map_keeps_the_cells_the_path_crosses():
    """Over 20 km the tube's cells are wider than its radius: the cells the path crosses stay
    in it (never an empty tube), nothing beyond a cell diagonal plus the radius."""
    from trailmap.planning.search import PathTube

    rng = np.random.default_rng(4)
    xy = rng.uniform(0.0, 20000.0, (50000, 2))
    path = np.c_[xy[:3], np.zeros(3)]
    tube = PathTube(xy, 4.0, np.ones(len(xy)))
    assert tube.c > 4.0
    got = tube(path)
    assert np.isin(np.arange(3), got).all()  # the path's own vertices
    a, b = path[:-1, None, :2], path[1:, None, :2]
    ab = b - a
    s = np.clip(np.einsum("kni,kni->kn", xy[None] - a, ab) / np.einsum("kni,kni->kn", ab, ab), 0, 1)
    dist = np.linalg.norm(xy[None] - (a + s[..., None] * ab), axis=-1).min(axis=0)
    assert dist[got].max() <= 4.0 + 2.0 * tube.c * math.sqrt(2.0)
