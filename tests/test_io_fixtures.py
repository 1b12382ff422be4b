"""Builders of small real logs for the io tests (ROS1 .bag, rosbag2 sqlite3/mcap, MCAP files).

Messages are built with rosbags' typestores (ROS1 Noetic or ROS2) and written with rosbags'
writers or the mcap library's Writer. The scenario is deterministic so decoded values can be
compared against what was written. Other test modules import the builders from here.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from rosbags.typesys import Stores, get_typestore

from trailmap.io.reader import add_tf_types

T0 = 1_700_000_000_000_000_000  # wall-clock-like start (ns)
LOG_DELAY = 30_000_000  # log time = header stamp + 30 ms
W, H = 32, 18  # camera image size
N_POINTS = 400  # LiDAR points per scan


def store(ros1: bool) -> Any:
    """A typestore (Noetic or latest ROS2) with tf2_msgs/TFMessage and ROS1 tf/tfMessage."""
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.LATEST)
    add_tf_types(ts)
    return ts


@dataclass(frozen=True)
class Item:
    topic: str
    msgtype: str
    log_time: int
    msg: Any


class Msgs:
    """Message constructors for one typestore (ROS1 and ROS2 differ in Header and CameraInfo)."""

    def __init__(self, ts: Any, ros1: bool) -> None:
        self.ts, self.ros1 = ts, ros1
        self.T = ts.types

    def header(self, stamp: int, frame: str) -> Any:
        t = self.T["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9)
        if self.ros1:
            return self.T["std_msgs/msg/Header"](seq=0, stamp=t, frame_id=frame)
        return self.T["std_msgs/msg/Header"](stamp=t, frame_id=frame)

    def field(self, name: str, offset: int, datatype: int, count: int = 1) -> Any:
        return self.T["sensor_msgs/msg/PointField"](
            name=name, offset=offset, datatype=datatype, count=count
        )

    def cloud(
        self,
        stamp: int,
        frame: str,
        data: np.ndarray,
        fields: list[Any],
        *,
        width: int,
        height: int = 1,
        point_step: int,
        row_step: int | None = None,
        bigendian: bool = False,
    ) -> Any:
        return self.T["sensor_msgs/msg/PointCloud2"](
            header=self.header(stamp, frame),
            height=height,
            width=width,
            fields=fields,
            is_bigendian=bigendian,
            point_step=point_step,
            row_step=row_step if row_step is not None else width * point_step,
            data=np.frombuffer(bytes(data), dtype=np.uint8),
            is_dense=False,
        )

    def image(
        self,
        stamp: int,
        frame: str,
        arr: np.ndarray,
        encoding: str,
        *,
        pad: int = 0,
        bigendian: bool = False,
    ) -> Any:
        h, w = arr.shape[:2]
        a = arr.astype(arr.dtype.newbyteorder(">" if bigendian else "<"))
        rows = a.reshape(h, -1).view(np.uint8)
        if pad:
            rows = np.hstack([rows, np.full((h, pad), 0xAB, np.uint8)])
        return self.T["sensor_msgs/msg/Image"](
            header=self.header(stamp, frame),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=bigendian,
            step=rows.shape[1],
            data=np.ascontiguousarray(rows).reshape(-1),
        )

    def compressed(self, stamp: int, frame: str, payload: bytes, fmt: str) -> Any:
        return self.T["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp, frame),
            format=fmt,
            data=np.frombuffer(payload, dtype=np.uint8),
        )

    def camera_info(self, stamp: int, frame: str, w: int, h: int, fx: float) -> Any:
        k = np.array([fx, 0, w / 2, 0, fx, h / 2, 0, 0, 1], dtype=np.float64)
        r = np.eye(3).reshape(-1)
        p = np.array([fx, 0, w / 2, 0, 0, fx, h / 2, 0, 0, 0, 1, 0], dtype=np.float64)
        d = np.array([0.01, -0.02, 0, 0, 0], dtype=np.float64)
        names = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        return self.T["sensor_msgs/msg/CameraInfo"](
            header=self.header(stamp, frame),
            height=h,
            width=w,
            distortion_model="plumb_bob",
            **dict(zip(names, (d, k, r, p), strict=True)),
            binning_x=0,
            binning_y=0,
            roi=roi,
        )

    def odometry(self, stamp: int, frame: str, child: str, pos, quat) -> Any:
        g = self.T
        pose = g["geometry_msgs/msg/Pose"](
            position=g["geometry_msgs/msg/Point"](x=pos[0], y=pos[1], z=pos[2]),
            orientation=g["geometry_msgs/msg/Quaternion"](
                x=quat[0], y=quat[1], z=quat[2], w=quat[3]
            ),
        )
        cov = np.zeros(36, dtype=np.float64)
        twist = g["geometry_msgs/msg/Twist"](
            linear=g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
            angular=g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
        )
        return g["nav_msgs/msg/Odometry"](
            header=self.header(stamp, frame),
            child_frame_id=child,
            pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
            twist=g["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
        )

    def pose(self, stamp: int, frame: str, pos, quat, *, covariance: bool = False) -> Any:
        """geometry_msgs/PoseStamped, or PoseWithCovarianceStamped with ``covariance``."""
        g = self.T
        pose = g["geometry_msgs/msg/Pose"](
            position=g["geometry_msgs/msg/Point"](x=pos[0], y=pos[1], z=pos[2]),
            orientation=g["geometry_msgs/msg/Quaternion"](
                x=quat[0], y=quat[1], z=quat[2], w=quat[3]
            ),
        )
        if covariance:
            return g["geometry_msgs/msg/PoseWithCovarianceStamped"](
                header=self.header(stamp, frame),
                pose=g["geometry_msgs/msg/PoseWithCovariance"](
                    pose=pose, covariance=np.zeros(36, dtype=np.float64)
                ),
            )
        return g["geometry_msgs/msg/PoseStamped"](header=self.header(stamp, frame), pose=pose)

    def tf(self, stamp: int, edges: list[tuple[str, str, tuple, tuple]], old: bool = False) -> Any:
        g = self.T
        transforms = [
            g["geometry_msgs/msg/TransformStamped"](
                header=self.header(stamp, parent),
                child_frame_id=child,
                transform=g["geometry_msgs/msg/Transform"](
                    translation=g["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                    rotation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                ),
            )
            for parent, child, t, q in edges
        ]
        name = "tf/msg/tfMessage" if old else "tf2_msgs/msg/TFMessage"
        return g[name](transforms=transforms)


# ---------------------------------------------------------------------------------------------
# Deterministic content


def velodyne_points(k: int) -> np.ndarray:
    """Structured points of scan ``k`` in the Velodyne ROS1 layout (32-byte points, padding)."""
    dt = np.dtype(
        {
            "names": ["x", "y", "z", "intensity", "ring", "time"],
            "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
            "offsets": [0, 4, 8, 16, 20, 24],
            "itemsize": 32,
        }
    )
    a = np.zeros(N_POINTS, dtype=dt)
    i = np.arange(N_POINTS)
    a["x"] = np.cos(i * 0.05) * (5 + k)
    a["y"] = np.sin(i * 0.05) * (5 + k)
    a["z"] = (i % 32) * 0.1 - 1.0
    a["intensity"] = i % 100
    a["ring"] = i % 32
    a["time"] = i / N_POINTS * 0.1
    a["x"][::50] = np.nan  # no-return points
    return a


def velodyne_fields(m: Msgs) -> list[Any]:
    return [
        m.field("x", 0, 7),
        m.field("y", 4, 7),
        m.field("z", 8, 7),
        m.field("intensity", 16, 7),
        m.field("ring", 20, 4),
        m.field("time", 24, 7),
    ]


def rgb_pixels(k: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB test pattern of frame ``k``."""
    v, u = np.mgrid[0:H, 0:W]
    return np.stack([(u * 7 + k) % 256, (v * 13) % 256, (u + v + 50 * k) % 256], 2).astype(np.uint8)


