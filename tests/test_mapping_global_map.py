"""The global voxel map: running means, majority label, counts, unmatched policy, bounds."""

from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np
import pytest

from trailmap.io.mapfile import load_map, save_map
from trailmap.mapping.fusion import FusedCloud
from trailmap.mapping.global_map import (
    GlobalMap,
    VoxelPoints,
    build_global_map,
    voxel_keys,
    voxel_means,
)
from trailmap.mapping.params import AssociationParams, MappingParams

NAN = np.nan


def fused(points, labels, cs, cg, stamp=0) -> FusedCloud:
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cg = np.asarray(cg, dtype=np.float64)
    return FusedCloud(stamp, stamp, "map", pts, np.asarray(labels, np.uint8),
                      np.asarray(cs, np.float64), cg,
                      np.where(np.isfinite(cg), 0.0, np.inf))


def by_position(tmap, xyz):
    i = int(np.argmin(np.linalg.norm(tmap.points - np.asarray(xyz), axis=1)))
    return {
        "xyz": tmap.points[i],
        "cs": tmap.semantic_cost[i],
        "cg": tmap.geometric_cost[i],
        "label": int(tmap.labels[i]),
        "obs": int(tmap.observations[i]),
    }


def test_means_majority_and_counts_on_crafted_voxels():
    g = GlobalMap(0.1)
    # keyframe 1: voxel A (0, 0, 0) gets three points, voxel B (10, 0, 0) one, C (-1, 0, 0) one
    g.integrate(fused(
        [[0.01, 0.01, 0.01], [0.05, 0.05, 0.05], [0.09, 0.03, 0.06],
         [1.05, 0.0, 0.0], [-0.05, 0.02, 0.02]],
        [2, 2, 0, 255, 6],
        [0.0, 0.0, 0.5, 0.6, 0.9],
        [0.1, NAN, 0.3, 0.2, NAN],  # C never gets a Cg
    ))
    # keyframe 2: B again (a tie of unknown vs rock: unknown loses), a new voxel D between them
    n_new = g.integrate(fused(
        [[1.06, 0.01, 0.02], [0.55, 0.0, 0.0]],
        [1, 7],
        [1.0, 0.3],
        [0.8, 0.05],
        stamp=1,
    ))
    assert n_new == 1 and len(g) == 4
    assert g.points_integrated == 7 and g.voxels_without_geometry == 1
    m = g.to_map(weight=0.75)
    assert len(m) == 3  # C (no geometry) dropped
    a = by_position(m, [0.05, 0.03, 0.04])
    np.testing.assert_allclose(a["xyz"], [0.05, 0.03, 0.04])
    assert a["cs"] == pytest.approx(0.5 / 3)  # mean of all three points' Cs
    assert a["cg"] == pytest.approx(0.2)  # mean over the two matched points only
    assert (a["label"], a["obs"]) == (2, 3)
    b = by_position(m, [1.055, 0.005, 0.01])
    np.testing.assert_allclose(b["xyz"], [1.055, 0.005, 0.01])
    assert (b["cs"], b["cg"], b["label"], b["obs"]) == pytest.approx((0.8, 0.5, 1, 2))
    d = by_position(m, [0.55, 0.0, 0.0])
    assert (d["label"], d["obs"]) == (7, 1)
    assert m.weight == 0.75 and g.to_map(weight=0.6).weight == 0.6  # the blend weight is kept
    filled = g.to_map(weight=0.75, unmatched="fill", unmatched_geometric_cost=0.7)
    c = by_position(filled, [-0.05, 0.02, 0.02])
    assert len(filled) == 4 and (c["cg"], c["label"], c["obs"]) == pytest.approx((0.7, 6, 1))
    assert len(g.to_map(weight=0.75, min_observations=2)) == 2


def test_floor_voxels_for_negative_coordinates():
    k = voxel_keys(np.array([[-0.05, 0.0, 0.0], [-0.15, 0.0, 0.0], [0.05, 0.0, 0.0]]), 0.1)
    assert len(set(k.tolist())) == 3
    with pytest.raises(ValueError, match="beyond"):
        voxel_keys(np.array([[1e6, 0.0, 0.0]]), 0.1)


def test_matches_a_dict_reference_over_many_integrations():
    rng = np.random.default_rng(3)
    g = GlobalMap(0.25)
    ref: dict[tuple, list] = defaultdict(list)
    for step in range(12):
        n = int(rng.integers(50, 400))
        pts = rng.uniform(-3, 3, (n, 3)) + step * 0.2  # the robot moves: new and old voxels
        lab = rng.choice([0, 2, 5, 255], n)
        cs = rng.uniform(0, 1, n)
        cg = np.where(rng.random(n) < 0.2, NAN, rng.uniform(0, 1, n))
        g.integrate(fused(pts, lab, cs, cg, step))
        for p, lb, s, c in zip(pts, lab, cs, cg, strict=True):
            ref[tuple(np.floor(p / 0.25).astype(int))].append((p, lb, s, c))
    m = g.to_map(weight=0.75, unmatched="fill", unmatched_geometric_cost=0.5)
    assert len(m) == len(ref)
    keys = [tuple(k) for k in np.floor(m.points / 0.25).astype(int)]
    assert set(keys) == set(ref)
    for i, key in enumerate(keys):
        rows = ref[key]
        pts = np.array([r[0] for r in rows])
        np.testing.assert_allclose(m.points[i], pts.mean(axis=0))
        assert m.semantic_cost[i] == pytest.approx(np.mean([r[2] for r in rows]))
        cgs = [r[3] for r in rows if np.isfinite(r[3])]
        assert m.geometric_cost[i] == pytest.approx(np.mean(cgs) if cgs else 0.5)
        assert m.observations[i] == len(rows)
        votes = Counter(int(r[1]) for r in rows)
        best = max(votes.values())
        winners = sorted(c for c, v in votes.items() if v == best)
        assert m.labels[i] == winners[0]  # ties: the lowest class id, unknown (255) last


