"""Semantic point cloud: back-projection, range / height cuts, voxel majority, two-sided SOR."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from trailmap.geometry import apply, invert, transform_from_rpy
from trailmap.perception.params import SemanticCloudParams
from trailmap.perception.semantic_cloud import (
    backproject,
    build_semantic_cloud,
    statistical_outlier_mask,
    voxel_downsample,
)
from trailmap.types import CameraIntrinsics

W, H, F = 64, 48, 80.0
K = np.array([[F, 0, 32.0], [0, F, 24.0], [0, 0, 1]])
INTR = CameraIntrinsics(W, H, K)
# optical frame (z forward, x right, y down) -> base_link (x forward, y left, z up)
R_OPT = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
RAW = SemanticCloudParams(voxel_size=0.0, sor=False, height_filter=False, min_range=0.0,
                          max_range=1e6)


def t_base_camera(z: float = 0.5) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = R_OPT
    t[:3, 3] = [0.0, 0.0, z]
    return t


def plane_depth(n: np.ndarray, d: float, k: np.ndarray = K, w: int = W, h: int = H):
    """Depth image (float32) of the plane n . X = d seen by a pinhole camera (NaN elsewhere)."""
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones((h, w))], -1)
    nr = rays @ n
    with np.errstate(divide="ignore"):
        z = np.where(nr > 1e-3, d / nr, np.nan)
    return z.astype(np.float32)


def single_pixel_depth(u: int, v: int, z: float) -> np.ndarray:
    depth = np.full((H, W), np.nan, np.float32)
    depth[v, u] = z
    return depth


def test_backprojection_recovers_plane():
    n = np.array([0.1, 1.0, 0.25])
    n /= np.linalg.norm(n)
    d = 1.2
    depth = plane_depth(n, d)
    pts, idx = backproject(depth, INTR)
    assert len(pts) == np.isfinite(depth).sum() > 1000
    # pixel bookkeeping: X = (u - cx) Z / fx, Y = (v - cy) Z / fy
    v, u = np.divmod(idx, W)
    z = depth.ravel()[idx]
    np.testing.assert_allclose(pts[:, 0], (u - 32.0) * z / F, rtol=1e-6)
    np.testing.assert_allclose(pts[:, 1], (v - 24.0) * z / F, rtol=1e-6)
    c = pts.mean(axis=0)
    *_, vt = np.linalg.svd(pts - c)
    normal = vt[2] * np.sign(vt[2] @ n)
    assert np.abs((pts - c) @ normal).max() < 2e-5  # float32 depth rounding only
    assert np.degrees(np.arccos(min(1.0, normal @ n))) < 1e-3
    assert abs(c @ normal - d) < 1e-5


def test_full_pipeline_keeps_plane_and_labels_in_map_frame():
    n = np.array([0.0, 1.0, 0.3])
    n /= np.linalg.norm(n)
    depth = plane_depth(n, 0.8)
    depth[depth > 20] = np.nan  # keep within 16UC1 millimetres (< 65.5 m) below
    labels = (np.arange(W)[None, :] // 8 % 8).repeat(H, 0).astype(np.uint8)
    t_bc = transform_from_rpy([0.3, -0.1, 0.6], 0.05, 0.2, -0.1) @ t_base_camera(0.0)
    t_mb = transform_from_rpy([12.0, -4.0, 1.5], 0.03, -0.08, 2.1)
    cloud = build_semantic_cloud(depth, labels, None, INTR, t_bc, t_mb, 77, RAW)
    assert cloud.frame_id == "map" and cloud.stamp_ns == 77
    assert len(cloud) == np.isfinite(depth).sum()
    cam = apply(invert(t_mb @ t_bc), cloud.points)
    assert np.abs(cam @ n - 0.8).max() < 1e-5
    u = np.rint(cam[:, 0] / cam[:, 2] * F + 32).astype(int)
    assert np.array_equal(cloud.labels, labels[0, u])
    # labels given at twice the depth size are resized nearest-neighbour
    big = labels.repeat(2, 0).repeat(2, 1)
    cloud2 = build_semantic_cloud(depth, big, None, INTR, t_bc, t_mb, 77, RAW)
    assert np.array_equal(cloud2.labels, cloud.labels)
    # intrinsics of a 2x camera scale to the depth image; 16UC1 millimetres read as metres
    intr2 = CameraIntrinsics(2 * W, 2 * H, np.array([[2 * F, 0, 64.5], [0, 2 * F, 48.5],
                                                     [0, 0, 1]]))
    cloud3 = build_semantic_cloud(depth, labels, None, intr2, t_bc, t_mb, 77, RAW)
    np.testing.assert_allclose(cloud3.points, cloud.points, atol=1e-9)
    mm = np.where(np.isfinite(depth), np.round(depth * 1000), 0).astype(np.uint16)
    cloud4 = build_semantic_cloud(mm, labels, None, INTR, t_bc, t_mb, 77, RAW)
    assert len(cloud4) == len(cloud)
    np.testing.assert_allclose(cloud4.points, cloud.points, atol=2e-3)


@pytest.mark.parametrize(("z", "kept"), [(0.49, False), (0.5, True), (6.0, True), (6.01, False)])
def test_range_edges_inclusive(z, kept):
    params = SemanticCloudParams(sor=False, height_filter=False)  # paper's 0.5 .. 6.0 m
    depth = single_pixel_depth(32, 24, z)  # on the optical axis: range == depth
    cloud = build_semantic_cloud(depth, np.full((H, W), 2, np.uint8), None, INTR,
                                 t_base_camera(), np.eye(4), 0, params)
    assert len(cloud) == int(kept)


def test_range_is_euclidean_and_invalid_depth_dropped():
    depth = np.full((H, W), np.nan, np.float32)
    # off-axis pixel: depth 5.9 m but Euclidean range sqrt(1 + (32/80)^2) * 5.9 = 6.35 m
    depth[24, 0] = 5.9
    depth[24, 10] = 3.0
    for bad, (v, u) in zip([np.inf, -np.inf, 0.0, -1.0], [(0, 0), (0, 1), (0, 2), (0, 3)],
                           strict=True):
        depth[v, u] = bad
    _, idx = backproject(depth, INTR, 0.5, 6.0)
    assert list(idx) == [24 * W + 10]
    _, idx = backproject(depth, INTR, 0.5, 6.0, range_metric="depth")
    assert sorted(idx) == [24 * W, 24 * W + 10]


@pytest.mark.parametrize("pitch_deg", [-10.0, 10.0])
def test_height_cut_uses_robot_attitude(pitch_deg):
    """Points are cut by height along the robot's up axis (z in base_link), not map z."""
    params = SemanticCloudParams(robot_height=1.0, voxel_size=0.1, sor=False)
    depth = np.full((H, W), np.nan, np.float32)
    # camera 0.5 m above base_link, looking forward; Z = 4 m ahead:
    # v = cy - 8 -> z_base = 0.5 + 8 * 4 / 80 = 0.9 (point A); v = cy - 14 -> 1.2 (point B)
    depth[24 - 8, 32] = 4.0
    depth[24 - 14, 32] = 4.0
    a_base, b_base = np.array([4.0, 0, 0.9]), np.array([4.0, 0, 1.2])
    t_mb = transform_from_rpy([3.0, 2.0, 0.0], 0.0, np.radians(pitch_deg), 0.4)
    cloud = build_semantic_cloud(depth, np.full((H, W), 2, np.uint8), None, INTR,
                                 t_base_camera(0.5), t_mb, 0, params)
    assert len(cloud) == 1
    a_map, b_map = apply(t_mb, a_base[None])[0], apply(t_mb, b_base[None])[0]
    np.testing.assert_allclose(cloud.points[0], a_map, atol=1e-9)
    if pitch_deg < 0:  # nose up: A is below robot height in base_link but above it in map z
        assert a_map[2] > params.robot_height
    else:  # nose down: B is above robot height in base_link but below it in map z
        assert b_map[2] < params.robot_height


