"""Waypoint selection for FALCO, the Husky follower model and the receding-horizon schedule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from trailmap.planning.follower import follow_path, resample_path
from trailmap.planning.params import FollowerParams, PlannerParams, WaypointParams
from trailmap.planning.rrt_star import plan_path
from trailmap.planning.waypoints import plan_waypoints, schedule_waypoints, select_waypoints


def polyline(*xy):
    p = np.asarray(xy, dtype=float)
    return np.c_[p, np.zeros(len(p))]


def chord_deviation(path, wps):
    """Largest horizontal distance of the densely resampled path from the waypoint polyline."""
    arc, pts = resample_path(path, 0.05)
    chain = np.vstack([path[:1], wps.points])
    worst = 0.0
    arcs = np.r_[0.0, wps.arc_m]
    for a, b, s0, s1 in zip(chain[:-1], chain[1:], arcs[:-1], arcs[1:], strict=True):
        sel = pts[(arc >= s0 - 1e-9) & (arc <= s1 + 1e-9), :2]
        d = b[:2] - a[:2]
        t = np.clip(((sel - a[:2]) @ d) / max(d @ d, 1e-12), 0, 1)
        worst = max(worst, float(np.linalg.norm(sel - a[:2] - t[:, None] * d, axis=1).max()))
    return worst


def test_straight_path_waypoints_evenly_spaced():
    path = polyline((0, 0), (10, 0), (25, 0), (41, 0))
    wp = select_waypoints(path, WaypointParams(spacing_m=4.0))
    sp = wp.spacing_m
    np.testing.assert_allclose(sp[:-1], 4.0, atol=0.11)
    assert 0 < sp[-1] <= 4.0 + 1e-9
    np.testing.assert_allclose(wp.points[-1], path[-1])
    assert wp.arc_m[-1] == pytest.approx(41.0)


def test_waypoints_denser_in_turns_and_follow_the_path():
    # a zig-zag: straight legs with two sharp turns
    path = polyline((0, 0), (21, 0), (21, 13), (41, 13))
    params = WaypointParams(spacing_m=4.0, min_spacing_m=1.5, max_deviation_m=0.3)
    wp = select_waypoints(path, params)
    sp = wp.spacing_m
    assert np.all(sp[:-1] >= params.min_spacing_m - 1e-9)
    assert np.all(sp <= params.spacing_m + 1e-9)
    # a waypoint sits on each corner (within the deviation), spacing shrinks around it
    for corner in ((21, 0), (21, 13)):
        d = np.linalg.norm(wp.points[:, :2] - corner, axis=1)
        assert d.min() <= params.max_deviation_m * 1.5
    straight = select_waypoints(polyline((0, 0), (54, 0)), params)
    assert len(wp) > len(straight)
    assert chord_deviation(path, wp) <= params.max_deviation_m + 0.06


def test_follower_time_at_least_length_over_top_speed():
    path = polyline((0, 0), (30, 0), (30, 20), (5, 25))
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
    f = follow_path(path, None, FollowerParams())
    assert f.length_m == pytest.approx(length)
    assert f.total_time_s >= length / 1.0
    assert np.all(f.speeds_mps <= 1.0 + 1e-9)
    assert f.speeds_mps[0] == 0.0 and f.speeds_mps[-1] == 0.0
    assert np.all(np.diff(f.times_s) > 0)
    # yaw rate never exceeds the limit by more than the discretisation allows
    yaw_rate = np.abs(np.diff(f.yaw_rad)) / np.diff(f.times_s)
    assert np.percentile(yaw_rate, 99) <= 1.0 * 1.5


def test_follower_slower_on_low_traversability_and_in_turns():
    straight = polyline((0, 0), (40, 0))
    good = follow_path(straight, np.array([1.0, 1.0]))
    poor = follow_path(straight, np.array([0.2, 0.2]))
    assert poor.total_time_s > 1.5 * good.total_time_s
    assert poor.speeds_mps.max() == pytest.approx(1.0 * (0.5 + 0.5 * 0.2), rel=1e-6)
    bent = follow_path(polyline((0, 0), (20, 0), (20, 20)), None)
    # same length (40 m), but the corner costs time
    assert bent.total_time_s > good.total_time_s + 0.5
    turned = follow_path(straight, None, FollowerParams(initial_yaw_rad=math.pi / 2))
    assert turned.total_time_s == pytest.approx(good.total_time_s + (math.pi / 2) / 1.0, rel=1e-6)


def test_receding_horizon_next_sent_while_current_still_ahead():
    path = polyline((0, 0), (20, 0), (20, 12), (60, 12))
    wparams = WaypointParams(send_ahead_m=4.0)
    sched = plan_waypoints(path, None, wparams)
    wp, f = sched.waypoints, sched.follower
    send = sched.send_times_s
    assert send[0] == 0.0
    assert np.all(np.diff(send) >= 0)
    later = np.flatnonzero(send > 0)
    assert len(later) >= len(wp) - 2
    for k in later:
        # the waypoint being replaced is still 3-5 m ahead of the robot along the path ...
        assert 3.0 <= sched.current_ahead_m[k] <= 5.0
        # ... the robot really is there at that time, short of the current waypoint
        np.testing.assert_allclose(sched.robot_positions[k], f.position_at(send[k]), atol=1e-9)
        assert np.linalg.norm(wp.points[k - 1] - sched.robot_positions[k]) > 2.0
        assert send[k] < f.time_at(wp.arc_m[k - 1])
    # every waypoint goes out before the robot reaches it (never only on arrival)
    assert np.all(send < f.time_at(wp.arc_m))
    assert sched.total_time_s == pytest.approx(f.total_time_s)


def test_schedule_send_ahead_is_configurable():
    path = polyline((0, 0), (60, 0))
    wp = select_waypoints(path)
    f = follow_path(path)
    near = schedule_waypoints(wp, f, WaypointParams(send_ahead_m=3.0))
    far = schedule_waypoints(wp, f, WaypointParams(send_ahead_m=5.0))
    assert np.all(near.send_times_s[2:] > far.send_times_s[2:])
    np.testing.assert_allclose(near.current_ahead_m[2:], 3.0, atol=1e-9)
    np.testing.assert_allclose(far.current_ahead_m[2:], 5.0, atol=1e-9)


def test_waypoints_from_a_real_plan():
    xs = np.arange(0, 40, 0.2)
    ys = np.arange(-6, 6, 0.2)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.c_[gx.ravel(), gy.ravel(), 0.01 * gx.ravel()]
    t = np.where(np.abs(pts[:, 1]) < 1.0, 1.0, 0.5)
    plan = plan_path(
        pts, t, (1, 0), (38, 0), PlannerParams(max_iterations=2000, time_budget_s=None)
    )
    sched = plan_waypoints(plan.path, plan.path_traversability)
    assert len(sched.points) >= 8
    np.testing.assert_allclose(sched.points[-1], plan.path[-1])
    assert sched.total_time_s >= plan.path_length_m / 1.0


def test_waypoint_params_validation():
    with pytest.raises(ValueError, match="min_spacing_m"):
        WaypointParams(spacing_m=2.0, min_spacing_m=3.0)
    with pytest.raises(ValueError):
        WaypointParams(send_ahead_m=0.0)
    with pytest.raises(ValueError):
        FollowerParams(max_speed_mps=-1.0)
