"""Raw Velodyne packets (``velodyne_msgs/VelodyneScan``, ROS1 and ROS2) -> :class:`LidarScan`.

Many HDL-32E bags hold only the driver's packets (``/velodyne_packets``); the point cloud is
made at replay time. Decoding uses ``velodyne-decoder`` (HDL-32E, VLP-16, VLP-32C, HDL-64E,
VLS-128 and others; per-point time and ring), the model detected from the packets' factory
bytes or given (``--lidar-model``; a model that contradicts the packets' product id is an
error). The HDL-32E, VLP-16 and VLP-32C use the calibration the Velodyne ROS driver and nebula
use (velodyne-decoder's bundled ``HDL-32E.yml``, ``VLP-16.yml``, ``VLP-32C.yml``), so clouds
match what ``velodyne_pointcloud`` makes from the same packets; ``--lidar-model FILE.yaml``
gives a calibration file of one's own. The scan comes out as the PointCloud2 path
gives it: sensor frame, x forward, y left, z up (REP-103), float32 metres, intensity 0-255,
ring 0 = lowest laser, time in s relative to the scan stamp.

:func:`encode_hdl32e` writes the HDL-32E packet format (1206 bytes: 12 blocks of 32 returns,
2 mm range, 0.01 deg azimuth, a microsecond timestamp, return mode and product id) so the
simulator can record packets.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

from trailmap.io.decode import CorruptMessage, UnsupportedMessage, frame_id, stamp_ns
from trailmap.io.typestore import (  # noqa: F401  (re-exported)
    VELODYNE_MSGDEFS,
    VELODYNE_PACKET,
    VELODYNE_SCAN,
    add_velodyne_types,
)
from trailmap.types import LidarScan

PACKET_SIZE = 1206
BLOCKS = 12
LASERS = 32
DISTANCE_M = 0.002  # HDL-32E range unit
AZIMUTH_DEG = 0.01
HDL32E_PRODUCT_ID = 0x21
STRONGEST = 0x37
BLOCK_US = 46.08  # one firing of the 32 lasers
LASER_US = 1.152  # between two lasers of a firing

#: ``--lidar-model`` names -> velodyne-decoder model names.
LIDAR_MODELS: dict[str, str] = {
    "HDL-32E": "HDL32E",
    "VLP-16": "VLP16",
    "VLP-32A": "VLP32A",
    "VLP-32B": "VLP32B",
    "VLP-32C": "VLP32C",
    "PUCK-LITE": "PuckLite",
    "PUCK-HI-RES": "PuckHiRes",
    "HDL-64E-S1": "HDL64E_S1",
    "HDL-64E-S2": "HDL64E_S2",
    "HDL-64E-S3": "HDL64E_S3",
    "VLS-128": "VLS128",
    "ALPHA-PRIME": "AlphaPrime",
}
#: velodyne-decoder's bundled calibration files used by default: the tables the ROS velodyne
#: driver (velodyne_pointcloud's params/*.yaml) and nebula ship, where they differ from
#: velodyne-decoder's built-in model tables (which add per-laser vertical offsets).
_CALIBRATIONS = {"HDL32E": "HDL-32E.yml", "VLP16": "VLP-16.yml", "VLP32C": "VLP-32C.yml"}
#: product id (the packet's last byte) -> the velodyne-decoder models that send it
PRODUCT_IDS: dict[int, tuple[str, ...]] = {
    0x21: ("HDL32E",),
    0x22: ("VLP16", "PuckLite"),
    0x24: ("PuckHiRes",),
    0x28: ("VLP32C",),
    0xA1: ("VLS128",),
}
#: prefix of a ``--lidar-model`` value that names a calibration file (see lidar_model_name)
CALIBRATION_FILE = "calibration:"

#: HDL-32E laser elevations (deg) in laser-id (firing) order: ids 0, 2, .. 30 are the lower
#: half -30.67 .. -10.67, ids 1, 3, .. 31 the upper half -9.33 .. +10.67 (1.33 deg apart).
_BY_RING = np.round((np.arange(32) - 23) * 4 / 3, 2)  # -30.67 .. +10.67, ring order
HDL32E_ELEVATIONS_DEG = tuple(
    float(v) for v in np.column_stack([_BY_RING[:16], _BY_RING[16:]]).ravel()
)
#: ring (0 = lowest) of each laser id, and the laser id of each ring
HDL32E_RING_OF_LASER = np.argsort(np.argsort(HDL32E_ELEVATIONS_DEG)).astype(np.uint16)
HDL32E_LASER_OF_RING = np.argsort(HDL32E_ELEVATIONS_DEG).astype(np.uint16)
HDL32E_ELEVATIONS_BY_RING_DEG = tuple(float(v) for v in _BY_RING)
def lidar_model_name(model: str | None) -> str | None:
    """``--lidar-model`` value -> velodyne-decoder model name (None: detect from packets).

    A value that is a ``.yaml``/``.yml`` file is a calibration in the ROS velodyne driver's
    format (laser angles and offsets): the model is then detected from the packets, and the
    result is ``calibration:<absolute path>#<content digest>``.
    """
    if model is None or not model.strip() or model.strip().lower() == "auto":
        return None
    from trailmap.errors import InputError

    if model.strip().lower().endswith((".yaml", ".yml")):
        return _calibration_spec(model.strip())
    key = model.strip().upper().replace("_", "-").replace(" ", "-")
    key = {"HDL32E": "HDL-32E", "VLP16": "VLP-16", "VLP32C": "VLP-32C", "VLS128": "VLS-128"}.get(
        key, key
    )
    if key not in LIDAR_MODELS:
        raise InputError(f"--lidar-model {model!r}: use auto, one of {', '.join(LIDAR_MODELS)} "
                         "or a calibration file (.yaml)")
    return LIDAR_MODELS[key]


def _calibration_spec(name: str) -> str:
    import hashlib
    from pathlib import Path

    from trailmap.errors import InputError

    path = Path(name).expanduser()
    if not path.is_file():
        raise InputError(f"--lidar-model {name}: no such calibration file (give a file in the "
                         "ROS velodyne driver's calibration format, or a model name)")
    data = path.read_bytes()
    try:
        _vd().Calibration.from_string(data.decode())
    except Exception as exc:
        why = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise InputError(f"--lidar-model {name}: not a Velodyne calibration file ({why})"
                         ) from None
    digest = hashlib.blake2b(data, digest_size=8).hexdigest()
    return f"{CALIBRATION_FILE}{path.resolve()}#{digest}"


def model_label(name: str | None) -> str:
    """``--lidar-model`` spelling of a velodyne-decoder model name."""
    return next((k for k, v in LIDAR_MODELS.items() if v == name), name or "unknown")


def check_model(model: str | None, data: np.ndarray) -> None:
    """An :class:`~trailmap.errors.InputError` when the model given (velodyne-decoder name)
    contradicts the product id of the packets ``data`` (N, 1206)."""
    if model is None or model.startswith(CALIBRATION_FILE) or not len(data):
        return
    product = int(data[0, PACKET_SIZE - 1])
    sent = PRODUCT_IDS.get(product)
    if sent is not None and model not in sent:
        from trailmap.errors import InputError

        raise InputError(
            f"--lidar-model {model_label(model)} contradicts the packets, whose product id "
            f"0x{product:02x} is a {' or '.join(model_label(m) for m in sent)}: pass "
            f"--lidar-model {model_label(sent[0])} or auto")


def _vd() -> Any:
    try:
        import velodyne_decoder
    except ImportError:  # pragma: no cover - a dependency; kept for a clear message
        raise UnsupportedMessage(
            "VelodyneScan needs the velodyne-decoder package: pip install velodyne-decoder"
        ) from None
    return velodyne_decoder


@lru_cache(maxsize=16)
def _config(model: str | None, calibration: str | None = None) -> Any:
    """velodyne-decoder's config for ``model`` (None: its own detection) with the calibration
    file ``calibration`` (a path) or, by default, the bundled ROS driver table of the model."""
    vd = _vd()
    cfg = vd.Config()
    cfg.min_range = 0.1
    cfg.max_range = 250.0
    if model is not None:
        cfg.model = vd.Model.__members__[model]
    if calibration is not None:
        cfg.calibration = vd.Calibration.read(calibration)
    elif model in _CALIBRATIONS:
        cfg.calibration = vd.get_bundled_calibration(_CALIBRATIONS[model])
    return cfg


def packet_arrays(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """The packets of a VelodyneScan: host stamps (ns, int64) and data (N, 1206) uint8."""
    packets = list(msg.packets)
    if not packets:
        raise CorruptMessage("VelodyneScan without packets")
    data = np.empty((len(packets), PACKET_SIZE), np.uint8)
    stamps = np.empty(len(packets), np.int64)
    for i, p in enumerate(packets):  # one row per packet (~180 per turn), not per point
        raw = np.asarray(p.data, dtype=np.uint8).reshape(-1)
        if raw.size != PACKET_SIZE:
            raise CorruptMessage(f"Velodyne packet of {raw.size} bytes (expected {PACKET_SIZE})")
        data[i] = raw
        stamps[i] = int(p.stamp.sec) * 1_000_000_000 + int(p.stamp.nanosec)
    return stamps, data


def detect_model(data: np.ndarray) -> str | None:
    """velodyne-decoder model name from a packet's factory bytes (None when unknown)."""
    product = int(data[0, PACKET_SIZE - 1]) if len(data) else 0
    return PRODUCT_IDS.get(product, (None,))[0]


