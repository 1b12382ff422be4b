"""The planning stage end to end: a traversability map and a goal in, a plan and its files out.

:func:`run_plan` computes T(w) on the map, runs the traversability-biased RRT*
(:func:`~trailmap.planning.rrt_star.plan_path`), cuts the path into waypoints for FALCO and
schedules them receding-horizon with the Husky follower model
(:func:`~trailmap.planning.waypoints.plan_waypoints`). :func:`write_plan_outputs` writes

- ``plan.mcap`` (ROS2 CDR) for Foxglove, all in the ``map`` frame (metres, REP-103/105):

  ==========================  =================================  ===========================
  topic                       type                               when (log time = stamp)
  ==========================  =================================  ===========================
  ``/tf_static``              tf2_msgs/TFMessage (map -> odom)   plan start
  ``/trailmap/map``           sensor_msgs/PointCloud2            plan start
  ``/trailmap/waypoints``     nav_msgs/Path (the waypoints)      plan start
  ``/trailmap/path``          nav_msgs/Path (dense RRT* path)    plan start
  ``/trailmap/rrt_tree``      visualization_msgs/MarkerArray     plan start
  ``/way_point``              geometry_msgs/PointStamped         plan start + each send time
  ``/trailmap/robot``         geometry_msgs/PoseStamped          plan start + each send time
  ==========================  =================================  ===========================

  The map cloud is the map file's PointCloud2 with ``traversability`` at the plan's w (which
  ``--weight`` may have changed). Send times come from the follower model; ties (several
  waypoints due at once, e.g. at the start) are broken by 1 ns so the order is unambiguous.
  `trailmap plan` takes the plan start from the map's stamp (meta.json ``stamp_ns``), not the
  wall clock, so that the same seed gives the same file.
- ``plan.png``: top-down picture (planning map coloured by T, tree, path, numbered waypoints);
- ``plan.json``: the summary numbers, the waypoints and their send times.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from trailmap.classes import TrailClass
from trailmap.errors import InputError
from trailmap.fileio import write_json
from trailmap.io.writer import LogWriter, header, static_tf_msg
from trailmap.planning.follower import arc_lengths, resample_path
from trailmap.planning.params import FollowerParams, PlannerParams, WaypointParams
from trailmap.planning.render import render_plan
from trailmap.planning.rrt_star import EmptyMapError, PlanningError, PlanResult, plan_path
from trailmap.planning.waypoints import WaypointSchedule, plan_waypoints
from trailmap.types import TraversabilityMap

__all__ = [
    "ON_TRAIL_CLASSES",
    "PATH_TOPIC",
    "PLAN_JSON",
    "PLAN_MCAP",
    "PLAN_PNG",
    "ROBOT_TOPIC",
    "TREE_TOPIC",
    "WAYPOINTS_TOPIC",
    "WAY_POINT_TOPIC",
    "GoalUnreachableError",
    "PlanOutcome",
    "on_trail_fraction",
    "run_plan",
    "unreachable_message",
    "write_plan_outputs",
]

ON_TRAIL_CLASSES = (int(TrailClass.TRAIL), int(TrailClass.ROUGH_TRAIL))

PLAN_MCAP = "plan.mcap"
PLAN_PNG = "plan.png"
PLAN_JSON = "plan.json"
WAYPOINTS_TOPIC = "/trailmap/waypoints"
PATH_TOPIC = "/trailmap/path"
TREE_TOPIC = "/trailmap/rrt_tree"
ROBOT_TOPIC = "/trailmap/robot"
WAY_POINT_TOPIC = "/way_point"

# Marker types / action (visualization_msgs/Marker)
_LINE_STRIP, _LINE_LIST, _SPHERE_LIST, _SPHERE, _TEXT = 4, 5, 7, 2, 9
_ADD = 0


class GoalUnreachableError(PlanningError):
    """The search ended without reaching the goal; the best partial path was written."""

    exit_code = 3


@dataclass(frozen=True)
class PlanOutcome:
    """A plan on a traversability map, map frame, metres, seconds.

    ``plan`` is the RRT* result (on the voxel-downsampled planning map), ``schedule`` the
    waypoints with their send times and the follower's drive, ``weight`` the semantic weight w
    and ``planner`` the RRT* settings used. ``start_query`` / ``goal_query`` are what
    was asked for (before snapping; ``plan.start`` / ``plan.goal`` are the snapped points).
    ``on_trail_fraction`` is the share of the path length whose nearest map point is trail or
    rough trail. ``stamp_ns`` is the plan's start time: send times are relative to it.
    """

    plan: PlanResult
    schedule: WaypointSchedule
    weight: float
    start_query: np.ndarray
    goal_query: np.ndarray
    on_trail_fraction: float
    stamp_ns: int
    planner: PlannerParams
    frame_id: str = "map"

    @property
    def length_m(self) -> float:
        """Length of the dense path (m)."""
        return self.plan.path_length_m

    @property
    def time_s(self) -> float:
        """The follower model's estimated driving time for the path (s)."""
        return self.schedule.total_time_s

    @property
    def cost(self) -> float:
        return self.plan.cost

    @property
    def iterations(self) -> int:
        return self.plan.iterations

    @property
    def send_stamps_ns(self) -> np.ndarray:
        """header.stamp (ns) of each ``/way_point`` message: plan start + send time, strictly
        increasing (ties broken by 1 ns)."""
        t = self.stamp_ns + np.round(self.schedule.send_times_s * 1e9).astype(np.int64)
        # a tie-break of +1 ns per repeat keeps the order and stays within 1 us of the schedule
        return np.maximum.accumulate(t - np.arange(len(t))) + np.arange(len(t))

    def summary(self) -> dict[str, Any]:
        """The plan's numbers as plain JSON-ready values."""
        p = self.plan
        return {
            "reached": bool(p.reached),
            "weight": float(self.weight),
            "length_m": self.length_m,
            "on_trail_fraction": self.on_trail_fraction,
            "estimated_time_s": self.time_s,
            "cost": self.cost,
            "iterations": self.iterations,
            "stop_reason": p.stop_reason,
            "first_solution_s": p.timing.first_solution_s,
            "plan_time_s": p.timing.total_s,
            "distance_to_goal_m": p.distance_to_goal_m,
            "start_query": self.start_query.tolist(),
            "goal_query": self.goal_query.tolist(),
            "start": p.start.tolist(),
            "goal": p.goal.tolist(),
            "seed": self.planner.seed,
            "stamp_ns": int(self.stamp_ns),
            "frame_id": self.frame_id,
            "waypoints": self.schedule.points.tolist(),
            "send_times_s": self.schedule.send_times_s.tolist(),
        }


