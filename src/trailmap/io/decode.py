"""Deserialised ROS messages (rosbags objects, ROS1 or ROS2) -> numpy and trailmap types.

All decoders are vectorised. Colour images come out as (H, W, 3) uint8 in RGB order, depth as
(H, W) float32 metres with NaN where invalid, PointCloud2 as a :class:`LidarScan` in the sensor
frame. Two error kinds: :class:`CorruptMessage` (this message is inconsistent: skip and count it)
and :class:`UnsupportedMessage` (the topic's format cannot be used at all: stop and say so).
"""

from __future__ import annotations

import struct
from functools import lru_cache
from typing import Any, NamedTuple

import cv2
import numpy as np

from trailmap.errors import InputError
from trailmap.types import CameraIntrinsics, LidarScan


class CorruptMessage(InputError):
    """A message whose content is inconsistent (sizes, offsets, undecodable payload)."""


class UnsupportedMessage(InputError):
    """A message format this reader cannot turn into numpy (encoding, missing fields)."""


# PointField datatypes -> numpy type codes
_PF_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
TIME_FIELDS = ("time", "t", "timestamp", "time_stamp", "offset_time", "time_offset", "ts")
RING_FIELDS = ("ring", "laser_id", "line", "channel")
INTENSITY_FIELDS = ("intensity", "i", "reflectivity")

# Image encodings -> (numpy type code, channels)
IMAGE_ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
    "mono8": ("u1", 1),
    "8uc1": ("u1", 1),
    "8uc3": ("u1", 3),
    "8uc4": ("u1", 4),
    "mono16": ("u2", 1),
    "16uc1": ("u2", 1),
    "16sc1": ("i2", 1),
    "32fc1": ("f4", 1),
    "64fc1": ("f8", 1),
}
_BGR_ORDER = {"bgr8", "bgra8", "8uc3", "8uc4"}


def stamp_ns(header: Any) -> int:
    """Header stamp (ROS1 or ROS2) as integer nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def frame_id(name: str) -> str:
    """Frame id without the leading slash of old ROS1 bags (``/velodyne`` -> ``velodyne``)."""
    return name.lstrip("/")


def _bytes(data: Any) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype != np.uint8 else data.reshape(-1)
    return np.frombuffer(data, dtype=np.uint8)


# --------------------------------------------------------------------------------------------
# PointCloud2


def pointcloud2_dtype(fields: Any, point_step: int, big_endian: bool) -> np.dtype:
    """A structured dtype of one point (itemsize ``point_step``) from PointField entries."""
    key = tuple((str(f.name), int(f.offset), int(f.datatype), int(f.count)) for f in fields)
    return _cloud_dtype(key, int(point_step), bool(big_endian))


@lru_cache(maxsize=64)
def _cloud_dtype(
    fields: tuple[tuple[str, int, int, int], ...], point_step: int, big_endian: bool
) -> np.dtype:
    order = ">" if big_endian else "<"
    names: list[str] = []
    formats: list[Any] = []
    offsets: list[int] = []
    for name, offset, datatype, count in fields:
        code = _PF_TYPES.get(datatype)
        if code is None or count < 1 or not name or name in names:
            continue
        fmt = np.dtype(order + code)
        end = offset + fmt.itemsize * count
        if end > point_step:
            raise CorruptMessage(
                f"PointCloud2 field {name!r} ends at byte {end} beyond point_step {point_step}"
            )
        names.append(name)
        formats.append(fmt if count == 1 else (fmt, (count,)))
        offsets.append(offset)
    return np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
    )


def pointcloud2_array(msg: Any) -> np.ndarray:
    """The cloud as a flat structured array (height * width points), row padding removed."""
    h, w, step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    if step <= 0:
        raise CorruptMessage(f"PointCloud2 with point_step {step}")
    dtype = pointcloud2_dtype(msg.fields, step, bool(msg.is_bigendian))
    buf = _bytes(msg.data)
    row_step = row_step or w * step
    if row_step < w * step or len(buf) < h * row_step - (row_step - w * step):
        raise CorruptMessage(
            f"PointCloud2 data has {len(buf)} bytes, {h}x{w} points of {step} bytes need more"
        )
    if row_step == w * step or h == 1:
        return np.frombuffer(buf, dtype=dtype, count=h * w)
    rows = np.lib.stride_tricks.as_strided(buf, shape=(h, w * step), strides=(row_step, 1))
    return np.ascontiguousarray(rows).view(dtype).reshape(-1)


def pointcloud2_xyz(arr: np.ndarray) -> np.ndarray | None:
    """(N, 3) view of the x, y, z fields of a cloud's structured array, without a copy.

    Possible where x, y and z are scalar fields of one float type at consecutive offsets
    (``y`` right after ``x``, ``z`` right after ``y``: the layout of every common driver,
    whatever the other fields, padding or point_step); None otherwise.
    """
    fields = arr.dtype.fields or {}
    if not all(a in fields for a in "xyz"):
        return None
    (tx, ox), (ty, oy), (tz, oz) = (fields[a][:2] for a in "xyz")
    if not (tx == ty == tz and tx.kind == "f" and tx.shape == ()):
        return None
    if oy != ox + tx.itemsize or oz != oy + tx.itemsize:
        return None
    xyz = np.dtype({"names": ["xyz"], "formats": [(tx, (3,))], "offsets": [ox],
                    "itemsize": arr.dtype.itemsize})  # fmt: skip
    return arr.view(xyz)["xyz"]


def pointcloud2_fields(msg: Any) -> list[str]:
    """Field names of a PointCloud2 (``x``, ``y``, ``z``, ``intensity``, ``ring``, ...)."""
    return [f.name for f in msg.fields]


def _first(v: np.ndarray) -> np.ndarray:
    """A field's per-point values (the first element of a field with count > 1)."""
    return v[:, 0] if v.ndim > 1 else v


