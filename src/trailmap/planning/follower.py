"""A kinematic follower model of the Clearpath Husky A200 driving a planned path.

The robot drives along the path (map frame, metres) with a speed profile: at most the top speed
(1.0 m/s), scaled down on low traversability, limited by the turn rate over the local curvature
(a polyline corner's heading change spread over ``turn_smoothing_m``), and by the acceleration
limit from rest at the start and to a stop at the goal. It gives the plan's estimated time and
where the robot is at any time, which the receding-horizon waypoint schedule needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from trailmap.geometry import resample_path
from trailmap.planning.params import FollowerParams

__all__ = ["FollowerResult", "arc_lengths", "follow_path", "resample_path", "segment_offsets"]


@dataclass(frozen=True)
class FollowerResult:
    """The robot's progress along the path: arc length (m), time (s), position (map frame, m),
    speed (m/s) and heading (rad, REP-103 yaw) at each integration step, (M,) / (M, 3)."""

    arc_m: np.ndarray
    times_s: np.ndarray
    positions: np.ndarray
    speeds_mps: np.ndarray
    yaw_rad: np.ndarray
    total_time_s: float
    length_m: float

    def time_at(self, arc_m) -> np.ndarray:
        """Time (s) at which the robot passes arc length ``arc_m`` (m), clamped to the path."""
        return np.interp(arc_m, self.arc_m, self.times_s)

    def position_at(self, t_s) -> np.ndarray:
        """Robot position(s) (map frame, m) at time(s) ``t_s``; shape (3,) or (n, 3)."""
        t = np.asarray(t_s, dtype=np.float64)
        pos = np.stack([np.interp(t, self.times_s, self.positions[:, i]) for i in range(3)], -1)
        return pos


def arc_lengths(path: np.ndarray) -> np.ndarray:
    """Arc length (m) at each vertex of the polyline ``path`` (K, 3): (K,), 0 at the first."""
    p = np.asarray(path, dtype=np.float64)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1) if len(p) > 1 else np.zeros(0)
    return np.r_[0.0, np.cumsum(seg)]


def segment_offsets(
    points_xy: np.ndarray, segments_xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Horizontal projection of points onto segments that all start at the origin.

    ``points_xy`` (w, 2) and ``segments_xy`` (m, 2) (each segment from (0, 0) to its row) are
    relative to the common start (m). Returns ``t`` (m, w), where along each segment (0..1,
    clamped) each point projects, and ``ex``, ``ey`` (m, w), the point minus its projection (m).
    """
    len2 = np.maximum(np.einsum("ij,ij->i", segments_xy, segments_xy), 1e-12)
    t = np.clip((segments_xy @ points_xy.T) / len2[:, None], 0.0, 1.0)
    ex = points_xy[None, :, 0] - t * segments_xy[:, 0:1]
    ey = points_xy[None, :, 1] - t * segments_xy[:, 1:2]
    return t, ex, ey


def follow_path(
    path: np.ndarray,
    traversability: np.ndarray | None = None,
    params: FollowerParams | None = None,
) -> FollowerResult:
    """Drive ``path`` (K, 3) with the Husky model; ``traversability`` (K,) at the path vertices
    (None: T = 1 throughout). Starts and ends at rest."""
    params = params or FollowerParams()
    p = np.asarray(path, dtype=np.float64)
    if traversability is None:
        t_v = np.ones(len(p))
    else:
        t_v = np.clip(np.asarray(traversability, dtype=np.float64), 0.0, 1.0)
        if t_v.shape != (len(p),):
            raise ValueError("traversability must have one value per path vertex")
    s_v = arc_lengths(p)
    arc, pts = resample_path(p, params.ds_m)
    if len(arc) < 2:
        zero = np.zeros(1)
        return FollowerResult(zero, zero, pts, zero, zero, 0.0, 0.0)
    t_along = np.interp(arc, s_v, t_v)
    ds = np.diff(arc)
    d = np.diff(pts[:, :2], axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))  # per interval
    yaw = np.r_[heading, heading[-1]]
    # turning demand: |heading change| per metre, spread over turn_smoothing_m
    dpsi = np.zeros(len(arc))
    dpsi[1:-1] = np.abs(np.diff(heading))
    n_w = max(1, round(params.turn_smoothing_m / params.ds_m))
    kernel = np.ones(n_w) / (n_w * params.ds_m)
    kappa = np.convolve(dpsi, kernel, mode="same")
    v_t = params.max_speed_mps * (
        params.low_t_speed_factor + (1.0 - params.low_t_speed_factor) * t_along
    )
    with np.errstate(divide="ignore"):
        v_turn = np.where(kappa > 1e-9, params.max_yaw_rate_rps / kappa, np.inf)
    v_lim = np.minimum(v_t, v_turn)
    v = v_lim.copy()
    v[0] = 0.0
    v[-1] = 0.0
    a2 = 2.0 * params.max_accel_mps2
    vl = v.tolist()
    dsl = ds.tolist()
    for i in range(len(vl) - 1):  # accelerate from rest
        vl[i + 1] = min(vl[i + 1], math.sqrt(vl[i] * vl[i] + a2 * dsl[i]))
    for i in range(len(vl) - 1, 0, -1):  # brake to a stop
        vl[i - 1] = min(vl[i - 1], math.sqrt(vl[i] * vl[i] + a2 * dsl[i - 1]))
    v = np.asarray(vl)
    v_mean = 0.5 * (v[:-1] + v[1:])
    dt = ds / np.maximum(v_mean, 1e-6)
    t0 = 0.0
    if params.initial_yaw_rad is not None:
        turn = abs(math.remainder(heading[0] - params.initial_yaw_rad, 2.0 * math.pi))
        t0 = turn / params.max_yaw_rate_rps
    times = t0 + np.r_[0.0, np.cumsum(dt)]
    if t0 > 0:  # turning on the spot before driving off
        arc = np.r_[0.0, arc]
        times = np.r_[0.0, times]
        pts = np.vstack([pts[:1], pts])
        v = np.r_[0.0, v]
        yaw = np.r_[params.initial_yaw_rad, yaw]
    return FollowerResult(
        arc_m=arc,
        times_s=times,
        positions=pts,
        speeds_mps=v,
        yaw_rad=yaw,
        total_time_s=float(times[-1]),
        length_m=float(arc[-1]),
    )
