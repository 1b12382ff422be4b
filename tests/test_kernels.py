"""The compiled point-cloud loops (trailmap.kernels) against the numpy code they stand for: the
same values to the last bit, in the same order."""

from __future__ import annotations

import numpy as np
import pytest

from trailmap import kernels
from trailmap.geometry import voxel_keys, voxel_means, voxel_means_around
from trailmap.pipeline import codecs
from trailmap.records import ScanSample, millimetre_cloud
from trailmap.terrain.deskew import _slerp_transforms, deskew_scan
from trailmap.types import TerrainCloud, Trajectory


def _scan_like(rng, offset, n=20_000):
    """A LiDAR-like cloud around ``offset`` (m): rings of points at 1-40 m, some repeated."""
    r = rng.uniform(0.5, 40.0, n)
    a = rng.uniform(0, 2 * np.pi, n)
    pts = np.stack([r * np.cos(a), r * np.sin(a), rng.normal(0, 0.5, n)], 1)
    pts[: n // 7] = pts[n // 7: 2 * (n // 7)]  # exact duplicates
    return pts + np.asarray(offset, np.float64)


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (5000.0, -5000.0, 120.0),
                                    (-90_000.0, 60_000.0, -300.0)])
def test_voxel_means_around_is_voxel_means_of_the_points_in_range(offset):
    rng = np.random.default_rng(4)
    pts = _scan_like(rng, offset)
    centre = np.asarray(offset) + np.array([0.3, -0.2, 0.9])
    d = pts - centre
    d2 = np.einsum("ij,ij->i", d, d)
    for r_min, r_max, voxel in ((1.0, 25.0, 0.2), (0.0, 60.0, 0.1), (3.0, 3.5, 0.5)):
        keep = (d2 >= r_min ** 2) & (d2 <= r_max ** 2)
        want = voxel_means(pts[keep], voxel)
        got = voxel_means_around(pts, voxel, centre, r_min, r_max)
        assert got.shape == want.shape and np.array_equal(got, want)
    sample = ScanSample(0.2, 1.0, 25.0).of(pts, centre)
    assert sample.dtype == np.float32
    assert np.array_equal(sample, voxel_means(pts[(d2 >= 1.0) & (d2 <= 625.0)],
                                              0.2).astype(np.float32))


def test_voxel_means_around_refuses_what_voxel_keys_refuses():
    with pytest.raises(ValueError, match="beyond"):
        voxel_means_around(np.array([[2e6, 0.0, 0.0]]), 0.1, np.array([2e6, 0.0, 0.0]),
                           0.0, 10.0)
    nan = np.array([[np.nan, 0.0, 0.0], [1.0, 1.0, 1.0]])
    # a non-finite point is never within range: left out, as the mask leaves it out
    assert np.array_equal(voxel_means_around(nan, 0.1, np.zeros(3), 0.0, 10.0),
                          voxel_means(nan[1:], 0.1))
    assert voxel_means_around(np.zeros((0, 3)), 0.1, np.zeros(3), 0.0, 1.0).shape == (0, 3)
    with np.errstate(invalid="ignore"), pytest.raises(ValueError):
        voxel_keys(nan, 0.1)


def test_unique_inverse_lists_values_in_order_of_first_appearance():
    rng = np.random.default_rng(5)
    v = rng.integers(-(2 ** 62), 2 ** 62, 3000)
    v = np.concatenate([v, v[::3], [0, -1, 1, np.iinfo(np.int64).min + 1]])
    rng.shuffle(v)
    uniq, inv = kernels.unique_inverse(v)
    assert np.array_equal(uniq[inv], v)
    assert len(uniq) == len(np.unique(v))
    _, first = np.unique(v, return_index=True)
    assert np.array_equal(uniq, v[np.sort(first)])


def test_deskew_is_the_per_point_transform_of_the_interpolated_poses():
    """Each point moved by the pose at its own time, R p + t summed as numpy sums it."""
    stamps = np.arange(0, 2_000_000_000, 100_000_000, dtype=np.int64)
    yaw = np.linspace(0.0, 0.8, len(stamps))
    q = np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], 1)
    pos = np.stack([np.linspace(0, 3, len(stamps)) + 4000.0, np.full(len(stamps), -200.0),
                    np.zeros(len(stamps))], 1)
    traj = Trajectory(stamps, pos, q)
    rng = np.random.default_rng(6)
    pts = rng.uniform(-30, 30, (5000, 3))
    tt = np.repeat(rng.uniform(-0.05, 0.05, 500), 10)
    t_bs = np.eye(4)
    t_bs[:3, 3] = [0.2, 0.0, 0.6]
    got = deskew_scan(pts, tt, 1_000_000_000, traj, t_bs)
    t_ns = 1_000_000_000 + np.round(tt * 1e6).astype(np.int64) * 1000
    poses = _slerp_transforms(traj, t_ns) @ t_bs
    r, t = poses[:, :3, :3], poses[:, :3, 3]
    want = np.empty_like(pts)
    for i in range(3):
        want[:, i] = ((r[:, i, 0] * pts[:, 0] + r[:, i, 1] * pts[:, 1])
                      + r[:, i, 2] * pts[:, 2]) + t[:, i]
    assert np.array_equal(got, want)


