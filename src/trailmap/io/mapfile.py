"""The map folder: a :class:`~trailmap.types.TraversabilityMap` on disk, written atomically.

A map folder holds

- ``map.npz``  every array (points, semantic_cost, geometric_cost, labels, observations) plus
  weight, frame_id and start (4x4, empty when unknown): the file :func:`load_map` reads;
- ``map.ply``  binary PLY for CloudCompare / Open3D: double x, y, z, uchar red, green, blue (class
  colour) and the scalar properties semantic_cost, geometric_cost, traversability (at the map's
  w), label (uchar), observations (int);
- ``map.mcap`` ROS2 MCAP for Foxglove: sensor_msgs/PointCloud2 on ``/trailmap/map`` in the map's
  frame (fields x, y, z, semantic_cost, geometric_cost, traversability, rgb, observations, label)
  and ``/tf_static`` (map -> odom identity, REP-105);
- ``meta.json`` format tag, sizes, bounds, class counts, weight, stamp and the caller's metadata.

Points are metres in the map frame (REP-103/105). The folder is built under a temporary sibling
and renamed into place, so a reader sees the old map or the new one, never a partial one.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from trailmap import __version__
from trailmap.classes import CLASS_NAMES, color_lut_rgb
from trailmap.errors import InputError
from trailmap.fileio import swap_folder_into_place
from trailmap.types import DEFAULT_WEIGHT, TraversabilityMap

__all__ = [
    "MAP_FORMAT",
    "MAP_FORMAT_VERSION",
    "MAP_TOPIC",
    "MCAP_NAME",
    "META_NAME",
    "NPZ_NAME",
    "PLY_NAME",
    "TF_STATIC_TOPIC",
    "check_map_problem",
    "is_map_folder",
    "load_map",
    "load_map_meta",
    "map_cloud_msg",
    "map_folder",
    "save_map",
    "staging_folder",
    "write_map_files",
    "write_ply",
]

MAP_FORMAT = "trailmap-map"
MAP_FORMAT_VERSION = 1
NPZ_NAME = "map.npz"
PLY_NAME = "map.ply"
MCAP_NAME = "map.mcap"
META_NAME = "meta.json"
MAP_TOPIC = "/trailmap/map"
TF_STATIC_TOPIC = "/tf_static"

_PER_POINT = ("semantic_cost", "geometric_cost", "labels", "observations")
_REQUIRED = ("points", *_PER_POINT)

# PointCloud2 layout (little endian); PointField datatypes: UINT8 = 2, UINT32 = 6, FLOAT32 = 7.
_CLOUD_DTYPE = np.dtype(
    {
        "names": [
            "x", "y", "z", "semantic_cost", "geometric_cost", "traversability", "rgb",
            "observations", "label",
        ],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<f4", "<f4", "<f4", "<u4", "u1"],
        "offsets": [0, 4, 8, 12, 16, 20, 24, 28, 32],
        "itemsize": 36,
    }
)  # fmt: skip

_PLY_DTYPE = np.dtype(
    [
        ("x", "<f8"),
        ("y", "<f8"),
        ("z", "<f8"),
        ("red", "u1"),
        ("green", "u1"),
        ("blue", "u1"),
        ("semantic_cost", "<f4"),
        ("geometric_cost", "<f4"),
        ("traversability", "<f4"),
        ("label", "u1"),
        ("observations", "<i4"),
    ]
)
_PLY_TYPE = {"<f8": "double", "<f4": "float", "|u1": "uchar", "<i4": "int"}


# --------------------------------------------------------------------------------------------
# validation


def _problem(
    points, semantic_cost, geometric_cost, labels, observations, weight, frame_id, start
) -> str | None:
    """The first reason these arrays do not make a map, or None."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        return f"points must be an (N, 3) array, got shape {pts.shape}"
    if not np.issubdtype(pts.dtype, np.floating):
        return f"points must be floating point, got {pts.dtype}"
    n = len(pts)
    arrays = {
        "semantic_cost": np.asarray(semantic_cost),
        "geometric_cost": np.asarray(geometric_cost),
        "labels": np.asarray(labels),
        "observations": np.asarray(observations),
    }
    for name, a in arrays.items():
        if a.shape != (n,):
            return f"{name} has shape {a.shape}, expected ({n},): one value per point"
    if not np.isfinite(pts).all():
        return f"points hold {int((~np.isfinite(pts)).any(axis=1).sum())} non-finite (NaN/inf) rows"
    for name in ("semantic_cost", "geometric_cost"):
        a = arrays[name]
        if not np.issubdtype(a.dtype, np.floating) and not np.issubdtype(a.dtype, np.integer):
            return f"{name} must be numeric, got {a.dtype}"
        bad = ~np.isfinite(a)
        if bad.any():
            return f"{name} holds {int(bad.sum())} NaN/inf values"
        if n and (a.min() < 0 or a.max() > 1):
            return f"{name} must lie in [0, 1], got [{a.min():.3g}, {a.max():.3g}]"
    lab = arrays["labels"]
    if not np.issubdtype(lab.dtype, np.integer):
        return f"labels must be integer class ids, got {lab.dtype}"
    if n and (lab.min() < 0 or lab.max() > 255):
        return f"labels must be class ids in 0..255, got [{lab.min()}, {lab.max()}]"
    obs = arrays["observations"]
    if not np.issubdtype(obs.dtype, np.integer):
        return f"observations must be integer counts, got {obs.dtype}"
    if n and obs.min() < 0:
        return "observations must not be negative"
    w = float(weight)
    if not (np.isfinite(w) and 0.0 <= w <= 1.0):
        return f"weight must lie in [0, 1], got {w}"
    if not isinstance(frame_id, str) or not frame_id:
        return "frame_id must be a non-empty string"
    if start is not None:
        s = np.asarray(start)
        if s.shape != (4, 4) or not np.isfinite(s).all():
            return f"start must be a finite 4x4 transform, got shape {s.shape}"
    return None