_ON_TRAIL_DS_M = 0.1  # resampling step of the path for on_trail_fraction (m)


def on_trail_fraction(path: np.ndarray, map_points: np.ndarray, labels: np.ndarray) -> float:
    """Share (0..1) of the length of ``path`` (K, 3) whose nearest map point is labelled trail
    or rough trail; the path is resampled every 0.1 m and each piece judged at its middle. A
    path of zero length counts by its one point."""
    tree = cKDTree(np.asarray(map_points, dtype=np.float64))
    on_trail = np.isin(np.asarray(labels), ON_TRAIL_CLASSES)
    path = np.asarray(path, dtype=np.float64)
    arc, pts = resample_path(path, _ON_TRAIL_DS_M)
    if len(arc) < 2:
        _, i = tree.query(pts[0])
        return float(on_trail[int(i)])
    mids = 0.5 * (pts[1:] + pts[:-1])
    seg = np.diff(arc)
    _, idx = tree.query(mids)
    return float(seg[on_trail[idx]].sum() / seg.sum())


def run_plan(
    tmap: TraversabilityMap,
    goal,
    start=None,
    weight: float | None = None,
    *,
    planner: PlannerParams | None = None,
    waypoints: WaypointParams | None = None,
    follower: FollowerParams | None = None,
    stamp_ns: int = 0,
    progress: Callable[[str], None] | None = None,
) -> PlanOutcome:
    """Plan from ``start`` to ``goal`` ((3,), map frame, metres) on ``tmap``.

    ``start`` defaults to the translation of the map's ``start`` pose (the recording's first
    pose); both snap to the nearest traversable map point within the planner's tolerance.
    ``weight`` overrides the map's w (T(w) is recomputed from Cs and Cg; nothing is rebuilt).
    ``stamp_ns`` is the plan's start time for the outputs.
    An unreachable goal is not an error here: the outcome then holds the best partial path with
    ``plan.reached`` False. Raises a one-line :class:`PlanningError` for an empty map, a start or
    goal off the map or in an obstacle, or a bad weight.
    """
    say = progress or (lambda _msg: None)
    planner = planner or PlannerParams()
    waypoints = waypoints or WaypointParams()
    follower = follower or FollowerParams()
    w = tmap.weight if weight is None else float(weight)
    if not (math.isfinite(w) and 0.0 <= w <= 1.0):
        raise PlanningError(f"weight w must lie in [0, 1], got {w}")
    if len(tmap) == 0:
        raise EmptyMapError("the map has no points: nothing to plan on; rebuild the map")
    if start is None:
        if tmap.start is None:
            raise InputError("the map has no start pose: give the start with --start X Y Z")
        start = np.asarray(tmap.start, dtype=np.float64)[:3, 3]
    start_q = _point3(start, "start")
    goal_q = _point3(goal, "goal")
    t = tmap.traversability(w)
    say(f"planning (RRT*, w = {w:g})")
    plan = plan_path(tmap.points, t, start_q, goal_q, planner, tmap.labels)
    say("waypoints")
    schedule = plan_waypoints(plan.path, plan.path_traversability, waypoints, follower)
    share = on_trail_fraction(plan.path, tmap.points, tmap.labels)
    return PlanOutcome(
        plan=plan,
        schedule=schedule,
        weight=w,
        start_query=start_q,
        goal_query=goal_q,
        on_trail_fraction=share,
        stamp_ns=int(stamp_ns),
        planner=planner,
        frame_id=tmap.frame_id,
    )


