"""ICP registration: a known offset is recovered, garbage falls back to odometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from trailmap.geometry import apply, invert, transform_from_rpy
from trailmap.mapping.icp import icp_refine
from trailmap.mapping.params import RegistrationParams
from trailmap.mapping.registration import run_registration_stage, sparse_sweep_warnings
from trailmap.terrain.stage import TerrainResult
from trailmap.types import TerrainCloud

# icp_sigma 0: every accepted step taken whole (no drift weighting), as the paper does; ICP
# on every sweep (no keyframe spacing)
PARAMS = RegistrationParams(max_correspondence_m=1.0, max_iterations=60, voxel_size_m=0.2,
                            icp_sigma_m=0.0, icp_sigma_deg=0.0, icp_sigma_xy_m=0.0,
                            icp_sigma_yaw_deg=0.0, keyframe_distance_m=0.0,
                            keyframe_angle_deg=0.0)


def scene(seed: int, n_ground: int = 5000) -> np.ndarray:
    """Points sampled at random on a bumpy 16 m x 16 m ground with poles, a wall and a box
    (centred on the origin, metres); each seed samples the same surfaces differently."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-8, 8, (n_ground, 2))
    ground = np.c_[xy, 0.2 * np.sin(xy[:, 0] / 2) * np.cos(xy[:, 1] / 3)]
    parts = [ground]
    for cx, cy in ((-5, -4), (-2, 5), (3, -6), (6, 2), (0, 0.5), (-6, 3)):
        a = rng.uniform(0, 2 * math.pi, 250)
        z = rng.uniform(0, 2, 250)
        parts.append(np.c_[cx + 0.3 * np.cos(a), cy + 0.3 * np.sin(a), z])
    wx = rng.uniform(-3, 4, 600)
    parts.append(np.c_[wx, 0.4 * wx - 3.0, rng.uniform(0, 1.5, 600)])  # a slanted wall
    u = rng.uniform(0, 1, (400, 2))
    parts.append(np.c_[4 + 1.5 * u[:, 0], 5 + 0 * u[:, 1], 1.2 * u[:, 1]])  # a box face
    parts.append(np.c_[4 + 0 * u[:, 0], 5 + 1.0 * u[:, 0], 1.2 * u[:, 1]])
    return np.concatenate(parts) + rng.normal(0, 0.01, (sum(len(p) for p in parts), 3))


def rotation_deg(t: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(t[:3, :3]) - 1) / 2, -1, 1)))


def test_icp_recovers_a_known_offset():
    truth = transform_from_rpy((0.3, -0.1, 0.05), 0.0, 0.0, math.radians(3.0))
    target = scene(1)
    source = apply(invert(truth), scene(2))  # the same world, seen displaced, sampled anew
    reg = icp_refine(source, target, np.eye(4), PARAMS, centre=np.zeros(3))
    assert reg.accepted and reg.reason == "ok"
    err = reg.correction @ invert(truth)
    assert np.linalg.norm(err[:3, 3]) < 0.03
    assert rotation_deg(err) < 0.3
    assert reg.fitness > 0.95 and reg.rmse < 0.15
    assert reg.step_translation_m == pytest.approx(np.linalg.norm([0.3, -0.1, 0.05]), abs=0.03)
    assert reg.step_rotation_deg == pytest.approx(3.0, abs=0.3)


def test_icp_falls_back_to_odometry_on_garbage():
    target = scene(1)
    initial = transform_from_rpy((0.1, 0.0, 0.0), 0.0, 0.0, 0.01)
    garbage = np.random.default_rng(5).uniform([-8, -8, 4], [8, 8, 14], (3000, 3))
    reg = icp_refine(garbage, target, initial, PARAMS)
    assert not reg.accepted and reg.reason == "low fitness"
    np.testing.assert_array_equal(reg.correction, initial)
    assert reg.fitness < PARAMS.min_fitness

    # the right scene, but 3 m off: ICP may find it, the step is implausible for odometry
    far = transform_from_rpy((3.0, 0.0, 0.0), 0.0, 0.0, 0.0)
    wide = PARAMS.model_copy(update={"max_correspondence_m": 5.0})
    reg = icp_refine(apply(invert(far), scene(2)), target, initial, wide)
    assert not reg.accepted and reg.reason == "large correction"
    np.testing.assert_array_equal(reg.correction, initial)

    few = icp_refine(target[:10], target, initial, PARAMS)
    assert few.reason == "too few points" and not few.ran_icp
    np.testing.assert_array_equal(few.correction, initial)


