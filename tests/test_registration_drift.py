"""On a short simulated recording with strong odometry drift, registration beats raw odometry
against the simulator's ground truth (trajectory APE and map surface error), and the
point-to-plane estimator's degeneracy projection keeps a flat-ground correction vertical."""

from __future__ import annotations

import numpy as np
import pytest

from trailmap.evaluation.trajectory import evaluate_trajectory, lowest_per_cell, surface_error
from trailmap.mapping.global_map import VoxelPoints
from trailmap.mapping.icp import constraint_eigen, icp_refine
from trailmap.mapping.params import RegistrationParams
from trailmap.mapping.registration import run_registration_stage, systematic_correction_warnings

# 40x today's random walks and a 6 deg/min heading bias, integrated along the path: after
# 5 s the odometry is ~0.2-0.3 m off (today's drift would be ~1 cm).
DRIFT = {"drift_scale": 40.0, "yaw_about": "path", "yaw_bias_deg_per_min": 6.0}


@pytest.fixture(scope="module")
def drifted(tmp_path_factory, tiny_world, robot):
    from trailmap.config import PipelineConfig
    from trailmap.pipeline import Pipeline
    from trailmap.sim.config import CameraConfig, OdometryConfig, SimConfig
    from trailmap.sim.record import Output, simulate
    from trailmap.sim.truth import load_ground_truth

    root = tmp_path_factory.mktemp("drifted")
    sim = SimConfig(odometry=OdometryConfig(**DRIFT),
                    camera=CameraConfig(width=64, height=36, rate_hz=1.0))
    log = root / "drift.mcap"
    simulate(tiny_world, sim, robot, "tiny", 7, 5.0, [Output(log, "mcap")])
    results = []
    with Pipeline(PipelineConfig()) as pipe:
        pipe.terrain(log, None, truth=False, on_result=results.append)
    t_bs = robot.extrinsics()["velodyne"]
    base = np.stack([r.sensor_pose for r in results]) @ np.linalg.inv(t_bs)
    return results, base, load_ground_truth(log)


def _evaluate(results, base, truth, params):
    regs = list(run_registration_stage(results, params))
    c = np.stack([r.correction for r in regs])
    stamps = np.array([r.stamp_ns for r in results])
    traj = evaluate_trajectory("x", stamps, c @ base, truth.trajectory)
    vox = VoxelPoints(0.1)  # the map of the registered sweeps (single scans, as build-map's
    for corr, res in zip(c, results, strict=True):  # camera frames are), its lowest points
        vox.add(res.scan @ corr[:3, :3].T + corr[:3, 3])
    return regs, traj, surface_error("x", lowest_per_cell(vox.means(), 0.2), truth.raster)


def test_drift_is_configurable(drifted):
    results, base, truth = drifted
    raw = evaluate_trajectory("odometry", np.array([r.stamp_ns for r in results]), base,
                              truth.trajectory)
    assert raw.ape_translation.max > 0.1  # the injected drift is there


@pytest.mark.parametrize("estimator", ["point_to_plane", "point_to_point", "gicp"])
def test_registration_beats_drifting_odometry(drifted, estimator):
    results, base, truth = drifted
    _, raw, raw_surface = _evaluate(results, base, truth, RegistrationParams(enabled=False))
    regs, reg, reg_surface = _evaluate(results, base, truth,
                                       RegistrationParams(estimator=estimator))
    ran = [r for r in regs if r.ran_icp]  # the keyframes (0.3 m / 10 deg apart)
    assert len(ran) >= 8 and sum(r.accepted for r in ran) > 0.8 * len(ran)
    assert reg.ape_translation.mean < raw.ape_translation.mean  # the direction (issue 17)
    assert reg_surface.median_m < raw_surface.median_m
    assert reg_surface.p95_m < raw_surface.p95_m


def test_the_terrain_cloud_as_source_follows_the_odometry(drifted):
    """Registering the terrain analyser's rolling cloud (which the map already holds, placed by
    the same drifting odometry) corrects much less of the drift than the sweep alone."""
    results, base, truth = drifted
    _, raw, _ = _evaluate(results, base, truth, RegistrationParams(enabled=False))
    _, scan, _ = _evaluate(results, base, truth, RegistrationParams())
    _, terrain, _ = _evaluate(results, base, truth, RegistrationParams(source="terrain"))
    assert scan.ape_translation.mean < 0.7 * raw.ape_translation.mean
    assert scan.ape_translation.mean < terrain.ape_translation.mean


def test_flat_ground_constrains_only_z_roll_pitch():
    rng = np.random.default_rng(3)
    ground = np.c_[rng.uniform(-10, 10, (6000, 2)), rng.normal(0, 0.005, 6000)]
    lt, vt, lr, vr = constraint_eigen(ground, np.tile([0.0, 0.0, 1.0], (6000, 1)),
                                      np.array([0.0, 0.0, 0.75]))
    assert lt[:2].max() < 1e-6 and lt[2] == pytest.approx(1.0)
    assert abs(vt[2, 2]) == pytest.approx(1.0)  # the constrained translation is z
    assert lr[0] < 1e-3 and abs(vr[2, 0]) == pytest.approx(1.0, abs=1e-3)  # yaw is free

    # odometry 0.3 m off along x and 5 cm in z over flat ground: only z is corrected
    offset = np.eye(4)
    offset[:3, 3] = [0.3, 0.0, 0.05]
    target = np.c_[rng.uniform(-10, 10, (6000, 2)), rng.normal(0, 0.005, 6000)]
    reg = icp_refine(ground + offset[:3, 3], target, np.eye(4), RegistrationParams(),
                     centre=np.array([0.0, 0.0, 0.75]))
    assert reg.accepted and reg.constrained == 3
    assert reg.correction[2, 3] == pytest.approx(-0.05, abs=0.01)
    assert abs(reg.correction[0, 3]) < 1e-3 and abs(reg.correction[1, 3]) < 1e-3  # not 0.3


def test_systematic_vertical_creep_warns_and_noise_does_not():
    from dataclasses import replace

    from trailmap.mapping.registration import Registration

    n = 300
    base = np.tile(np.eye(4), (n, 1, 1))
    base[:, 0, 3] = np.arange(n) * 0.1  # driving +x at 1 m/s
    rng = np.random.default_rng(0)

    def regs(z_steps: np.ndarray) -> list[Registration]:
        out = []
        z = np.cumsum(z_steps)
        for k in range(n):
            c = np.eye(4)
            c[2, 3] = z[k]
            r = Registration(k * 100_000_000, c, c, c, 1.0, 0.01, True, "ok",
                             centre=base[k, :3, 3] + [0, 0, 0.75])
            out.append(r)
        return out

    creep = regs(np.full(n, -0.0002) + rng.normal(0, 0.0002, n))  # -2 mm/s and noise
    lines = systematic_correction_warnings(creep, base)
    assert len(lines) == 1 and "down by 0.06" in lines[0] and "mm/s" in lines[0]
    noise = regs(rng.normal(0, 0.003, n))
    assert systematic_correction_warnings(noise, base) == []
    reused = [replace(r, reused=True) for r in creep]
    assert systematic_correction_warnings(reused, base) == []