def _cloud_heights_numpy(q, hq, sensor):
    """The codec's height prediction as numpy computes it (the kernel's definition)."""
    x = (q[:, :2] / 1000 - sensor[:2]) / codecs._HEIGHT_CELL_M + 0.5
    c = np.floor(x).astype(np.int64)
    lo, hi = c.min(0), c.max(0)
    size = hi - lo + 1
    cell = (c[:, 0] - lo[0]) * size[1] + (c[:, 1] - lo[1])
    x -= c
    edge = 1.0 / (codecs._HEIGHT_CELL_M * 1000)
    inner = (x[:, 0] > edge) & (x[:, 0] < 1.0 - edge) & (x[:, 1] > edge) & (x[:, 1] < 1.0 - edge)
    g = q[:, 2] - hq
    none = np.iinfo(np.int64).min
    top, top_inner = np.full(int(size.prod()), none), np.full(int(size.prod()), none)
    np.maximum.at(top, cell, g)
    np.maximum.at(top_inner, cell[inner], g[inner])
    ground = np.where(top_inner > none, top_inner, np.where(top > none, top, 0))
    return lo, size, ground, hq - np.abs(q[:, 2] - ground[cell])


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (512_345.6, 5_412_345.2, 310.0)])
def test_cloud_heights_kernel_is_the_numpy_prediction(offset):
    rng = np.random.default_rng(7)
    pts = _scan_like(rng, offset, 8000)
    q = codecs._mm(pts)
    hq = codecs._mm(np.abs(rng.normal(0, 0.2, len(pts))))
    sensor = np.asarray(offset, np.float64) + np.array([0.05, -0.1, 0.8])
    # points on the cells' borders, to the millimetre
    q[:50, 0] = np.rint((sensor[0] + 0.1 + 0.2 * np.arange(50)) * 1000)
    got = codecs._cloud_heights(q, hq, sensor)
    want = _cloud_heights_numpy(q, hq, sensor)
    for a, b in zip(got, want, strict=True):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("reorder", [False, True])
def test_the_pool_numbers_points_in_order_of_first_appearance_across_clouds(reorder):
    """The chunk's pool, cloud by cloud: each point's index is the place its key first appears
    in the chunk's clouds, one after the other (what the encoder stored before: np.unique),
    whether a cloud repeats the previous one's points in its order (taken without a look-up)
    or in another (blocks of them moved: looked up, then in order again)."""
    rng = np.random.default_rng(8)
    pool = codecs._Pool()
    base = rng.integers(0, 2 ** 20, (30_000, 3))
    clouds = []
    for _ in range(6):  # rolling clouds: most points again, some new, some twice
        keep = base[rng.random(len(base)) < 0.8]
        if reorder:  # blocks of 700 in reverse order, and a few points swapped
            blocks = np.array_split(keep, len(keep) // 700)
            keep = np.concatenate(blocks[::-1])
            swap = rng.integers(0, len(keep), (50, 2))
            keep[swap[:, 0]], keep[swap[:, 1]] = keep[swap[:, 1]], keep[swap[:, 0]]
        fresh = rng.integers(0, 2 ** 20, (5000, 3))
        cloud = np.concatenate([keep, fresh, keep[:100]])
        clouds.append(cloud)
        base = np.concatenate([keep, fresh])
    got = np.concatenate([pool.add(c, False) for c in clouds])
    key = np.concatenate([c[:, 0] << 42 | c[:, 1] << 21 | c[:, 2] for c in clouds])
    first, want = codecs._pool_index(key)
    assert np.array_equal(got, want)
    assert np.array_equal(pool.points(), np.concatenate(clouds)[first])


@pytest.mark.parametrize("offset", [0.0, 5000.0, 8191.9995, 8191.9996, 600_000.0])
def test_millimetre_cloud_is_the_rounded_cloud_in_the_narrowest_exact_type(offset):
    """Points and heights to the nearest millimetre (halves to even, as np.rint), float32
    only where every value is within 8192 m of zero."""
    rng = np.random.default_rng(9)
    pts = rng.uniform(-30, 30, (5000, 3)) + offset
    pts[:3, 0] = offset + np.array([0.0005, -0.0005, 0.0015])
    h = np.abs(rng.normal(0, 0.2, 5000))
    got = millimetre_cloud(TerrainCloud(7, "map", pts, h))
    for v, g in ((pts, got.points), (h, got.height)):
        r = np.rint(v * 1000) / 1000
        want = r.astype(np.float32) if np.abs(r).max() < 8192.0 else r
        assert g.dtype == want.dtype and np.array_equal(g, want)
    assert got.stamp_ns == 7 and got.frame_id == "map"


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (-7000.0, 3000.0, 50.0)])
def test_registration_map_ball_query_is_the_whole_map_filtered(offset):
    """VoxelPoints.within looks only at the columns the ball reaches; it gives what filtering
    every voxel mean gives, in the same order."""
    from trailmap.mapping.global_map import VoxelPoints

    rng = np.random.default_rng(10)
    vp = VoxelPoints(0.4)
    for k in range(30):  # a drive's sweeps, each adding voxels along the way
        centre = np.asarray(offset) + np.array([3.0 * k, 0.5 * k, 0.0])
        vp.add(_scan_like(rng, centre, 3000))
    assert len(vp) > 4096
    means = vp.means()
    for k in (0, 7, 29, 40):
        for r in (0.3, 5.0, 20.0, 23.0):
            c = np.asarray(offset) + np.array([3.0 * k, 0.5 * k, 0.2])
            d2 = ((means - c) ** 2).sum(axis=1)
            assert np.array_equal(vp.within(c, r), means[d2 <= r * r])
