"""Recording a simulated drive into logs (MCAP, ROS1 .bag, rosbag2), with ground truth.

Messages carry header.stamp = sensor time; log times add each driver's latency, so readers
must use header stamps for geometry (as with real bags). One simulation can feed several
outputs at once: they then hold identical messages.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from trailmap import __version__
from trailmap.classes import CLASS_NAMES, NUM_CLASSES
from trailmap.fileio import check_output, strict_json, swap_folder_into_place
from trailmap.io.velodyne import (
    HDL32E_LASER_OF_RING,
    VELODYNE_SCAN,
    encode_hdl32e,
    velodyne_scan_msg,
)
from trailmap.io.writer import (
    BackgroundWriter,
    LogFormat,
    LogWriter,
    check_output_log,
    header,
    pointcloud2_msg,
    transform_msg,
)
from trailmap.robot import RobotProfile
from trailmap.sim import sensors
from trailmap.sim.config import LidarConfig, SimConfig
from trailmap.sim.drive import Drive, plan_drive
from trailmap.sim.sensors import CameraRenderer, Hdl32e, LidarScanData, NoisePool, intrinsics_for
from trailmap.sim.truth import ground_truth_dir
from trailmap.sim.world import World
from trailmap.types import CameraIntrinsics

START_NS = 1_700_000_000_000_000_000  # sim clock origin (2023-11-14), like a real bag's epoch
LIDAR_LATENCY_NS = 5_000_000  # after the end of the turn
CAMERA_LATENCY_NS = 40_000_000
ODOM_LATENCY_NS = 15_000_000
GROUND_TRUTH_MARGIN = 30.0  # m of world kept around the driven path in the saved raster

POINT_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "ring", "time"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
        "offsets": [0, 4, 8, 12, 16, 18],
        "itemsize": 22,
    }
)


@dataclass(frozen=True)
class Output:
    path: Path
    format: LogFormat


@dataclass
class SimulationSummary:
    """What a simulation wrote."""

    route: str
    seed: int
    duration_s: float
    wall_s: float
    outputs: list[Path]
    ground_truth: list[Path]
    counts: Counter = field(default_factory=Counter)
    lidar_points: list[int] = field(default_factory=list)
    dataset_frames: int = 0
    loop_s: float = 0.0  # wall time of the sensor loop alone (no start-up, no ground truth)

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall-clock second, start-up and ground truth included."""
        return self.duration_s / self.wall_s if self.wall_s > 0 else float("inf")

    @property
    def loop_realtime_factor(self) -> float:
        """Simulated seconds per wall-clock second of the sensor loop (steady state)."""
        return self.duration_s / self.loop_s if self.loop_s > 0 else float("inf")


# --------------------------------------------------------------------------------------------
# message dicts (ROS2 field names; the writer adapts them for ROS1)