def _field(arr: np.ndarray, names: tuple[str, ...]) -> np.ndarray | None:
    have = arr.dtype.names or ()
    for n in names:
        if n in have:
            return _first(arr[n])
    return None


def relative_point_time(values: np.ndarray, stamp: int) -> np.ndarray:
    """Per-point time (s, float32) relative to ``stamp`` (ns), from relative or absolute sources.

    Floats are seconds, integers nanoseconds; each may be relative to the stamp or absolute:
    the reading that keeps the values closer to the stamp wins (a scan lasts ~0.1 s).
    """
    if values.size == 0:
        return values.astype(np.float32)
    if values.dtype.kind == "f":
        lo, hi = float(np.min(values)), float(np.max(values))
        if not (np.isfinite(lo) and np.isfinite(hi)):
            finite = values[np.isfinite(values)]
            if finite.size == 0:
                return values.astype(np.float32)
            lo, hi = float(finite.min()), float(finite.max())
        s = stamp * 1e-9
        if max(abs(lo - s), abs(hi - s)) < max(abs(lo), abs(hi)):
            return (values.astype(np.float64) - s).astype(np.float32)
        return np.ascontiguousarray(values, dtype=np.float32)
    lo_i, hi_i = int(np.min(values)), int(np.max(values))
    if max(abs(lo_i - stamp), abs(hi_i - stamp)) < max(abs(lo_i), abs(hi_i)):
        return ((values.astype(np.int64) - np.int64(stamp)) * 1e-9).astype(np.float32)
    return (values * 1e-9).astype(np.float32)