# --------------------------------------------------------------------------------------------
# message and file builders


def _rgb_float(labels: np.ndarray) -> np.ndarray:
    """Class colours packed as PCL/Foxglove ``rgb`` float32 (bytes b, g, r, 0)."""
    rgb = color_lut_rgb()[np.asarray(labels, dtype=np.int64)].astype(np.uint32)
    packed = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
    return packed.astype("<u4").view("<f4")


def map_cloud_msg(tmap: TraversabilityMap, stamp_ns: int, weight: float | None = None) -> dict:
    """sensor_msgs/PointCloud2 dict of the map (frame ``tmap.frame_id``, float32 metres).

    Fields: x, y, z, semantic_cost, geometric_cost, traversability (T at ``weight``, default
    the map's w), rgb (class colour, packed float), observations (uint32), label (uint8).
    """
    from trailmap.io.writer import pointcloud2_msg

    arr = np.zeros(len(tmap), _CLOUD_DTYPE)
    pts = np.asarray(tmap.points)
    arr["x"], arr["y"], arr["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    arr["semantic_cost"] = tmap.semantic_cost
    arr["geometric_cost"] = tmap.geometric_cost
    arr["traversability"] = tmap.traversability(weight)
    arr["rgb"] = _rgb_float(tmap.labels)
    arr["observations"] = np.clip(tmap.observations, 0, np.iinfo(np.uint32).max)
    arr["label"] = tmap.labels
    return pointcloud2_msg(stamp_ns, tmap.frame_id, arr)


def write_ply(path: str | os.PathLike, tmap: TraversabilityMap) -> Path:
    """Write the map as a binary little-endian PLY (see the module docstring for properties)."""
    path = Path(path)
    n = len(tmap)
    arr = np.empty(n, _PLY_DTYPE)
    pts = np.asarray(tmap.points, dtype=np.float64)
    arr["x"], arr["y"], arr["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rgb = color_lut_rgb()[np.asarray(tmap.labels, dtype=np.int64)]
    arr["red"], arr["green"], arr["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    arr["semantic_cost"] = tmap.semantic_cost
    arr["geometric_cost"] = tmap.geometric_cost
    arr["traversability"] = tmap.traversability()
    arr["label"] = tmap.labels
    arr["observations"] = np.clip(tmap.observations, 0, np.iinfo(np.int32).max)
    lines = [
        "ply",
        "format binary_little_endian 1.0",
        f"comment trailmap {__version__} traversability map, frame {tmap.frame_id}, metres",
        f"comment traversability at w = {tmap.weight:g}",
        f"element vertex {n}",
        *(f"property {_PLY_TYPE[_PLY_DTYPE.fields[k][0].str]} {k}" for k in _PLY_DTYPE.names),
        "end_header",
    ]
    with open(path, "wb") as f:
        f.write(("\n".join(lines) + "\n").encode("ascii"))
        f.write(arr.tobytes())
    return path


def _write_npz(path: Path, tmap: TraversabilityMap) -> None:
    start = np.zeros((0, 4)) if tmap.start is None else np.asarray(tmap.start, dtype=np.float64)
    with open(path, "wb") as f:
        np.savez(
            f,
            format=np.array(MAP_FORMAT),
            format_version=np.array(MAP_FORMAT_VERSION),
            points=np.asarray(tmap.points),
            semantic_cost=np.asarray(tmap.semantic_cost),
            geometric_cost=np.asarray(tmap.geometric_cost),
            labels=np.asarray(tmap.labels),
            observations=np.asarray(tmap.observations),
            weight=np.array(float(tmap.weight)),
            frame_id=np.array(tmap.frame_id),
            start=start,
        )


def _write_mcap(path: Path, tmap: TraversabilityMap, stamp_ns: int) -> None:
    from trailmap.io.writer import LogWriter, static_tf_msg

    with LogWriter(path, "mcap") as w:
        w.write(TF_STATIC_TOPIC, "tf2_msgs/msg/TFMessage", stamp_ns, static_tf_msg(stamp_ns))
        w.write(MAP_TOPIC, "sensor_msgs/msg/PointCloud2", stamp_ns, map_cloud_msg(tmap, stamp_ns))


def _meta(tmap: TraversabilityMap, stamp_ns: int, meta: dict | None) -> dict[str, Any]:
    n = len(tmap)
    ids, counts = np.unique(np.asarray(tmap.labels, dtype=np.int64), return_counts=True)
    names = {i: CLASS_NAMES[i] if i < len(CLASS_NAMES) else f"class_{i}" for i in ids.tolist()}
    names = {i: ("unknown" if i == 255 else v) for i, v in names.items()}
    pts = np.asarray(tmap.points, dtype=np.float64)
    reserved = {
        "format": MAP_FORMAT,
        "format_version": MAP_FORMAT_VERSION,
        "created_by": f"trailmap {__version__}",
        "frame_id": tmap.frame_id,
        "points": n,
        "weight": float(tmap.weight),
        "stamp_ns": int(stamp_ns),
        "bounds_min_m": pts.min(axis=0).tolist() if n else None,
        "bounds_max_m": pts.max(axis=0).tolist() if n else None,
        "class_counts": {names[i]: int(c) for i, c in zip(ids.tolist(), counts, strict=True)},
        "start": None if tmap.start is None else np.asarray(tmap.start, float).tolist(),
        "files": {"arrays": NPZ_NAME, "ply": PLY_NAME, "mcap": MCAP_NAME},
        "mcap_topic": MAP_TOPIC,
    }
    return {**(meta or {}), **reserved}


# --------------------------------------------------------------------------------------------
# save / load


def is_map_folder(folder: Path) -> bool:
    """An existing path that a new map may replace: an empty folder or a map folder."""
    if not folder.is_dir() or folder.is_symlink():
        return False
    return (folder / NPZ_NAME).is_file() or not any(folder.iterdir())


def check_map_problem(tmap: TraversabilityMap) -> None:
    """ValueError naming the first reason ``tmap``'s arrays do not make a map."""
    problem = _problem(
        tmap.points,
        tmap.semantic_cost,
        tmap.geometric_cost,
        tmap.labels,
        tmap.observations,
        tmap.weight,
        tmap.frame_id,
        tmap.start,
    )
    if problem:
        raise ValueError(f"cannot save the map: {problem}")


def write_map_files(
    tmap: TraversabilityMap, folder: Path, *, stamp_ns: int = 0, meta: dict | None = None
) -> list[Path]:
    """Write map.npz, map.ply, map.mcap and meta.json into the existing folder ``folder`` (a
    staging folder: see :func:`save_map`); returns their paths."""
    check_map_problem(tmap)
    _write_npz(folder / NPZ_NAME, tmap)
    write_ply(folder / PLY_NAME, tmap)
    _write_mcap(folder / MCAP_NAME, tmap, stamp_ns)
    text = json.dumps(_meta(tmap, stamp_ns, meta), indent=1)
    (folder / META_NAME).write_text(text + "\n")
    return [folder / n for n in (NPZ_NAME, PLY_NAME, MCAP_NAME, META_NAME)]


def staging_folder(folder: Path) -> Path:
    """A new empty sibling of ``folder`` to build an output in before it is swapped into place
    (InputError when the parent cannot be written)."""
    parent = folder.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".partial", dir=parent))
        tmp.chmod(0o755)  # mkdtemp makes it private; an output folder is an ordinary folder
    except OSError as exc:
        raise InputError(f"{parent}: cannot write here ({exc.strerror})") from None
    return tmp


def save_map(
    tmap: TraversabilityMap,
    folder: str | os.PathLike,
    *,
    stamp_ns: int = 0,
    meta: dict | None = None,
) -> Path:
    """Write ``tmap`` as a map folder (map.npz, map.ply, map.mcap, meta.json), atomically.

    ``stamp_ns`` is the header.stamp of the map cloud (e.g. the recording's last stamp);
    ``meta`` (JSON-serialisable) is merged into meta.json. An existing map folder at ``folder``
    is replaced as a whole; any other existing non-empty path is refused. On any failure
    nothing is left behind and an older map stays in place. Raises ValueError for arrays that
    do not make a map, InputError for an unusable output path. Returns ``folder``.
    """
    folder = Path(folder)
    check_map_problem(tmap)
    if folder.exists() and not is_map_folder(folder):
        raise InputError(
            f"{folder}: exists and is not a trailmap map folder; choose another output"
        )
    tmp = staging_folder(folder)
    try:
        write_map_files(tmap, tmp, stamp_ns=stamp_ns, meta=meta)
        swap_folder_into_place(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def _npz_path(folder_or_npz: str | os.PathLike) -> Path:
    p = Path(folder_or_npz)
    if not p.exists():
        raise InputError(
            f"{p}: map not found; build one with `trailmap build-map` or pass --map DIR"
        )
    if p.is_dir():
        npz = p / NPZ_NAME
        if not npz.is_file():
            raise InputError(f"{p}: not a trailmap map folder (no {NPZ_NAME} in it)")
        return npz
    return p


def load_map(folder_or_npz: str | os.PathLike) -> TraversabilityMap:
    """Read a map folder written by :func:`save_map` (or its ``map.npz``).

    Raises a one-line InputError for a missing path, a file that is not a map, missing or
    mismatched arrays, NaN/inf coordinates or costs, or costs outside [0, 1].
    """
    npz = _npz_path(folder_or_npz)
    try:
        with np.load(npz, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"{npz}: not a readable trailmap map ({reason})") from None
    fmt = arrays.get("format")
    if fmt is None or fmt.shape != () or str(fmt) != MAP_FORMAT:
        raise InputError(f"{npz}: not a trailmap map (no '{MAP_FORMAT}' format tag)")
    version = int(arrays.get("format_version", np.array(1)))
    if version > MAP_FORMAT_VERSION:
        raise InputError(
            f"{npz}: map format version {version} is newer than this trailmap reads "
            f"({MAP_FORMAT_VERSION}); upgrade trailmap"
        )
    missing = [k for k in _REQUIRED if k not in arrays]
    if missing:
        raise InputError(f"{npz}: map lacks the array(s) {', '.join(missing)}")
    weight = arrays.get("weight", np.array(DEFAULT_WEIGHT))
    frame = arrays.get("frame_id", np.array("map"))
    start = arrays.get("start", np.zeros((0, 4)))
    if weight.shape != () or frame.shape != () or not np.issubdtype(weight.dtype, np.number):
        raise InputError(f"{npz}: weight and frame_id must be scalars")
    start_m = None if start.size == 0 else start
    problem = _problem(
        arrays["points"],
        arrays["semantic_cost"],
        arrays["geometric_cost"],
        arrays["labels"],
        arrays["observations"],
        float(weight),
        str(frame),
        start_m,
    )
    if problem:
        raise InputError(f"{npz}: {problem}")
    return TraversabilityMap(
        points=arrays["points"],
        semantic_cost=arrays["semantic_cost"],
        geometric_cost=arrays["geometric_cost"],
        labels=arrays["labels"],
        observations=arrays["observations"],
        weight=float(weight),
        frame_id=str(frame),
        start=None if start_m is None else start_m.astype(np.float64),
    )


def map_folder(folder_or_npz: str | os.PathLike) -> Path:
    """The map folder of a map folder or of a file in it (its ``map.npz``)."""
    p = Path(folder_or_npz)
    return p if p.is_dir() else p.parent


def load_map_meta(folder_or_npz: str | os.PathLike) -> dict[str, Any]:
    """meta.json of a map folder ({} when absent or unreadable: it is informative only)."""
    meta = map_folder(folder_or_npz) / META_NAME
    try:
        data = json.loads(meta.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}
