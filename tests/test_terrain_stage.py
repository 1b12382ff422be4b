"""Terrain stage: scans (sensor frame) + trajectory -> terrain results with Cg, and its report."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trailmap.errors import InputError
from trailmap.geometry import invert, transform_from_rpy
from trailmap.terrain.cost import geometric_cost
from trailmap.terrain.params import CostParams, TerrainParams
from trailmap.terrain.stage import run_terrain_stage
from trailmap.types import LidarScan, Trajectory

T0_NS = 1_600_000_000_000_000_000
DT_NS = 100_000_000
T_BASE_SENSOR = transform_from_rpy([0.1, 0.0, 0.5], 0.0, 0.0, 0.0)  # velodyne on base_link
BASE_XY = np.array([100.0, 50.0])  # base_link in odom (ground z = 0, base at z = 0.25)
YAW = np.radians(30.0)
BOX_LO, BOX_HI = np.array([102.0, 51.0, 0.0]), np.array([102.4, 51.4, 0.3])


def trajectory(n=40, jump_at=None, jump=50.0) -> Trajectory:
    """Static base_link pose (sample every 0.1 s); optionally jumps by ``jump`` m in x."""
    stamps = T0_NS + np.arange(n) * DT_NS
    pos = np.tile([BASE_XY[0], BASE_XY[1], 0.25], (n, 1))
    if jump_at is not None:
        pos[jump_at:, 0] += jump
    quat = np.tile(Rotation.from_euler("z", YAW).as_quat(), (n, 1))
    return Trajectory(stamps, pos, quat)


def world_points(rng, center_xy) -> np.ndarray:
    n = rng.poisson(150 * np.pi * 36)
    r = 6 * np.sqrt(rng.random(n))
    th = 2 * np.pi * rng.random(n)
    g = np.column_stack([center_xy[0] + r * np.cos(th), center_xy[1] + r * np.sin(th), np.zeros(n)])
    g = g[~np.all((g[:, :2] > BOX_LO[:2]) & (g[:, :2] < BOX_HI[:2]), axis=1)]
    m = rng.poisson(2000 * 0.16)
    top = np.column_stack(
        [
            rng.uniform(BOX_LO[0], BOX_HI[0], m),
            rng.uniform(BOX_LO[1], BOX_HI[1], m),
            np.full(m, BOX_HI[2]),
        ]
    )
    return np.concatenate([g, top])


def scans(traj, n, rng, with_time=True, start=0):
    """Scans in the sensor frame, as the robot (static) would record them."""
    out = []
    for i in range(start, start + n):
        stamp = T0_NS + i * DT_NS
        t_ms = traj.transforms_at([min(max(stamp, traj.start_ns), traj.end_ns)])[0] @ T_BASE_SENSOR
        w = world_points(rng, t_ms[:2, 3])
        inv = invert(t_ms)
        pts = w @ inv[:3, :3].T + inv[:3, 3]
        time = np.linspace(0.0, 0.099, len(pts)) if with_time else None
        out.append(LidarScan(stamp, "velodyne", pts.astype(np.float32), time=time))
    return out


def test_stage_basic_map_frame_and_cost():
    rng = np.random.default_rng(0)
    traj = trajectory()
    run = run_terrain_stage(scans(traj, 20, rng), traj, T_BASE_SENSOR, TerrainParams())
    results = list(run)
    assert len(results) == 20 and run.report.processed == 20 and run.report.deskewed == 20
    last = results[-1]
    assert last.cloud.frame_id == "map" and last.deskewed and not last.reset
    assert np.allclose(
        last.sensor_pose[:3, 3],
        [BASE_XY[0] + 0.1 * np.cos(YAW), BASE_XY[1] + 0.1 * np.sin(YAW), 0.75],
    )
    p, h, cg = last.cloud.points, last.cloud.height, last.cost
    assert cg.shape == h.shape and np.all((cg >= 0) & (cg <= 1))
    top = np.all((p >= BOX_LO + np.array([0.0, 0.0, 0.29])) & (p <= BOX_HI + 1e-6), axis=1)
    assert top.sum() > 10  # the box appears at its map position
    assert np.all(cg[top] == 1.0)  # 0.3 m > 0.1 m
    far = np.linalg.norm(p[:, :2] - (BOX_LO[:2] + 0.2), axis=1) > 0.8
    assert np.all(cg[far] < 1e-4)
    assert run.report.summary().startswith("terrain: 20/20 scans processed")


def test_stage_empty_and_all_nan_scans():
    rng = np.random.default_rng(1)
    traj = trajectory()
    ss = scans(traj, 12, rng)
    ss[5] = LidarScan(ss[5].stamp_ns, "velodyne", np.empty((0, 3)), time=np.empty(0))
    ss[8] = LidarScan(ss[8].stamp_ns, "velodyne", np.full((1000, 3), np.nan), time=np.zeros(1000))
    ss[9] = LidarScan(
        ss[9].stamp_ns,
        "velodyne",
        np.concatenate([ss[9].points, [[np.inf, 0, 0]]]),
        time=np.append(ss[9].time, 0.05),
    )
    run = run_terrain_stage(ss, traj, T_BASE_SENSOR, TerrainParams())
    results = list(run)
    assert len(results) == 12
    assert run.report.empty == 2 and run.report.processed == 12
    assert run.report.non_finite_points == 1001
    assert results[5].n_points == 0 and results[8].n_points == 0
    assert len(results[8].cloud) > 1000  # stored points are still output
    assert all(np.all(np.isfinite(r.cloud.points)) for r in results)


def test_stage_scans_without_pose_are_counted():
    rng = np.random.default_rng(2)
    traj = trajectory(n=20)
    ss = scans(traj, 2, rng, start=-3) + scans(traj, 20, rng) + scans(traj, 2, rng, start=25)
    run = run_terrain_stage(ss, traj, T_BASE_SENSOR, TerrainParams())
    results = list(run)
    assert len(results) == 20
    assert run.report.no_pose == 4 and run.report.scans == 24 and run.report.processed == 20
    assert any("time span" in n for n in run.report.notices)
    # The last covered scan's point times run past the trajectory's end: reported.
    assert run.report.time_clamped == 1


def test_stage_pose_jump_resets_state():
    rng = np.random.default_rng(3)
    traj = trajectory(n=30, jump_at=15, jump=50.0)
    run = run_terrain_stage(scans(traj, 30, rng), traj, T_BASE_SENSOR, TerrainParams())
    results = list(run)
    assert [r.reset for r in results].count(True) == 1 and results[15].reset
    assert run.report.resets == 1
    assert any("pose jump" in n for n in run.report.notices)
    after = results[15].cloud.points
    assert len(after) > 0
    assert np.all(np.abs(after[:, 0] - (BASE_XY[0] + 50.0)) < 6.0)  # nothing from before
    assert np.all(np.abs(results[14].cloud.points[:, 0] - BASE_XY[0]) < 6.0)


def test_stage_missing_time_field_is_reported():
    rng = np.random.default_rng(4)
    traj = trajectory()
    run = run_terrain_stage(scans(traj, 5, rng, with_time=False), traj, T_BASE_SENSOR)
    results = list(run)
    assert len(results) == 5 and not any(r.deskewed for r in results)
    assert run.report.not_deskewed == 5 and run.report.deskewed == 0
    assert any("not deskewed" in n for n in run.report.notices)
    # deskew=False: no deskewing asked for, nothing to report; progress callback counts.
    seen = []
    run = run_terrain_stage(
        scans(traj, 5, rng), traj, T_BASE_SENSOR, deskew=False, progress=seen.append
    )
    results = list(run)
    assert not any(r.deskewed for r in results) and run.report.not_deskewed == 0
    assert run.report.notices == [] and seen == [1, 2, 3, 4, 5]


def test_stage_rejects_mismatched_time_field():
    rng = np.random.default_rng(5)
    traj = trajectory()
    s = scans(traj, 1, rng)[0]
    bad = LidarScan(s.stamp_ns, "velodyne", s.points, time=s.time[:-3])
    with pytest.raises(InputError):
        list(run_terrain_stage([bad], traj, T_BASE_SENSOR))
    with pytest.raises(ValueError):
        run_terrain_stage([], traj, np.eye(3))


def test_geometric_cost_modes():
    h = np.array([-0.01, 0.0, 0.05, 0.1, 0.15, 0.3, np.nan])
    lin = geometric_cost(h)
    assert np.allclose(lin[:6], [0.0, 0.0, 0.5, 1.0, 1.0, 1.0]) and np.isnan(lin[6])
    step = geometric_cost(h, CostParams(mode="step", threshold=0.15))
    assert np.array_equal(step[:6], [0, 0, 0, 0, 0, 1]) and np.isnan(step[6])
    paper = geometric_cost(h, CostParams(mode="step", threshold=0.1))
    assert np.array_equal(paper[:6], [0, 0, 0, 0, 1, 1])


def test_stage_keeps_the_sweep_for_registration():
    """With a ScanSample the result holds this scan alone (not the accumulated terrain cloud):
    float32 voxel means in the map frame, only points in the range band."""
    from trailmap.geometry import voxel_means
    from trailmap.terrain.stage import ScanSample, TerrainStage

    rng = np.random.default_rng(4)
    traj = trajectory()
    ss = scans(traj, 3, rng)
    sample = ScanSample(0.2, 1.0, 4.0)
    stage = TerrainStage(traj, T_BASE_SENSOR, TerrainParams(), scan_sample=sample)
    results = [stage.process(s) for s in ss]
    last, scan = results[-1], ss[-1]
    assert last.scan is not None and last.scan.dtype == np.float32
    assert len(last.cloud.points) > len(results[0].cloud.points)  # the cloud accumulates
    sensor = last.sensor_pose[:3, 3]
    rng_m = np.linalg.norm(last.scan - sensor, axis=1)
    assert rng_m.min() >= 1.0 - 0.15 and rng_m.max() <= 4.0 + 0.15  # means of in-band points
    r = np.linalg.norm(scan.points, axis=1)  # the static robot: sensor frame = map at the pose
    band = scan.points[(r >= 1.0) & (r <= 4.0)].astype(np.float64)
    expected = voxel_means(band @ last.sensor_pose[:3, :3].T + sensor, 0.2)
    assert len(last.scan) == len(expected)
    np.testing.assert_allclose(np.sort(last.scan, axis=0), np.sort(expected, axis=0), atol=1e-4)
    plain = TerrainStage(traj, T_BASE_SENSOR, TerrainParams()).process(ss[0])
    assert plain.scan is None


def test_registration_of_sweeps_needs_them():
    from trailmap.mapping.params import RegistrationParams
    from trailmap.mapping.registration import RegistrationStage

    rng = np.random.default_rng(5)
    traj = trajectory()
    result = next(iter(run_terrain_stage(scans(traj, 1, rng), traj, T_BASE_SENSOR)))
    with pytest.raises(ValueError, match="scan_sample"):
        RegistrationStage(RegistrationParams()).process(result)
    reg = RegistrationStage(RegistrationParams(source="terrain")).process(result)
    assert reg.reason == "first"
    with pytest.raises(ValueError, match="source_min_range_m"):
        RegistrationParams(source_min_range_m=30.0)


def test_results_through_the_cache_codec():
    """The stage's results through the cache codec: points and heights the nearest whole
    millimetre of the analyser's, Cg from the stored heights, the scan sample as it is; a
    chunk of results decodes to what each alone gives."""
    from trailmap.pipeline.codecs import decode_terrain, encode_terrain, terrain_as_stored
    from trailmap.terrain.stage import ScanSample, TerrainStage

    traj = trajectory()
    params = TerrainParams()
    stage = TerrainStage(traj, T_BASE_SENSOR, params, scan_sample=ScanSample(0.25, 0.5, 30.0))
    results = [stage.process(scan) for scan in scans(traj, 6, np.random.default_rng(1))]
    chunk = decode_terrain(encode_terrain(results), params.cost)
    for a, b in zip(results, chunk, strict=True):
        assert len(b.cloud) == len(a.cloud) > 1000
        assert np.array_equal(np.rint(b.cloud.points * 1000), np.rint(a.cloud.points * 1000))
        assert np.abs(b.cloud.points - a.cloud.points).max() <= 0.0005 + 1e-12
        assert np.array_equal(np.rint(b.cloud.height * 1000), np.rint(a.cloud.height * 1000))
        assert np.abs(b.cloud.height - a.cloud.height).max() <= 0.0005 + 1e-12
        assert np.array_equal(b.cost, geometric_cost(b.cloud.height, params.cost))
        assert np.array_equal(b.scan, a.scan) and b.scan.dtype == np.float32 and len(b.scan)
        assert np.array_equal(b.sensor_pose, a.sensor_pose) and b.stamp_ns == a.stamp_ns
        for alone in (decode_terrain(encode_terrain([a]), params.cost)[0],
                      terrain_as_stored(a, params.cost)):
            assert np.array_equal(alone.cloud.points, b.cloud.points)
            assert np.array_equal(alone.cloud.height, b.cloud.height)
            assert np.array_equal(alone.cost, b.cost)


def test_millimetre_clouds_are_the_results_as_the_cache_gives_them_back():
    """``millimetre_clouds`` (the result sent from the LiDAR branch's process: float32 near
    the origin, no Cg) gives the same results through the cache as the float64 result."""
    from trailmap.pipeline.codecs import decode_terrain, encode_terrain, terrain_as_stored
    from trailmap.terrain.stage import TerrainStage

    traj = trajectory()
    params = TerrainParams()
    wide, narrow = (TerrainStage(traj, T_BASE_SENSOR, params, millimetre_clouds=f)
                    for f in (False, True))
    for scan in scans(traj, 4, np.random.default_rng(2)):
        a, b = wide.process(scan), narrow.process(scan)
        assert a.cloud.points.dtype == np.float64 and b.cloud.points.dtype == np.float32
        assert b.cost is None and len(a.cost) == len(a.cloud)
        x, y = (decode_terrain(encode_terrain([r]), params.cost)[0] for r in (a, b))
        for stored in (y, terrain_as_stored(b, params.cost)):
            assert np.array_equal(x.cloud.points, stored.cloud.points) and len(x.cloud) > 1000
            assert np.array_equal(x.cloud.height, stored.cloud.height)
            assert np.array_equal(x.cost, stored.cost)
