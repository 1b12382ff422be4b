"""``trailmap terrain LOG``: the terrain-analysis stage alone, from a log to an MCAP of terrain
clouds (PointCloud2 on ``/terrain_map`` in frame ``map``, ``intensity`` = height above the local
ground in metres, as CMU's node publishes it), for inspection in Foxglove."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from trailmap.io import (
    iter_lidar_scans,
    load_tf,
    load_trajectory,
    open_log,
    resolve_extrinsic,
    roles_for,
    sensor_frame,
)
from trailmap.io.frames import ScanReport
from trailmap.io.writer import LogWriter, pointcloud2_msg, static_tf_msg, transform_msg
from trailmap.robot import RobotProfile
from trailmap.terrain.params import TerrainParams
from trailmap.terrain.stage import StageReport, TerrainResult, run_terrain_stage
from trailmap.types import Trajectory

TERRAIN_TOPIC = "/terrain_map"
_CLOUD_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])


@dataclass
class TerrainRunSummary:
    """What a terrain run read and wrote."""

    log: Path
    out: Path | None
    lidar_topic: str
    extrinsic_source: str
    scans: ScanReport
    stage: StageReport
    points: int = 0
    above_threshold: int = 0
    threshold: float = 0.1
    lines: list[str] = field(default_factory=list)

    @property
    def fraction_above(self) -> float:
        return self.above_threshold / self.points if self.points else 0.0


def terrain_cloud_msg(result: TerrainResult) -> dict:
    """PointCloud2 dict (x, y, z, intensity = height above ground) in the map frame."""
    c = result.cloud
    arr = np.empty(len(c), _CLOUD_DTYPE)
    arr["x"], arr["y"], arr["z"] = np.asarray(c.points).T
    arr["intensity"] = c.height
    return pointcloud2_msg(result.stamp_ns, c.frame_id, arr)


def _odom_msgs(trajectory: Trajectory, stamp: int) -> tuple[dict, dict]:
    """The robot pose (PoseStamped, map frame) and its TF map -> base_link at ``stamp``."""
    tf = transform_msg(stamp, "map", "base_link", trajectory.transforms_at([stamp])[0])
    t = tf["transform"]
    pose = {"position": t["translation"], "orientation": t["rotation"]}
    return {"header": tf["header"], "pose": pose}, {"transforms": [tf]}


def run_terrain(
    log: Path | list[Path],
    out: Path | None,
    params: TerrainParams,
    robot: RobotProfile,
    overrides: Mapping[str, str] | None = None,
    *,
    deskew: bool | None = None,
    recover: bool = False,
    progress: Callable[[int, int], None] | None = None,
    on_result: Callable[[TerrainResult], None] | None = None,
) -> TerrainRunSummary:
    """Run the stage over a log; write the terrain clouds to ``out`` (MCAP) when given and hand
    each result to ``on_result``. Memory stays bounded whatever the log's length."""
    writer = LogWriter(out) if out is not None else None
    try:
        with open_log(log, recover=recover) as reader:
            roles = roles_for(reader, overrides)
            lidar_topic = roles.require("lidar")
            trajectory, pose_report = load_trajectory(reader, roles)
            tf = load_tf(reader, roles, dynamic=False)
            frame = sensor_frame(reader, lidar_topic, "velodyne")
            extrinsic = resolve_extrinsic(
                tf, robot.base_frame, frame, robot.extrinsics(), role="lidar"
            )
            scan_report = ScanReport()
            total = reader.topics[lidar_topic].count if lidar_topic in reader.topics else 0
            summary = TerrainRunSummary(
                Path(log if not isinstance(log, list) else log[0]),
                None,
                lidar_topic,
                extrinsic.source,
                scan_report,
                StageReport(),
                threshold=params.cost.threshold,
            )
            summary.lines.extend(pose_report.lines())
            scans = iter_lidar_scans(reader, roles, trajectory=trajectory, report=scan_report)
            tick = (lambda n: progress(n, total)) if progress else None
            stage = run_terrain_stage(scans, trajectory, extrinsic.transform, params, deskew, tick)
            summary.stage = stage.report
            if writer:
                start = trajectory.start_ns
                writer.write("/tf_static", "tf2_msgs/msg/TFMessage", start, static_tf_msg(start))
            for result in stage:
                summary.points += len(result.cloud)
                summary.above_threshold += int(
                    np.count_nonzero(result.cloud.height > params.cost.threshold)
                )
                if writer:
                    writer.write(
                        TERRAIN_TOPIC,
                        "sensor_msgs/msg/PointCloud2",
                        result.stamp_ns,
                        terrain_cloud_msg(result),
                    )
                    pose, tf_msg = _odom_msgs(trajectory, result.stamp_ns)
                    writer.write(
                        "/trailmap/robot", "geometry_msgs/msg/PoseStamped", result.stamp_ns, pose
                    )
                    writer.write("/tf", "tf2_msgs/msg/TFMessage", result.stamp_ns, tf_msg)
                if on_result:
                    on_result(result)
        if writer:
            summary.out = writer.close()
    except BaseException:
        if writer:
            writer.abort()
        raise
    return summary
