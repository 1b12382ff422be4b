"""Benchmark of log decoding: trailmap.io against the bare mcap reader on the same messages.

The bare reader (``mcap.reader.make_reader(...).iter_messages(topics=...)``) only decompresses
chunks and yields payloads; trailmap.io also deserialises them (rosbags typestore) and decodes
them to numpy (LidarScan, RGB, depth in metres, intrinsics, poses). The figure of merit is the
ratio of the two wall times (target <= 3x). A third pass times the frame API (RGB-D pairing and
LiDAR scans ordered by stamp), a fourth the same without decoding to arrays: build-map's reading
thread, whose camera and LiDAR branches decode what they use (``reading_thread_s``).

Usage: ``.venv/bin/python bench/bench_io.py [LOG] [--synthetic] [--seconds S] [--repeat N]``.
Without LOG it uses data/samples/trail_p1.mcap when present (unless --synthetic), else writes a
synthetic recording (HDL-32E-like 70 000-point scans at 10 Hz, ZED-like 640x360 bgra8 + 32FC1 at
15 Hz, odometry at 20 Hz, zstd chunks) to a temporary folder. Prints a table and writes
``bench/results/io.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from trailmap.io import (
    EncodedScan,
    decode_camera_info,
    decode_depth,
    decode_odometry,
    decode_pointcloud2,
    decode_rgb,
    decode_tf,
    iter_sensor_frames,
    load_trajectory,
    open_log,
    roles_for,
)
from trailmap.types import LidarScan

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_LOG = ROOT / "data" / "samples" / "trail_p1.mcap"
RESULTS = ROOT / "bench" / "results" / "io.json"
TARGET_RATIO = 3.0
N_POINTS = 32 * 2188  # ~70 000 points per turn
W, H = 640, 360
# topic role -> its trailmap decoder; the roles timed by both readers
DECODERS: dict[str, Callable[[Any], object]] = {
    "lidar": decode_pointcloud2,
    "rgb": decode_rgb,
    "depth": decode_depth,
    "camera_info": decode_camera_info,
    "depth_info": decode_camera_info,
    "odometry": decode_odometry,
    "tf": decode_tf,
    "tf_static": decode_tf,
}


def write_synthetic(path: Path, seconds: float) -> Path:
    """A ROS2-profile MCAP of ``seconds`` with LiDAR, RGB-D, camera_info and odometry.

    Messages are built one at a time in log order, so writing needs little memory.
    """
    from mcap.writer import CompressionType, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.LATEST)
    T = ts.types
    rng = np.random.default_rng(0)
    t0 = 1_700_000_000_000_000_000

    def header(stamp: int, frame: str) -> object:
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9),
            frame_id=frame,
        )

    pf = T["sensor_msgs/msg/PointField"]
    names = ["x", "y", "z", "intensity", "ring", "time"]
    offsets = [0, 4, 8, 12, 16, 18]
    datatypes = [7, 7, 7, 7, 4, 7]
    fields = [
        pf(name=n, offset=o, datatype=d, count=1)
        for n, o, d in zip(names, offsets, datatypes, strict=True)
    ]
    dt = np.dtype(
        {
            "names": names,
            "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
            "offsets": offsets,
            "itemsize": 22,
        }
    )
    per_ring = N_POINTS // 32
    az = np.tile(np.linspace(0, 2 * np.pi, per_ring, endpoint=False), 32)
    el = np.repeat(np.radians(np.linspace(10.67, -30.67, 32)), per_ring)
    rr = 5 + 20 * rng.random(N_POINTS)
    pts = np.zeros(N_POINTS, dt)
    pts["x"] = rr * np.cos(el) * np.cos(az)
    pts["y"] = rr * np.cos(el) * np.sin(az)
    pts["z"] = rr * np.sin(el)
    pts["intensity"] = rng.integers(0, 255, N_POINTS)
    pts["ring"] = np.repeat(np.arange(32), per_ring)
    pts["time"] = az / (2 * np.pi) * 0.1
    v, u = np.mgrid[0:H, 0:W]
    bgra = np.dstack([u % 256, v % 256, (u + v) % 256, np.full((H, W), 255)]).astype(np.uint8)
    depth = (1.0 + 0.01 * u + 0.005 * v).astype(np.float32)
    info = {
        "height": H,
        "width": W,
        "distortion_model": "plumb_bob",
        "d": np.zeros(5),
        "k": np.array([500.0, 0, W / 2, 0, 500.0, H / 2, 0, 0, 1]),
        "r": np.eye(3).reshape(-1),
        "p": np.zeros(12),
        "binning_x": 0,
        "binning_y": 0,
        "roi": T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    }
    z3 = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    cam = "zed_left_camera_optical_frame"

    def cloud(i: int, s: int) -> object:
        return T["sensor_msgs/msg/PointCloud2"](
            header=header(s, "velodyne"),
            height=1,
            width=N_POINTS,
            fields=fields,
            is_bigendian=False,
            point_step=22,
            row_step=22 * N_POINTS,
            data=np.roll(pts, i * 97).view(np.uint8).reshape(-1),
            is_dense=True,
        )

    def image(i: int, s: int, enc: str) -> object:
        arr = np.roll(bgra, i, 1) if enc == "bgra8" else depth + np.float32(i * 0.01)
        return T["sensor_msgs/msg/Image"](
            header=header(s, cam),
            height=H,
            width=W,
            encoding=enc,
            is_bigendian=False,
            step=W * 4,
            data=arr.view(np.uint8).reshape(-1),
        )

    def camera_info(s: int) -> object:
        return T["sensor_msgs/msg/CameraInfo"](header=header(s, cam), **info)

    def odometry(i: int, s: int) -> object:
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=i * 0.05, y=0.0, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        )
        return T["nav_msgs/msg/Odometry"](
            header=header(s, "odom"),
            child_frame_id="odom_mapping",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=z3, angular=z3),
                covariance=np.zeros(36),
            ),
        )

    img_t, info_t, pc_t = (
        "sensor_msgs/msg/Image",
        "sensor_msgs/msg/CameraInfo",
        "sensor_msgs/msg/PointCloud2",
    )
    events: list[tuple[int, str, str, Callable[[], object]]] = []
    for i in range(int(seconds * 10)):
        s = t0 + i * 100_000_000
        events.append((s, "/velodyne_points", pc_t, partial(cloud, i, s)))
    for i in range(int(seconds * 15)):
        s = t0 + i * 66_666_667
        events += [
            (s, "/zed/zed_node/rgb/image_rect_color", img_t, partial(image, i, s, "bgra8")),
            (s, "/zed/zed_node/depth/depth_registered", img_t, partial(image, i, s, "32FC1")),
            (s, "/zed/zed_node/rgb/camera_info", info_t, partial(camera_info, s)),
            (s, "/zed/zed_node/depth/camera_info", info_t, partial(camera_info, s)),
        ]
    for i in range(int(seconds * 20) + 2):
        s = t0 - 50_000_000 + i * 50_000_000
        events.append(
            (s, "/lio_sam/mapping/odometry", "nav_msgs/msg/Odometry", partial(odometry, i, s))
        )
    events.sort(key=lambda e: e[0])
    with path.open("wb") as f:
        w = Writer(f, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="trailmap bench")
        schemas: dict[str, int] = {}
        chans: dict[str, int] = {}
        for stamp, topic, msgtype, make in events:
            if topic not in chans:
                if msgtype not in schemas:
                    text = ts.generate_msgdef(msgtype, ros_version=2)[0].encode()
                    schemas[msgtype] = w.register_schema(msgtype, "ros2msg", text)
                chans[topic] = w.register_channel(topic, "cdr", schemas[msgtype])
            data = bytes(ts.serialize_cdr(make(), msgtype))
            w.add_message(chans[topic], stamp + 2_000_000, data, stamp + 2_000_000)
        w.finish()
    return path


def bare(path: Path, topics: list[str]) -> tuple[float, int, int]:
    """Seconds, messages and payload bytes of the bare mcap reader over ``topics``."""
    from mcap.reader import make_reader

    t = time.perf_counter()
    n = size = 0
    with path.open("rb") as f:
        for _schema, _channel, msg in make_reader(f).iter_messages(topics=topics):
            n += 1
            size += len(msg.data)
    return time.perf_counter() - t, n, size


def decoded(path: Path) -> tuple[float, int, dict[str, float], dict[str, int]]:
    """Seconds and messages of trailmap.io: read, deserialise and decode to numpy."""
    t = time.perf_counter()
    per_role: dict[str, float] = {}
    counts: dict[str, int] = {}
    n = 0
    with open_log(path) as r:
        roles = roles_for(r)
        by_topic = {t: role for role, t in roles.topics.items()}
        topics = [t for t, role in by_topic.items() if role in DECODERS]
        for m in r.messages(topics):
            role = by_topic[m.topic]
            t1 = time.perf_counter()
            DECODERS[role](m.msg)
            per_role[role] = per_role.get(role, 0.0) + time.perf_counter() - t1
            counts[role] = counts.get(role, 0) + 1
            n += 1
    return time.perf_counter() - t, n, per_role, counts


def frames_api(path: Path, decode: bool = True) -> tuple[float, int, int]:
    """Seconds, RGB-D frames and scans through the frame API: the trajectory pass, then one
    pass pairing RGB-D and ordering scans (``iter_sensor_frames``). ``decode=False`` is what
    build-map's reading thread does (its branches decode the frames)."""
    t = time.perf_counter()
    with open_log(path) as r:
        roles = roles_for(r)
        traj, _ = load_trajectory(r, roles)
        frames = scans = 0
        for item in iter_sensor_frames(r, roles, trajectory=traj, decode=decode):
            if isinstance(item, LidarScan | EncodedScan):
                scans += 1
            else:
                frames += 1
    return time.perf_counter() - t, frames, scans


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", nargs="?", type=Path, default=None)
    ap.add_argument("--seconds", type=float, default=20.0, help="synthetic recording length")
    ap.add_argument("--repeat", type=int, default=2, help="runs per measurement (best kept)")
    ap.add_argument("--synthetic", action="store_true", help="ignore the sample, synthesise")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    tmp = None
    synthetic = False
    path = args.log or (DEFAULT_LOG if DEFAULT_LOG.exists() and not args.synthetic else None)
    if path is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_io_")
        t = time.perf_counter()
        path = write_synthetic(Path(tmp.name) / "synthetic.mcap", args.seconds)
        print(f"wrote synthetic {args.seconds:.0f} s recording in {time.perf_counter() - t:.1f} s")
        synthetic = True
    if path.suffix != ".mcap":
        raise SystemExit(f"{path}: the bare-reader baseline needs a standalone .mcap file")
    try:
        with open_log(path) as r:
            roles = roles_for(r)
            topics = sorted({t for role, t in roles.topics.items() if role in DECODERS})
            duration = r.duration_s
        bare(path, topics)  # warm the page cache
        runs_bare = [bare(path, topics) for _ in range(args.repeat)]
        runs_dec = [decoded(path) for _ in range(args.repeat)]
        runs_frames = [frames_api(path) for _ in range(args.repeat)]
        runs_reading = [frames_api(path, decode=False) for _ in range(args.repeat)]
        t_bare, n_bare, size = min(runs_bare)
        t_dec, n_dec, per_role, counts = min(runs_dec, key=lambda x: x[0])
        t_frames, n_frames, n_scans = min(runs_frames)
        ratio = t_dec / t_bare
        result = {
            "log": str(path) if not synthetic else f"synthetic {args.seconds:.0f} s",
            "file_mb": round(path.stat().st_size / 1e6, 1),
            "duration_s": round(duration, 2),
            "messages": n_dec,
            "payload_mb": round(size / 1e6, 1),
            "bare_s": round(t_bare, 3),
            "decode_s": round(t_dec, 3),
            "ratio": round(ratio, 2),
            "target_ratio": TARGET_RATIO,
            "meets_target": ratio <= TARGET_RATIO,
            "decode_mb_per_s": round(size / 1e6 / t_dec, 1),
            "realtime_factor": round(duration / t_dec, 1) if t_dec else None,
            "decode_ms_per_message": {
                k: round(1e3 * per_role[k] / counts[k], 3) for k in sorted(per_role)
            },
            "frames_api_s": round(t_frames, 3),
            "reading_thread_s": round(min(runs_reading)[0], 3),
            "rgbd_frames": n_frames,
            "scans": n_scans,
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "python": platform.python_version(),
            "machine": platform.machine(),
        }
        assert n_bare == n_dec, f"bare reader saw {n_bare} messages, trailmap.io {n_dec}"
    finally:
        if tmp is not None:
            tmp.cleanup()
    print(f"{'log':<22}{result['log']}")
    for key in (
        "file_mb",
        "payload_mb",
        "messages",
        "bare_s",
        "decode_s",
        "ratio",
        "decode_mb_per_s",
        "realtime_factor",
        "frames_api_s",
        "reading_thread_s",
        "rgbd_frames",
        "scans",
        "peak_rss_mb",
    ):
        print(f"{key:<22}{result[key]}")
    for role, ms in result["decode_ms_per_message"].items():
        print(f"  decode {role:<14}{ms:.3f} ms/message")
    print(f"target ratio <= {TARGET_RATIO}: {'met' if result['meets_target'] else 'NOT met'}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