def _vec(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quat(q) -> dict:
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def pointcloud_msg(stamp_ns: int, frame_id: str, scan: LidarScanData) -> dict:
    """Velodyne-layout PointCloud2 dict (x, y, z, intensity, ring, time) of one simulated turn."""
    arr = np.empty(len(scan.points), POINT_DTYPE)
    arr["x"], arr["y"], arr["z"] = scan.points.T
    arr["intensity"], arr["ring"], arr["time"] = scan.intensity, scan.ring, scan.time
    return pointcloud2_msg(stamp_ns, frame_id, arr)


def packets_msg(stamp_ns: int, cfg: LidarConfig, lidar: Hdl32e, scan: LidarScanData) -> dict:
    """velodyne_msgs/VelodyneScan dict of one simulated turn: the HDL-32E packets the driver
    would publish (header stamp = first firing, like the driver's timestamp_first_packet)."""
    columns = lidar.columns
    # a laser fires < 0.8 column after its firing's start (laser_delays): floor finds the column
    col = np.floor(scan.time.astype(np.float64) * cfg.rate_hz * columns + 0.01).astype(np.int64)
    laser = HDL32E_LASER_OF_RING[scan.ring]
    dist = np.linalg.norm(scan.points.astype(np.float64), axis=1)
    # sim column c looks at pi - c * 2 pi / columns (CCW from +x); Velodyne azimuth is clockwise
    azimuth = np.arange(columns) * (360.0 / columns) - 180.0
    times = stamp_ns + np.round(lidar.column_time * 1e9).astype(np.int64)
    stamps, packets = encode_hdl32e(col, laser, dist, scan.intensity, azimuth, times)
    return velodyne_scan_msg(stamp_ns, cfg.frame_id, stamps, packets)


def image_msg(stamp_ns: int, frame_id: str, data: np.ndarray, encoding: str) -> dict:
    h, w = data.shape[:2]
    return {
        "header": header(stamp_ns, frame_id),
        "height": h,
        "width": w,
        "encoding": encoding,
        "is_bigendian": 0,
        "step": data.strides[0],
        "data": np.ascontiguousarray(data).view(np.uint8).reshape(-1),
    }


def depth_msg(stamp_ns: int, frame_id: str, depth: np.ndarray, encoding: str) -> dict:
    """32FC1 metres (NaN invalid) or 16UC1 millimetres (0 invalid), as the ZED wrapper does."""
    if encoding == "16UC1":
        mm = np.nan_to_num(depth * 1000.0, nan=0.0).clip(0, 65535)
        return image_msg(stamp_ns, frame_id, np.round(mm).astype("<u2"), "16UC1")
    return image_msg(stamp_ns, frame_id, depth.astype("<f4"), "32FC1")


def camera_info_msg(stamp_ns: int, k: CameraIntrinsics) -> dict:
    p = np.zeros((3, 4))
    p[:, :3] = k.k
    return {
        "header": header(stamp_ns, k.frame_id),
        "height": k.height,
        "width": k.width,
        "distortion_model": k.distortion_model,
        "d": k.d,
        "k": k.k.ravel(),
        "r": np.eye(3).ravel(),
        "p": p.ravel(),
    }


def odometry_msg(stamp_ns: int, cfg, position, quat, linear, angular) -> dict:
    cov = np.zeros(36)
    cov[[0, 7, 14]] = 0.01
    cov[[21, 28, 35]] = 0.001
    return {
        "header": header(stamp_ns, cfg.frame_id),
        "child_frame_id": cfg.child_frame_id,
        "pose": {
            "pose": {"position": _vec(position), "orientation": _quat(quat)},
            "covariance": cov,
        },
        "twist": {"twist": {"linear": _vec(linear), "angular": _vec(angular)}, "covariance": cov},
    }


def pose_stamped_msg(stamp_ns: int, cfg, position, quat) -> dict:
    """geometry_msgs/PoseStamped dict: base_link's pose in ``cfg.frame_id``."""
    return {
        "header": header(stamp_ns, cfg.frame_id),
        "pose": {"position": _vec(position), "orientation": _quat(quat)},
    }


def pose_covariance_msg(stamp_ns: int, cfg, position, quat) -> dict:
    """geometry_msgs/PoseWithCovarianceStamped dict (AMCL style): the pose and a covariance."""
    cov = np.zeros(36)
    cov[[0, 7, 14]] = 0.01
    cov[[21, 28, 35]] = 0.001
    return {
        "header": header(stamp_ns, cfg.frame_id),
        "pose": {
            "pose": {"position": _vec(position), "orientation": _quat(quat)},
            "covariance": cov,
        },
    }


POSE_MESSAGES = {
    "pose": ("geometry_msgs/msg/PoseStamped", pose_stamped_msg),
    "pose_covariance": ("geometry_msgs/msg/PoseWithCovarianceStamped", pose_covariance_msg),
}


# --------------------------------------------------------------------------------------------


def _schedule(duration_s: float, cfg: SimConfig) -> list[tuple[int, int, str, int]]:
    """(log time, order, kind, stamp) of every message, in log-time order."""
    events = [(START_NS, 0, "tf_static", START_NS)]
    lidar_period = 1.0 / cfg.lidar.rate_hz
    n_scans = int(np.floor((duration_s - lidar_period) / lidar_period + 1e-9)) + 1
    for k in range(max(n_scans, 0)):
        stamp = START_NS + round(k * lidar_period * 1e9)
        events.append((stamp + round(lidar_period * 1e9) + LIDAR_LATENCY_NS, 1, "lidar", stamp))
    for k in range(int(np.floor(duration_s * cfg.camera.rate_hz + 1e-9)) + 1):
        stamp = START_NS + round((k / cfg.camera.rate_hz + 0.013) * 1e9)
        if stamp <= START_NS + duration_s * 1e9:
            events.append((stamp + CAMERA_LATENCY_NS, 2, "camera", stamp))
    for k in range(int(np.floor(duration_s * cfg.odometry.rate_hz + 1e-9)) + 1):
        stamp = START_NS + round(k / cfg.odometry.rate_hz * 1e9)
        events.append((stamp + ODOM_LATENCY_NS, 3, "odometry", stamp))
    events.sort()
    return events


def exported_frames(world: World, sim: SimConfig, drive: Drive, t_base_cam: np.ndarray,
                   cam_stamps: Sequence[int]) -> set[int]:
    """Indices of the camera frames a data set exports: every ``dataset_every``-th, and with
    ``dataset_near`` also every ``every``-th of those that see an object of its classes.

    An object is in view when its centre (half its height above its base, world frame) lies
    in front of the camera within ``within_m`` along the optical axis (z) and inside the
    horizontal field of view; occlusion is not checked.
    """
    picked = set(range(0, len(cam_stamps), sim.dataset_every))
    near = sim.dataset_near
    if near is None or not cam_stamps:
        return picked
    ids = {CLASS_NAMES.index(c) for c in near.classes}
    objs = [o for o in world.objects if o.class_id in ids]
    if not objs:
        return picked
    centres = np.array([(o.x, o.y, o.z + o.height / 2) for o in objs])
    t_wc = drive.truth.transforms_at(list(cam_stamps)) @ t_base_cam  # (n, 4, 4), optical frame
    rel = centres[None, :, :] - t_wc[:, None, :3, 3]
    p_cam = np.einsum("nji,nkj->nki", t_wc[:, :3, :3], rel)  # R^T (p - t) per frame / object
    z = p_cam[..., 2]
    half = np.tan(np.radians(sim.camera.hfov_deg) / 2)
    seen = ((z > 0.3) & (z < near.within_m) & (np.abs(p_cam[..., 0]) < half * z)).any(axis=1)
    candidates = np.flatnonzero(seen)
    return picked | {int(i) for i in candidates[:: near.every]}


def simulate(
    world: World,
    sim: SimConfig,
    robot: RobotProfile,
    route: str,
    seed: int,
    duration_s: float | None,
    outputs: Sequence[Output],
    dataset_dir: Path | None = None,
    progress: Callable[[float, float], None] | None = None,
    *,
    overwrite: bool = False,
) -> SimulationSummary:
    """Drive ``route`` and record every sensor into each of ``outputs`` (and a dataset). An
    existing output (log or its ground-truth folder) is replaced only with ``overwrite`` and
    only when it is a log of that format / a ground-truth folder; checked before any work."""
    check_simulation_outputs(outputs, dataset_dir, overwrite=overwrite)
    wall0 = time.perf_counter()
    seed_drive, seed_lidar, seed_cam = np.random.SeedSequence(seed).spawn(3)
    rng_drive, rng_lidar = np.random.default_rng(seed_drive), np.random.default_rng(seed_lidar)
    drive = plan_drive(
        world, route, robot, sim.drive, sim.odometry, duration_s, rng_drive, START_NS
    )
    lidar = Hdl32e(sim.lidar)
    intrinsics = intrinsics_for(sim.camera)  # frames are rendered by `renderer`
    lidar_noise = NoisePool(rng_lidar)
    t_base_lidar = robot.extrinsic(sim.lidar.frame_id)
    t_base_cam = robot.extrinsic(sim.camera.frame_id)
    ns = sim.camera.namespace.rstrip("/")
    topics = {
        "rgb": f"{ns}/rgb/image_rect_color",
        "rgb_info": f"{ns}/rgb/camera_info",
        "depth": f"{ns}/depth/depth_registered",
        "depth_info": f"{ns}/depth/camera_info",
        "labels": sim.camera.labels_topic,
    }
    summary = SimulationSummary(route, seed, drive.duration_s, 0.0, [o.path for o in outputs], [])
    writer = BackgroundWriter([LogWriter(o.path, o.format, overwrite=overwrite)
                               for o in outputs])
    exporter = DatasetExporter(dataset_dir, f"{route}_s{seed}") if dataset_dir else None
    gt_dirs: list[Path] = []
    staged: dict[Path, Path | None] = {}
    renderer = None
    try:
        events = _schedule(drive.duration_s, sim)
        dataset_only = not outputs
        if dataset_only and exporter is None:
            raise ValueError("simulate needs at least one output or a dataset folder")
        # camera frames to render, in order (dataset-only runs render only exported frames)
        cam_stamps = [e[3] for e in events if e[2] == "camera"]
        exported = exported_frames(world, sim, drive, t_base_cam, cam_stamps) if exporter else set()
        if dataset_only:
            cam_stamps = [s for i, s in enumerate(cam_stamps) if i in exported]
        if cam_stamps:
            renderer = CameraRenderer(world, sim.camera, seed_cam)
            # the camera renders in two worker processes beside this one: one core each
            cast_threads, sensors.CAST_THREADS = sensors.CAST_THREADS, 1
            for stamp in cam_stamps:
                t_wc = drive.truth.transforms_at([stamp])[0] @ t_base_cam
                renderer.submit(t_wc, _exposure(stamp))
        odom_stamps = np.array([e[3] for e in events if e[2] == "odometry"], np.int64)
        odom = drive.odometry(odom_stamps)
        odom_index = {int(s): i for i, s in enumerate(odom_stamps)}
        cam_index = 0

        def write(topic: str, msgtype: str, log_ns: int, msg: dict) -> None:
            writer.write(topic, msgtype, log_ns, msg)
            summary.counts[topic] += 1

        loop0 = time.perf_counter()
        for log_ns, _, kind, stamp in events:
            if dataset_only and kind != "camera":
                continue
            if dataset_only and cam_index not in exported:
                cam_index += 1  # only the exported frames are rendered
                continue
            if kind == "tf_static":
                msg = {
                    "transforms": [
                        transform_msg(stamp, robot.base_frame, sim.lidar.frame_id, t_base_lidar),
                        transform_msg(stamp, robot.base_frame, sim.camera.frame_id, t_base_cam),
                    ]
                }
                write("/tf_static", "tf2_msgs/msg/TFMessage", log_ns, msg)
            elif kind == "lidar":
                scan = lidar.scan(world, drive.truth, t_base_lidar, stamp, lidar_noise)
                summary.lidar_points.append(len(scan.points))
                if sim.lidar.packets:
                    write(
                        sim.lidar.packets_topic,
                        VELODYNE_SCAN,
                        log_ns,
                        packets_msg(stamp, sim.lidar, lidar, scan),
                    )
                else:
                    write(
                        sim.lidar.topic,
                        "sensor_msgs/msg/PointCloud2",
                        log_ns,
                        pointcloud_msg(stamp, sim.lidar.frame_id, scan),
                    )
            elif kind == "camera":
                frame = renderer.next()
                fid = sim.camera.frame_id
                bgra = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGRA)
                info = camera_info_msg(stamp, intrinsics)
                write(
                    topics["rgb"],
                    "sensor_msgs/msg/Image",
                    log_ns,
                    image_msg(stamp, fid, bgra, "bgra8"),
                )
                write(
                    topics["rgb_info"],
                    "sensor_msgs/msg/CameraInfo",
                    log_ns,
                    info,
                )
                write(
                    topics["depth"],
                    "sensor_msgs/msg/Image",
                    log_ns,
                    depth_msg(stamp, fid, frame.depth, sim.camera.depth_encoding),
                )
                write(
                    topics["depth_info"],
                    "sensor_msgs/msg/CameraInfo",
                    log_ns,
                    info,
                )
                write(
                    topics["labels"],
                    "sensor_msgs/msg/Image",
                    log_ns,
                    image_msg(stamp, fid, frame.labels, "mono8"),
                )
                if exporter and cam_index in exported:
                    exporter.add(cam_index, frame.rgb, frame.labels)
                cam_index += 1
            else:
                i = odom_index[int(stamp)]
                kind_msg = sim.odometry.message
                pos, quat = odom.positions[i], odom.quaternions[i]
                if kind_msg == "odometry":
                    lin, ang = _body_twist(drive, stamp)
                    write(
                        sim.odometry.topic,
                        "nav_msgs/msg/Odometry",
                        log_ns,
                        odometry_msg(stamp, sim.odometry, pos, quat, lin, ang),
                    )
                elif kind_msg in POSE_MESSAGES:
                    msgtype, build = POSE_MESSAGES[kind_msg]
                    write(
                        sim.odometry.topic, msgtype, log_ns, build(stamp, sim.odometry, pos, quat)
                    )
                if kind_msg in ("odometry", "tf"):
                    t_ob = odom.transforms_at([stamp])[0]
                    write(
                        "/tf",
                        "tf2_msgs/msg/TFMessage",
                        log_ns,
                        {
                            "transforms": [
                                transform_msg(stamp, sim.odometry.frame_id, robot.base_frame, t_ob)
                            ]
                        },
                    )
            if progress:
                progress((stamp - START_NS) * 1e-9, drive.duration_s)
        summary.loop_s = time.perf_counter() - loop0
        for d in sorted({ground_truth_dir(o.path) for o in outputs}):
            staged[d] = write_ground_truth(d, world, sim, robot, drive, seed, summary, topics)
        writer.close()  # the logs in place; then their ground truth (old pairs stay old pairs)
        for d, tmp in staged.items():
            swap_folder_into_place(tmp, d)
            staged[d] = None
            gt_dirs.append(d)
        if renderer:
            renderer.close()
            sensors.CAST_THREADS = cast_threads
        if exporter:
            summary.dataset_frames = exporter.close()
    except BaseException:
        if renderer:
            renderer.close()
            sensors.CAST_THREADS = cast_threads
        writer.abort()
        for tmp in staged.values():
            if tmp is not None:  # staged, not yet in place
                shutil.rmtree(tmp, ignore_errors=True)
        if exporter:
            exporter.abort()
        raise
    summary.ground_truth = gt_dirs
    summary.wall_s = time.perf_counter() - wall0
    return summary


