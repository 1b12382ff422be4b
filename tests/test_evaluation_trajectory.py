"""Trajectory error (APE/RPE) matches evo's numbers; the map surface error reads the raster."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trailmap.classes import TrailClass
from trailmap.evaluation.trajectory import (
    absolute_pose_error,
    evaluate_trajectory,
    relative_pose_error,
    surface_error,
)
from trailmap.sim.truth import TruthRaster
from trailmap.types import Trajectory


def _drive(n: int = 400, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A curving true trajectory (stamps, 4x4 poses) and a drifting, noisy estimate of it."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.1
    yaw = 0.3 * np.sin(t / 5)
    pos = np.c_[np.cumsum(np.cos(yaw)) * 0.1, np.cumsum(np.sin(yaw)) * 0.1, 0.2 * np.sin(t / 7)]
    ref = np.tile(np.eye(4), (n, 1, 1))
    ref[:, :3, :3] = Rotation.from_euler("zyx", np.c_[yaw, 0.02 * np.cos(t), 0 * t]).as_matrix()
    ref[:, :3, 3] = pos
    drift = np.cumsum(rng.normal(0, 0.01, (n, 6)), axis=0)
    est = ref.copy()
    est[:, :3, :3] = Rotation.from_rotvec(drift[:, 3:] * 0.1).as_matrix() @ ref[:, :3, :3]
    est[:, :3, 3] += drift[:, :3]
    stamps = (1_000_000_000 + t * 1e9).astype(np.int64)
    return stamps, ref, est


def test_ape_and_rpe_match_evo():
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    stamps, ref, est = _drive()
    ev_ref = PoseTrajectory3D(poses_se3=list(ref), timestamps=stamps * 1e-9)
    ev_est = PoseTrajectory3D(poses_se3=list(est), timestamps=stamps * 1e-9)
    trans, rot = absolute_pose_error(est, ref)
    for relation, ours in ((metrics.PoseRelation.translation_part, trans),
                           (metrics.PoseRelation.rotation_angle_deg, rot)):
        ape = metrics.APE(relation)
        ape.process_data((ev_ref, ev_est))
        for key in ("rmse", "mean", "median", "std", "min", "max"):
            assert getattr(ours, key) == pytest.approx(ape.get_statistic(
                getattr(metrics.StatisticsType, key)), rel=1e-9, abs=1e-12)
    for kw, delta, unit in (({"delta": 1}, 1, metrics.Unit.frames),
                            ({"delta": 5}, 5, metrics.Unit.frames),
                            ({"delta_m": 2.0}, 2.0, metrics.Unit.meters)):
        trans, rot = relative_pose_error(est, ref, **kw)
        for relation, ours in ((metrics.PoseRelation.translation_part, trans),
                               (metrics.PoseRelation.rotation_angle_deg, rot)):
            rpe = metrics.RPE(relation, delta, unit, all_pairs=False, pairs_from_reference=True)
            rpe.process_data((ev_ref, ev_est))
            assert ours.n == len(rpe.error)
            for key in ("rmse", "mean", "median", "max"):
                assert getattr(ours, key) == pytest.approx(rpe.get_statistic(
                    getattr(metrics.StatisticsType, key)), rel=1e-9, abs=1e-12)


def test_evaluate_trajectory_interpolates_the_truth_and_splits_out_height():
    stamps, ref, _ = _drive()
    truth = Trajectory(stamps, ref[:, :3, 3], Rotation.from_matrix(ref[:, :3, :3]).as_quat(),
                       "world")
    perfect = evaluate_trajectory("truth", stamps[5:-5:3], ref[5:-5:3], truth)
    assert perfect.ape_translation.max < 1e-9 and perfect.ape_rotation_deg.max < 1e-5
    up = ref.copy()
    up[:, 2, 3] += 0.25
    lifted = evaluate_trajectory("lifted", stamps, up, truth)
    assert lifted.ape_translation.mean == pytest.approx(0.25)
    assert lifted.ape_vertical.mean == pytest.approx(0.25)
    assert lifted.rpe_translation.max < 1e-9  # a constant offset has no relative error
    assert "APE 0.250 m mean" in lifted.lines()[0]
    with pytest.raises(ValueError, match="outside"):
        evaluate_trajectory("late", stamps + 10**10, ref, truth)


def test_surface_error_uses_open_ground_only():
    ground = np.zeros((20, 20), np.float32) + 1.0
    top_class = np.full((20, 20), int(TrailClass.GRASS), np.uint8)
    top_class[:, 10:] = int(TrailClass.TREE_TRUNK)  # the right half is under trees
    raster = TruthRaster(0.0, 0.0, 0.1, top_class, top_class, ground + 5.0, ground)
    rng = np.random.default_rng(1)
    xy = rng.uniform(0.0, 2.0, (2000, 2))
    dz = rng.normal(0.0, 0.02, 2000)
    pts = np.c_[xy, 1.0 + dz]
    pts[xy[:, 0] >= 1.0, 2] += 3.0  # tree points: not counted
    err = surface_error("map", np.r_[pts, [[50.0, 50.0, 0.0]]], raster, margin_m=0.0)
    left = np.abs(dz[xy[:, 0] < 1.0])
    assert err.points == len(left) and err.skipped == 2001 - len(left)
    assert err.median_m == pytest.approx(np.median(left))
    assert err.p95_m == pytest.approx(np.percentile(left, 95))
    assert "median 0.01" in err.lines()[0]


def test_lowest_per_cell_keeps_the_ground_under_a_canopy():
    from trailmap.evaluation.trajectory import lowest_per_cell

    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 2, (400, 2))
    ground = np.c_[xy, 0.01 * xy[:, 0]]
    canopy = np.c_[xy[:200], 3.0 + rng.uniform(0, 1, 200)]  # leaves above half the ground
    out = lowest_per_cell(np.r_[canopy, ground], 0.5)
    assert len(out) == 16  # one point per occupied 0.5 m cell of the 2 m square
    assert out[:, 2].max() < 0.05  # every cell's lowest point is a ground point
    cells = np.floor(out[:, :2] / 0.5).astype(int)
    for (i, j), p in zip(cells, out, strict=True):  # and it is the lowest of its cell
        inside = (np.floor(ground[:, :2] / 0.5).astype(int) == (i, j)).all(axis=1)
        assert p[2] == ground[inside, 2].min()
    only_canopy = lowest_per_cell(canopy[:1], 0.5)
    np.testing.assert_array_equal(only_canopy, canopy[:1])
