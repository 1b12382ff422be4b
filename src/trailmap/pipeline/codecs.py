"""The codecs of the pipeline's stages: each stage's typed output as numpy arrays and back (no
pickle), as the stage cache stores them. Which stage uses which codec is declared in
:mod:`trailmap.pipeline.graph`."""

from __future__ import annotations

import dataclasses
import io
import json
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import zstandard

from trailmap.geometry import column_range
from trailmap.mapping.registration import Registration
from trailmap.records import MM_PER_M as _MM_PER_M
from trailmap.records import TerrainResult
from trailmap.terrain.cost import geometric_cost
from trailmap.terrain.params import CostParams, TerrainParams
from trailmap.types import SemanticCloud, TerrainCloud, TraversabilityMap

__all__ = [
    "FusedKeyframe",
    "decode_fusion",
    "decode_map",
    "decode_perception",
    "decode_prepared_map",
    "decode_registrations",
    "decode_terrain",
    "encode_fusion",
    "encode_map",
    "encode_perception",
    "encode_prepared_map",
    "encode_registrations",
    "encode_terrain",
    "terrain_as_stored",
]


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
_ZSTD_LEVEL = 5  # the sizes and costs of the levels: docs/cache.md
# the ground cells that predict the heights: the analyser's planar cell (any size decodes
# exactly; this one predicts nearly every height)
_HEIGHT_CELL_M = TerrainParams.model_fields["planar_voxel_size"].default
_TERRAIN_PAYLOAD = "terrain_zstd_npz"
_KEY_BITS = 21  # per axis in a pool key: chunks up to 2 km across (else a slower path)


def _shuffled(a: np.ndarray) -> np.ndarray:
    """The bytes of ``a`` grouped by their place in an element (all first bytes, then all
    second bytes, ...): (itemsize, n) uint8, which zstd compresses far better for numbers
    of similar magnitude."""
    a = np.ascontiguousarray(a).reshape(-1)
    return np.ascontiguousarray(a.view(np.uint8).reshape(len(a), a.dtype.itemsize).T)


def _unshuffled(b: np.ndarray, dtype: np.dtype) -> np.ndarray:
    return np.ascontiguousarray(b.T).view(dtype).reshape(-1)


def _narrow_int(a: np.ndarray) -> np.ndarray:
    """``a`` (integers) in the narrowest of int8 / int16 / int32 / int64 that holds its
    values."""
    if len(a) == 0:
        return a.astype(np.int8)
    lo, hi = int(a.min()), int(a.max())
    for dt in (np.int8, np.int16, np.int32):
        info = np.iinfo(dt)
        if info.min <= lo and hi <= info.max:
            return a.astype(dt, copy=False)
    return a.astype(np.int64, copy=False)


_TRITS = 3 ** np.arange(5)  # five values of -1, 0, 1 to a byte


