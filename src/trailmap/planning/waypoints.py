"""Waypoints for CMU's FALCO local planner and the receding-horizon order they are sent in.

FALCO takes one waypoint at a time (``/way_point``, geometry_msgs/PointStamped in ``map``). The
solution path is cut into waypoints about ``spacing_m`` apart, denser where it bends; a follower
model drives the path and the next waypoint is sent while the current one is still
``send_ahead_m`` ahead of the robot (along the path), never only on arrival.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from trailmap.planning.follower import (
    FollowerResult,
    follow_path,
    resample_path,
    segment_offsets,
)
from trailmap.planning.params import FollowerParams, WaypointParams

__all__ = [
    "WaypointSchedule",
    "Waypoints",
    "plan_waypoints",
    "schedule_waypoints",
    "select_waypoints",
]


@dataclass(frozen=True)
class Waypoints:
    """Waypoints (K, 3) in the ``map`` frame (metres) after the start, the goal last; ``arc_m``
    (K,) is each one's arc length along the path it was cut from."""

    points: np.ndarray
    arc_m: np.ndarray
    path_length_m: float

    def __len__(self) -> int:
        return len(self.points)

    @property
    def spacing_m(self) -> np.ndarray:
        """Arc-length spacing (K,) from the previous waypoint (the first from the start)."""
        return np.diff(np.r_[0.0, self.arc_m])


@dataclass(frozen=True)
class WaypointSchedule:
    """The order and time each waypoint is sent to the local planner, receding horizon.

    ``send_times_s`` (K,) are seconds after the robot sets off; ``robot_positions`` (K, 3) and
    ``robot_arc_m`` (K,) where the robot is then; ``current_ahead_m`` (K,) how far along the path
    the waypoint being replaced still is at that moment (NaN for the first waypoint).
    ``total_time_s`` is the follower's estimated time for the whole path.
    """

    waypoints: Waypoints
    send_times_s: np.ndarray
    robot_positions: np.ndarray
    robot_arc_m: np.ndarray
    current_ahead_m: np.ndarray
    follower: FollowerResult
    total_time_s: float

    @property
    def points(self) -> np.ndarray:
        return self.waypoints.points


def _chord_deviation(pts: np.ndarray, i: int, cand: np.ndarray) -> np.ndarray:
    """Largest horizontal distance of pts[i..j] from the chord pts[i] -> pts[j], per j in cand."""
    j_max = int(cand[-1])
    mid = pts[i : j_max + 1, :2] - pts[i, :2]  # (w, 2)
    chord = pts[cand, :2] - pts[i, :2]  # (m, 2)
    _, ex, ey = segment_offsets(mid, chord)  # (m, w)
    d = np.hypot(ex, ey)
    upto = np.arange(i, j_max + 1)[None, :] <= cand[:, None]
    return np.where(upto, d, 0.0).max(axis=1)


def _corners(arc: np.ndarray, pts: np.ndarray, angle: float) -> np.ndarray:
    """Indices of resampled points where the path's heading turns by more than ``angle``."""
    d = np.diff(pts[:, :2], axis=0)
    keep = np.einsum("ij,ij->i", d, d) > 1e-18
    heading = np.arctan2(d[:, 1], d[:, 0])
    turn = np.zeros(len(arc))
    turn[1:-1] = np.abs(np.angle(np.exp(1j * np.diff(heading))))
    turn[1:-1][~(keep[1:] & keep[:-1])] = 0.0
    return np.flatnonzero(turn > angle)


def select_waypoints(path: np.ndarray, params: WaypointParams | None = None) -> Waypoints:
    """Cut ``path`` (K, 3, map frame) into waypoints for FALCO.

    Greedy along the path: from the last waypoint take the farthest point at most ``spacing_m``
    on whose chord stays within ``max_deviation_m`` of the path (so turns get denser waypoints),
    but at least ``min_spacing_m`` on, stopping short of a sharp corner (more than
    ``corner_angle_rad``) so that the corner gets a waypoint of its own; the goal comes last.
    """
    params = params or WaypointParams()
    arc, pts = resample_path(path, params.resample_m)
    length = float(arc[-1])
    if length <= 0.0:
        return Waypoints(pts[-1:].copy(), np.zeros(1), 0.0)
    corners = _corners(arc, pts, params.corner_angle_rad)
    chosen: list[int] = []
    i = 0
    last = len(arc) - 1
    while i < last:
        hi = int(np.searchsorted(arc, arc[i] + params.spacing_m + 1e-9, side="right")) - 1
        lo = int(np.searchsorted(arc, arc[i] + params.min_spacing_m - 1e-9, side="left"))
        hi = min(hi, last)
        if lo > hi:  # the rest of the path is shorter than the minimum spacing
            chosen.append(last)
            break
        cand = np.arange(lo, hi + 1)
        dev = _chord_deviation(pts, i, cand)
        ok = np.flatnonzero(dev <= params.max_deviation_m)
        j = int(cand[ok[-1]]) if len(ok) else lo
        # look ahead: a sharp corner just past j could not get its own waypoint (min spacing),
        # so stop short of it by the minimum spacing instead
        c = corners[(arc[corners] > arc[j] + 1e-9) & (arc[corners] < arc[j] + params.min_spacing_m)]
        if len(c) and j != last:
            back = int(np.searchsorted(arc, arc[c[0]] - params.min_spacing_m + 1e-9, side="right"))
            if back - 1 >= lo:
                j = back - 1
        chosen.append(j)
        i = j
    idx = np.asarray(chosen, dtype=np.intp)
    return Waypoints(pts[idx].copy(), arc[idx].copy(), length)


def schedule_waypoints(
    waypoints: Waypoints,
    follower: FollowerResult,
    params: WaypointParams | None = None,
) -> WaypointSchedule:
    """Send times of ``waypoints`` as the ``follower`` drives the same path (receding horizon).

    The first waypoint goes out when the robot sets off (t = 0); waypoint k + 1 goes out the
    moment waypoint k is ``send_ahead_m`` ahead of the robot along the path (at once if it
    already is nearer at t = 0), so the local planner always has a target ahead of the robot.
    """
    params = params or WaypointParams()
    arc = waypoints.arc_m
    k = len(arc)
    trigger = np.r_[0.0, arc[:-1] - params.send_ahead_m]
    send = np.where(trigger > 0.0, follower.time_at(np.maximum(trigger, 0.0)), 0.0)
    send = np.maximum.accumulate(send)
    robot_arc = np.where(trigger > 0.0, trigger, 0.0)
    robot_pos = np.atleast_2d(follower.position_at(send)).reshape(k, 3)
    ahead = np.full(k, math.nan)
    ahead[1:] = arc[:-1] - robot_arc[1:]
    return WaypointSchedule(
        waypoints=waypoints,
        send_times_s=send,
        robot_positions=robot_pos,
        robot_arc_m=robot_arc,
        current_ahead_m=ahead,
        follower=follower,
        total_time_s=follower.total_time_s,
    )


def plan_waypoints(
    path: np.ndarray,
    traversability: np.ndarray | None = None,
    waypoint_params: WaypointParams | None = None,
    follower_params: FollowerParams | None = None,
) -> WaypointSchedule:
    """Waypoints of ``path`` (K, 3) and their send schedule under the follower model.

    ``traversability`` (K,) at the path vertices slows the follower on poor ground; pass
    ``PlanResult.path`` and ``PlanResult.path_traversability``.
    """
    wp = select_waypoints(path, waypoint_params)
    follower = follow_path(path, traversability, follower_params)
    return schedule_waypoints(wp, follower, waypoint_params)
