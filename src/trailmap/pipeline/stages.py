"""The pipeline's stages as the cache sees them: names, order, code versions, chunk sizes and
the codecs that turn each stage's typed output into numpy arrays and back (no pickle).

Stage order (each depends on the ones before it that it names)::

    perception (RGB-D frames -> semantic clouds, map frame)      reads rgb, depth, camera_info,
                                                                 odometry, tf
    terrain    (LiDAR scans -> terrain clouds with height, Cg)   reads lidar, odometry, tf
    fusion     (perception x terrain -> fused points: labels, Cg)
    registration (every scan's terrain result -> corrections)
    map        (fused points x corrections x Cs table -> global voxel map)

The fusion weight w is applied at output time only: T(w) = 1 − (w·Cs + (1 − w)·Cg) from the
map's Cs and Cg, so no stage depends on it. Cs comes from the class labels and the cost table
in the map stage, so a new cost table redoes only the map stage.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from trailmap.mapping.registration import Registration
from trailmap.terrain.cost import geometric_cost
from trailmap.terrain.params import CostParams
from trailmap.terrain.stage import TerrainResult
from trailmap.types import SemanticCloud, TerrainCloud, TraversabilityMap

__all__ = [
    "DOWNSTREAM",
    "STAGES",
    "STAGE_VERSIONS",
    "FusedKeyframe",
    "decode_map",
    "decode_perception",
    "decode_registrations",
    "decode_terrain",
    "encode_map",
    "encode_perception",
    "encode_registrations",
    "encode_terrain",
]

STAGES = ("perception", "terrain", "fusion", "registration", "map")
# bump a stage's number when what it computes changes: its entries (and those downstream,
# whose keys contain its key) are then recomputed
STAGE_VERSIONS = {"perception": 2, "terrain": 4, "fusion": 1, "registration": 5, "map": 1}
DOWNSTREAM = {
    "perception": ("perception", "fusion", "map"),
    "terrain": ("terrain", "fusion", "registration", "map"),
    "fusion": ("fusion", "map"),
    "registration": ("registration", "map"),
    "map": ("map",),
}
CHUNK_ITEMS = {"perception": 32, "terrain": 32, "fusion": 64, "registration": 256, "map": 1}
ITEM_UNITS = {"perception": "RGB-D frames", "terrain": "scans", "fusion": "keyframes",
              "registration": "scans", "map": "map"}  # fmt: skip


def _pack(items: Sequence[dict[str, Any]], ragged: Iterable[str]) -> dict[str, np.ndarray]:
    """Records of equal keys -> arrays: fixed-shape fields stacked, ``ragged`` fields (first axis
    varies per record) concatenated with their lengths in ``<name>__n``."""
    ragged = set(ragged)
    out: dict[str, np.ndarray] = {}
    for k in items[0]:
        vals = [np.asarray(it[k]) for it in items]
        if k in ragged:
            out[k] = np.concatenate(vals)
            out[f"{k}__n"] = np.array([len(v) for v in vals], np.int64)
        else:
            out[k] = np.stack(vals)
    return out


def _unpack(arrays: dict[str, np.ndarray]) -> list[dict[str, np.ndarray]]:
    ragged = {k[:-3] for k in arrays if k.endswith("__n")}
    fixed = [k for k in arrays if not k.endswith("__n") and k not in ragged]
    n = len(arrays[fixed[0]]) if fixed else len(arrays[f"{next(iter(ragged))}__n"])
    splits = {k: np.split(arrays[k], np.cumsum(arrays[f"{k}__n"])[:-1]) for k in ragged}
    return [{**{k: arrays[k][i] for k in fixed}, **{k: splits[k][i] for k in ragged}}
            for i in range(n)]


# ------------------------------------------------------------------------------ perception
def encode_perception(clouds: Sequence[SemanticCloud]) -> dict[str, np.ndarray]:
    """Semantic clouds (map frame): points float64, labels uint8, confidence float32 (NaN when
    the segmenter gave none). The label images are not stored: nothing downstream reads them."""
    return _pack([
        {"stamp_ns": np.int64(c.stamp_ns), "points": np.asarray(c.points, np.float64),
         "labels": np.asarray(c.labels, np.uint8),
         "confidence": (np.full(len(c), np.nan, np.float32) if c.confidence is None
                        else np.asarray(c.confidence, np.float32))}
        for c in clouds
    ], ragged=("points", "labels", "confidence"))  # fmt: skip


def decode_perception(arrays: dict[str, np.ndarray], frame_id: str = "map"
                      ) -> list[SemanticCloud]:
    return [SemanticCloud(int(r["stamp_ns"]), frame_id, r["points"], r["labels"],
                          r["confidence"]) for r in _unpack(arrays)]


# --------------------------------------------------------------------------------- terrain
def encode_terrain(results: Sequence[TerrainResult]) -> dict[str, np.ndarray]:
    """Terrain results: points and heights as float32 (sub-0.1 mm at 1 km from the origin),
    the sensor pose, flags and counts, and the registration's scan sample (float32 voxel
    means; ``has_scan`` false where the result kept none). Cg is not stored: it is
    ``geometric_cost`` of the height with the stage's own cost parameters, recomputed on
    decoding."""
    return _pack([
        {"stamp_ns": np.int64(r.stamp_ns), "sensor_pose": np.asarray(r.sensor_pose, np.float64),
         "deskewed": np.bool_(r.deskewed), "reset": np.bool_(r.reset),
         "n_points": np.int64(r.n_points),
         "points": np.asarray(r.cloud.points, np.float32).reshape(-1, 3),
         "height": np.asarray(r.cloud.height, np.float32),
         "has_scan": np.bool_(r.scan is not None),
         "scan": (np.zeros((0, 3), np.float32) if r.scan is None
                  else np.asarray(r.scan, np.float32).reshape(-1, 3))}
        for r in results
    ], ragged=("points", "height", "scan"))  # fmt: skip


def decode_terrain(arrays: dict[str, np.ndarray], cost: CostParams, frame_id: str = "map"
                   ) -> list[TerrainResult]:
    out = []
    for r in _unpack(arrays):
        pts = r["points"].astype(np.float64)
        h = r["height"].astype(np.float64)
        out.append(TerrainResult(
            stamp_ns=int(r["stamp_ns"]), cloud=TerrainCloud(int(r["stamp_ns"]), frame_id, pts, h),
            cost=geometric_cost(h, cost), sensor_pose=r["sensor_pose"],
            deskewed=bool(r["deskewed"]), reset=bool(r["reset"]), n_points=int(r["n_points"]),
            scan=r["scan"] if bool(r["has_scan"]) else None,
        ))  # fmt: skip
    return out


# ---------------------------------------------------------------------------------- fusion
@dataclasses.dataclass(frozen=True)
class FusedKeyframe:
    """One keyframe's fused points in the odometry-placed map frame (before registration):
    x, y, z of the semantic points (m), class labels, Cg (NaN where no terrain point lay within
    the association radius) and the match distance (m, inf where none)."""

    stamp_ns: int
    terrain_stamp_ns: int
    points: np.ndarray
    labels: np.ndarray
    geometric_cost: np.ndarray
    match_distance: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def encode_fusion(frames: Sequence[FusedKeyframe]) -> dict[str, np.ndarray]:
    return _pack([
        {"stamp_ns": np.int64(f.stamp_ns), "terrain_stamp_ns": np.int64(f.terrain_stamp_ns),
         "points": np.asarray(f.points, np.float64), "labels": np.asarray(f.labels, np.uint8),
         "geometric_cost": np.asarray(f.geometric_cost, np.float64),
         "match_distance": np.asarray(f.match_distance, np.float32)}
        for f in frames
    ], ragged=("points", "labels", "geometric_cost", "match_distance"))  # fmt: skip


def decode_fusion(arrays: dict[str, np.ndarray]) -> list[FusedKeyframe]:
    return [FusedKeyframe(int(r["stamp_ns"]), int(r["terrain_stamp_ns"]), r["points"],
                          r["labels"], r["geometric_cost"], r["match_distance"].astype(np.float64))
            for r in _unpack(arrays)]


# ---------------------------------------------------------------------------- registration
def encode_registrations(regs: Sequence[Registration]) -> dict[str, np.ndarray]:
    """Registration records, field by field (strings as unicode arrays)."""
    return _pack([{f.name: np.asarray(getattr(r, f.name)) for f in dataclasses.fields(r)}
                  for r in regs], ragged=())


def decode_registrations(arrays: dict[str, np.ndarray]) -> list[Registration]:
    names = {f.name: f for f in dataclasses.fields(Registration)}
    out = []
    for r in _unpack(arrays):
        kw: dict[str, Any] = {}
        for k, v in r.items():
            if k not in names:
                continue
            if v.ndim == 0:
                v = v.item()
            kw[k] = v
        out.append(Registration(**kw))
    return out


# ------------------------------------------------------------------------------------- map
def encode_map(tmap: TraversabilityMap, stats: dict[str, Any]) -> dict[str, np.ndarray]:
    """The global map's arrays (no weight: w is applied at output time) and its build figures
    (JSON in a string array)."""
    start = np.zeros((0, 4)) if tmap.start is None else np.asarray(tmap.start, np.float64)
    return {
        "points": np.asarray(tmap.points), "semantic_cost": np.asarray(tmap.semantic_cost),
        "geometric_cost": np.asarray(tmap.geometric_cost), "labels": np.asarray(tmap.labels),
        "observations": np.asarray(tmap.observations), "start": start,
        "frame_id": np.array(tmap.frame_id), "stats": np.array(json.dumps(stats)),
    }  # fmt: skip


def decode_map(arrays: dict[str, np.ndarray], weight: float) -> tuple[TraversabilityMap, dict]:
    start = arrays["start"]
    tmap = TraversabilityMap(
        points=arrays["points"], semantic_cost=arrays["semantic_cost"],
        geometric_cost=arrays["geometric_cost"], labels=arrays["labels"],
        observations=arrays["observations"], weight=float(weight),
        frame_id=str(arrays["frame_id"]), start=None if start.size == 0 else start,
    )  # fmt: skip
    return tmap, json.loads(str(arrays["stats"]))