def test_icp_without_enough_improvement_keeps_odometry():
    # Aligned already: ICP cannot halve the alignment error, so the deadband keeps odometry.
    strict = PARAMS.model_copy(update={"min_improvement": 0.5})
    reg = icp_refine(scene(2), scene(1), np.eye(4), strict)
    assert reg.ran_icp and not reg.accepted and reg.reason == "no improvement"
    np.testing.assert_array_equal(reg.correction, np.eye(4))
    # A real offset: ICP removes most of the error and passes the same deadband.
    truth = transform_from_rpy((0.3, -0.1, 0.05), 0.0, 0.0, math.radians(3.0))
    moved = icp_refine(apply(invert(truth), scene(2)), scene(1), np.eye(4), strict)
    assert moved.accepted and moved.reason == "ok"


def _result(stamp: int, points: np.ndarray, pose: np.ndarray) -> TerrainResult:
    cloud = TerrainCloud(stamp, "map", points, np.zeros(len(points)))
    return TerrainResult(stamp, cloud, np.zeros(len(points)), pose, False, False, len(points),
                         scan=points)  # one sweep: the terrain cloud and the scan alike


def test_stage_corrects_odometry_drift_and_reuses_shared_clouds():
    drift = transform_from_rpy((0.2, 0.1, 0.0), 0.0, 0.0, math.radians(2.0))
    sensor = np.eye(4)
    sensor[2, 3] = 0.75
    clouds = [
        _result(1, scene(1), sensor),
        _result(2, apply(drift, scene(2)), drift @ sensor),  # odometry has drifted by `drift`
        _result(2, apply(drift, scene(2)), drift @ sensor),  # shared by a second keyframe
    ]
    regs = list(run_registration_stage(clouds, PARAMS))
    assert [r.reason for r in regs] == ["first", "ok", "ok"]
    assert [r.reused for r in regs] == [False, False, True]
    np.testing.assert_array_equal(regs[0].correction, np.eye(4))
    err = regs[1].correction @ drift
    assert np.linalg.norm(err[:3, 3]) < 0.05 and rotation_deg(err) < 0.3
    np.testing.assert_array_equal(regs[2].correction, regs[1].correction)
    at = (drift @ sensor)[:3, 3]  # sizes are measured at the (odometry-placed) sensor
    moved = np.linalg.norm(apply(invert(drift), at[None])[0] - at)
    assert regs[1].correction_translation_m == pytest.approx(moved, abs=0.03)

    off = list(run_registration_stage(clouds, RegistrationParams(enabled=False)))
    assert {r.reason for r in off} == {"disabled"}
    assert all(np.array_equal(r.correction, np.eye(4)) for r in off)


def test_icp_runs_at_keyframes_and_every_sweep_enters_the_map():
    """With keyframes 0.3 m / 10 deg, ICP runs on the first sweep past either threshold since
    the last ICP; a sweep in between keeps the latest correction, and its points still enter
    the registration map; a stage restored from a snapshot decides as the original does."""
    from trailmap.mapping.registration import RegistrationStage

    params = PARAMS.model_copy(update={"keyframe_distance_m": 0.3, "keyframe_angle_deg": 10.0})
    drift = transform_from_rpy((0.05, 0.02, 0.0), 0.0, 0.0, math.radians(1.0))
    steps = [(0.0, 0.0), (0.1, 0.0), (0.2, 0.0), (0.4, 0.0), (0.5, 0.0), (0.5, 12.0)]
    clouds = []
    for k, (x, yaw) in enumerate(steps):
        sensor = transform_from_rpy((x, 0.0, 0.75), 0.0, 0.0, math.radians(yaw))
        odom = np.eye(4) if k == 0 else drift  # odometry drifted after the first sweep
        clouds.append(_result(k + 1, apply(odom, scene(10 + k)), odom @ sensor))
    stage = RegistrationStage(params)
    sizes, regs = [], []
    for c in clouds:
        regs.append(stage.process(c))
        sizes.append(len(stage.reg_map))
        if len(regs) == 3:
            snapshot = stage.state()
    assert [r.reason for r in regs] == ["first", "between keyframes", "between keyframes",
                                        "ok", "between keyframes", "ok"]
    assert not any(r.ran_icp for r in regs if r.reason == "between keyframes")
    np.testing.assert_array_equal(regs[1].correction, regs[0].correction)
    np.testing.assert_array_equal(regs[4].correction, regs[3].correction)
    err = regs[3].correction @ drift
    assert np.linalg.norm(err[:3, 3]) < 0.05
    assert sizes[1] > sizes[0] and sizes[4] > sizes[3]  # the skipped sweeps were mapped
    again = RegistrationStage(params)
    again.restore(snapshot)
    resumed = [again.process(c) for c in clouds[3:]]
    assert [r.reason for r in resumed] == [r.reason for r in regs[3:]]
    for a, b in zip(resumed, regs[3:], strict=True):
        np.testing.assert_array_equal(a.correction, b.correction)