def _exposure(stamp: int) -> float:
    """Slow auto-exposure drift of the camera."""
    return 1.0 + 0.04 * np.sin(2 * np.pi * (stamp - START_NS) * 1e-9 / 23.0)


def _body_twist(drive: Drive, stamp: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear and angular velocity of base_link in its own frame (finite differences)."""
    dt = 0.01
    t = drive.truth.transforms_at([stamp - int(dt * 5e8), stamp + int(dt * 5e8)])
    r = t[0, :3, :3]
    lin = r.T @ (t[1, :3, 3] - t[0, :3, 3]) / dt
    rel = r.T @ t[1, :3, :3]
    ang = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]]) / (2 * dt)
    return lin, ang


def write_ground_truth(
    path: Path,
    world: World,
    sim: SimConfig,
    robot: RobotProfile,
    drive: Drive,
    seed: int,
    summary: SimulationSummary,
    topics: dict[str, str],
) -> Path:
    """World config, trails, objects, a cropped class/height raster and the true trajectory,
    written into a staging folder beside ``path``; returns it (the caller swaps it into place
    with :func:`~trailmap.fileio.swap_folder_into_place` once the log itself is in place)."""
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    tmp.chmod(0o755)
    try:
        cfg = world.config
        (tmp / "world.yaml").write_text(
            yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
        )
        trails = {}
        for name, t in world.trails.items():
            step = 5  # every 0.5 m
            n = t.line.normal[::step] * (t.width[::step, None] / 2)
            c = t.line.xy[::step]
            trails[name] = {
                "centre_line": c.round(3).tolist(),
                "width": t.width[::step].round(3).tolist(),
                "rough": [list(r) for r in next(x.rough for x in cfg.trails if x.name == name)],
                "polygon": np.vstack([c + n, (c - n)[::-1]]).round(3).tolist(),
            }
        routes = {name: r.xy[::5].round(3).tolist() for name, r in world.routes.items()}
        for name, data in (("trails.json", {"trails": trails, "routes": routes}),
                           ("objects.json", [o.as_dict() for o in world.objects])):
            (tmp / name).write_text(json.dumps(strict_json(data), allow_nan=False))
        r = world.raster
        xy = drive.truth.positions[:, :2]
        lo = xy.min(0) - GROUND_TRUTH_MARGIN
        hi = xy.max(0) + GROUND_TRUTH_MARGIN
        j0, i0 = np.maximum(np.floor((lo - [r.x0, r.y0]) / r.resolution).astype(int), 0)
        j1, i1 = np.ceil((hi - [r.x0, r.y0]) / r.resolution).astype(int)
        sl = np.s_[i0:i1, j0:j1]
        np.savez_compressed(
            tmp / "raster.npz",
            x0=r.x0 + j0 * r.resolution,
            y0=r.y0 + i0 * r.resolution,
            resolution=r.resolution,
            ground_class=r.ground_class[sl],
            top_class=r.top_class[sl],
            height_mm=np.round(r.height[sl] * 1000).astype(np.int16),
            ground_height_mm=np.round(r.ground_height[sl] * 1000).astype(np.int16),
            class_names=np.array(CLASS_NAMES),
        )
        odom_stamps = drive.truth.stamps_ns[::20]
        odom = drive.odometry(odom_stamps)
        np.savez_compressed(
            tmp / "trajectory.npz",
            stamps_ns=drive.truth.stamps_ns,
            positions=drive.truth.positions,
            quaternions=drive.truth.quaternions,
            odom_stamps_ns=odom_stamps,
            odom_positions=odom.positions,
            odom_quaternions=odom.quaternions,
            driven_path=drive.path.xy[::5],
        )
        meta = {
            "trailmap_version": __version__,
            "world": cfg.name,
            "route": drive.route,
            "seed": seed,
            "duration_s": drive.duration_s,
            "start_ns": START_NS,
            "frames": {
                "world": "ENU; the odometry frame 'odom' starts aligned with it",
                "base_link": "on the ground under the robot's centre",
            },
            "robot": robot.model_dump(mode="json"),
            "sim": sim.model_dump(mode="json"),
            "topics": {
                **topics,
                "lidar": sim.lidar.packets_topic if sim.lidar.packets else sim.lidar.topic,
                "odometry": sim.odometry.topic if sim.odometry.message != "tf" else None,
            },
            "pose_source": (
                f"tf:{sim.odometry.frame_id}:{robot.base_frame}"
                if sim.odometry.message == "tf"
                else sim.odometry.topic
            ),
            "message_counts": dict(summary.counts),
        }
        (tmp / "recording.json").write_text(
            json.dumps(strict_json(meta), indent=1, allow_nan=False))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return tmp


def check_simulation_outputs(outputs: Sequence[Output], dataset_dir: Path | None = None, *,
                             overwrite: bool = False) -> None:
    """InputError (one line) for a log output or ground-truth folder that may not be written
    (see :func:`trailmap.io.writer.check_output_log`), or a dataset folder that is neither new,
    empty nor an earlier export of this simulator (frames are added to one)."""
    if dataset_dir is not None:
        check_output(dataset_dir, "YOLO segmentation dataset", folder=True,
                     same_kind=DatasetExporter.is_export, overwrite=True, option="--dataset")
    for o in outputs:
        check_output_log(o.path, o.format, overwrite=overwrite)
        check_output(ground_truth_dir(o.path), "ground-truth folder", folder=True,
                     same_kind=lambda p: (p / "recording.json").is_file(), overwrite=overwrite)


class DatasetExporter:
    """Writes RGB frames and their labels as a Roboflow-style YOLO segmentation dataset.

    Layout: ``data.yaml``, ``{train,valid,test}/images/*.jpg`` and ``.../labels/*.txt`` with one
    ``class x1 y1 x2 y2 ...`` polygon per line (normalised to [0, 1]), larger regions first so a
    reader that paints polygons in order reproduces nested regions. Split 70/20/10.
    """

    SPLITS = ("train", "valid", "test")
    MARK = "trailmap_export"  # the data.yaml key that marks this exporter's datasets

    @classmethod
    def is_export(cls, root: Path) -> bool:
        """Whether ``root`` is an earlier export: its data.yaml has :attr:`MARK`, or (written
        before the mark) exactly this exporter's classes and split folders."""
        from trailmap.configfile import load_yaml
        from trailmap.errors import TrailmapError

        try:
            data = load_yaml(root / "data.yaml")
        except TrailmapError:
            return False
        return data.get(cls.MARK) is not None or {k: data.get(k) for k in cls._data()} == (
            cls._data())

    @staticmethod
    def _data() -> dict:
        return {
            "train": "../train/images",
            "val": "../valid/images",
            "test": "../test/images",
            "nc": NUM_CLASSES,
            "names": list(CLASS_NAMES),
        }

    def __init__(self, root: Path, prefix: str) -> None:
        self.root = Path(root)
        self.prefix = prefix
        self.count = 0
        self._written: list[Path] = []
        self._created: list[Path] = []
        for d in [self.root] + [
            self.root / s / sub for s in self.SPLITS for sub in ("images", "labels")
        ]:
            missing = [p for p in (d, *d.parents) if not p.exists()]
            d.mkdir(parents=True, exist_ok=True)
            self._created.extend(missing)

    @staticmethod
    def split_of(index: int) -> str:
        k = (index * 7919 + 3) % 10
        return "train" if k < 7 else "valid" if k < 9 else "test"

    @staticmethod
    def polygons(labels: np.ndarray, min_area: float = 12.0) -> list[tuple[int, np.ndarray]]:
        """(class, (K, 2) pixel polygon) per region, largest first."""
        out = []
        for cid in range(NUM_CLASSES):
            mask = (labels == cid).astype(np.uint8)
            if not mask.any():
                continue
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            for c in contours:
                area = cv2.contourArea(c)
                if area < min_area:
                    continue
                poly = cv2.approxPolyDP(c, 0.8, True).reshape(-1, 2)
                if len(poly) >= 3:
                    out.append((area, cid, poly))
        out.sort(key=lambda x: -x[0])
        return [(cid, poly) for _, cid, poly in out]

    def add(self, index: int, rgb: np.ndarray, labels: np.ndarray) -> None:
        split = self.split_of(self.count)
        name = f"{self.prefix}_{index:05d}"
        h, w = labels.shape
        lines = []
        for cid, poly in self.polygons(labels):
            xy = (poly.astype(np.float64) + 0.5) / [w, h]
            lines.append(f"{cid} " + " ".join(f"{v:.5f}" for v in xy.clip(0, 1).ravel()))
        img_path = self.root / split / "images" / f"{name}.jpg"
        lbl_path = self.root / split / "labels" / f"{name}.txt"
        for path, writer in (
            (lbl_path, lambda p: p.write_text("\n".join(lines) + "\n")),
            (
                img_path,
                lambda p: cv2.imwrite(
                    str(p), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95]
                ),
            ),
        ):
            tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
            writer(tmp)
            os.replace(tmp, path)
            self._written.append(path)
        self.count += 1

    def close(self) -> int:
        data = {**self._data(), self.MARK: "trailmap simulate"}
        tmp = self.root / ".data.yaml.tmp"
        tmp.write_text(yaml.safe_dump(data, sort_keys=False))
        os.replace(tmp, self.root / "data.yaml")
        return self.count

    def abort(self) -> None:
        """Remove what this export wrote (folders it created, if left empty)."""
        for p in self._written:
            p.unlink(missing_ok=True)
        for d in sorted(set(self._created), key=lambda p: -len(p.parts)):
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()
