"""Perception stage: frames + poses -> label images and map-frame semantic clouds."""

from __future__ import annotations

import numpy as np

from trailmap.geometry import transform_from_rpy
from trailmap.perception.params import SemanticCloudParams
from trailmap.perception.segmenter import LabelsSegmenter
from trailmap.perception.semantic_cloud import build_semantic_cloud
from trailmap.perception.stage import run_perception_stage, with_poses
from trailmap.types import CameraIntrinsics, RGBDFrame, Trajectory

W, H = 32, 24
INTR = CameraIntrinsics(W, H, np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]))
T_BC = np.array([[0.0, 0, 1, 0.2], [-1, 0, 0, 0], [0, -1, 0, 0.6], [0, 0, 0, 1]])


def frame(stamp: int, seed: int) -> RGBDFrame:
    rng = np.random.default_rng(seed)
    depth = rng.uniform(1.0, 5.0, (H, W)).astype(np.float32)
    labels = rng.integers(0, 8, (H, W)).astype(np.uint8)
    rgb = np.zeros((2 * H, 2 * W, 3), np.uint8)
    return RGBDFrame(stamp, rgb, depth, INTR, labels=labels)


def test_stage_with_trajectory_poses():
    traj = Trajectory(
        stamps_ns=np.array([1_000, 3_000], np.int64),
        positions=np.array([[0.0, 0, 0], [2.0, 0, 0]]),
        quaternions=np.array([[0.0, 0, 0, 1], [0.0, 0, 0, 1]]),
        frame_id="map",
    )
    frames = [frame(500, 0), frame(2_000, 1), frame(3_000, 2), frame(4_000, 3)]
    params = SemanticCloudParams(robot_height=0.8)
    done = []
    results = list(run_perception_stage(with_poses(frames, traj), LabelsSegmenter(), T_BC,
                                        params, progress=done.append))
    assert [r.stamp_ns for r in results] == [2_000, 3_000]  # outside the trajectory: skipped
    assert done == [1, 2]
    r = results[0]
    np.testing.assert_allclose(r.T_map_base[:3, 3], [1.0, 0, 0])
    assert np.array_equal(r.labels, frames[1].labels)
    truth = LabelsSegmenter.from_labels(frames[1].labels)  # independent of the stage's output
    assert np.array_equal(r.confidence, truth.confidence) and r.confidence.dtype == np.float32
    t_mb = np.eye(4)
    t_mb[0, 3] = 1.0  # halfway between the two trajectory poses
    expected = build_semantic_cloud(frames[1].depth, truth.labels, truth.confidence, INTR, T_BC,
                                    t_mb, 2_000, params)
    np.testing.assert_allclose(r.cloud.points, expected.points)
    assert np.array_equal(r.cloud.labels, expected.labels)
    assert r.cloud.confidence is not None and expected.confidence is not None
    np.testing.assert_allclose(r.cloud.confidence, expected.confidence)
    assert r.cloud.stamp_ns == 2_000
    assert r.cloud.frame_id == "map" and len(r.cloud) > 50
    assert (r.cloud.points[:, 2] <= 0.8 + 1e-9).all()  # flat robot: map z == base z


def test_stage_with_pose_callable():
    pose = transform_from_rpy([5.0, 1.0, 0.0], 0.0, 0.0, np.pi / 2)
    frames = [frame(10, 4), frame(20, 5)]
    results = list(run_perception_stage(
        with_poses(frames, lambda s: pose if s == 20 else None), LabelsSegmenter(), T_BC))
    assert len(results) == 1 and results[0].stamp_ns == 20
    # camera looks along base x, which the yaw turns to map +y
    assert (results[0].cloud.points[:, 1] > 1.0).all()


def test_keyframe_selector_by_distance_and_by_angle():
    from trailmap.perception.stage import KeyframeSelector

    steps = [transform_from_rpy([0.1 * i, 0.0, 0.0], 0.0, 0.0, 0.0) for i in range(10)]
    select = KeyframeSelector(distance_m=0.25)
    assert [select.accept(t) for t in steps] == [True, False, False, True, False, False,
                                                  True, False, False, True]
    assert (select.accepted, select.skipped) == (4, 6)
    turns = [transform_from_rpy([1.0, 2.0, 0.0], 0.0, 0.0, np.radians(5.0 * i))
             for i in range(7)]
    select = KeyframeSelector(angle_deg=12.0)  # a turn on the spot: distance plays no part
    assert [select.accept(t) for t in turns] == [True, False, False, True, False, False, True]
    off = KeyframeSelector()
    assert all(off.accept(t) for t in steps + turns)
    select = KeyframeSelector(distance_m=0.25)  # the frame at 0.3 m taken back: as if absent
    assert [select.accept(t) for t in steps[:4]] == [True, False, False, True]
    select.retract()
    assert [select.accept(t) for t in steps[4:]] == [True, False, False, True, False, False]
    assert (select.accepted, select.skipped) == (3, 6)


def test_keyframe_selection_off_keeps_every_frame_and_on_skips():
    traj = Trajectory(
        stamps_ns=np.array([0, 10_000], np.int64),
        positions=np.array([[0.0, 0, 0], [1.0, 0, 0]]),  # 0.1 m per 1000 ns
        quaternions=np.array([[0.0, 0, 0, 1], [0.0, 0, 0, 1]]),
        frame_id="map",
    )
    frames = [frame(1_000 * i, i) for i in range(11)]
    seg = LabelsSegmenter()
    off = SemanticCloudParams(keyframe_distance_m=0, keyframe_angle_deg=0)
    every = list(run_perception_stage(with_poses(frames, traj), seg, T_BC, off))
    assert [r.stamp_ns for r in every] == [f.stamp_ns for f in frames]
    kf = list(run_perception_stage(with_poses(frames, traj), seg, T_BC,
                                   SemanticCloudParams(keyframe_distance_m=0.35)))
    assert [r.stamp_ns for r in kf] == [0, 4_000, 8_000]
    for r in kf:  # a keyframe's result is the frame's own, as without selection
        same = every[r.stamp_ns // 1_000]
        np.testing.assert_array_equal(r.cloud.points, same.cloud.points)