def decode_velodyne_scan(
    msg: Any, stamp: int | None = None, *, model: str | None = None
) -> LidarScan:
    """VelodyneScan -> :class:`LidarScan` (sensor frame, float32 m, ring, time s from ``stamp``).

    ``stamp`` (ns) defaults to the header stamp; ``model`` is what :func:`lidar_model_name`
    gives (a velodyne-decoder model name, a calibration file) or None to detect the model
    from the packets. A model that contradicts the packets' product id is an InputError.
    """
    vd = _vd()
    if stamp is None:
        stamp = stamp_ns(msg.header)
    stamps, data = packet_arrays(msg)
    check_model(model, data)
    calibration = None
    if model is not None and model.startswith(CALIBRATION_FILE):
        calibration, model = model[len(CALIBRATION_FILE):].rsplit("#", 1)[0], None
    name = model or detect_model(data)  # None: velodyne-decoder's own detection
    # the packets' bytes as lists of ints: the binding converts those element by element
    # faster than it reads bytes objects
    vec = vd.PacketVector([vd.VelodynePacket(t, row) for t, row in
                           zip((stamps * 1e-9).tolist(), data.tolist(), strict=True)])
    try:
        times, pts = vd.ScanDecoder(_config(name, calibration)).decode(vec)
    except Exception as exc:
        if name is None:
            raise UnsupportedMessage(
                f"cannot tell the Velodyne model from the packets (product id "
                f"0x{int(data[0, -1]):02x}; {exc}): pass --lidar-model "
                f"({', '.join(LIDAR_MODELS)})"
            ) from None
        raise CorruptMessage(f"Velodyne packets not decodable as {name}: {exc}") from None
    pts = np.asarray(pts, dtype=np.float32).reshape(-1, 8)
    ref = float(times.host)  # point times are relative to it (s)
    offset = (ref - stamps[-1] * 1e-9) + (stamps[-1] - stamp) * 1e-9
    return LidarScan(
        stamp_ns=stamp,
        frame_id=frame_id(msg.header.frame_id),
        points=np.ascontiguousarray(pts[:, :3]),
        intensity=np.ascontiguousarray(pts[:, 3]),
        ring=pts[:, 6].astype(np.uint16),
        time=(pts[:, 4].astype(np.float64) + offset).astype(np.float32),
    )