def decode_pointcloud2(msg: Any, stamp: int | None = None) -> LidarScan:
    """PointCloud2 -> :class:`LidarScan` (sensor frame, float32 metres), NaN points dropped.

    Intensity, ring and per-point time (s, relative to the scan stamp) are picked up under
    their common names; any of them may be None. The scan stamp (ns) is ``stamp`` when given
    (e.g. the log time of a message without header stamp), else the header stamp.
    """
    arr = pointcloud2_array(msg)
    have = arr.dtype.names or ()
    if not {"x", "y", "z"} <= set(have):
        raise UnsupportedMessage(
            f"PointCloud2 without x/y/z fields (it has {', '.join(have) or 'none'})"
        )
    if stamp is None:
        stamp = stamp_ns(msg.header)
    # One (N, 3) view of the buffer where the layout allows, copied once into float32 (else
    # one column per axis); NaN/inf rows are looked for only when there are any.
    pts = np.empty((len(arr), 3), dtype=np.float32)
    xyz = pointcloud2_xyz(arr)
    if xyz is not None:
        np.copyto(pts, xyz, casting="same_kind")
    else:
        for i, axis in enumerate("xyz"):
            pts[:, i] = _first(arr[axis])
    keep = None
    if not np.isfinite(pts).all():
        keep = np.isfinite(pts[:, 0] + pts[:, 1] + pts[:, 2])  # NaN/inf in any axis
        pts = pts[keep]

    def pick(v: np.ndarray | None, dtype: Any) -> np.ndarray | None:
        if v is None:
            return None
        return v.astype(dtype) if keep is None else v[keep].astype(dtype, copy=False)

    intensity = pick(_field(arr, INTENSITY_FIELDS), np.float32)
    ring = pick(_field(arr, RING_FIELDS), np.uint16)
    tvals = _field(arr, TIME_FIELDS)
    time = None
    if tvals is not None:
        sel = tvals if keep is None else tvals[keep]
        time = relative_point_time(sel, stamp)
    return LidarScan(
        stamp_ns=stamp,
        frame_id=frame_id(msg.header.frame_id),
        points=pts,
        intensity=intensity,
        ring=ring,
        time=time,
    )


# --------------------------------------------------------------------------------------------
# Images


def image_array(msg: Any) -> np.ndarray:
    """sensor_msgs/Image -> (H, W) or (H, W, C) array in its encoding's channel order.

    Honours row ``step`` padding and ``is_bigendian``; returns native-endian arrays.
    """
    enc = str(msg.encoding).lower()
    if enc not in IMAGE_ENCODINGS:
        raise UnsupportedMessage(
            f"image encoding {msg.encoding!r} is not supported "
            f"(use one of {', '.join(sorted(IMAGE_ENCODINGS))})"
        )
    code, ch = IMAGE_ENCODINGS[enc]
    dt = np.dtype((">" if msg.is_bigendian else "<") + code)
    h, w = int(msg.height), int(msg.width)
    if h <= 0 or w <= 0:
        raise CorruptMessage(f"{enc} image {w}x{h}: no pixels")
    row = w * ch * dt.itemsize
    step = int(msg.step) or row
    buf = _bytes(msg.data)
    if step < row or len(buf) < (h - 1) * step + row:
        raise CorruptMessage(
            f"{enc} image {w}x{h}: {len(buf)} bytes with step {step} (needs {h * row})"
        )
    if step == row:
        flat = buf[: h * row]
    else:
        rows = np.lib.stride_tricks.as_strided(buf, shape=(h, row), strides=(step, 1))
        flat = np.ascontiguousarray(rows).reshape(-1)
    arr = flat.view(dt).reshape((h, w, ch) if ch > 1 else (h, w))
    if dt.byteorder == ">" or (dt.byteorder == "=" and not np.little_endian):
        arr = arr.astype(dt.newbyteorder("="))
    return arr


def _to_rgb(arr: np.ndarray, bgr: bool) -> np.ndarray:
    """(H, W[, C]) uint8 -> (H, W, 3) uint8 RGB (grey replicated); other types are refused."""
    if arr.dtype != np.uint8:
        raise UnsupportedMessage(f"colour image of type {arr.dtype} (expected 8-bit)")
    if arr.ndim == 2:
        return np.repeat(arr[:, :, None], 3, axis=2)
    if arr.shape[2] == 4:
        code = cv2.COLOR_BGRA2RGB if bgr else cv2.COLOR_RGBA2RGB
        return cv2.cvtColor(np.ascontiguousarray(arr), code)
    if bgr:
        return cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(arr)


def decode_image(msg: Any) -> np.ndarray:
    """sensor_msgs/Image -> RGB (H, W, 3) uint8 for colour, (H, W) native dtype otherwise."""
    arr = image_array(msg)
    if arr.ndim == 3:
        return _to_rgb(arr, str(msg.encoding).lower() in _BGR_ORDER)
    return arr


