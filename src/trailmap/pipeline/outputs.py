"""What the pipeline writes: map folders, terrain MCAPs and plan folders, each atomically.

Every output is built under a temporary sibling (``.NAME.*.partial``) and swapped into place
as a whole (:func:`trailmap.fileio.place_output`), so an interrupted command leaves the old
output or the new complete one, never a mix; when something else appeared at the output path
while the command ran, it is left as it is and the new output is kept beside it. An existing
output is replaced only when it is an output of the same kind (or an empty folder); anything
else is refused before any work starts (:func:`check_output_folder`).

Map folder (``trailmap build-map``): map.npz, map.ply, map.mcap, meta.json
(:mod:`trailmap.io.mapfile`), map.png (classes), map_traversability.png (T at the run's w),
build.json (the build report, per-keyframe registration) and config.yaml (the effective
configuration).

Plan folder (``trailmap plan``), all in the ``map`` frame (metres, REP-103/105):

- ``plan.mcap`` (ROS2 CDR) for Foxglove:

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

  The map cloud carries ``traversability`` at the plan's w. Send times come from the follower
  model; ties are broken by 1 ns so the order is unambiguous. The plan start is the map's
  stamp (meta.json ``stamp_ns``), not the wall clock, so the same seed gives the same file.
- ``plan.png``: top-down picture (planning map coloured by T, tree, path, numbered waypoints);
- ``plan.json``: the summary numbers, the waypoints and their send times.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Collection, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from trailmap.fileio import check_output, forget_checks, place_output, strict_json, write_json
from trailmap.io.mapfile import (
    MAP_TOPIC,
    NPZ_NAME,
    TF_STATIC_TOPIC,
    map_cloud_msg,
    staging_folder,
    write_map_files,
)
from trailmap.io.writer import (
    LogWriter,
    header,
    pointcloud2_msg,
    robot_tf_msg,
    static_tf_msg,
    transform_msg,
)
from trailmap.planning.follower import arc_lengths
from trailmap.planning.render import render_plan, render_plan_png
from trailmap.planning.stage import PlanOutcome
from trailmap.records import TerrainResult
from trailmap.types import Trajectory, TraversabilityMap

__all__ = [
    "BUILD_JSON",
    "CLASS_PNG",
    "CONFIG_YAML",
    "PLAN_JSON",
    "PLAN_MCAP",
    "PLAN_PNG",
    "TERRAIN_TOPIC",
    "TRAVERSABILITY_PNG",
    "check_output_folder",
    "strict_json",
    "write_map_folder",
    "write_plan_folder",
    "write_staged",
    "write_terrain_mcap",
]

CLASS_PNG = "map.png"
TRAVERSABILITY_PNG = "map_traversability.png"
BUILD_JSON = "build.json"
CONFIG_YAML = "config.yaml"
PLAN_MCAP = "plan.mcap"
PLAN_PNG = "plan.png"
PLAN_JSON = "plan.json"
WAYPOINTS_TOPIC = "/trailmap/waypoints"
PATH_TOPIC = "/trailmap/path"
TREE_TOPIC = "/trailmap/rrt_tree"
ROBOT_TOPIC = "/trailmap/robot"
WAY_POINT_TOPIC = "/way_point"
TERRAIN_TOPIC = "/terrain_map"

# Marker types / action (visualization_msgs/Marker)
_LINE_STRIP, _LINE_LIST, _SPHERE_LIST, _SPHERE, _TEXT = 4, 5, 7, 2, 9
_ADD = 0

_KIND_MARKER = {"map": NPZ_NAME, "plan": PLAN_JSON, "sweep": "sweep.json",
                "batch": "batch.json"}


def folder_names(paths: Sequence[str | os.PathLike], reserved: Collection[str] = ()
                 ) -> list[str]:
    """An output folder name per input (a batch's logs, a sweep's recordings): its file name
    without the suffix (a folder's name); where two share it, with the suffix (``run-bag``),
    then with the parent folder's name, then a counter; never one of ``reserved``."""
    paths = [Path(p) for p in paths]
    stems = [p.stem if p.suffix in (".mcap", ".bag", ".npz") else p.name for p in paths]
    tagged = [f"{s}-{p.suffix[1:]}" if s != p.name else s
              for p, s in zip(paths, stems, strict=True)]
    names: list[str] = []
    for p, stem, tag in zip(paths, stems, tagged, strict=True):
        name = (stem if stems.count(stem) == 1 else tag if tagged.count(tag) == 1
                else f"{p.resolve().parent.name}-{tag}")
        k, base = 2, name
        while name in names or name in reserved:
            name, k = f"{base}-{k}", k + 1
        names.append(name)
    return names


def check_output_folder(folder: str | os.PathLike, kind: str, overwrite: bool = False) -> Path:
    """Refuse (InputError) an output folder that exists and is neither empty nor a trailmap
    ``kind`` ("map", "plan", "sweep") output, a ``kind`` output without ``overwrite``, and one
    whose parent cannot be created or written; checked before any work starts."""
    marker = _KIND_MARKER[kind]
    return check_output(folder, f"{kind} folder", folder=True,
                        same_kind=lambda p: (p / marker).is_file(), overwrite=overwrite)


def write_staged(folder: str | os.PathLike, kind: str, write: Callable[[Path], None],
                 overwrite: bool = False) -> Path:
    """Build an output folder of ``kind`` by ``write(staging_folder)`` and swap it into place
    (see :func:`check_output_folder` for what may be replaced)."""
    folder = Path(folder)
    check_output_folder(folder, kind, overwrite)
    tmp = staging_folder(folder)
    try:
        write(tmp)
        place_output(tmp, folder, f"{kind} folder")
    except BaseException:
        forget_checks(folder)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


# --------------------------------------------------------------------------------------------
# map folder


def _render_map(folder: Path, tmap: TraversabilityMap) -> list[Path]:
    """Top-down PNGs of the map, each with its legend, axes and scale: class colours, and T at
    the map's w with its colour bar; the start marked."""
    start = None if tmap.start is None else tmap.start[:3, 3]
    outputs = []
    for name, colour_by in ((CLASS_PNG, "labels"), (TRAVERSABILITY_PNG, "traversability")):
        render_plan_png(
            folder / name,
            tmap.points,
            traversability=tmap.traversability(),
            labels=tmap.labels,
            colour_by=colour_by,
            start=start,
            weight=tmap.weight,
        )
        outputs.append(folder / name)
    return outputs


def write_map_folder(
    folder: str | os.PathLike,
    tmap: TraversabilityMap,
    *,
    stamp_ns: int,
    meta: dict[str, Any],
    report: dict[str, Any],
    config: dict[str, Any],
    overwrite: bool = False,
) -> list[Path]:
    """Write the whole map folder in one atomic swap; returns the paths of its files."""
    folder = Path(folder)
    names: list[str] = []

    def write(tmp: Path) -> None:
        files = write_map_files(tmap, tmp, stamp_ns=stamp_ns, meta=meta)
        files += _render_map(tmp, tmap)
        files.append(write_json(tmp / BUILD_JSON, report))
        (tmp / CONFIG_YAML).write_text(
            "# the effective configuration of this build (trailmap build-map --config this)\n"
            + yaml.safe_dump(config, sort_keys=False)
        )
        files.append(tmp / CONFIG_YAML)
        names.extend(p.name for p in files)

    write_staged(folder, "map", write, overwrite)
    return [folder / n for n in names]


# --------------------------------------------------------------------------------------------
# terrain MCAP

_TERRAIN_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])


