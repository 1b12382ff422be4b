"""Fusion of one keyframe: cost table, nearest-neighbour association, Cs and Cg kept apart."""

from __future__ import annotations

import numpy as np
import pytest

from trailmap.classes import TrailClass
from trailmap.mapping.fusion import associate, blend_cost, fuse_keyframe, semantic_cost
from trailmap.mapping.params import AssociationParams, SemanticCostTable
from trailmap.types import SemanticCloud, TerrainCloud

TERRAIN = np.array(
    [
        [0.0, 0.0, 0.0],  # 0
        [1.0, 0.0, 0.0],  # 1
        [0.0, 1.0, 0.5],  # 2
        [3.0, 3.0, 0.0],  # 3: its cost is NaN (unknown height)
    ]
)
TERRAIN_CG = np.array([0.1, 0.4, 1.0, np.nan])
QUERY = np.array(
    [
        [0.1, 0.0, 0.0],  # -> 0 at 0.10
        [0.9, 0.05, 0.0],  # -> 1 at sqrt(0.01 + 0.0025)
        [0.0, 1.0, 0.3],  # -> 2 at 0.20
        [1.35, 0.0, 0.0],  # nearest is 1 at 0.35: beyond the 0.3 m radius
        [3.0, 3.0, 0.1],  # nearest is 3 at 0.10, but its Cg is unknown
        [0.45, 0.0, 0.0],  # nearest is 0 at 0.45: beyond the radius
    ]
)
LABELS = np.array([TrailClass.TRAIL, TrailClass.GRASS, TrailClass.ROCK, TrailClass.ROOT,
                   TrailClass.VEGETATION, 255], dtype=np.uint8)


def test_cost_table_lookup():
    table = SemanticCostTable(grass=0.7)
    cs = semantic_cost(np.array([0, 1, 2, 3, 4, 5, 6, 7, 255, 42]), table)
    assert cs.tolist() == [0.7, 1.0, 0.0, 0.3, 1.0, 1.0, 0.9, 0.3, 0.6, 0.6]
    with pytest.raises(ValueError):
        SemanticCostTable(rock=1.5)


def test_association_hand_checked():
    idx, dist = associate(QUERY, TERRAIN, 0.3)
    assert idx.tolist() == [0, 1, 2, -1, 3, -1]
    np.testing.assert_allclose(dist[[0, 1, 2, 4]], [0.1, np.hypot(0.1, 0.05), 0.2, 0.1])
    assert np.isinf(dist[[3, 5]]).all()
    # a larger radius reaches the far points
    idx, _ = associate(QUERY, TERRAIN, 0.5)
    assert idx.tolist() == [0, 1, 2, 1, 3, 0]


def test_fuse_keeps_semantic_points_and_both_costs():
    sem = SemanticCloud(5, "map", QUERY.copy(), LABELS)
    ter = TerrainCloud(4, "map", TERRAIN, np.zeros(len(TERRAIN)))
    f = fuse_keyframe(sem, ter, TERRAIN_CG, AssociationParams(radius_m=0.3))
    assert (f.stamp_ns, f.terrain_stamp_ns, f.frame_id) == (5, 4, "map")
    np.testing.assert_array_equal(f.points, QUERY)  # the semantic point's x, y, z
    assert f.labels.tolist() == LABELS.tolist()
    np.testing.assert_allclose(f.semantic_cost, [0.0, 0.5, 1.0, 0.3, 0.9, 0.6])
    np.testing.assert_allclose(f.geometric_cost[:3], [0.1, 0.4, 1.0])
    assert np.isnan(f.geometric_cost[3:]).all()  # unmatched: marked unknown, not invented
    assert f.matched.tolist() == [True, True, True, False, False, False]
    assert np.isinf(f.match_distance[3:]).all()
    # the blend is formed on demand, C = w·Cs + (1 − w)·Cg
    np.testing.assert_allclose(f.cost(0.75)[:3], 0.75 * np.array([0.0, 0.5, 1.0])
                               + 0.25 * np.array([0.1, 0.4, 1.0]))
    np.testing.assert_allclose(f.cost(0.0)[:3], f.geometric_cost[:3])
    np.testing.assert_allclose(f.cost(1.0)[:3], f.semantic_cost[:3])


def test_blend_and_frame_checks():
    assert blend_cost(0.2, 0.6, 0.25) == pytest.approx(0.25 * 0.2 + 0.75 * 0.6)
    with pytest.raises(ValueError, match="weight"):
        blend_cost(0.2, 0.6, 1.5)
    sem = SemanticCloud(0, "odom", QUERY, LABELS)
    ter = TerrainCloud(0, "map", TERRAIN, np.zeros(4))
    with pytest.raises(ValueError, match="odom"):
        fuse_keyframe(sem, ter, TERRAIN_CG)
    empty = fuse_keyframe(SemanticCloud(0, "map", np.zeros((0, 3)), np.zeros(0, np.uint8)),
                          ter, TERRAIN_CG)
    assert len(empty) == 0


def test_transformed_moves_points_only():
    sem = SemanticCloud(5, "map", QUERY.copy(), LABELS)
    ter = TerrainCloud(4, "map", TERRAIN, np.zeros(len(TERRAIN)))
    f = fuse_keyframe(sem, ter, TERRAIN_CG)
    t = np.eye(4)
    t[:3, 3] = [1.0, -2.0, 0.5]
    g = f.transformed(t)
    np.testing.assert_allclose(g.points, QUERY + np.array([1.0, -2.0, 0.5]))
    np.testing.assert_array_equal(g.semantic_cost, f.semantic_cost)
    np.testing.assert_array_equal(g.geometric_cost, f.geometric_cost)
