"""The simulated robot's drive along a route: true trajectory and LIO-SAM-style odometry.

The robot follows the route's centre line with a small lateral wander, detours off the trail
around impassable hazards, slows in tight turns and takes roll, pitch and height from the
terrain under its wheels. Poses are base_link (on the ground under the robot's centre) in the
world frame; the odometry frame starts aligned with the world frame and drifts slowly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from trailmap.robot import RobotProfile
from trailmap.sim.config import DriveConfig, OdometryConfig
from trailmap.sim.trails import TRAIL_SPACING, Polyline, resample
from trailmap.sim.world import World
from trailmap.types import Trajectory

POSE_RATE_HZ = 200.0  # sampling of the true trajectory (sensors interpolate between samples)


@dataclass(frozen=True)
class Drive:
    """A simulated drive: the true trajectory, the driven path and its odometry drift."""

    route: str
    truth: Trajectory  # base_link in world, POSE_RATE_HZ samples
    path: Polyline  # the driven path (x, y), m
    duration_s: float
    drift: Trajectory  # odom <- world correction at the same stamps

    def odometry(self, stamps_ns: np.ndarray) -> Trajectory:
        """Odometry poses (base_link in odom, with drift) at ``stamps_ns``."""
        true = self.truth.transforms_at(stamps_ns)
        drift = self.drift.transforms_at(stamps_ns)
        t = drift @ true
        return Trajectory(
            stamps_ns=np.asarray(stamps_ns, np.int64),
            positions=t[:, :3, 3],
            quaternions=Rotation.from_matrix(t[:, :3, :3]).as_quat(),
            frame_id="odom",
            child_frame_id="base_link",
        )


def _smoothstep_bump(x: np.ndarray, plateau: float, ramp: float) -> np.ndarray:
    """1 on |x| <= plateau, cosine ramp to 0 at plateau + ramp."""
    a = np.clip((np.abs(x) - plateau) / ramp, 0.0, 1.0)
    return 0.5 + 0.5 * np.cos(np.pi * a)


def _hazards_on_route(world: World, route: Polyline) -> list[tuple[float, float, float]]:
    """(route arc length, bounding radius, detour side) of impassable objects near the route."""
    out = []
    for obj in world.objects:
        if obj.traversable:
            continue
        d = np.hypot(route.xy[:, 0] - obj.x, route.xy[:, 1] - obj.y)
        k = int(np.argmin(d))
        if d[k] > obj.radius + 0.6:
            continue
        # go round on the side with more free room within 5 m
        n = route.normal[k]
        others = [
            o
            for o in world.objects
            if o is not obj and not o.traversable and np.hypot(o.x - obj.x, o.y - obj.y) < 6.0
        ]
        left = sum(1 for o in others if (o.x - obj.x) * n[0] + (o.y - obj.y) * n[1] > 0)
        right = len(others) - left
        side = 1.0 if left <= right else -1.0
        out.append((float(route.s[k]), obj.radius, side))
    return out


def plan_drive(
    world: World,
    route_name: str,
    robot: RobotProfile,
    cfg: DriveConfig,
    odom: OdometryConfig,
    duration_s: float | None,
    rng: np.random.Generator,
    start_ns: int,
) -> Drive:
    """Drive ``route_name`` for ``duration_s`` (None: to the route's end) from ``start_ns``."""
    route = world.route(route_name)
    s = route.s
    phase = rng.uniform(0, 2 * np.pi, 2)
    offset = cfg.wander * (
        0.6 * np.sin(2 * np.pi * s / 17.0 + phase[0]) + 0.4 * np.sin(2 * np.pi * s / 7.3 + phase[1])
    )
    offset *= np.clip(s / 3.0, 0, 1)  # start on the centre line
    for s_h, radius, side in _hazards_on_route(world, route):
        amplitude = radius + robot.width / 2 + cfg.detour_clearance
        offset += side * amplitude * _smoothstep_bump(s - s_h, radius * 0.5 + robot.length / 2, 4.0)
    xy = route.xy + offset[:, None] * route.normal
    path = resample(gaussian_filter1d(xy, 3.0, axis=0, mode="nearest"), TRAIL_SPACING)

    # speed profile: cruise, slower in turns, gentle start
    heading = np.unwrap(np.arctan2(*np.gradient(path.xy, axis=0)[:, ::-1].T))
    curvature = np.abs(gaussian_filter1d(np.gradient(heading, path.s), 5.0))
    speed = np.minimum(cfg.speed, np.sqrt(cfg.max_lateral_accel / np.maximum(curvature, 1e-6)))
    speed = np.minimum(speed, np.sqrt(2 * 0.5 * path.s) + 0.05)  # 0.5 m/s^2 from rest
    back = cfg.out_and_back and duration_s is not None
    if back:  # and to rest at the route's end, where it turns
        speed = np.minimum(speed, np.sqrt(2 * 0.5 * (path.s[-1] - path.s)) + 0.05)
    dt = np.diff(path.s) / (0.5 * (speed[1:] + speed[:-1]))
    t_of_s = np.concatenate([[0.0], np.cumsum(dt)])
    total = float(t_of_s[-1])
    if duration_s is None:
        duration = total
    else:  # out and back: as long as asked; else at most to the route's end
        duration = float(duration_s) if back else min(float(duration_s), total)

    times = np.arange(0.0, duration + 1e-9, 1.0 / POSE_RATE_HZ)
    if back:
        u, yaw = _out_and_back(times, t_of_s, path.s, heading, np.pi / cfg.turn_rate)
    else:
        u = np.interp(times, t_of_s, path.s)
        yaw = np.interp(u, path.s, heading)
    pos2 = path.at(u)
    pose = _terrain_attitude(world, pos2, yaw, robot)
    stamps = start_ns + np.round(times * 1e9).astype(np.int64)
    truth = Trajectory(
        stamps_ns=stamps,
        positions=pose[0],
        quaternions=pose[1],
        frame_id="world",
        child_frame_id="base_link",
    )

    # odometry drift: random walks in x, y, z and yaw, starting at zero
    steps = np.sqrt(1.0 / POSE_RATE_HZ)
    walk = np.cumsum(rng.normal(0, 1, (len(times), 4)) * steps, axis=0)
    walk -= walk[0]
    scale = odom.drift_scale
    walk *= np.array([odom.drift_xy, odom.drift_xy, odom.drift_z, odom.drift_yaw]) * scale
    drift = _drift(truth.positions, times, walk, odom, stamps)
    return Drive(route=route_name, truth=truth, path=path, duration_s=duration, drift=drift)


def _out_and_back(times: np.ndarray, t_of_s: np.ndarray, s: np.ndarray, heading: np.ndarray,
                  turn_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Arc length u(t) (m) and yaw(t) (rad, continuous) of a drive that goes to the route's
    end, turns there in place by +pi over ``turn_s``, drives back (the same speeds, reversed),
    turns by +pi again at the start, and so on."""
    total = float(t_of_s[-1])
    tc = np.mod(times, 2 * (total + turn_s))
    laps = np.floor_divide(times, 2 * (total + turn_s))
    u = np.empty_like(times)
    yaw = np.empty_like(times)
    out = tc < total
    turn_end = (tc >= total) & (tc < total + turn_s)
    ret = (tc >= total + turn_s) & (tc < 2 * total + turn_s)
    turn_start = tc >= 2 * total + turn_s
    u[out] = np.interp(tc[out], t_of_s, s)
    yaw[out] = np.interp(u[out], s, heading)
    u[turn_end] = s[-1]
    yaw[turn_end] = heading[-1] + np.pi * (tc[turn_end] - total) / turn_s
    u[ret] = np.interp(2 * total + turn_s - tc[ret], t_of_s, s)
    yaw[ret] = np.interp(u[ret], s, heading) + np.pi
    u[turn_start] = s[0]
    yaw[turn_start] = heading[0] + np.pi + np.pi * (tc[turn_start] - 2 * total - turn_s) / turn_s
    return u, yaw + 2 * np.pi * laps


def _drift(positions: np.ndarray, times: np.ndarray, walk: np.ndarray, odom: OdometryConfig,
           stamps: np.ndarray) -> Trajectory:
    """The odom <- world drift transform at each true pose sample.

    ``walk`` (N, 4): the x, y, z and yaw random walks (m, rad); the heading error is
    e(t) = walk_yaw(t) + bias·t. ``odom.yaw_about == "origin"``: D(t) = [Rz(e), walk_xyz], a
    rotation of the odometry frame about the world origin. ``"path"``: the odometry position
    is p(0) + Σ Rz(e_k)·(p_k − p_{k−1}) + walk_xyz (each true motion step integrated with the
    erroneous heading), so D(t) = [Rz(e), q(t) − Rz(e)·p(t)].
    """
    yaw = walk[:, 3] + np.radians(odom.yaw_bias_deg_per_min / 60.0) * times
    rot = Rotation.from_euler("z", yaw[:, None])
    if odom.yaw_about == "origin":
        translation = walk[:, :3]
    else:
        step = np.diff(positions, axis=0, prepend=positions[:1])
        q = positions[0] + np.cumsum(rot.apply(step), axis=0) + walk[:, :3]
        translation = q - rot.apply(positions)
    return Trajectory(
        stamps_ns=stamps,
        positions=translation,
        quaternions=rot.as_quat(),
        frame_id="odom",
        child_frame_id="world",
    )


def _terrain_attitude(world: World, xy: np.ndarray, yaw: np.ndarray, robot: RobotProfile):
    """base_link position (on the ground) and orientation from the wheel contact heights."""
    c, s = np.cos(yaw), np.sin(yaw)
    hx, hy = robot.wheelbase / 2, robot.track / 2
    h = {}
    for name, (ax, ay) in {
        "fl": (hx, hy),
        "fr": (hx, -hy),
        "rl": (-hx, hy),
        "rr": (-hx, -hy),
    }.items():
        wx = xy[:, 0] + c * ax - s * ay
        wy = xy[:, 1] + s * ax + c * ay
        h[name] = world.heightfield.height_at(wx, wy)
    front, rear = (h["fl"] + h["fr"]) / 2, (h["rl"] + h["rr"]) / 2
    left, right = (h["fl"] + h["rl"]) / 2, (h["fr"] + h["rr"]) / 2
    pitch = np.arctan2(rear - front, robot.wheelbase)  # REP-103: positive pitch = nose down
    roll = np.arctan2(left - right, robot.track)
    z = (front + rear) / 2
    quats = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], 1)).as_quat()
    return np.column_stack([xy, z]), quats
