"""ROS message dicts of the simulated sensors (ROS2 field names; the writer adapts them for
ROS1): Velodyne PointCloud2 and VelodyneScan packets, ZED images and camera info, odometry and
poses. Stamps are nanoseconds; frames are the sensors' own (REP-103)."""

from __future__ import annotations

import struct

import cv2
import numpy as np

from trailmap.io.velodyne import (
    HDL32E_LASER_OF_RING,
    encode_hdl32e,
    velodyne_scan_msg,
)
from trailmap.io.writer import header, pointcloud2_msg
from trailmap.sim.config import LidarConfig
from trailmap.sim.sensors import Hdl32e, LidarScanData
from trailmap.types import CameraIntrinsics

POINT_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "ring", "time"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
        "offsets": [0, 4, 8, 12, 16, 18],
        "itemsize": 22,
    }
)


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
        return image_msg(stamp_ns, frame_id, _millimetres(depth), "16UC1")
    return image_msg(stamp_ns, frame_id, depth.astype("<f4"), "32FC1")


def _millimetres(depth: np.ndarray) -> np.ndarray:
    """Depth (m, NaN invalid) as 16UC1 whole millimetres (0 invalid)."""
    return np.round(np.nan_to_num(depth * 1000.0, nan=0.0).clip(0, 65535)).astype("<u2")


def compressed_image_msg(stamp_ns: int, frame_id: str, fmt: str, data: bytes) -> dict:
    """sensor_msgs/CompressedImage: ``data`` in ``fmt`` (image_transport's format string)."""
    return {"header": header(stamp_ns, frame_id), "format": fmt,
            "data": np.frombuffer(data, np.uint8)}


def _encoded(ext: str, image: np.ndarray, params: list[int]) -> bytes:
    ok, buf = cv2.imencode(ext, image, params)
    if not ok:  # pragma: no cover - cv2 encodes any uint8/uint16 array
        raise ValueError(f"cv2 could not encode a {image.dtype} {image.shape} image as {ext}")
    return buf.tobytes()


def jpeg_msg(stamp_ns: int, frame_id: str, bgr: np.ndarray, quality: int) -> dict:
    """A BGR (H, W, 3) uint8 image as image_transport's ``compressed`` JPEG."""
    data = _encoded(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return compressed_image_msg(stamp_ns, frame_id, "bgr8; jpeg compressed bgr8", data)


def png_mono8_msg(stamp_ns: int, frame_id: str, image: np.ndarray) -> dict:
    """A mono8 (H, W) image (class ids) as image_transport's ``compressed`` PNG (lossless)."""
    data = _encoded(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    return compressed_image_msg(stamp_ns, frame_id, "mono8; png compressed mono8", data)


def compressed_depth_msg(stamp_ns: int, frame_id: str, depth: np.ndarray, encoding: str,
                         depth_max: float) -> dict:
    """Depth (H, W) float32 metres, NaN invalid, as image_transport's ``compressedDepth``: a
    12-byte header (int32 format, float32 quantA, quantB), then a 16-bit PNG. 16UC1 stores
    millimetres; 32FC1 the inverse depth quantised as the transport does by default
    (quantA / d + quantB with quantisation 100, 0 for invalid or beyond ``depth_max``)."""
    if encoding == "16UC1":
        head, image = struct.pack("<iff", 0, 0.0, 0.0), _millimetres(depth)
    else:
        quant_a = np.float32(100.0 * (100.0 + depth_max))
        quant_b = np.float32(1.0 - quant_a / np.float32(depth_max))
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = quant_a / depth + quant_b
        ok = np.isfinite(depth) & (depth > 0) & (depth < depth_max)
        image = np.where(ok, inv, 0.0).clip(0, 65535).astype(np.uint16)
        head = struct.pack("<iff", 0, float(quant_a), float(quant_b))
    data = head + _encoded(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    return compressed_image_msg(stamp_ns, frame_id, f"{encoding}; compressedDepth png", data)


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