def _point3(value, what: str) -> np.ndarray:
    q = np.asarray(value, dtype=np.float64).ravel()
    if q.shape != (3,) or not np.isfinite(q).all():
        raise PlanningError(f"{what} must be three finite numbers x y z (map frame, metres)")
    return q


def unreachable_message(outcome: PlanOutcome) -> str:
    """One line telling the user that (and why, as far as known) the goal was not reached."""
    p = outcome.plan
    g = ", ".join(f"{v:.2f}" for v in p.goal)
    if p.stop_reason == "stalled":
        why = "the tree stopped growing, so the goal is likely cut off by obstacles or gaps"
        hint = "pick a goal on the start's side or check the map"
    else:
        why = f"the search stopped ({p.stop_reason}) before reaching it"
        hint = "raise --iterations / --time-budget, or pick another goal"
    return (
        f"goal ({g}) not reached: {why}; the best partial path ends "
        f"{p.distance_to_goal_m:.2f} m from it and was written anyway; {hint}"
    )


# --------------------------------------------------------------------------------------------
# messages


def _yaw_quat(yaw: np.ndarray) -> np.ndarray:
    """(n, 4) quaternions x, y, z, w of rotations by ``yaw`` (rad) about z (REP-103)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    q = np.zeros((len(yaw), 4))
    q[:, 2] = np.sin(0.5 * yaw)
    q[:, 3] = np.cos(0.5 * yaw)
    return q


def _headings(points: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
    """Yaw (rad) of each point's incoming direction (from ``origin`` for the first, or the
    outgoing one when there is no origin); a zero-length step keeps the previous heading."""
    pts = np.asarray(points, dtype=np.float64)
    prev = np.vstack([pts[:1] if origin is None else origin[None, :], pts[:-1]])
    d = pts[:, :2] - prev[:, :2]
    if origin is None and len(pts) > 1:
        d[0] = pts[1, :2] - pts[0, :2]
    moved = np.hypot(d[:, 0], d[:, 1]) > 1e-9
    yaw = np.arctan2(d[:, 1], d[:, 0])
    if not moved.any():
        return np.zeros(len(pts))
    # carry the last valid heading forward (and the first one backwards)
    idx = np.where(moved, np.arange(len(pts)), 0)
    np.maximum.accumulate(idx, out=idx)
    first = int(np.argmax(moved))
    idx[: first + 1] = first
    return yaw[idx]


def _pose_stamped(stamp_ns: int, frame: str, p: np.ndarray, q: np.ndarray) -> dict:
    return {
        "header": header(int(stamp_ns), frame),
        "pose": {
            "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
            "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
        },
    }


def _path_msg(stamp_ns: int, frame: str, pts, stamps_ns, yaw) -> dict:
    quats = _yaw_quat(yaw)
    poses = [
        _pose_stamped(s, frame, p, q)
        for s, p, q in zip(np.asarray(stamps_ns).tolist(), pts, quats, strict=True)
    ]
    return {"header": header(stamp_ns, frame), "poses": poses}


def _points(store, pts: np.ndarray) -> list:
    point = store.types["geometry_msgs/msg/Point"]
    return [point(x=x, y=y, z=z) for x, y, z in np.asarray(pts, dtype=np.float64).tolist()]


def _marker(
    stamp_ns: int,
    frame: str,
    ns: str,
    mid: int,
    mtype: int,
    scale: tuple[float, float, float],
    rgba: tuple[float, float, float, float],
    points: list | None = None,
    position=(0.0, 0.0, 0.0),
    text: str = "",
) -> dict:
    return {
        "header": header(stamp_ns, frame),
        "ns": ns,
        "id": mid,
        "type": mtype,
        "action": _ADD,
        "pose": {
            "position": {"x": float(position[0]), "y": float(position[1]), "z": float(position[2])},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        },
        "scale": {"x": scale[0], "y": scale[1], "z": scale[2]},
        "color": {"r": rgba[0], "g": rgba[1], "b": rgba[2], "a": rgba[3]},
        "lifetime": {"sec": 0, "nanosec": 0},
        "frame_locked": False,
        "points": points or [],
        "text": text,
    }


def _markers(store, outcome: PlanOutcome, stamp_ns: int, frame: str) -> dict:
    """MarkerArray: the tree (LINE_LIST), the path (LINE_STRIP), the waypoints (SPHERE_LIST)
    with their numbers (TEXT_VIEW_FACING), the snapped start and goal (SPHERE)."""
    p = outcome.plan
    edges = p.tree_edges().reshape(-1, 3)
    wps = outcome.schedule.points
    ms = [
        _marker(stamp_ns, frame, "rrt_tree", 0, _LINE_LIST, (0.03, 0.0, 0.0),
                (0.55, 0.55, 0.55, 0.6), _points(store, edges)),
        _marker(stamp_ns, frame, "path", 0, _LINE_STRIP, (0.15, 0.0, 0.0),
                (0.0, 0.25, 0.85, 1.0), _points(store, p.path)),
        _marker(stamp_ns, frame, "waypoints", 0, _SPHERE_LIST, (0.45, 0.45, 0.45),
                (1.0, 0.55, 0.0, 1.0), _points(store, wps)),
        _marker(stamp_ns, frame, "start", 0, _SPHERE, (0.7, 0.7, 0.7),
                (0.0, 0.65, 0.0, 1.0), position=p.start),
        _marker(stamp_ns, frame, "goal", 0, _SPHERE, (0.7, 0.7, 0.7),
                (0.65, 0.0, 0.8, 1.0), position=p.goal),
    ]  # fmt: skip
    for k, wp in enumerate(wps):
        ms.append(
            _marker(stamp_ns, frame, "waypoint_numbers", k, _TEXT, (0.0, 0.0, 0.6),
                    (1.0, 1.0, 1.0, 1.0), position=wp + np.array([0.0, 0.0, 0.6]),
                    text=str(k + 1))
        )  # fmt: skip
    return {"markers": ms}


def _write_mcap(path: Path, outcome: PlanOutcome, tmap: TraversabilityMap) -> Path:
    from trailmap.mapping.store import MAP_TOPIC, TF_STATIC_TOPIC, map_cloud_msg

    frame = outcome.frame_id
    t0 = int(outcome.stamp_ns)
    plan, sched = outcome.plan, outcome.schedule
    send_ns = outcome.send_stamps_ns
    fol = sched.follower
    with LogWriter(path, "mcap") as w:
        w.write(TF_STATIC_TOPIC, "tf2_msgs/msg/TFMessage", t0, static_tf_msg(t0, frame, "odom"))
        w.write(MAP_TOPIC, "sensor_msgs/msg/PointCloud2", t0,
                map_cloud_msg(tmap, t0, outcome.weight))  # fmt: skip
        wps = sched.points
        w.write(WAYPOINTS_TOPIC, "nav_msgs/msg/Path", t0,
                _path_msg(t0, frame, wps, send_ns, _headings(wps, plan.start)))  # fmt: skip
        path_ns = t0 + np.round(fol.time_at(arc_lengths(plan.path)) * 1e9).astype(np.int64)
        w.write(PATH_TOPIC, "nav_msgs/msg/Path", t0,
                _path_msg(t0, frame, plan.path, path_ns, _headings(plan.path)))  # fmt: skip
        w.write(TREE_TOPIC, "visualization_msgs/msg/MarkerArray", t0,
                _markers(w.store, outcome, t0, frame))  # fmt: skip
        yaw = np.interp(sched.send_times_s, fol.times_s, fol.yaw_rad)
        quats = _yaw_quat(yaw)
        for k, s_ns in enumerate(send_ns.tolist()):
            wp = wps[k]
            w.write(WAY_POINT_TOPIC, "geometry_msgs/msg/PointStamped", s_ns, {
                "header": header(s_ns, frame),
                "point": {"x": float(wp[0]), "y": float(wp[1]), "z": float(wp[2])},
            })  # fmt: skip
            w.write(ROBOT_TOPIC, "geometry_msgs/msg/PoseStamped", s_ns,
                    _pose_stamped(s_ns, frame, sched.robot_positions[k], quats[k]))  # fmt: skip
    return path


def write_plan_outputs(
    outcome: PlanOutcome, tmap: TraversabilityMap, out_dir: str | os.PathLike
) -> list[Path]:
    """Write plan.mcap, plan.png and plan.json into ``out_dir`` (created if needed), each
    atomically; returns their paths. A partial plan (goal not reached) is written the same way.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out}: cannot create the output folder ({exc.strerror})") from None
    if not os.access(out, os.W_OK):
        raise InputError(f"{out}: output folder is not writable; choose another --out")
    mcap = _write_mcap(out / PLAN_MCAP, outcome, tmap)
    png = out / PLAN_PNG
    render_plan(png, outcome.plan, outcome.schedule, colour_by="traversability")
    js = write_json(out / PLAN_JSON, outcome.summary())
    return [mcap, png, js]
