"""Motion compensation (de-skewing) of LiDAR scans into the map frame.

A spinning LiDAR takes ~0.1 s per turn; while the robot moves, each point is measured from a
different sensor pose. :func:`deskew_scan` transforms every point with the sensor pose
interpolated at its own time (the registered, de-skewed scan CMU's terrain analysis expects);
:func:`transform_scan` uses the single pose at the scan stamp (no motion compensation).

Frames: points in the sensor frame (e.g. ``velodyne``), ``trajectory`` = base_link in the
map/odom frame, ``T_base_sensor`` = base_link <- sensor; output in the trajectory's frame.
"""

from __future__ import annotations

import numpy as np

from trailmap.geometry import apply
from trailmap.types import Trajectory


def sensor_poses_at(trajectory: Trajectory, stamps_ns, T_base_sensor: np.ndarray) -> np.ndarray:
    """(N, 4, 4) map <- sensor transforms at ``stamps_ns`` (clamped to the trajectory span)."""
    return trajectory.transforms_at(np.asarray(stamps_ns, dtype=np.int64)) @ np.asarray(
        T_base_sensor, dtype=np.float64
    )


def sensor_pose_at(trajectory: Trajectory, stamp_ns: int, T_base_sensor: np.ndarray) -> np.ndarray:
    """4x4 map <- sensor transform at ``stamp_ns``."""
    return sensor_poses_at(trajectory, [int(stamp_ns)], T_base_sensor)[0]


def transform_scan(
    points_sensor: np.ndarray, stamp_ns: int, trajectory: Trajectory, T_base_sensor: np.ndarray
) -> np.ndarray:
    """Points (N, 3) sensor frame -> map frame with the one sensor pose at ``stamp_ns``."""
    pts = np.asarray(points_sensor, dtype=np.float64).reshape(-1, 3)
    return apply(sensor_pose_at(trajectory, stamp_ns, T_base_sensor), pts)


def deskew_scan(
    points_sensor: np.ndarray,
    time_s: np.ndarray,
    stamp_ns: int,
    trajectory: Trajectory,
    T_base_sensor: np.ndarray,
    time_resolution_s: float = 1e-6,
) -> np.ndarray:
    """Points (N, 3) sensor frame -> map frame, each with the sensor pose at its own time.

    ``time_s``: per-point time (s) relative to ``stamp_ns`` (may be negative). Times are
    rounded to ``time_resolution_s`` and the pose is interpolated once per distinct time
    (a Velodyne firing shares one time), then applied to all its points. Non-finite times use
    the scan stamp. Poses outside the trajectory span are clamped to its ends.
    """
    pts = np.asarray(points_sensor, dtype=np.float64).reshape(-1, 3)
    tt = np.asarray(time_s, dtype=np.float64).reshape(-1)
    if len(tt) != len(pts):
        raise ValueError(f"time has {len(tt)} entries for {len(pts)} points")
    if len(pts) == 0:
        return np.empty((0, 3))
    tt = np.where(np.isfinite(tt), tt, 0.0)
    res_ns = max(int(round(time_resolution_s * 1e9)), 1)
    stamps = int(stamp_ns) + np.round(tt * (1e9 / res_ns)).astype(np.int64) * res_ns
    uniq, inv = np.unique(stamps, return_inverse=True)
    poses = sensor_poses_at(trajectory, uniq, T_base_sensor)
    inv = inv.reshape(-1)
    # R p + t per point, one output axis at a time from the per-time entries (no (N, 3, 3)
    # gather of rotations): row i = R[i, 0] x + R[i, 1] y + R[i, 2] z + t[i].
    m = poses[:, :3, :].reshape(len(uniq), 12).T.copy()  # (12, U): R row-major, t
    p = pts.T
    out = np.empty((len(pts), 3))
    for i in range(3):
        o = m[4 * i].take(inv)
        o *= p[0]
        for j in (1, 2):
            term = m[4 * i + j].take(inv)
            term *= p[j]
            o += term
        o += m[4 * i + 3].take(inv)
        out[:, i] = o
    return out