def _pack_small(parts: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
    """Integers (``parts`` one after the other), mostly -1, 0 or 1: those five to a byte
    (base 3), the others by place and value."""
    n = sum(len(r) for r in parts)
    t = np.zeros(n + (-n % 5), np.uint8)
    big_at, big = [np.zeros(0, np.int64)], [np.zeros(0, np.int8)]
    at = 0
    for r in parts:
        np.add(np.clip(r, -1, 1), 1, out=t[at:at + len(r)], casting="unsafe")
        b = np.flatnonzero((r < -1) | (r > 1))
        big_at.append(b + at)
        big.append(r[b])
        at += len(r)
    return {"trits": (t.reshape(-1, 5) @ _TRITS).astype(np.uint8),
            "big_at": _narrow_int(np.concatenate(big_at)),
            "big": _narrow_int(np.concatenate(big)), "n": np.int64(n)}


def _unpack_small(a: dict[str, np.ndarray], prefix: str) -> np.ndarray:
    trits = a[f"{prefix}trits"].astype(np.int64)
    r = (trits[:, None] // _TRITS % 3 - 1).reshape(-1)[: int(a[f"{prefix}n"])]
    r[a[f"{prefix}big_at"].astype(np.int64)] = a[f"{prefix}big"]
    return r


def _mm(values) -> np.ndarray:
    """Metres -> the nearest integer millimetres (int64)."""
    return np.rint(np.asarray(values, dtype=np.float64) * _MM_PER_M).astype(np.int64)


def _pool_index(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the first row of each distinct ``key`` (N,) in order of first appearance, index (N,)
    of each row's key in that order)."""
    if len(key) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.argsort(key)
    sk = key[order]
    new = np.empty(len(sk), bool)
    new[0] = True
    np.not_equal(sk[1:], sk[:-1], out=new[1:])
    del sk
    first = np.minimum.reduceat(order, np.flatnonzero(new))  # each group's first row
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    index = np.empty(len(order), np.int64)
    index[order] = rank[np.cumsum(new) - 1]
    return np.sort(first), index


class _Pool:
    """The distinct points of a chunk's clouds in order of first appearance, built cloud by
    cloud (no whole-chunk temporaries): :meth:`add` takes a cloud's points (n, 3) as integer
    mm relative to the chunk's lowest corner and returns each point's index in the pool (a
    hash table of the packed keys, :func:`trailmap.kernels.pool_add`, which takes the points
    repeated from the previous cloud, in its order, without a look-up)."""

    def __init__(self) -> None:
        self.table = np.zeros((0, 2), np.int64)  # hash table: (cap, 2) key, id; key -1 free
        self.ordered = np.zeros(0, np.int64)  # the pool's keys by id (first appearance)
        self.place = np.zeros(0, np.int64)  # by id: its place in the previous cloud (or stale)
        self.size = 0
        self.prev_keys = self.prev_index = np.zeros(0, np.int64)  # the previous cloud's
        self.rows: list[np.ndarray] = []  # chunks too wide for packed keys: the clouds as rows

    def add(self, rel: np.ndarray, wide: bool) -> np.ndarray | None:
        if wide:
            self.rows.append(rel)
            return None
        from trailmap import kernels

        key = rel[:, 0] << 2 * _KEY_BITS | rel[:, 1] << _KEY_BITS | rel[:, 2]
        need = self.size + len(key)
        if need > len(self.ordered):
            cap = max(need, 2 * len(self.ordered))
            self.ordered = np.resize(self.ordered[:self.size], cap)
            self.place = np.resize(self.place[:self.size], cap)
        index = np.empty(len(key), np.int64)
        if len(self.table) == 0:
            self.table = kernels.empty_table(1024)
        done, j = 0, -1
        while True:
            self.size, done, j = kernels.pool_add(self.table, self.ordered, self.size, key,
                                                  index, done, self.prev_keys,
                                                  self.prev_index, self.place, j)
            if done == len(key):
                break
            # 3/4 full: twice the slots. The table stays small (at most 16 MB on a chunk of
            # 0.6 M distinct points), as its random reads share the cache with the stages.
            self.table = kernels.rehash(self.table, kernels.empty_table(2 * len(self.table)))
        self.place[index] = np.arange(len(index))
        self.prev_keys, self.prev_index = key, index
        return index

    def points(self) -> np.ndarray:
        """(M, 3) int64: the pool's points relative to the chunk's corner."""
        k = self.ordered[:self.size]
        mask = (1 << _KEY_BITS) - 1
        return np.stack([k >> 2 * _KEY_BITS, k >> _KEY_BITS & mask, k & mask], 1)

    def wide(self) -> tuple[np.ndarray, np.ndarray]:
        """(pool (M, 3), index (N,)) of the clouds added as rows."""
        rel = np.concatenate(self.rows) if self.rows else np.zeros((0, 3), np.int64)
        if len(rel) == 0:
            return rel, np.zeros(0, np.int64)
        key = np.unique(rel, axis=0, return_inverse=True)[1].reshape(-1)
        first, index = _pool_index(key)
        return rel[first], index


def _cells(points: np.ndarray, sensor: np.ndarray, cell_m: float) -> np.ndarray:
    """(N, 2) cells of a horizontal grid of ``cell_m`` squares centred on the sensor (the
    analyser's planar cells, up to where a border falls) of ``points`` (N, 3, map frame, m)."""
    return np.floor((points[:, :2] - sensor[:2]) / cell_m + 0.5).astype(np.int64)


def _numbered(c: np.ndarray, lo: np.ndarray, size: np.ndarray) -> np.ndarray:
    return (c[:, 0] - lo[0]) * size[1] + (c[:, 1] - lo[1])


def _cloud_heights(q: np.ndarray, hq: np.ndarray, sensor: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A cloud's heights (``hq``, integer mm) as the residuals of a prediction from its
    points (``q``, integer mm): the height above the ground of the point's cell, |z - ground|,
    where the ground is the highest z - height in the cell (the analyser's heights are above
    the ground of its own cell, so z - height is that ground to the millimetre, up or down by
    the roundings; a point below the ground gives less), of the points not within a
    millimetre of the cell's border (which the rounding may have moved out of the analyser's
    cell) where the cell has any. The residuals are 0 or 1 but where a cell is not one of the
    analyser's. Returns (lowest cell (2,), grid size (2,), ground (cells,) int64 mm,
    residual (N,) int64). Compiled: :func:`trailmap.kernels.cloud_heights`."""
    from trailmap.kernels import cloud_heights

    return cloud_heights(q, hq, float(sensor[0]), float(sensor[1]), _HEIGHT_CELL_M,
                         float(_MM_PER_M))


def _finite_cloud(result: TerrainResult) -> tuple[np.ndarray, np.ndarray]:
    """A result's cloud points (n, 3) and heights (n,) as given (m), checked finite."""
    p = np.asarray(result.cloud.points).reshape(-1, 3)
    h = np.asarray(result.cloud.height).reshape(-1)
    if not (np.isfinite(p).all() and np.isfinite(h).all()):
        raise ValueError("terrain cloud points and heights must be finite to be stored")
    return p, h


def terrain_as_stored(result: TerrainResult, cost: CostParams) -> TerrainResult:
    """``result`` as the terrain cache gives it back (what ``decode_terrain(encode_terrain(
    [result]), cost)[0]`` gives, without the pool and the compression)."""
    p, h = _finite_cloud(result)
    q = _mm(p)
    h = _mm(h) / _MM_PER_M
    return TerrainResult(
        stamp_ns=int(result.stamp_ns),
        cloud=TerrainCloud(int(result.stamp_ns), result.cloud.frame_id, q / _MM_PER_M, h),
        cost=geometric_cost(h, cost), sensor_pose=np.array(result.sensor_pose, np.float64),
        deskewed=bool(result.deskewed), reset=bool(result.reset), n_points=int(result.n_points),
        scan=None if result.scan is None
        else np.array(result.scan, np.float32).reshape(-1, 3),
    )  # fmt: skip


def encode_terrain(results: Sequence[TerrainResult]) -> dict[str, np.ndarray]:
    """Terrain results of one chunk, compact (docs/cache.md): the terrain clouds' points as
    the nearest integer millimetres of the map frame (at any distance from its origin), each
    distinct point once per chunk (a pool relative to the chunk's lowest corner, in order of
    first appearance) and each cloud as the deltas of its points' pool indices; heights in
    the nearest integer millimetres (residuals of the stored point's height above a per-cell
    ground, almost all -1, 0 or 1: :func:`_cloud_heights`);
    the sensor pose, flags and counts; the registration's scan sample as it is (float32 voxel
    means; ``has_scan`` false where the result kept none). Everything in one zstd-compressed
    ``.npz`` (a uint8 array). Cg is not stored: it is ``geometric_cost`` of the height with
    the stage's own cost parameters, recomputed on decoding. What decoding gives does not
    depend on the chunk a result is in (:func:`terrain_as_stored`)."""
    poses = np.array([np.asarray(r.sensor_pose, np.float64) for r in results]).reshape(-1, 4, 4)
    clouds = [_finite_cloud(r) for r in results]
    full = [p for p, _h in clouds if len(p)]
    ranges = [column_range(p) for p in full]
    origin = (np.min([_mm(lo) for lo, _hi in ranges], axis=0) if full
              else np.zeros(3, np.int64))  # the chunk's lowest corner (mm)
    top = np.max([_mm(hi) for _lo, hi in ranges], axis=0) if full else origin
    wide = int((top - origin).max()) >= 1 << _KEY_BITS  # rows compared as rows
    pool = _Pool()
    n = np.array([len(p) for p, _h in clouds], np.int64)
    lo, size = np.zeros((len(clouds), 2), np.int64), np.zeros((len(clouds), 2), np.int64)
    grounds, residuals, deltas = [], [], []
    last = 0  # the previous point's pool index
    for i, ((p, h), pose) in enumerate(zip(clouds, poses, strict=True)):
        q = _mm(p)
        lo[i], size[i], ground, residual = _cloud_heights(q, _mm(h), pose[:3, 3])
        grounds.append(ground)
        residuals.append(_narrow_int(residual))
        q -= origin
        index = pool.add(q, wide)
        if index is not None and len(index):
            deltas.append(_narrow_int(np.diff(index, prepend=last)))
            last = int(index[-1])
        del q, index
    del clouds, full
    if wide:
        points, index = pool.wide()
        deltas = [np.diff(index, prepend=0)]
    else:
        points = pool.points()
    del pool
    pool_dtype = np.dtype(np.int32 if points.max(initial=0) < 2**31 else np.int64)
    pool_mm = _shuffled(points.T.astype(pool_dtype))
    del points
    index_delta = _narrow_int(np.concatenate(deltas) if deltas else np.zeros(0, np.int64))
    del deltas
    scans = [np.zeros((0, 3), np.float32) if r.scan is None
             else np.asarray(r.scan, np.float32).reshape(-1, 3) for r in results]
    inner = {
        "stamp_ns": np.array([r.stamp_ns for r in results], np.int64),
        "sensor_pose": poses,
        "deskewed": np.array([r.deskewed for r in results], bool),
        "reset": np.array([r.reset for r in results], bool),
        "n_points": np.array([r.n_points for r in results], np.int64),
        "has_scan": np.array([r.scan is not None for r in results], bool),
        "points__n": n, "origin_mm": origin, "pool_mm": pool_mm,
        "pool_dtype": np.array(pool_dtype.str), "index_delta": index_delta,
        "height_cell_m": np.float64(_HEIGHT_CELL_M), "ground_lo": lo, "ground_size": size,
        "ground_mm": _narrow_int(np.concatenate(grounds) if grounds else np.zeros(0, np.int64)),
        **{f"height_residual_{k}": v for k, v in _pack_small(residuals).items()},
        "scan": _shuffled(np.concatenate(scans).T if scans else np.zeros((3, 0), np.float32)),
        "scan__n": np.array([len(s) for s in scans], np.int64),
    }  # fmt: skip
    del pool_mm, index_delta, grounds, residuals, scans
    raw = io.BytesIO()  # the uncompressed .npz, compressed from its buffer (not a copy)
    np.savez(raw, **inner)
    del inner
    blob = zstandard.ZstdCompressor(level=_ZSTD_LEVEL).compress(raw.getbuffer())
    return {_TERRAIN_PAYLOAD: np.frombuffer(blob, np.uint8)}


def decode_terrain(arrays: dict[str, np.ndarray], cost: CostParams, frame_id: str = "map"
                   ) -> list[TerrainResult]:
    raw = zstandard.ZstdDecompressor().decompress(arrays[_TERRAIN_PAYLOAD].tobytes())
    with np.load(io.BytesIO(raw), allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    n, ns, poses = a["points__n"], a["scan__n"], a["sensor_pose"]
    pool = _unshuffled(a["pool_mm"], np.dtype(str(a["pool_dtype"]))).reshape(3, -1).T
    index = np.cumsum(a["index_delta"], dtype=np.int64)
    ground = a["ground_mm"].astype(np.int64)
    residual = _unpack_small(a, "height_residual_")
    scan = _unshuffled(a["scan"], np.dtype(np.float32)).reshape(3, -1).T
    cell_m, lo, size = float(a["height_cell_m"]), a["ground_lo"], a["ground_size"]
    at = np.r_[0, np.cumsum(n)]
    at_s = np.r_[0, np.cumsum(ns)]
    at_g = np.r_[0, np.cumsum(size[:, 0] * size[:, 1])]
    out = []
    for i in range(len(n)):
        stamp = int(a["stamp_ns"][i])
        q = pool[index[at[i]:at[i + 1]]] + a["origin_mm"]
        p = q / _MM_PER_M
        cell = _numbered(_cells(p, poses[i, :3, 3], cell_m), lo[i], size[i])
        predicted = np.abs(q[:, 2] - ground[at_g[i]:at_g[i + 1]][cell])
        h = (predicted + residual[at[i]:at[i + 1]]) / _MM_PER_M
        out.append(TerrainResult(
            stamp_ns=stamp, cloud=TerrainCloud(stamp, frame_id, p, h),
            cost=geometric_cost(h, cost), sensor_pose=poses[i],
            deskewed=bool(a["deskewed"][i]), reset=bool(a["reset"][i]),
            n_points=int(a["n_points"][i]),
            scan=scan[at_s[i]:at_s[i + 1]].copy() if bool(a["has_scan"][i]) else None,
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


# -------------------------------------------------------------------------------- planning
def encode_prepared_map(pmap) -> dict[str, np.ndarray]:
    """A :class:`~trailmap.planning.rrt_star.PreparedMap` as its own arrays."""
    return pmap.to_arrays()


def decode_prepared_map(arrays: dict[str, np.ndarray]):
    from trailmap.planning.rrt_star import PreparedMap

    return PreparedMap.from_arrays(arrays)