@pytest.fixture(scope="module")
def sample_terrain():
    """The small sample recording's terrain clouds (50 scans, map frame)."""
    from trailmap.config import PipelineConfig
    from trailmap.pipeline import Pipeline

    from .conftest import SAMPLES

    results: list[TerrainResult] = []
    with Pipeline(PipelineConfig()) as pipe:
        pipe.terrain(SAMPLES / "small" / "trail_small.mcap", None, truth=False,
                     on_result=results.append)
    return results


def _assert_same(a, b) -> None:
    from dataclasses import fields

    from trailmap.mapping.registration import Registration

    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        for f in fields(Registration):
            va, vb = getattr(ra, f.name), getattr(rb, f.name)
            # bit for bit: NaN fitness of an odometry result equals itself
            np.testing.assert_array_equal(np.asarray(va), np.asarray(vb), err_msg=f.name)


MATCHERS = ["small_gicp_gicp", "small_gicp_vgicp", "kiss_icp"]


@pytest.mark.parametrize("setting", [{"estimator": "point_to_plane"}, {"estimator": "gicp"},
                                     *({"matcher": m} for m in MATCHERS)])
def test_registration_is_bit_for_bit_reproducible(sample_terrain, setting):
    """Open3D's parallel reductions would make two runs differ by ~1e-16 m per ICP call;
    single-threaded (every matcher), two runs on the same clouds give identical registrations,
    and a stage restored from a snapshot (through npz bytes, as the cache stores it; with
    KISS-ICP's adaptive threshold) continues exactly."""
    import io

    from trailmap.mapping.registration import RegistrationStage

    params = RegistrationParams(**setting)
    first = list(run_registration_stage(sample_terrain, params))
    second = list(run_registration_stage(sample_terrain, params))
    ran = [r for r in first if r.ran_icp]  # the keyframes: a sweep in between keeps its
    assert len(ran) >= 8 and sum(r.accepted for r in ran) > 0.8 * len(ran)  # predecessor's
    _assert_same(first, second)

    stage = RegistrationStage(params)
    head = [stage.process(r) for r in sample_terrain[:23]]
    buf = io.BytesIO()
    np.savez(buf, **stage.state())
    with np.load(io.BytesIO(buf.getvalue())) as z:
        snapshot = {k: z[k] for k in z.files}
    resumed = RegistrationStage(params)
    resumed.restore(snapshot)
    tail = [resumed.process(r) for r in sample_terrain[23:]]
    _assert_same(first, head + tail)


def test_icp_sigma_matches_the_spread_of_repeated_icp():
    """icp_sigma's rmse²·H⁻¹ is the spread of point-to-plane ICP over re-drawn noise: 60 ICP
    runs of the scene seen with new 2 cm noise each time, against one clean copy with its
    normals; the per-axis standard deviation of the results is within a factor 1.6 of the
    predicted one (itself far from constant across axes: yaw and z are constrained by
    different surfaces)."""
    from trailmap.mapping.icp import estimate_normals, icp_sigma, step_to_twist

    rng = np.random.default_rng(7)
    target = scene(1)
    params = PARAMS.model_copy(update={"min_constraint": 0.0, "robust_kernel": "none",
                                       "max_correspondence_m": 0.3})
    normals = estimate_normals(target, params)
    twists, sigmas = [], []
    for _ in range(60):
        source = target + rng.normal(0, 0.02, target.shape)
        reg = icp_refine(source, target, np.eye(4), params, centre=np.zeros(3),
                         target_normals=normals)
        assert reg.accepted
        twists.append(step_to_twist(reg.correction, np.zeros(3)))
        sigmas.append(reg.sigma)
    spread = np.std(twists, axis=0)
    predicted = np.median(sigmas, axis=0)
    assert np.all(np.isfinite(predicted)) and predicted.max() / predicted.min() > 3
    np.testing.assert_array_less(spread, 1.3 * predicted)
    np.testing.assert_array_less(predicted, 1.3 * spread)

    # flat ground alone says nothing about x, y and yaw: those axes get inf
    xy = rng.uniform(-8, 8, (3000, 2))
    up = np.tile([0.0, 0.0, 1.0], (3000, 1))
    dz = rng.choice([-0.01, 0.01], 3000)
    dz -= dz.mean()  # plane residuals of RMS 1 cm about the fitted height
    flat = icp_sigma(np.c_[xy, dz], np.c_[xy, np.zeros(3000)], up, np.zeros(3))
    assert np.all(np.isinf(flat[[2, 3, 4]])) and np.all(np.isfinite(flat[[0, 1, 5]]))
    # z: s/√N (s² = Σr²/(N − 6)), up to the small coupling with roll and pitch
    assert flat[5] == pytest.approx(math.sqrt(float(dz @ dz) / 2994 / 3000), rel=0.01)


