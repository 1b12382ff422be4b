"""The simulator's odometry drift is configurable: scale, heading bias, and how heading error
moves the position; the built-in model is unchanged."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trailmap.sim.config import DriveConfig, OdometryConfig
from trailmap.sim.drive import plan_drive


def _drive(tiny_world, robot, **odom):
    rng = np.random.default_rng(5)
    return plan_drive(tiny_world, "tiny", robot, DriveConfig(), OdometryConfig(**odom), 20.0,
                      rng, 0)


def _errors(drive):
    stamps = drive.truth.stamps_ns[::40]
    odom = drive.odometry(stamps)
    true = drive.truth.transforms_at(stamps)
    pos = np.linalg.norm(odom.positions - true[:, :3, 3], axis=1)
    yaw = (Rotation.from_quat(odom.quaternions) * Rotation.from_matrix(true[:, :3, :3]).inv())
    return pos, np.degrees(yaw.magnitude())


def test_scale_multiplies_the_random_walks(tiny_world, robot):
    base, x5 = _drive(tiny_world, robot), _drive(tiny_world, robot, drift_scale=5.0)
    np.testing.assert_allclose(x5.drift.positions, 5 * base.drift.positions, atol=1e-12)
    none = _drive(tiny_world, robot, drift_scale=0.0)
    assert np.abs(none.drift.positions).max() == 0.0
    pos, yaw = _errors(none)
    assert pos.max() < 1e-9 and yaw.max() < 1e-9


def test_heading_bias_integrated_along_the_path(tiny_world, robot):
    d = _drive(tiny_world, robot, drift_scale=0.0, yaw_bias_deg_per_min=6.0, yaw_about="path")
    pos, yaw = _errors(d)
    t = (d.truth.stamps_ns[::40] - d.truth.stamps_ns[0]) * 1e-9
    np.testing.assert_allclose(yaw, 0.1 * t, atol=1e-6)  # 6 deg/min
    # a heading error integrated along ~1 m/s of travel: ~ v * bias * t^2 / 2, from zero
    assert pos[0] == 0.0
    expected = np.radians(0.1) * t[-1] ** 2 / 2 * (d.path.s[-1] / d.duration_s)
    assert pos[-1] == pytest.approx(expected, rel=0.5)
    # the same bias about the world origin moves the robot by angle x distance from origin
    o = _drive(tiny_world, robot, drift_scale=0.0, yaw_bias_deg_per_min=6.0)
    pos_o, _ = _errors(o)
    r = np.linalg.norm(o.truth.transforms_at(o.truth.stamps_ns[::40])[:, :2, 3], axis=1)
    np.testing.assert_allclose(pos_o, 2 * r * np.sin(np.radians(0.1 * t) / 2), atol=1e-6)


def test_out_and_back_drives_past_the_route_and_returns(tiny_world, robot):
    plain = plan_drive(tiny_world, "tiny", robot, DriveConfig(), OdometryConfig(), 1000.0,
                       np.random.default_rng(1), 0)
    route_s = plain.duration_s  # capped at the route's end
    assert route_s < 1000.0
    cfg = DriveConfig(out_and_back=True, turn_rate=0.5)
    long = plan_drive(tiny_world, "tiny", robot, cfg, OdometryConfig(), 2.5 * route_s,
                      np.random.default_rng(1), 0)
    truth = long.truth
    t = (truth.stamps_ns - truth.stamps_ns[0]) / 1e9
    assert long.duration_s == pytest.approx(2.5 * route_s)
    assert t[-1] == pytest.approx(2.5 * route_s, abs=0.02)
    dt = np.diff(t)
    speed = np.linalg.norm(np.diff(truth.positions[:, :2], axis=0), axis=1) / dt
    assert speed.max() <= cfg.speed + 0.1  # no jump: it slows, stops, turns and goes back
    yaw = np.unwrap(Rotation.from_quat(truth.quaternions).as_euler("ZYX")[:, 0])
    assert (np.abs(np.diff(yaw)) / dt).max() <= 2.0
    # the first stop: the route's end, turned in place by pi at turn_rate
    still = np.flatnonzero(speed < 1e-6)
    first = still[: np.argmax(np.diff(still) > 1)] if (np.diff(still) > 1).any() else still
    turn_s = np.pi / cfg.turn_rate
    assert t[first[-1]] - t[first[0]] == pytest.approx(turn_s, abs=0.05)
    assert yaw[first[-1]] - yaw[first[0]] == pytest.approx(np.pi, abs=0.02)
    end = truth.positions[first[0], :2]
    assert np.linalg.norm(end - plain.truth.positions[-1, :2]) < 0.05
    # then back along the route: at the start again after another route's time
    back = int(np.searchsorted(t, 2 * t[first[0]] + turn_s))
    assert np.linalg.norm(truth.positions[back, :2] - truth.positions[0, :2]) < 0.05
