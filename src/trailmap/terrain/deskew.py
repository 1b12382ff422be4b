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


def _slerp_transforms(trajectory: Trajectory, stamps_ns: np.ndarray) -> np.ndarray:
    """(N, 4, 4) map <- base_link at ``stamps_ns`` (clamped to the span): positions linear and
    rotations slerped between the key poses around each stamp, as
    :meth:`Trajectory.transforms_at` interpolates them (the same poses to rounding), in numpy
    throughout: a scan's ~1800 firing times cost a few hundred microseconds, not milliseconds."""
    keys = trajectory.stamps_ns
    s = np.clip(np.asarray(stamps_ns, dtype=np.int64), keys[0], keys[-1])
    out = np.zeros((len(s), 4, 4))
    out[:, 3, 3] = 1.0
    if len(trajectory) == 1:
        out[:] = trajectory.transforms_at(s[:1])[0]
        return out
    i = np.clip(np.searchsorted(keys, s, "right") - 1, 0, len(keys) - 2)
    span = (keys[i + 1] - keys[i]).astype(np.float64)
    f = np.divide((s - keys[i]).astype(np.float64), span, out=np.zeros(len(s)), where=span > 0)
    p0, p1 = trajectory.positions[i], trajectory.positions[i + 1]
    out[:, :3, 3] = p0 + f[:, None] * (p1 - p0)
    q0 = trajectory.quaternions[i]  # x, y, z, w
    q1 = trajectory.quaternions[i + 1]
    dot = np.einsum("ij,ij->i", q0, q1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)  # the shorter arc
    theta = np.arccos(np.clip(np.abs(dot), 0.0, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-9  # (almost) no rotation between the keys: linear, renormalised
    safe = np.where(near, 1.0, sin_t)
    w0 = np.where(near, 1.0 - f, np.sin((1.0 - f) * theta) / safe)
    w1 = np.where(near, f, np.sin(f * theta) / safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    out[:, 0, 0] = 1 - 2 * (y * y + z * z)
    out[:, 0, 1] = 2 * (x * y - z * w)
    out[:, 0, 2] = 2 * (x * z + y * w)
    out[:, 1, 0] = 2 * (x * y + z * w)
    out[:, 1, 1] = 1 - 2 * (x * x + z * z)
    out[:, 1, 2] = 2 * (y * z - x * w)
    out[:, 2, 0] = 2 * (x * z - y * w)
    out[:, 2, 1] = 2 * (y * z + x * w)
    out[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return out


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
    max_poses: int = 4096,
) -> np.ndarray:
    """Points (N, 3) sensor frame -> map frame, each with the sensor pose at its own time.

    ``time_s``: per-point time (s) relative to ``stamp_ns`` (may be negative). Times are
    rounded to ``time_resolution_s`` and the pose is interpolated once per distinct time
    (a firing column of a PointCloud2 driver shares one time), then applied to all its points.
    Where that gives more than ``max_poses`` distinct times (decoded HDL-32E packets: every
    laser fires at its own time, 1.152 us apart), the times are rounded to the finest step of
    whole microseconds that keeps a scan within ``max_poses`` poses: 25 us for a 0.1 s turn,
    so each point takes the pose of a time at most 12.5 us from its own (1.25 mm at 100 m while
    turning at 1 rad/s). Non-finite times use the scan stamp. Poses outside the trajectory span are
    clamped to its ends.
    """
    pts = np.asarray(points_sensor, dtype=np.float64).reshape(-1, 3)
    tt = np.asarray(time_s, dtype=np.float64).reshape(-1)
    if len(tt) != len(pts):
        raise ValueError(f"time has {len(tt)} entries for {len(pts)} points")
    if len(pts) == 0:
        return np.empty((0, 3))
    tt = np.where(np.isfinite(tt), tt, 0.0)
    from trailmap.kernels import transform_rows, unique_inverse

    def rounded(res_ns: int) -> np.ndarray:  # the point times (ns) on a grid of res_ns
        return int(stamp_ns) + np.round(tt * (1e9 / res_ns)).astype(np.int64) * res_ns

    res_ns = max(int(round(time_resolution_s * 1e9)), 1)
    stamps = rounded(res_ns)
    uniq, inv = unique_inverse(stamps)  # a firing's points share one time
    if len(uniq) > max_poses:
        span_ns = int(stamps.max() - stamps.min())
        stamps = rounded(max(res_ns, -(-span_ns // max(max_poses - 1, 1) // 1000) * 1000))
        uniq, inv = unique_inverse(stamps)
    poses = _slerp_transforms(trajectory, uniq) @ np.asarray(T_base_sensor, dtype=np.float64)
    # R p + t per point from the per-time entries, one compiled pass (no (N, 3, 3) gather)
    m = poses[:, :3, :].reshape(len(uniq), 12).T.copy()  # (12, U): R row-major, t
    out = transform_rows(m, inv, np.ascontiguousarray(pts))
    return out