def test_sparse_sweep_warning_only_where_the_gain_takes_a_noisy_step_whole():
    noisy = {"x_m": 0.005, "y_m": 0.0045, "z_m": 0.001, "yaw_deg": 0.04}
    quiet = {"x_m": 0.002, "y_m": 0.0019, "z_m": 0.0008, "yaw_deg": 0.011}
    assert len(sparse_sweep_warnings(noisy, RegistrationParams())) == 1
    assert sparse_sweep_warnings(quiet, RegistrationParams()) == []
    assert sparse_sweep_warnings(noisy, RegistrationParams(icp_sigma_xy_m=0.03)) == []
    assert sparse_sweep_warnings(noisy, RegistrationParams(enabled=False)) == []
    assert sparse_sweep_warnings(None, RegistrationParams()) == []


@pytest.mark.parametrize("matcher", ["open3d", *MATCHERS])
def test_each_matcher_recovers_a_known_offset_on_a_real_scan_pair(sample_terrain, matcher):
    """Two consecutive sweeps of the small sample (map frame, 0.1 s apart, voxel means): the
    second is registered onto the first as odometry placed it (correction C0: the pair's own
    residual misalignment), and again after a known rigid offset of 12 cm and 1 deg of yaw
    about the sensor; every matcher recovers the offset (C1 = C0 · offset) to within
    2 cm at the sensor (and 0.3 deg)."""
    from trailmap.mapping.global_map import voxel_means

    params = RegistrationParams(matcher=matcher, min_constraint=0.0, voxel_size_m=0.2,
                                max_iterations=100)
    a, b = sample_terrain[20], sample_terrain[21]
    sensor = b.sensor_pose[:3, 3]
    about = np.eye(4)
    about[:3, 3] = sensor
    offset = about @ transform_from_rpy((0.1, -0.06, 0.03), 0.0, 0.0,
                                        math.radians(1.0)) @ invert(about)
    target = voxel_means(a.scan, params.voxel_size_m)
    source = voxel_means(b.scan, params.voxel_size_m)
    base = icp_refine(source, target, np.eye(4), params, centre=sensor)
    reg = icp_refine(apply(invert(offset), source), target, np.eye(4), params, centre=sensor)
    assert base.accepted and reg.accepted and reg.reason == "ok", reg.reason
    assert base.correction_translation_m < 0.15  # the pair's own misalignment: centimetres
    err = reg.correction @ invert(base.correction @ offset)
    assert np.linalg.norm(apply(err, sensor[None])[0] - sensor) < 0.02  # at the sensor
    assert rotation_deg(err) < 0.3
    assert reg.fitness > 0.8 and np.isfinite(reg.rmse)


def test_matcher_setting_is_validated(tmp_path):
    from trailmap.config import load_config
    from trailmap.errors import ConfigError

    cfg = tmp_path / "c.yaml"
    cfg.write_text("mapping:\n  registration:\n    matcher: kiss_icp\n")
    assert load_config(cfg).mapping.registration.matcher == "kiss_icp"
    assert RegistrationParams().matcher == "open3d"
    cfg.write_text("mapping:\n  registration:\n    matcher: ndt\n")
    with pytest.raises(ConfigError, match=r"mapping\.registration\.matcher"):
        load_config(cfg)
    cfg.write_text("mapping:\n  registration:\n    matcher_voxel_m: 0\n")
    with pytest.raises(ConfigError, match=r"matcher_voxel_m"):
        load_config(cfg)


@pytest.mark.parametrize(("matcher", "dist"), [("small_gicp_vgicp", "small_gicp"),
                                               ("kiss_icp", "kiss-icp")])
def test_a_missing_matcher_package_is_one_error_line(tmp_path, monkeypatch, matcher, dist):
    """Without the package (its import spec not found), choosing the matcher is one
    ``error:`` line naming the extra to install, exit 2, no traceback; the other matchers and
    the default still load."""
    import importlib.util

    from typer.testing import CliRunner

    from trailmap.cli import app
    from trailmap.mapping.matchers import MATCHER_PACKAGES, require

    module = MATCHER_PACKAGES[matcher][0]
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == module else real(name, *a))
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"mapping:\n  registration:\n    matcher: {matcher}\n")
    from .conftest import SAMPLES

    res = CliRunner().invoke(app, ["build-map", str(SAMPLES / "small" / "trail_small.mcap"),
                                   "--config", str(cfg),
                                   "--out", str(tmp_path / "out")])
    lines = res.output.strip().splitlines()
    assert res.exit_code == 2, res.output
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    assert f"needs the {dist} package" in lines[0]
    assert "trailmap[bench]" in lines[0] and "Traceback" not in res.output
    from trailmap.errors import ConfigError

    with pytest.raises(ConfigError, match=r"trailmap\[bench\]"):
        require(matcher)
    assert RegistrationParams().matcher == "open3d"