def _try_imdecode(raw: np.ndarray) -> np.ndarray | None:
    """A jpeg/png payload (uint8 bytes) decoded as stored, or None when it is not an image."""
    return cv2.imdecode(raw, cv2.IMREAD_UNCHANGED) if raw.size else None


def _imdecode(data: Any, what: str) -> np.ndarray:
    raw = _bytes(data)
    img = _try_imdecode(raw)
    if img is None:
        raise CorruptMessage(f"{what}: payload of {raw.size} bytes is not a decodable image")
    return img


def decode_compressed_image(msg: Any) -> np.ndarray:
    """sensor_msgs/CompressedImage (jpeg/png) -> RGB (H, W, 3) uint8, or (H, W) if single-channel.

    image_transport compresses colour as BGR (format ``"<enc>; jpeg compressed bgr8"``).
    """
    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt:
        raise UnsupportedMessage("a compressedDepth image is depth, not a colour image")
    img = _imdecode(msg.data, "CompressedImage")
    if img.ndim == 2:
        return img
    return _to_rgb(img, bgr="compressed rgb" not in fmt)


def depth_to_metres(arr: np.ndarray, encoding: str) -> np.ndarray:
    """Depth in its encoding -> float32 metres, NaN where invalid (0, negative, NaN, ±inf).

    16-bit unsigned encodings (16UC1, mono16) are millimetres.
    """
    if arr.ndim != 2:
        raise UnsupportedMessage(f"depth image with {arr.shape[2]} channels ({encoding})")
    if arr.dtype.kind in "ui":
        out = arr.astype(np.float32) * np.float32(1e-3)
        out[arr <= 0] = np.nan
        return out
    out = arr.astype(np.float32, copy=True)
    np.copyto(out, np.float32(np.nan), where=~((out > 0) & (out < np.inf)))
    return out


def decode_compressed_depth(msg: Any) -> np.ndarray:
    """image_transport ``compressedDepth`` -> float32 metres, NaN where invalid.

    Payload: a 12-byte ConfigHeader (int32 format, float32 depthQuantA, depthQuantB), then PNG.
    32FC1 stores quantised inverse depth: depth = quantA / (value - quantB), value 0 = invalid;
    16UC1 stores millimetres as a plain 16-bit PNG.
    """
    fmt = str(msg.format)
    enc = fmt.split(";")[0].strip().lower()
    if "rvl" in fmt.lower():
        raise UnsupportedMessage(f"compressedDepth format {fmt!r} (RVL) is not supported")
    raw = _bytes(msg.data)
    if raw.size < 12:
        raise CorruptMessage(f"compressedDepth payload of {raw.size} bytes (header needs 12)")
    _fmt_id, quant_a, quant_b = struct.unpack("<iff", raw[:12].tobytes())
    img = _imdecode(raw[12:], "compressedDepth")
    if img.ndim != 2:
        raise CorruptMessage(f"compressedDepth PNG with {img.shape[2]} channels")
    if enc == "32fc1":
        out = np.full(img.shape, np.nan, dtype=np.float32)
        valid = img != 0
        out[valid] = np.float32(quant_a) / (img[valid].astype(np.float32) - np.float32(quant_b))
        out[~np.isfinite(out) | (out <= 0)] = np.nan
        return out
    if enc in ("16uc1", "mono16"):
        return depth_to_metres(img, enc)
    raise UnsupportedMessage(f"compressedDepth of encoding {enc!r} (expected 32FC1 or 16UC1)")


def _is_compressed(msg: Any) -> bool:
    return hasattr(msg, "format") and not hasattr(msg, "encoding")


def decode_rgb(msg: Any) -> np.ndarray:
    """Image or CompressedImage -> (H, W, 3) uint8 RGB (8-bit grey images are replicated).

    Images that are not 8-bit (mono16, 32FC1, 16-bit PNG) raise :class:`UnsupportedMessage`.
    """
    img = decode_compressed_image(msg) if _is_compressed(msg) else decode_image(msg)
    return _to_rgb(img, bgr=False) if img.ndim == 2 else img


def decode_depth(msg: Any) -> np.ndarray:
    """Image (32FC1 m, 16UC1/mono16 mm) or compressedDepth -> (H, W) float32 m, NaN invalid."""
    if _is_compressed(msg):
        return decode_compressed_depth(msg)
    return depth_to_metres(image_array(msg), str(msg.encoding))


