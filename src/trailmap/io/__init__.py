"""Reading robot logs: open (MCAP, ROS1 .bag, ROS2 bag folders), detect topic roles, decode
to numpy, align in time and interpolate poses. The only code that knows bag formats.

Writing (MCAP, ROS1 .bag, rosbag2) lives in :mod:`trailmap.io.writer`, not imported here.
"""

from trailmap.io.decode import (
    CorruptMessage,
    UnsupportedMessage,
    decode_camera_info,
    decode_compressed_depth,
    decode_compressed_image,
    decode_depth,
    decode_image,
    decode_labels,
    decode_odometry,
    decode_pointcloud2,
    decode_rgb,
    decode_tf,
)
from trailmap.io.frames import (
    PoseReport,
    RGBDReport,
    ScanReport,
    iter_lidar_scans,
    iter_rgbd_frames,
    iter_sensor_frames,
    load_trajectory,
)
from trailmap.io.info import LogInfo, describe, info_renderables, inspect_log, print_info
from trailmap.io.reader import LogReader, Message, ReadReport, TopicInfo, detect_format, open_log
from trailmap.io.roles import ROLE_FLAGS, ROLES, RoleAssignment, detect_roles, roles_for
from trailmap.io.tf import Extrinsic, TfBuffer, load_tf, resolve_extrinsic, sensor_frame

__all__ = [
    "ROLES",
    "ROLE_FLAGS",
    "CorruptMessage",
    "Extrinsic",
    "LogInfo",
    "LogReader",
    "Message",
    "PoseReport",
    "RGBDReport",
    "ReadReport",
    "RoleAssignment",
    "ScanReport",
    "TfBuffer",
    "TopicInfo",
    "UnsupportedMessage",
    "decode_camera_info",
    "decode_compressed_depth",
    "decode_compressed_image",
    "decode_depth",
    "decode_image",
    "decode_labels",
    "decode_odometry",
    "decode_pointcloud2",
    "decode_rgb",
    "decode_tf",
    "describe",
    "detect_format",
    "detect_roles",
    "info_renderables",
    "inspect_log",
    "iter_lidar_scans",
    "iter_rgbd_frames",
    "iter_sensor_frames",
    "load_tf",
    "load_trajectory",
    "open_log",
    "print_info",
    "resolve_extrinsic",
    "roles_for",
    "sensor_frame",
]