def test_memory_is_bounded_by_the_area():
    g = GlobalMap(0.1)
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 2, (3000, 3))
    cloud = fused(pts, np.full(3000, 2), np.zeros(3000), np.zeros(3000))
    g.integrate(cloud)
    n = len(g)
    for _ in range(30):
        g.integrate(cloud)
    assert len(g) == n
    assert int(g.to_map(weight=0.75).observations.sum()) == 31 * 3000


def test_exported_map_round_trips_through_the_store(tmp_path):
    g = GlobalMap(0.1)
    g.integrate(fused([[0, 0, 0], [1, 1, 0]], [2, 1], [0.0, 1.0], [0.0, 1.0]))
    start = np.eye(4)
    start[:3, 3] = [0.5, 0.5, 0.0]
    p = MappingParams(association=AssociationParams(unmatched="fill"))
    m = g.to_map(weight=0.6, start=start, unmatched=p.association.unmatched)
    loaded = load_map(save_map(m, tmp_path / "map"))
    assert loaded.weight == 0.6 and loaded.frame_id == "map"
    np.testing.assert_array_equal(loaded.start, start)
    np.testing.assert_allclose(loaded.traversability(), [1.0, 0.0])


def test_voxel_points_and_means():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [5.0, 5.0, 5.0]])
    np.testing.assert_allclose(sorted(voxel_means(pts, 0.1).tolist()),
                               [[0.02, 0.02, 0.02], [5.0, 5.0, 5.0]])
    v = VoxelPoints(0.1)
    v.add(pts)
    v.add(pts[:1])  # one more point in the first voxel
    assert len(v) == 2
    near = v.within([0.0, 0.0, 0.0], 1.0)
    np.testing.assert_allclose(near, [[(0.01 * 2 + 0.03) / 3] * 3])


def test_build_global_map_is_the_integrate_and_export_entry_point():
    clouds = [fused([[0, 0, 0], [0.02, 0, 0]], [2, 2], [0.0, 0.0], [0.2, NAN], 0),
              fused([[3, 0, 0]], [1], [1.0], [NAN], 1)]
    m = build_global_map(clouds, MappingParams(), weight=0.3)
    assert len(m) == 1 and m.weight == 0.3  # the voxel without geometry is dropped
    np.testing.assert_allclose(m.points, [[0.01, 0.0, 0.0]])
    assert (m.semantic_cost[0], m.geometric_cost[0], int(m.observations[0])) == (0.0, 0.2, 2)


@pytest.mark.parametrize("store", [VoxelPoints, GlobalMap])
def test_the_new_keys_index_merged_or_not_changes_nothing_the_store_gives(store, monkeypatch):
    """A drive that keeps reaching new ground: the new keys' index merged into the main one
    every few clouds gives the same voxels, rows, ball queries and state as one merge at the
    end, and a store restored from a state taken between merges goes on as one never
    stopped."""
    rng = np.random.default_rng(12)
    clouds = []
    for k in range(40):  # each cloud around the robot: old voxels and new ones ahead
        pts = rng.uniform(-4.0, 4.0, (400, 3)) + np.array([0.6 * k, 0.1 * k, 0.0])
        clouds.append(fused(pts, rng.choice([0, 2, 5], 400), rng.uniform(0, 1, 400),
                            rng.uniform(0, 1, 400), k))

    def add(s, c):
        if isinstance(s, GlobalMap):
            s.integrate(c)
        else:
            s.add(c.points)

    def built(new_min: int, scale: int, restore_at: int | None = None):
        monkeypatch.setattr(store, "_NEW_MIN", new_min)
        monkeypatch.setattr(store, "_NEW_SCALE", scale)
        s, balls, both = store(0.5), [], 0
        for k, c in enumerate(clouds):
            if k == restore_at:
                fresh = store(0.5)
                fresh.restore(s.state())
                s = fresh
            add(s, c)
            both += len(s._sorted) > 0 and len(s._new_sorted) > 0
            if isinstance(s, VoxelPoints):
                balls.append(s.within(c.points.mean(axis=0), 3.0))
        return s, balls, both

    merged_often, balls_often, both = built(1000, 1)  # a merge every two or three clouds
    merged_once, balls_once, _ = built(10**9, 1)
    assert both >= 10  # clouds added (and balls queried) with keys in both indexes
    assert len(merged_once._sorted) == 0 < len(merged_once._new_sorted)  # never merged
    for a, b in ((merged_often, merged_once), (built(1000, 1, restore_at=23)[0], merged_once)):
        sa, sb = a.state(), b.state()
        assert sa.keys() == sb.keys()
        for key in sa:
            np.testing.assert_array_equal(sa[key], sb[key])
    assert len(merged_often) == len({tuple(k) for c in clouds
                                    for k in np.floor(c.points / 0.5).astype(int)})
    for x, y in zip(balls_often, balls_once, strict=True):
        np.testing.assert_array_equal(x, y)
    if store is VoxelPoints:  # the ball query is the whole map filtered, between merges too
        means = merged_often.means()
        c = clouds[-1].points.mean(axis=0)
        np.testing.assert_array_equal(
            balls_often[-1], means[((means - c) ** 2).sum(axis=1) <= 9.0])
