"""Recording a simulated drive into logs (MCAP, ROS1 .bag, rosbag2), with ground truth.

Messages carry header.stamp = sensor time; log times add each driver's latency, so readers
must use header stamps for geometry (as with real bags). One simulation can feed several
outputs at once: they then hold identical messages. The message dicts are in
:mod:`~trailmap.sim.messages`, the clock in :mod:`~trailmap.sim.schedule`, the ground-truth
folder in :mod:`~trailmap.sim.truth_writer`, the dataset export in
:mod:`~trailmap.sim.dataset_export`.
"""

from __future__ import annotations

import shutil
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from trailmap.classes import CLASS_NAMES
from trailmap.fileio import check_output, swap_folder_into_place
from trailmap.io.roles import COMPRESSED_IMAGE
from trailmap.io.velodyne import VELODYNE_SCAN
from trailmap.io.writer import (
    BackgroundWriter,
    LogFormat,
    LogWriter,
    check_output_log,
    transform_msg,
)
from trailmap.robot import RobotProfile
from trailmap.sim import sensors
from trailmap.sim.config import CameraConfig, SimConfig
from trailmap.sim.dataset_export import DatasetExporter
from trailmap.sim.drive import Drive, plan_drive
from trailmap.sim.messages import (
    POSE_MESSAGES,
    camera_info_msg,
    compressed_depth_msg,
    depth_msg,
    image_msg,
    jpeg_msg,
    odometry_msg,
    packets_msg,
    png_mono8_msg,
    pointcloud_msg,
)
from trailmap.sim.schedule import START_NS, message_schedule
from trailmap.sim.sensors import (
    CameraFrameData,
    CameraRenderer,
    Hdl32e,
    NoisePool,
    intrinsics_for,
)
from trailmap.sim.truth import ground_truth_dir
from trailmap.sim.truth_writer import write_ground_truth
from trailmap.sim.world import World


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


def exported_frames(world: World, sim: SimConfig, drive: Drive, t_base_cam: np.ndarray,
                   cam_stamps: Sequence[int]) -> set[int]:
    """Indices of the camera frames a data set exports: every ``dataset_every``-th, and with
    each ``dataset_near`` rule also every ``every``-th of those that see an object of its classes.

    An object is in view when its centre (half its height above its base, world frame) lies
    in front of the camera within ``within_m`` along the optical axis (z) and inside the
    horizontal field of view; occlusion is not checked.
    """
    picked = set(range(0, len(cam_stamps), sim.dataset_every))
    if not sim.dataset_near or not cam_stamps:
        return picked
    t_wc = drive.truth.transforms_at(list(cam_stamps)) @ t_base_cam  # (n, 4, 4), optical frame
    half = np.tan(np.radians(sim.camera.hfov_deg) / 2)
    for near in sim.dataset_near:
        ids = {CLASS_NAMES.index(c) for c in near.classes}
        objs = [o for o in world.objects if o.class_id in ids]
        if not objs:
            continue
        centres = np.array([(o.x, o.y, o.z + o.height / 2) for o in objs])
        rel = centres[None, :, :] - t_wc[:, None, :3, 3]
        p_cam = np.einsum("nji,nkj->nki", t_wc[:, :3, :3], rel)  # R^T (p - t) per frame / object
        z = p_cam[..., 2]
        seen = ((z > 0.3) & (z < near.within_m) & (np.abs(p_cam[..., 0]) < half * z)).any(axis=1)
        picked |= {int(i) for i in np.flatnonzero(seen)[:: near.every]}
    return picked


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
    compressed = sim.camera.compressed
    topics = {
        "rgb": f"{ns}/rgb/image_rect_color" + ("/compressed" if compressed else ""),
        "rgb_info": f"{ns}/rgb/camera_info",
        "depth": f"{ns}/depth/depth_registered" + ("/compressedDepth" if compressed else ""),
        "depth_info": f"{ns}/depth/camera_info",
        "labels": sim.camera.labels_topic + ("/compressed" if compressed else ""),
    }
    summary = SimulationSummary(route, seed, drive.duration_s, 0.0, [o.path for o in outputs], [])
    writer = BackgroundWriter([LogWriter(o.path, o.format, overwrite=overwrite)
                               for o in outputs])
    exporter = DatasetExporter(dataset_dir, f"{route}_s{seed}") if dataset_dir else None
    gt_dirs: list[Path] = []
    staged: dict[Path, Path | None] = {}
    renderer = None
    try:
        events = message_schedule(drive.duration_s, sim)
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
                info = camera_info_msg(stamp, intrinsics)
                rgb_type, rgb_msg, depth_type, depth_msg_, labels_type, labels_msg = (
                    _image_messages(sim.camera, stamp, frame))
                write(topics["rgb"], rgb_type, log_ns, rgb_msg)
                write(
                    topics["rgb_info"],
                    "sensor_msgs/msg/CameraInfo",
                    log_ns,
                    info,
                )
                write(topics["depth"], depth_type, log_ns, depth_msg_)
                write(
                    topics["depth_info"],
                    "sensor_msgs/msg/CameraInfo",
                    log_ns,
                    info,
                )
                write(topics["labels"], labels_type, log_ns, labels_msg)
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
            staged[d] = write_ground_truth(d, world, sim, robot, drive, seed, summary.counts,
                                           topics)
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


def _image_messages(camera: CameraConfig, stamp: int, frame: CameraFrameData
                    ) -> tuple[str, dict, str, dict, str, dict]:
    """(type, message) of a rendered frame's RGB, depth and labels: raw Images as the ZED
    wrapper publishes them, or image_transport's compressed forms (``camera.compressed``)."""
    fid = camera.frame_id
    if camera.compressed:
        bgr = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)
        return (COMPRESSED_IMAGE, jpeg_msg(stamp, fid, bgr, camera.jpeg_quality),
                COMPRESSED_IMAGE, compressed_depth_msg(stamp, fid, frame.depth,
                                                       camera.depth_encoding,
                                                       camera.compressed_depth_max),
                COMPRESSED_IMAGE, png_mono8_msg(stamp, fid, frame.labels))
    bgra = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGRA)
    return ("sensor_msgs/msg/Image", image_msg(stamp, fid, bgra, "bgra8"),
            "sensor_msgs/msg/Image", depth_msg(stamp, fid, frame.depth, camera.depth_encoding),
            "sensor_msgs/msg/Image", image_msg(stamp, fid, frame.labels, "mono8"))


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