def decode_labels(msg: Any) -> np.ndarray:
    """A class-id image (mono8 Image or PNG CompressedImage) -> (H, W) uint8."""
    img = _imdecode(msg.data, "labels") if _is_compressed(msg) else image_array(msg)
    if img.ndim == 3:
        img = img[:, :, 0]
    if img.dtype != np.uint8:
        if img.size and (img.min() < 0 or img.max() > 255):
            raise CorruptMessage("label image values outside 0..255")
        img = img.astype(np.uint8)
    return img


def image_size(msg: Any) -> tuple[int, int] | None:
    """(width, height) of an Image; of a CompressedImage after decoding its header."""
    if not _is_compressed(msg):
        return int(msg.width), int(msg.height)
    raw = _bytes(msg.data)
    if "compresseddepth" in str(msg.format).lower():
        raw = raw[12:]
    img = _try_imdecode(raw)
    return None if img is None else (int(img.shape[1]), int(img.shape[0]))


# --------------------------------------------------------------------------------------------
# CameraInfo, Odometry, TF


def decode_camera_info(msg: Any) -> CameraIntrinsics:
    """CameraInfo (ROS1 ``K``/``D`` or ROS2 ``k``/``d``) -> :class:`CameraIntrinsics`."""
    k = getattr(msg, "k", None)
    k = msg.K if k is None else k
    d = getattr(msg, "d", None)
    d = msg.D if d is None else d
    kk = np.asarray(k, dtype=np.float64).reshape(3, 3)
    if kk[0, 0] <= 0 or kk[1, 1] <= 0:
        raise UnsupportedMessage(
            "camera_info has no focal length (K is zero): the camera is not calibrated"
        )
    return CameraIntrinsics(
        width=int(msg.width),
        height=int(msg.height),
        k=kk,
        d=np.asarray(d, dtype=np.float64).copy(),
        distortion_model=str(msg.distortion_model) or "plumb_bob",
        frame_id=frame_id(msg.header.frame_id),
    )


class Pose(NamedTuple):
    """One stamped pose of ``child_frame_id`` in ``frame_id``; quaternion x, y, z, w."""

    stamp_ns: int
    frame_id: str
    child_frame_id: str
    position: np.ndarray
    quaternion: np.ndarray


def decode_odometry(msg: Any) -> Pose:
    """nav_msgs/Odometry -> :class:`Pose` (metres, unit quaternion as recorded)."""
    return _pose_of(msg.header, msg.pose.pose, frame_id(msg.child_frame_id))


def decode_tf(msg: Any) -> list[Pose]:
    """tf2_msgs/TFMessage (or ROS1 tf/tfMessage) -> one :class:`Pose` per transform.

    Each pose is ``child_frame_id`` expressed in ``frame_id`` (parent), i.e. T_parent_child.
    """
    out = []
    for ts in msg.transforms:
        t = ts.transform.translation
        r = ts.transform.rotation
        out.append(
            Pose(
                stamp_ns(ts.header),
                frame_id(ts.header.frame_id),
                frame_id(ts.child_frame_id),
                np.array([t.x, t.y, t.z], dtype=np.float64),
                np.array([r.x, r.y, r.z, r.w], dtype=np.float64),
            )
        )
    return out


def decode_pose_stamped(msg: Any) -> Pose:
    """geometry_msgs/PoseStamped -> :class:`Pose` (no child frame: ``child_frame_id`` empty)."""
    return _pose_of(msg.header, msg.pose, "")


def decode_pose_with_covariance(msg: Any) -> Pose:
    """geometry_msgs/PoseWithCovarianceStamped -> :class:`Pose` (covariance not kept)."""
    return _pose_of(msg.header, msg.pose.pose, "")


def _pose_of(header: Any, pose: Any, child: str) -> Pose:
    p, q = pose.position, pose.orientation
    return Pose(
        stamp_ns(header),
        frame_id(header.frame_id),
        child,
        np.array([p.x, p.y, p.z], dtype=np.float64),
        np.array([q.x, q.y, q.z, q.w], dtype=np.float64),
    )