def test_voxel_majority_label_and_centroid():
    pts = np.array([
        [0.01, 0.02, 0.03], [0.05, 0.06, 0.01], [0.09, 0.01, 0.08],  # voxel (0,0,0): 2, 2, 7
        [1.01, 0.01, 0.01], [1.02, 0.02, 0.02],  # voxel (10,0,0): tie 7 / 3 -> 3
        [-0.05, 0.5, 0.5], [-0.04, 0.51, 0.52],  # voxel (-1,5,5): 255 / 6 -> 6
    ])
    labels = np.array([2, 2, 7, 7, 3, 255, 6], np.uint8)
    conf = np.array([0.9, 0.7, 0.2, 0.5, 0.6, 0.0, 0.8], np.float32)
    cent, lab, c, count = voxel_downsample(pts, labels, 0.1, conf)
    assert len(cent) == 3
    by_label = {int(lab_i): i for i, lab_i in enumerate(lab)}
    assert set(by_label) == {2, 3, 6}
    i2 = by_label[2]
    np.testing.assert_allclose(cent[i2], pts[:3].mean(axis=0))
    assert count[i2] == 3
    assert c[i2] == pytest.approx(0.8)  # mean confidence of the label-2 points
    np.testing.assert_allclose(cent[by_label[3]], pts[3:5].mean(axis=0))
    np.testing.assert_allclose(cent[by_label[6]], pts[5:7].mean(axis=0))
    assert c[by_label[6]] == pytest.approx(0.8)