def terrain_cloud_msg(result: TerrainResult) -> dict:
    """PointCloud2 dict (x, y, z, intensity = height above ground) in the map frame."""
    c = result.cloud
    arr = np.empty(len(c), _TERRAIN_DTYPE)
    arr["x"], arr["y"], arr["z"] = np.asarray(c.points).T
    arr["intensity"] = c.height
    return pointcloud2_msg(result.stamp_ns, c.frame_id, arr)


def _robot_msgs(trajectory: Trajectory, stamp: int) -> tuple[dict, dict]:
    """The robot pose (PoseStamped, map frame) and its TF on the REP-105 chain
    map -> odom (identity, /tf_static) -> base_link at ``stamp``."""
    t_map_base = trajectory.transforms_at([stamp])[0]
    t = transform_msg(stamp, "map", "base_link", t_map_base)["transform"]
    pose = {"position": t["translation"], "orientation": t["rotation"]}
    return {"header": header(stamp, "map"), "pose": pose}, robot_tf_msg(stamp, t_map_base)


def write_terrain_mcap(
    path: str | os.PathLike, results: Iterable[TerrainResult], trajectory: Trajectory,
    on_result: Callable[[TerrainResult], None] | None = None, overwrite: bool = False,
) -> Path:
    """The terrain clouds (``/terrain_map``, intensity = height above ground, m), the robot
    pose and TF as one MCAP, written atomically; each result is also handed to ``on_result``.
    An existing MCAP file is replaced only with ``overwrite``."""
    writer = LogWriter(Path(path), "mcap", overwrite=overwrite)
    try:
        start = trajectory.start_ns
        writer.write(TF_STATIC_TOPIC, "tf2_msgs/msg/TFMessage", start, static_tf_msg(start))
        for result in results:
            writer.write(TERRAIN_TOPIC, "sensor_msgs/msg/PointCloud2", result.stamp_ns,
                         terrain_cloud_msg(result))  # fmt: skip
            pose, tf_msg = _robot_msgs(trajectory, result.stamp_ns)
            writer.write(ROBOT_TOPIC, "geometry_msgs/msg/PoseStamped", result.stamp_ns, pose)
            writer.write("/tf", "tf2_msgs/msg/TFMessage", result.stamp_ns, tf_msg)
            if on_result is not None:
                on_result(result)
        return writer.close()
    except BaseException:
        writer.abort()
        raise


# --------------------------------------------------------------------------------------------
# plan folder: messages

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


def _write_plan_mcap(path: Path, outcome: PlanOutcome, tmap: TraversabilityMap) -> Path:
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




def write_plan_folder(
    outcome: PlanOutcome, tmap: TraversabilityMap, out_dir: str | os.PathLike,
    overwrite: bool = False,
) -> list[Path]:
    """Write plan.mcap, plan.png and plan.json as one folder, swapped into place atomically;
    returns their paths. A partial plan (goal not reached) is written the same way."""
    folder = Path(out_dir)

    def write(tmp: Path) -> None:
        _write_plan_mcap(tmp / PLAN_MCAP, outcome, tmap)
        render_plan(tmp / PLAN_PNG, outcome.plan, outcome.schedule, colour_by="traversability",
                    weight=outcome.weight)
        write_json(tmp / PLAN_JSON, outcome.summary())

    write_staged(folder, "plan", write, overwrite)
    return [folder / n for n in (PLAN_MCAP, PLAN_PNG, PLAN_JSON)]