def depth_m(k: int) -> np.ndarray:
    """(H, W) float32 depth (m) of frame ``k``; one NaN and one +inf pixel."""
    v, u = np.mgrid[0:H, 0:W]
    d = (1.0 + 0.05 * u + 0.02 * v + 0.1 * k).astype(np.float32)
    d[0, 0] = np.nan
    d[1, 1] = np.inf
    return d


def label_pixels(k: int) -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W]
    return ((u // 4 + v // 4 + k) % 8).astype(np.uint8)


def pose_at(stamp: int) -> tuple[np.ndarray, np.ndarray]:
    """Odometry pose at ``stamp``: 1 m/s along x, yaw 0.1 rad/s."""
    t = (stamp - T0) * 1e-9
    yaw = 0.1 * t
    return np.array([t, 0.0, 0.0]), np.array([0, 0, np.sin(yaw / 2), np.cos(yaw / 2)])


NAMING = {
    "ros1": {
        "rgb": "/zed2i/zed_node/rgb/image_rect_color",
        "rgb_info": "/zed2i/zed_node/rgb/camera_info",
        "depth": "/zed2i/zed_node/depth/depth_registered",
        "depth_info": "/zed2i/zed_node/depth/camera_info",
        "left": "/zed2i/zed_node/left/image_rect_color",
        "frame": "zed2i_left_camera_optical_frame",
    },
    "ros2": {
        "rgb": "/zed/zed_node/rgb/image_rect_color",
        "rgb_info": "/zed/zed_node/rgb/camera_info",
        "depth": "/zed/zed_node/depth/depth_registered",
        "depth_info": "/zed/zed_node/depth/camera_info",
        "left": "/zed/zed_node/left/image_rect_color",
        "frame": "zed_left_camera_optical_frame",
    },
    "ros2_v51": {
        "rgb": "/zed/zed_node/rgb/color/rect/image",
        "rgb_info": "/zed/zed_node/rgb/color/rect/camera_info",
        "depth": "/zed/zed_node/depth/depth_registered",
        "depth_info": "/zed/zed_node/depth/camera_info",
        "left": "/zed/zed_node/left/color/rect/image",
        "frame": "zed_left_camera_optical_frame",
    },
}
LIDAR = "/velodyne_points"
ODOM = "/lio_sam/mapping/odometry"
LABELS = "/ground_truth/labels"


def scenario(
    ros1: bool,
    naming: str = "ros2",
    *,
    seconds: float = 1.0,
    ts: Any = None,
    old_tf: bool = False,
) -> tuple[Any, list[Item]]:
    """A small recording: LiDAR 10 Hz, RGB (bgra8) + depth (32FC1) + labels 5 Hz, odometry
    20 Hz (one out-of-order pair in log order), camera_info, tf_static, plus distractors."""
    ts = ts or store(ros1)
    m = Msgs(ts, ros1)
    names = NAMING[naming]
    items: list[Item] = []

    def add(topic: str, msgtype: str, stamp: int, msg: Any, delay: int = LOG_DELAY) -> None:
        items.append(Item(topic, msgtype, stamp + delay, msg))

    n_lidar = int(seconds * 10)
    for k in range(n_lidar):
        stamp = T0 + k * 100_000_000 + 5_000_000
        add(
            LIDAR,
            "sensor_msgs/msg/PointCloud2",
            stamp,
            m.cloud(
                stamp,
                "velodyne",
                velodyne_points(k).tobytes(),
                velodyne_fields(m),
                width=N_POINTS,
                point_step=32,
            ),
        )
        add(
            "/lio_sam/mapping/cloud_registered",
            "sensor_msgs/msg/PointCloud2",
            stamp,
            m.cloud(
                stamp,
                "odom",
                velodyne_points(k)[:10].tobytes(),
                velodyne_fields(m),
                width=10,
                point_step=32,
            ),
        )
    n_cam = int(seconds * 5)
    for k in range(n_cam):
        stamp = T0 + k * 200_000_000 + 10_000_000
        frame = names["frame"]
        bgra = np.dstack([rgb_pixels(k)[:, :, ::-1], np.full((H, W), 255, np.uint8)])
        add(names["rgb"], "sensor_msgs/msg/Image", stamp, m.image(stamp, frame, bgra, "bgra8"))
        add(names["left"], "sensor_msgs/msg/Image", stamp, m.image(stamp, frame, bgra, "bgra8"))
        add(
            names["depth"],
            "sensor_msgs/msg/Image",
            stamp + 1_000_000,
            m.image(stamp + 1_000_000, frame, depth_m(k), "32FC1"),
        )
        add(LABELS, "sensor_msgs/msg/Image", stamp, m.image(stamp, frame, label_pixels(k), "mono8"))
        add(
            names["rgb_info"],
            "sensor_msgs/msg/CameraInfo",
            stamp,
            m.camera_info(stamp, frame, W, H, 20.0),
        )
        add(
            names["depth_info"],
            "sensor_msgs/msg/CameraInfo",
            stamp,
            m.camera_info(stamp, frame, W, H, 20.0),
        )
    n_odom = int(seconds * 20) + 4
    for k in range(n_odom):
        stamp = T0 - 100_000_000 + k * 50_000_000
        pos, quat = pose_at(stamp)
        delay = LOG_DELAY + (60_000_000 if k == 5 else 0)  # k=5 logged after k=6
        add(
            ODOM,
            "nav_msgs/msg/Odometry",
            stamp,
            m.odometry(stamp, "odom", "odom_mapping", pos, quat),
            delay,
        )
        add(
            "/odometry/imu",
            "nav_msgs/msg/Odometry",
            stamp,
            m.odometry(stamp, "odom", "base_link", pos, quat),
            delay,
        )
    tf_type = "tf/msg/tfMessage" if old_tf else "tf2_msgs/msg/TFMessage"
    static = m.tf(
        T0,
        [
            ("base_link", "velodyne", (0.1, 0.0, 0.5), (0, 0, 0, 1)),
            ("base_link", "zed_base", (0.3, 0.0, 0.3), (0, 0, 0, 1)),
            ("zed_base", names["frame"], (0.0, 0.06, 0.0), (-0.5, 0.5, -0.5, 0.5)),
        ],
        old=old_tf,
    )
    add("/tf_static", tf_type, T0, static, 0)
    for k in range(5):
        stamp = T0 + k * 200_000_000
        pos, quat = pose_at(stamp)
        add(
            "/tf",
            tf_type,
            stamp,
            m.tf(stamp, [("odom", "base_link", tuple(pos), tuple(quat))], old=old_tf),
        )
    items.sort(key=lambda it: it.log_time)
    return ts, items


FOOTPRINT_Z = 0.12  # base_footprint -> base_link height in pose_scenario (m)


def pose_scenario(
    ros1: bool,
    *,
    odometry: bool = True,
    tf: bool = True,
    poses: bool = True,
    map_frame: bool = True,
    seconds: float = 1.0,
) -> tuple[Any, list[Item]]:
    """Poses recorded every way robots do, 20 Hz, motion of :func:`pose_at`:

    - ``/odom`` nav_msgs/Odometry odom -> base_footprint (``odometry``);
    - ``/tf`` odom -> base_footprint and, with ``map_frame``, map -> odom (a constant 2 m
      offset that changes once: a localisation correction), and ``/tf_static``
      base_footprint -> base_link (z = FOOTPRINT_Z) and base_link -> velodyne (``tf``);
    - ``/slam_pose`` PoseStamped and ``/amcl_pose`` PoseWithCovarianceStamped in odom (``poses``);
    - a LiDAR topic so the log has something to place.
    """
    ts = store(ros1)
    m = Msgs(ts, ros1)
    items: list[Item] = []
    n = int(seconds * 20) + 1
    tf_type = "tf2_msgs/msg/TFMessage"
    if tf:
        static = m.tf(
            T0,
            [
                ("base_footprint", "base_link", (0.0, 0.0, FOOTPRINT_Z), (0, 0, 0, 1)),
                ("base_link", "velodyne", (0.1, 0.0, 0.5), (0, 0, 0, 1)),
            ],
        )
        items.append(Item("/tf_static", tf_type, T0, static))
    for k in range(n):
        stamp = T0 + k * 50_000_000
        pos, quat = pose_at(stamp)
        log = stamp + LOG_DELAY
        if odometry:
            msg = m.odometry(stamp, "odom", "base_footprint", pos, quat)
            items.append(Item("/odom", "nav_msgs/msg/Odometry", log, msg))
        if tf:
            edges = [("odom", "base_footprint", tuple(pos), tuple(quat))]
            if map_frame:
                x = 2.0 if k < n // 2 else 2.5
                edges.append(("map", "odom", (x, 0.0, 0.0), (0, 0, 0, 1)))
            items.append(Item("/tf", tf_type, log, m.tf(stamp, edges)))
        if poses:
            items.append(
                Item(
                    "/slam_pose",
                    "geometry_msgs/msg/PoseStamped",
                    log,
                    m.pose(stamp, "odom", pos, quat),
                )
            )
            items.append(
                Item(
                    "/amcl_pose",
                    "geometry_msgs/msg/PoseWithCovarianceStamped",
                    log,
                    m.pose(stamp, "odom", pos, quat, covariance=True),
                )
            )
        if k % 2 == 0:
            cloud = m.cloud(
                stamp,
                "velodyne",
                velodyne_points(k).tobytes(),
                velodyne_fields(m),
                width=N_POINTS,
                point_step=32,
            )
            items.append(Item(LIDAR, "sensor_msgs/msg/PointCloud2", log, cloud))
    items.sort(key=lambda it: it.log_time)
    return ts, items


# ---------------------------------------------------------------------------------------------
# Writers


def write_ros1_bag(path: Path, ts: Any, items: list[Item]) -> Path:
    from rosbags.rosbag1 import Writer

    with Writer(path) as w:
        conns: dict[str, Any] = {}
        for it in items:
            if it.topic not in conns:
                conns[it.topic] = w.add_connection(it.topic, it.msgtype, typestore=ts)
            w.write(conns[it.topic], it.log_time, ts.serialize_ros1(it.msg, it.msgtype))
    return path


def write_ros2_bag(path: Path, ts: Any, items: list[Item], storage: str = "sqlite3") -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns: dict[str, Any] = {}
        for it in items:
            if it.topic not in conns:
                conns[it.topic] = w.add_connection(it.topic, it.msgtype, typestore=ts)
            w.write(conns[it.topic], it.log_time, ts.serialize_cdr(it.msg, it.msgtype))
    return path


def ros1_name(msgtype: str) -> str:
    return msgtype.replace("/msg/", "/")


def write_mcap(
    path: Path,
    ts: Any,
    items: list[Item],
    profile: str = "ros2",
    *,
    chunk_size: int = 64 * 1024,
    raw: dict[str, bytes] | None = None,
    schema_override: dict[str, tuple[str, str, bytes]] | None = None,
    compression: str = "zstd",
    enable_crcs: bool = True,
) -> Path:
    """Standalone MCAP with the mcap library's Writer and rosbags-serialised payloads.

    ``raw`` replaces the payload of the first message of a topic (corruption tests);
    ``schema_override`` maps a topic to (schema name, encoding, data).
    """
    from mcap.writer import CompressionType, Writer

    ros1 = profile == "ros1"
    raw = dict(raw or {})
    with path.open("wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=CompressionType[compression.upper()],
                   enable_crcs=enable_crcs)
        w.start(profile=profile, library="trailmap-tests")
        schemas: dict[str, int] = {}
        chans: dict[str, int] = {}
        for it in items:
            if it.topic not in chans:
                if schema_override and it.topic in schema_override:
                    name, enc, data = schema_override[it.topic]
                    sid = w.register_schema(name, enc, data)
                else:
                    if it.msgtype not in schemas:
                        text, _ = ts.generate_msgdef(it.msgtype, ros_version=1 if ros1 else 2)
                        name = ros1_name(it.msgtype) if ros1 else it.msgtype
                        schemas[it.msgtype] = w.register_schema(
                            name, "ros1msg" if ros1 else "ros2msg", text.encode()
                        )
                    sid = schemas[it.msgtype]
                chans[it.topic] = w.register_channel(it.topic, "ros1" if ros1 else "cdr", sid)
            if it.topic in raw:
                data = raw.pop(it.topic)
            elif ros1:
                data = bytes(ts.serialize_ros1(it.msg, it.msgtype))
            else:
                data = bytes(ts.serialize_cdr(it.msg, it.msgtype))
            w.add_message(chans[it.topic], it.log_time, data, it.log_time)
        w.finish()
    return path


def build(kind: str, folder: Path, *, seconds: float = 1.0) -> Path:
    """One log of ``kind``: ros1_bag, ros2_sqlite3, ros2_mcap, mcap_ros2, mcap_ros1."""
    ros1 = kind in ("ros1_bag", "mcap_ros1")
    naming = "ros1" if ros1 else ("ros2_v51" if kind == "ros2_mcap" else "ros2")
    ts, items = scenario(ros1, naming, seconds=seconds, old_tf=kind == "mcap_ros1")
    if kind == "ros1_bag":
        return write_ros1_bag(folder / "run.bag", ts, items)
    if kind in ("ros2_sqlite3", "ros2_mcap"):
        return write_ros2_bag(folder / kind, ts, items, kind.split("_")[1])
    return write_mcap(folder / f"{kind}.mcap", ts, items, "ros1" if ros1 else "ros2")


KINDS = ("ros1_bag", "ros2_sqlite3", "ros2_mcap", "mcap_ros2", "mcap_ros1")


def compressed_depth_payload(depth: np.ndarray, encoding: str) -> bytes:
    """image_transport compressedDepth encoder (ConfigHeader + PNG), as the C++ plugin does."""
    if encoding == "32FC1":
        z0, dmax = 100.0, 10.0
        qa = np.float32(z0 * (z0 + 1.0))
        qb = np.float32(1.0 - qa / dmax)
        inv = np.zeros(depth.shape, dtype=np.uint16)
        ok = np.isfinite(depth) & (depth > 0) & (depth < dmax)
        inv[ok] = (qa / depth[ok] + qb).astype(np.uint16)
        header = struct.pack("<iff", 0, qa, qb)
        return header + cv2.imencode(".png", inv)[1].tobytes()
    mm = depth.astype(np.uint16)
    return struct.pack("<iff", 0, 0.0, 0.0) + cv2.imencode(".png", mm)[1].tobytes()


def test_builders_write_readable_logs(tmp_path: Path) -> None:
    """Each builder's output is recognised by rosbags or mcap as the format it claims."""
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    for kind in KINDS:
        path = build(kind, tmp_path, seconds=0.4)
        if kind.startswith("mcap"):
            with path.open("rb") as f:
                r = make_reader(f)
                assert r.get_header().profile == ("ros1" if kind == "mcap_ros1" else "ros2")
                assert r.get_summary().statistics.message_count > 20
        else:
            with AnyReader([path]) as r:
                assert r.message_count > 20
                assert "/velodyne_points" in r.topics