def test_voxel_grid_is_aligned_to_the_map_origin():
    # 0.09 and 0.11 straddle the 0.1 m boundary although they are 2 cm apart
    pts = np.array([[0.09, 0.0, 0.0], [0.11, 0.0, 0.0], [0.19, 0.0, 0.0]])
    cent, _, _, count = voxel_downsample(pts, np.array([1, 1, 1], np.uint8), 0.1)
    assert sorted(count.tolist()) == [1, 2]
    np.testing.assert_allclose(np.sort(cent[:, 0]), [0.09, 0.15])


def _sor_reference(points, k, alpha):
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    mean_k = np.sort(d, axis=1)[:, 1:k + 1].mean(axis=1)
    mu, sigma = mean_k.mean(), mean_k.std(ddof=1)
    return (mean_k >= mu - alpha * sigma) & (mean_k <= mu + alpha * sigma), mean_k, mu, sigma


def test_sor_two_sided_removes_far_outlier_and_too_tight_cluster():
    grid = np.stack(np.meshgrid(np.arange(12.0), np.arange(12.0), [0.0]), -1).reshape(-1, 3)
    outlier = np.array([[5.5, 5.5, 6.0]])  # 6 m above the grid: mean distance far above mu
    tight = np.array([20.0, 5.0, 0.0]) + np.c_[0.02 * np.arange(11), np.zeros((11, 2))]
    pts = np.vstack([grid, outlier, tight])
    keep = statistical_outlier_mask(pts, k=10, alpha=2.0)
    ref, mean_k, mu, sigma = _sor_reference(pts, 10, 2.0)
    assert np.array_equal(keep, ref)
    removed = np.flatnonzero(~keep)
    assert removed.tolist() == list(range(144, 156))  # the outlier and all tight-cluster points
    assert mean_k[144] > mu + 2 * sigma
    assert np.all(mean_k[145:] < mu - 2 * sigma)
    # a one-sided rule (Open3D / PCL style) drops only the far outlier and keeps the tight
    # cluster; the two-sided rule is that rule plus the lower bound
    one_sided = _open3d_sor(pts, 10, 2.0)
    assert np.flatnonzero(~one_sided).tolist() == [144]
    assert np.array_equal(keep, one_sided & (mean_k >= mu - 2 * sigma))


def _open3d_sor(points, k, alpha):
    """Open3D's keep mask; its k nearest neighbours include the point itself, hence k + 1."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, kept = cloud.remove_statistical_outlier(nb_neighbors=k + 1, std_ratio=alpha)
    mask = np.zeros(len(points), bool)
    mask[np.asarray(kept, np.int64)] = True
    return mask


@pytest.mark.parametrize("seed", range(4))
def test_sor_matches_open3d_where_no_point_is_too_tight(seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(400, 3)) * rng.uniform(0.5, 2.0, 3)
    pts[:6] += rng.normal(0.0, 8.0, (6, 3))  # a few far outliers
    k, alpha = 8, 1.5
    _, mean_k, mu, sigma = _sor_reference(pts, k, alpha)
    assert not np.any(mean_k < mu - alpha * sigma)  # the lower bound removes nothing here
    keep = statistical_outlier_mask(pts, k=k, alpha=alpha)
    assert 6 <= np.count_nonzero(~keep) < 100
    assert np.array_equal(keep, _open3d_sor(pts, k, alpha))


def test_sor_runs_in_pipeline_on_voxel_centroids():
    rng = np.random.default_rng(3)
    depth = np.full((H, W), 3.0, np.float32) + rng.normal(0, 0.002, (H, W)).astype(np.float32)
    depth[5, 5] = 0.6  # a lone point far in front of the wall
    p_on = SemanticCloudParams(height_filter=False)
    p_off = SemanticCloudParams(height_filter=False, sor=False)
    args = (np.full((H, W), 4, np.uint8), None, INTR, t_base_camera(), np.eye(4), 0)
    on, off = build_semantic_cloud(depth, *args, p_on), build_semantic_cloud(depth, *args, p_off)
    ref, *_ = _sor_reference(off.points, 10, 2.0)
    np.testing.assert_allclose(on.points, off.points[ref])
    lone = np.linalg.norm(off.points, axis=1) < 2.0
    assert lone.sum() == 1 and not ref[lone].any()
