"""De-skewing LiDAR scans with the trajectory (per-point sensor poses)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trailmap.geometry import transform_from_rpy
from trailmap.terrain.deskew import deskew_scan, sensor_pose_at, transform_scan
from trailmap.types import Trajectory

WALL_X = 6.0  # wall plane x = 6 m in the map frame
YAW_RATE = 1.0  # rad/s
SPEED = 1.0  # m/s along map x
T0_NS = 1_700_000_000_000_000_000
T_BASE_SENSOR = transform_from_rpy([0.2, 0.0, 0.5], 0.0, 0.0, 0.0)


def turning_trajectory() -> Trajectory:
    """base_link in odom at 100 Hz: yaw = rate * t, x = speed * t, from t = -1 s to +1 s."""
    t = np.arange(-100, 101) * 0.01
    pos = np.column_stack([SPEED * t, np.zeros_like(t), np.full_like(t, 0.3)])
    quat = Rotation.from_euler("z", (YAW_RATE * t)[:, None]).as_quat()
    return Trajectory(T0_NS + np.round(t * 1e9).astype(np.int64), pos, quat)


def wall_scan(traj: Trajectory, t_start: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """One 0.1 s turn of a 16-laser spinning sensor seeing the wall; sensor-frame points."""
    n_az = 1800
    tau = t_start + np.arange(n_az) * (0.1 / n_az)  # one firing per azimuth step
    az = np.linspace(-np.pi, np.pi, n_az, endpoint=False)
    el = np.radians(np.linspace(-15, 15, 16))
    pts, times = [], []
    poses = traj.transforms_at(T0_NS + np.round(tau * 1e9).astype(np.int64)) @ T_BASE_SENSOR
    for i in range(n_az):
        d_s = np.column_stack([np.cos(el) * np.cos(az[i]), np.cos(el) * np.sin(az[i]), np.sin(el)])
        r, o = poses[i][:3, :3], poses[i][:3, 3]
        d_m = d_s @ r.T
        ok = d_m[:, 0] > 0.2
        lam = (WALL_X - o[0]) / d_m[ok, 0]
        lam = lam + rng.normal(0.0, 0.002, lam.shape)  # 2 mm range noise
        pts.append(d_s[ok] * lam[:, None])
        times.append(np.full(ok.sum(), tau[i]))
    return np.concatenate(pts), np.concatenate(times)


def test_deskew_turning_robot_against_flat_wall():
    rng = np.random.default_rng(0)
    traj = turning_trajectory()
    pts_s, tau = wall_scan(traj, 0.0, rng)  # stamp at the start of the turn
    assert len(pts_s) > 5000
    before = transform_scan(pts_s, T0_NS, traj, T_BASE_SENSOR)
    after = deskew_scan(pts_s, tau, T0_NS, traj, T_BASE_SENSOR)
    err_before = np.abs(before[:, 0] - WALL_X).mean()
    err_after = np.abs(after[:, 0] - WALL_X).mean()
    assert err_before > 0.1  # ~0.1 rad of yaw and 0.1 m of travel within one turn
    assert err_after < 0.005  # range noise level
    assert err_after < err_before / 20


def test_deskew_with_stamp_at_end_of_turn():
    # Velodyne drivers often stamp the end of the turn: times are negative then.
    rng = np.random.default_rng(1)
    traj = turning_trajectory()
    pts_s, tau = wall_scan(traj, -0.1, rng)
    after = deskew_scan(pts_s, tau, T0_NS, traj, T_BASE_SENSOR)
    before = transform_scan(pts_s, T0_NS, traj, T_BASE_SENSOR)
    assert np.abs(after[:, 0] - WALL_X).mean() < 0.005
    assert np.abs(before[:, 0] - WALL_X).mean() > 0.1


def test_deskew_zero_times_equals_plain_transform():
    traj = turning_trajectory()
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(500, 3)) * 5
    a = deskew_scan(pts, np.zeros(len(pts)), T0_NS + 12_345_678, traj, T_BASE_SENSOR)
    b = transform_scan(pts, T0_NS + 12_345_678, traj, T_BASE_SENSOR)
    assert np.allclose(a, b, atol=1e-9)
    pose = sensor_pose_at(traj, T0_NS, T_BASE_SENSOR)
    assert np.allclose(pose[:3, 3], [0.2, 0.0, 0.8])  # base (0, 0, 0.3) + mount (0.2, 0, 0.5)


def test_deskew_input_checks_and_edge_cases():
    traj = turning_trajectory()
    with pytest.raises(ValueError):
        deskew_scan(np.zeros((3, 3)), np.zeros(2), T0_NS, traj, T_BASE_SENSOR)
    assert deskew_scan(np.empty((0, 3)), np.empty(0), T0_NS, traj, T_BASE_SENSOR).shape == (0, 3)
    # Non-finite times fall back to the scan stamp.
    p = np.array([[1.0, 2.0, 3.0]])
    a = deskew_scan(p, np.array([np.nan]), T0_NS, traj, T_BASE_SENSOR)
    assert np.allclose(a, transform_scan(p, T0_NS, traj, T_BASE_SENSOR))


def test_deskew_interpolates_the_poses_as_the_trajectory_does():
    """The vectorised slerp of deskew gives Trajectory.transforms_at's poses (to rounding):
    between key poses, at them, beyond the span (clamped), across a quaternion sign flip and
    for a one-pose trajectory."""
    from trailmap.terrain.deskew import _slerp_transforms

    rng = np.random.default_rng(3)
    n = 40
    stamps = np.cumsum(rng.integers(10_000_000, 60_000_000, n)).astype(np.int64)
    quats = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.3, (n, 3)), axis=0)).as_quat()
    quats[::3] *= -1  # the same rotations, the other sign
    traj = Trajectory(stamps, np.cumsum(rng.normal(0, 0.1, (n, 3)), axis=0), quats,
                      "odom", "base_link")
    query = np.sort(np.r_[rng.integers(stamps[0] - 10**8, stamps[-1] + 10**8, 3000), stamps])
    np.testing.assert_allclose(_slerp_transforms(traj, query), traj.transforms_at(query),
                               atol=1e-12)
    one = Trajectory(stamps[:1], traj.positions[:1], quats[:1], "odom", "base_link")
    np.testing.assert_allclose(_slerp_transforms(one, query[:5]), one.transforms_at(query[:5]),
                               atol=1e-12)


def test_deskew_of_per_laser_times_stays_within_its_pose_budget():
    """Decoded HDL-32E packets give every point its own time (52k a turn): the poses are
    interpolated on a grid of at most ``max_poses`` times, and each point lands within the
    motion of half a grid step of its exact pose; a scan with fewer distinct times (a
    PointCloud2 driver's firing columns) is de-skewed exactly as before."""
    rng = np.random.default_rng(3)
    traj = turning_trajectory()
    n = 52_000
    t = np.sort(rng.uniform(-0.05, 0.05, n))  # every point at its own time
    r = rng.uniform(1.0, 100.0, n)
    az, el = rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.5, 0.2, n)
    pts = np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az),
                           r * np.sin(el)])
    exact = deskew_scan(pts, t, T0_NS, traj, T_BASE_SENSOR, max_poses=10 * n)
    grid = deskew_scan(pts, t, T0_NS, traj, T_BASE_SENSOR)
    step_s = 25e-6  # 0.1 s over 4096 poses, in whole microseconds
    bound = (SPEED + YAW_RATE * (r + 1.0)) * step_s / 2 + 1e-9
    err = np.linalg.norm(grid - exact, axis=1)
    assert (err <= bound).all(), (err / bound).max()
    assert err.max() > 0  # the grid is coarser than the points' times
    # few distinct times: the same numbers as with no budget at all
    cols = np.round(t / 44e-6) * 44e-6  # 2273 firing columns
    np.testing.assert_array_equal(
        deskew_scan(pts, cols, T0_NS, traj, T_BASE_SENSOR),
        deskew_scan(pts, cols, T0_NS, traj, T_BASE_SENSOR, max_poses=10 * n))
