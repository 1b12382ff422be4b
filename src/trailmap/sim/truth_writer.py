"""Writing a recording's ground truth (``<name>.groundtruth/``): world config, trails, objects,
a cropped class/height raster, the true trajectory and the recording's metadata (world frame,
ENU, metres). :mod:`trailmap.sim.truth` reads it."""

from __future__ import annotations

import json
import shutil
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import yaml

from trailmap import __version__
from trailmap.classes import CLASS_NAMES
from trailmap.fileio import strict_json
from trailmap.robot import RobotProfile
from trailmap.sim.config import SimConfig
from trailmap.sim.drive import Drive
from trailmap.sim.schedule import START_NS
from trailmap.sim.world import World

GROUND_TRUTH_MARGIN = 30.0  # m of world kept around the driven path in the saved raster


def write_ground_truth(
    path: Path,
    world: World,
    sim: SimConfig,
    robot: RobotProfile,
    drive: Drive,
    seed: int,
    message_counts: Counter,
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
            "message_counts": dict(message_counts),
        }
        (tmp / "recording.json").write_text(
            json.dumps(strict_json(meta), indent=1, allow_nan=False))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return tmp
