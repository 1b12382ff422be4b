"""Traversability-biased RRT* on crafted point maps (map frame, metres)."""

from __future__ import annotations

import numpy as np
import pytest

from trailmap.errors import TrailmapError
from trailmap.planning.params import PlannerParams
from trailmap.planning.rrt_star import (
    EdgeChecker,
    EmptyMapError,
    GoalInObstacleError,
    GoalOffMapError,
    StartInObstacleError,
    StartOffMapError,
    edge_costs,
    plan_path,
    prepare_map,
    rrt_radius_gamma,
    voxel_downsample,
)

SPACING = 0.15


def grid(x0, x1, y0, y1, spacing=SPACING, z=None):
    """A dense point grid (N, 3) on the plane z = 0 (or z(x, y))."""
    xs = np.arange(x0, x1 + 1e-9, spacing)
    ys = np.arange(y0, y1 + 1e-9, spacing)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    if z is not None:
        pts[:, 2] = z(pts[:, 0], pts[:, 1])
    return pts


def params(**kw):
    base = {"max_iterations": 4000, "time_budget_s": None, "convergence_window": None, "seed": 1}
    base.update(kw)
    return PlannerParams(**base)


def seg_point_dist_xy(a, b, p):
    """Horizontal distance of points p (m, 3) to each segment a[i] -> b[i]: (k, m)."""
    d = (b - a)[:, None, :2]
    rel = p[None, :, :2] - a[:, None, :2]
    t = np.clip((rel * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0, 1)
    return np.linalg.norm(rel - t[..., None] * d, axis=-1)


def trail_map():
    """40 m x 20 m: a straight 2 m wide trail (T = 1) along y = 0 in grass (T = 0.4)."""
    pts = grid(0, 40, -10, 10)
    t = np.where(np.abs(pts[:, 1]) < 1.0, 1.0, 0.4)
    return pts, t


def test_straight_trail_path_stays_on_trail():
    pts, t = trail_map()
    res = plan_path(pts, t, (1.0, 0.0), (39.0, 0.0), params())
    assert res.reached
    assert np.all(np.abs(res.path[:, 1]) < 1.0)
    assert np.all(res.path_traversability == 1.0)
    # every edge is between T = 1 nodes, so the cost is the path length, near the straight line
    assert res.cost == pytest.approx(res.path_length_m, rel=1e-9)
    assert res.path_length_m < 1.05 * 38.0
    np.testing.assert_allclose(res.path[0, :2], (1.0, 0.0), atol=0.2)
    np.testing.assert_allclose(res.path[-1, :2], (39.0, 0.0), atol=0.2)


def test_trunk_across_trail_detours_and_returns():
    pts, t = trail_map()
    trunk = (np.abs(pts[:, 0] - 20.0) < 0.3) & (np.abs(pts[:, 1]) < 4.0)
    t[trunk] = 0.0
    p = params(max_iterations=6000)
    res = plan_path(pts, t, (1.0, 0.0), (39.0, 0.0), p)
    assert res.reached
    # no trunk point within the robot's half-width of any path segment
    d = seg_point_dist_xy(res.path[:-1], res.path[1:], pts[trunk])
    assert d.min() >= p.robot_half_width_m
    # it leaves the trail to get round the trunk ...
    near = np.abs(res.path[:, 0] - 20.0) < 1.0
    assert np.any(np.abs(res.path[near, 1]) >= 4.0)
    # ... and is back on the trail away from it
    far = np.abs(res.path[:, 0] - 20.0) > 8.0
    assert np.mean(np.abs(res.path[far, 1]) < 1.0) > 0.9


def u_trail_map(w):
    """Start (0, 0), goal (20, 0); a U-shaped trail via y = 6 (32 m) or 20 m across grass.

    Grass has semantic cost Cs = 0.6 and geometric cost Cg = 0; the trail has 0 for both, so
    T(w) = 1 - (w * Cs + (1 - w) * Cg) is 1 everywhere at w = 0 and 0.4 on grass at w = 1.
    """
    pts = grid(-3, 23, -3, 9)
    trail = on_u_trail(pts)
    cs = np.where(trail, 0.0, 0.6)
    cg = np.zeros(len(pts))
    t = 1.0 - (w * cs + (1.0 - w) * cg)
    return pts, t


def on_u_trail(p):
    x, y = p[:, 0], p[:, 1]
    legs = ((np.abs(x) < 1.0) | (np.abs(x - 20) < 1.0)) & (y > -1.0) & (y < 7.0)
    top = (np.abs(y - 6.0) < 1.0) & (x > -1.0) & (x < 21.0)
    return legs | top


def test_shortcut_taken_at_low_w_not_at_w_one():
    for w, shortcut in ((0.0, True), (1.0, False)):
        pts, t = u_trail_map(w)
        res = plan_path(pts, t, (0.0, 0.0), (20.0, 0.0), params(max_iterations=5000))
        assert res.reached
        if shortcut:
            assert res.path[:, 1].max() < 2.0
            assert res.path_length_m < 22.0
        else:
            assert res.path[:, 1].max() > 5.0
            assert np.all(res.path_traversability == 1.0)
            assert on_u_trail(res.path).mean() > 0.9
            assert res.path_length_m > 25.0  # the U is 32 m centre line, the shortcut 20


def gap_map(gap_width=0.6, unmapped=False):
    """30 m x 10 m with a band across the whole width at x = 15 that is T = 0 (or unmapped)."""
    pts = grid(0, 30, -5, 5)
    band = np.abs(pts[:, 0] - 15.0) < gap_width / 2
    t = np.full(len(pts), 0.8)
    if unmapped:
        return pts[~band], t[~band]
    t[band] = 0.0
    return pts, t


def test_narrow_obstacle_gap_never_crossed_with_segment_check():
    pts, t = gap_map(0.6)
    p = params(max_iterations=3000)
    assert 0.6 < p.step_m
    res = plan_path(pts, t, (2.0, 0.0), (28.0, 0.0), p)
    assert not res.reached
    assert res.stop_reason in {"iterations", "stalled"}
    # no tree edge crosses the band, and the partial path ends short of it
    assert np.all(res.tree_vertices[:, 0] < 15.0)
    assert res.path[-1, 0] < 15.0 - 0.3 - p.robot_half_width_m + 1e-9
    assert res.distance_to_goal_m > 13.0


def test_paper_literal_node_check_jumps_the_gap():
    pts, t = gap_map(0.6)
    p = PlannerParams.paper_literal(
        max_iterations=6000, time_budget_s=None, convergence_window=None, seed=1
    )
    assert p.edge_check == "nodes" and p.reject_far_samples
    res = plan_path(pts, t, (2.0, 0.0), (28.0, 0.0), p)
    assert res.reached
    crossing = (res.path[:-1, 0] < 15.0) & (res.path[1:, 0] > 15.0)
    assert crossing.sum() >= 1
    # the jump is over T = 0 points: the segment check would refuse that edge
    pm = prepare_map(pts, t, params())
    checker = EdgeChecker(pm, params())
    i = int(np.flatnonzero(crossing)[0])
    assert not checker.check(res.path[i], res.path[i + 1])


def test_unmapped_gap_longer_than_max_gap_not_crossed_shorter_one_is():
    p = params(max_iterations=3000)
    wide_pts, wide_t = gap_map(1.2, unmapped=True)
    assert 1.2 > prepare_map(wide_pts, wide_t, p).max_gap_m == 0.8  # derived, dense map
    res = plan_path(wide_pts, wide_t, (2.0, 0.0), (28.0, 0.0), p)
    assert not res.reached and np.all(res.tree_vertices[:, 0] < 15.0)
    narrow_pts, narrow_t = gap_map(0.35, unmapped=True)
    res = plan_path(narrow_pts, narrow_t, (2.0, 0.0), (28.0, 0.0), p)
    assert res.reached


def test_tree_invariants_costs_edges_and_history():
    pts, t = trail_map()
    t[(np.abs(pts[:, 0] - 20.0) < 0.3) & (np.abs(pts[:, 1]) < 4.0)] = 0.0
    p = params(max_iterations=3000)
    res = plan_path(pts, t, (1.0, 0.0), (39.0, 0.0), p)
    par = res.tree_parents
    assert par[0] == -1 and np.all(par[1:] >= 0)
    child = np.arange(1, len(par))
    a, b = res.tree_vertices[par[child]], res.tree_vertices[child]
    d = np.linalg.norm(b - a, axis=1)
    assert d.max() <= p.step_m + 1e-9
    # cost-to-come is consistent after all the rewiring
    ta = res.map_traversability[res.tree_indices[par[child]]]
    tb = res.map_traversability[res.tree_indices[child]]
    expect = res.tree_costs[par[child]] + edge_costs(d, ta, tb, p.traversability_weight)
    np.testing.assert_allclose(res.tree_costs[child], expect, rtol=1e-9, atol=1e-9)
    # T = 0 points are never vertices, and no vertex repeats
    assert np.all(res.map_traversability[res.tree_indices] > 0)
    assert len(np.unique(res.tree_indices)) == len(res.tree_indices)
    # every edge passes the segment check
    checker = EdgeChecker(prepare_map(pts, t, p), p)
    assert all(checker.check(x, y) for x, y in zip(a, b, strict=True))
    # cost history: improving, with seconds and iterations increasing
    hist = np.array(res.cost_history)
    assert len(hist) >= 2
    assert np.all(np.diff(hist[:, 2]) < 0) and np.all(np.diff(hist[:, 1]) > 0)
    assert hist[-1, 2] == pytest.approx(res.cost)
    assert res.iterations == 3000 and res.stop_reason == "iterations"


def test_same_seed_same_path_other_seed_other_tree():
    pts, t = trail_map()
    p = params(max_iterations=1500)
    r1 = plan_path(pts, t, (1.0, 0.0), (39.0, 0.0), p)
    r2 = plan_path(pts, t, (1.0, 0.0), (39.0, 0.0), p)
    r3 = plan_path(pts, t, (1.0, 0.0), (39.0, 0.0), p.model_copy(update={"seed": 2}))
    np.testing.assert_array_equal(r1.path, r2.path)
    np.testing.assert_array_equal(r1.tree_parents, r2.tree_parents)
    assert r1.cost == r2.cost
    assert not np.array_equal(r1.tree_indices, r3.tree_indices)


def test_per_metre_cost_form():
    d = np.array([2.0, 2.0, 1.0])
    ta = np.array([1.0, 0.5, 0.4])
    tb = np.array([1.0, 0.5, 0.4])
    np.testing.assert_allclose(edge_costs(d, ta, tb, 1.5), [2.0, 5.0, 1.0 + 1.5 / 0.4])
    np.testing.assert_allclose(
        edge_costs(d, ta, tb, 1.5, "per_metre"), [2.0, 2.0 * 2.5, 1.0 * (1 + 1.5 * 1.5)]
    )
    pts, t = trail_map()
    p = params(max_iterations=2000, cost_form="per_metre")
    res = plan_path(pts, t, (1.0, 0.0), (39.0, 9.0), p)
    seg = np.linalg.norm(np.diff(res.path, axis=0), axis=1)
    tv = res.path_traversability
    assert res.reached
    assert res.cost == pytest.approx(
        edge_costs(seg, tv[:-1], tv[1:], 1.0, "per_metre").sum(), rel=1e-9
    )


def test_far_samples_steered_not_discarded():
    pts, t = trail_map()
    steer = plan_path(pts, t, (1.0, 0.0), (39.0, 0.0), params(max_iterations=300))
    literal = plan_path(
        pts, t, (1.0, 0.0), (39.0, 0.0), params(max_iterations=300, reject_far_samples=True)
    )
    # steering grows the tree from the first samples; rejecting waits for near ones
    assert len(steer.tree_vertices) > 3 * len(literal.tree_vertices)


def obstacle_disk_map():
    pts = grid(0, 20, 0, 20, spacing=0.2)
    t = np.full(len(pts), 0.9)
    disk = np.hypot(pts[:, 0] - 10, pts[:, 1] - 10) < 3.0
    t[disk] = 0.0
    return pts, t


def test_goal_on_obstacle_is_an_error_not_a_snap():
    pts, t = obstacle_disk_map()
    for goal in ((10.0, 10.0), (10.0, 7.3)):  # the centre, and 0.3 m inside the rim
        with pytest.raises(GoalInObstacleError, match=r"inside an obstacle \(T = 0\)") as ei:
            plan_path(pts, t, (2.0, 2.0), goal, params())
        assert "\n" not in str(ei.value) and isinstance(ei.value, TrailmapError)


def test_goal_beside_obstacle_without_clearance_snaps_out():
    pts, t = obstacle_disk_map()
    p = params(max_iterations=2000)
    pm = prepare_map(pts, t, p)
    # a traversable planning point too close to the disk for the robot
    tight = np.flatnonzero(~pm.usable & (pm.traversability > 0))
    r = np.hypot(pm.points[tight, 0] - 10, pm.points[tight, 1] - 10)
    goal = pm.points[tight[np.argmin(np.abs(r - 3.1))], :2]
    res = plan_path(pts, t, (2.0, 2.0), goal, p)
    assert 0 < res.goal_snap_m <= p.snap_tolerance_m
    assert pm.usable[res.goal_index]
    assert np.hypot(res.goal[0] - 10, res.goal[1] - 10) >= 3.0 + pm.clearance_m - 0.2
    assert res.reached


def test_goal_off_map_is_an_error():
    pts, t = obstacle_disk_map()
    with pytest.raises(GoalOffMapError, match="off the map") as ei:
        plan_path(pts, t, (2.0, 2.0), (60.0, 10.0), params())
    assert "\n" not in str(ei.value)
    # Mapped at this (x, y), but the given z is 3 m too high: the message names the map's z.
    with pytest.raises(GoalOffMapError, match=r"lies at z = 0\.00 m \(-3\.00 m\)") as ei:
        plan_path(pts, t, (2.0, 2.0), (10.0, 2.0, 3.0), params())
    assert "\n" not in str(ei.value)


def test_start_in_obstacle_and_off_map_are_errors():
    pts, t = obstacle_disk_map()
    with pytest.raises(StartInObstacleError, match="start"):
        plan_path(pts, t, (10.0, 10.5), (2.0, 2.0), params())
    with pytest.raises(StartOffMapError, match="start"):
        plan_path(pts, t, (-5.0, 2.0), (2.0, 2.0), params())


def test_empty_map_and_no_traversable_point_are_errors():
    with pytest.raises(EmptyMapError, match="no points"):
        plan_path(np.zeros((0, 3)), np.zeros(0), (0, 0), (1, 1), params())
    pts = grid(0, 5, 0, 5)
    with pytest.raises(EmptyMapError, match="traversable"):
        plan_path(pts, np.zeros(len(pts)), (0, 0), (1, 1), params())
    with pytest.raises(TrailmapError, match="one value per map point"):
        plan_path(pts, np.zeros(3), (0, 0), (1, 1), params())


def test_unreachable_goal_returns_best_partial_path():
    pts = grid(0, 20, 0, 20, spacing=0.2)
    t = np.full(len(pts), 0.9)
    r = np.hypot(pts[:, 0] - 15, pts[:, 1] - 15)
    t[(r > 2.0) & (r < 2.8)] = 0.0  # a closed ring walls the goal in
    res = plan_path(pts, t, (2.0, 2.0), (15.0, 15.0), params(max_iterations=4000))
    assert not res.reached
    assert res.distance_to_goal_m > 2.0
    d_all = np.linalg.norm(res.tree_vertices - res.goal, axis=1)
    assert res.distance_to_goal_m == pytest.approx(d_all.min())
    np.testing.assert_allclose(res.path[0], res.start)
    assert np.all(np.hypot(res.tree_vertices[:, 0] - 15, res.tree_vertices[:, 1] - 15) > 2.8)


def test_voxel_downsample_keeps_obstacles():
    pts = grid(0, 4, 0, 4, spacing=0.05)
    t = np.ones(len(pts))
    line = np.abs(pts[:, 0] - 2.0) < 0.03  # a thin obstacle, a fraction of a voxel wide
    t[line] = 0.0
    labels = np.where(line, 5, 2).astype(np.uint8)
    vp, vt, vl = voxel_downsample(pts, t, labels, 0.25)
    assert len(vp) < len(pts) / 20
    blocked = vt == 0.0
    assert blocked.any() and np.all(np.abs(vp[blocked, 0] - 2.0) < 0.25)
    assert np.all(vl[blocked] == 5) and np.all(vl[~blocked] == 2)
    # the downsampled planning map still cannot be crossed
    res = plan_path(pts, t, (0.5, 2.0), (3.5, 2.0), params(max_iterations=1500))
    assert not res.reached


def test_time_budget_and_convergence_stop():
    pts, t = trail_map()
    res = plan_path(pts, t, (1, 0), (39, 0), PlannerParams(max_iterations=None, time_budget_s=0.3))
    assert res.stop_reason in {"time", "converged"}
    assert res.timing.search_s < 1.5
    res = plan_path(
        pts,
        t,
        (1, 0),
        (39, 0),
        PlannerParams(max_iterations=50_000, time_budget_s=None, convergence_window=300),
    )
    assert res.stop_reason == "converged" and res.iterations < 50_000


def test_radius_gamma_and_params_validation():
    g = rrt_radius_gamma(100.0, 2, 1.0)
    assert g == pytest.approx((2 * 1.5 * 100.0 / np.pi) ** 0.5)
    with pytest.raises(ValueError, match="max_gap_m"):
        PlannerParams(voxel_size_m=0.5, max_gap_m=0.8)
    with pytest.raises(ValueError):
        PlannerParams(step_m=0)


def test_start_equals_goal_is_trivial():
    pts, t = trail_map()
    res = plan_path(pts, t, (5.0, 0.0), (5.0, 0.0), params())
    assert res.reached and len(res.path) == 1 and res.cost == 0.0


def reference_edge_valid(pts, t, p, a, b):
    """Brute-force segment check: obstacle points of the full map within the clearance (and
    the vertical corridor), and samples every max_gap / 4 farther than max_gap / 2 from all
    points of the planning map."""
    pm = prepare_map(pts, t, p)
    obst = pts[t <= p.obstacle_threshold]
    d = b - a
    rel = obst[:, :2] - a[:2]
    s = np.clip(rel @ d[:2] / max(d[:2] @ d[:2], 1e-12), 0, 1)
    dist = np.linalg.norm(rel - s[:, None] * d[:2], axis=1)
    dz = obst[:, 2] - (a[2] + s * d[2])
    if np.any((dist <= pm.clearance_m) & (dz >= -p.corridor_below_m) & (dz <= p.corridor_above_m)):
        return False
    ns = max(1, int(np.ceil(np.linalg.norm(d) / (pm.max_gap_m / 4))))
    samples = a + np.linspace(0, 1, ns + 1)[:, None] * d
    nearest = np.linalg.norm(samples[:, None, :] - pm.points[None, :, :], axis=-1).min(axis=1)
    return bool(np.all(nearest <= pm.max_gap_m / 2))


def test_edge_checker_fast_path_matches_brute_force():
    rng = np.random.default_rng(3)
    pts = grid(0, 12, 0, 12, spacing=0.15, z=lambda x, y: 0.3 * np.sin(x / 2) + 0.05 * y)
    hole = np.hypot(pts[:, 0] - 4, pts[:, 1] - 8) < 0.9  # unmapped patch
    pts = pts[~hole]
    t = np.full(len(pts), 0.7)
    t[np.hypot(pts[:, 0] - 8, pts[:, 1] - 4) < 1.0] = 0.0  # a rock
    t[(np.abs(pts[:, 0] - 6) < 0.1) & (pts[:, 1] < 3)] = 0.0  # a thin log
    p = params()
    pm = prepare_map(pts, t, p)
    checker = EdgeChecker(pm, p)
    a_idx = rng.integers(0, len(pm), 150)
    b_idx = rng.integers(0, len(pm), 150)
    keep = np.linalg.norm(pm.points[a_idx] - pm.points[b_idx], axis=1) < 3.0
    answers = []
    for i, j in zip(a_idx[keep], b_idx[keep], strict=True):
        a, b = pm.points[i], pm.points[j]
        got = checker.check(a, b)
        assert got == reference_edge_valid(pts, t, p, a, b)
        answers.append(got)
    assert 0 < sum(answers) < len(answers)  # both outcomes occur


def test_edge_checker_off_the_map_matches_brute_force():
    """Edges whose far end leaves the raster (as refined path vertices may): outside it the
    raster settles nothing, the k-d trees answer."""
    rng = np.random.default_rng(5)
    pts = grid(0, 10, 0, 10, spacing=0.15, z=lambda x, y: 0.2 * np.cos(y / 2))
    t = np.full(len(pts), 0.8)
    t[np.hypot(pts[:, 0] - 9.5, pts[:, 1] - 5) < 0.6] = 0.0  # a rock at the edge
    p = params()
    pm = prepare_map(pts, t, p)
    checker = EdgeChecker(pm, p)
    edge = np.flatnonzero(pm.usable & ((pm.points[:, 0] > 9.2) | (pm.points[:, 1] < 0.8)))
    answers = []
    for i in rng.choice(edge, 60):
        a = pm.points[i]
        b = a + np.c_[rng.uniform(-1.5, 1.5, (8, 2)), np.zeros(8)]
        got = checker.check_from(a, b)
        want = [reference_edge_valid(pts, t, p, a, x) for x in b]
        np.testing.assert_array_equal(got, want)
        answers += got.tolist()
    assert 0 < sum(answers) < len(answers)


def test_corridor_height_decides_what_blocks():
    pts = grid(0, 10, -3, 3)
    t = np.full(len(pts), 0.9)
    for z_branch, blocks in ((0.5, True), (1.6, False)):
        branch = np.array([[5.0, y, z_branch] for y in np.arange(-0.3, 0.31, 0.05)])
        allp = np.vstack([pts, branch])
        allt = np.r_[t, np.zeros(len(branch))]
        p = params()
        checker = EdgeChecker(prepare_map(allp, allt, p), p)
        ok = checker.check(np.array([4.0, 0.0, 0.0]), np.array([6.0, 0.0, 0.0]))
        assert ok is (not blocks)