def velodyne_scan_info(msg: Any) -> tuple[str, int]:
    """(model name or ``"unknown"``, packets per message) of a VelodyneScan, for ``info``."""
    _stamps, data = packet_arrays(msg)
    return model_label(detect_model(data)), len(data)


# --------------------------------------------------------------------------------------------
# Encoding (simulator)


def encode_hdl32e(
    column: np.ndarray,
    laser: np.ndarray,
    distance_m: np.ndarray,
    intensity: np.ndarray,
    column_azimuth_deg: np.ndarray,
    column_time_ns: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """HDL-32E packets of one turn: 12 columns (firings) per packet, in column order.

    ``column``/``laser``/``distance_m``/``intensity`` describe each return; the columns'
    Velodyne azimuth (deg, clockwise from +x) and firing time (ns) are given per column. A
    return is quantised to 2 mm and 0.01 deg; lasers without return send distance 0. Returns
    the packets' host stamps (ns of their first firing) and their bytes (N, 1206).
    """
    n_cols = len(column_azimuth_deg)
    n_packets = -(-n_cols // BLOCKS)
    dist = np.zeros((n_packets * BLOCKS, LASERS), np.uint16)
    inten = np.zeros((n_packets * BLOCKS, LASERS), np.uint8)
    dist[column, laser] = np.clip(np.round(distance_m / DISTANCE_M), 1, 65535).astype(np.uint16)
    inten[column, laser] = np.clip(np.round(intensity), 0, 255).astype(np.uint8)
    az = np.round(np.mod(column_azimuth_deg, 360.0) / AZIMUTH_DEG).astype(np.int64) % 36000
    step = int(np.round(np.median(np.diff(az) % 36000))) if n_cols > 1 else 16
    pad = (az[-1] + step * np.arange(1, n_packets * BLOCKS - n_cols + 1)) % 36000
    az = np.concatenate([az, pad]).astype(np.uint16)
    block = np.dtype(
        [("flag", "<u2"), ("azimuth", "<u2"), ("returns", [("d", "<u2"), ("i", "u1")], LASERS)]
    )
    tail = np.dtype([("usec", "<u4"), ("mode", "u1"), ("product", "u1")])
    packet = np.dtype([("blocks", block, BLOCKS), ("tail", tail)])
    assert packet.itemsize == PACKET_SIZE
    out = np.zeros(n_packets, packet)
    blocks = out["blocks"]  # (packets, 12) view: assigned field by field, never copied
    blocks["flag"] = 0xEEFF
    blocks["azimuth"] = az.reshape(n_packets, BLOCKS)
    blocks["returns"]["d"] = dist.reshape(n_packets, BLOCKS, LASERS)
    blocks["returns"]["i"] = inten.reshape(n_packets, BLOCKS, LASERS)
    first = np.asarray(column_time_ns, np.int64)[::BLOCKS]
    out["tail"]["usec"] = (first // 1000) % 3_600_000_000  # microseconds past the hour
    out["tail"]["mode"] = STRONGEST
    out["tail"]["product"] = HDL32E_PRODUCT_ID
    return first, out.view(np.uint8).reshape(n_packets, PACKET_SIZE)


def velodyne_scan_msg(
    stamp_ns_: int, frame: str, packet_stamps_ns: np.ndarray, packets: np.ndarray
) -> dict[str, Any]:
    """velodyne_msgs/VelodyneScan dict (ROS2 field names; the writer adapts them for ROS1)."""
    from trailmap.io.writer import header, stamp

    return {
        "header": header(stamp_ns_, frame),
        "packets": [
            {"stamp": stamp(int(t)), "data": row}
            for t, row in zip(packet_stamps_ns, packets, strict=True)
        ],
    }
