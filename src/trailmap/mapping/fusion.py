"""Fusion of one keyframe: semantic cloud + terrain cloud -> points with Cs and Cg kept apart.

Both clouds are in the ``map`` frame (= the odometry frame, REP-105; metres). As in the paper,
every semantic point is associated with its nearest terrain point (k-d tree on the terrain
cloud, scipy ``cKDTree``); the semantic cost Cs comes from the point's class (a config table),
the geometric cost Cg from the matched terrain point (the terrain stage's cost of its height
above ground). The fused point keeps the semantic point's x, y, z. A semantic point without a
(finite-cost) terrain point within ``radius_m`` gets Cg = NaN: unknown, marked, not invented;
the global map averages Cg over matched points only. The blend C = w·Cs + (1 − w)·Cg is
formed on demand (:func:`blend_cost`), never stored in place of Cs and Cg.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np
from scipy.spatial import cKDTree

from trailmap.geometry import apply, column_range
from trailmap.mapping.params import AssociationParams, SemanticCostTable
from trailmap.types import SemanticCloud, TerrainCloud

__all__ = [
    "FusedCloud",
    "associate",
    "blend_cost",
    "fuse_keyframe",
    "pair_keyframes",
    "semantic_cost",
]


@dataclass(frozen=True)
class FusedCloud:
    """One keyframe's fused points (N, 3) in ``frame_id`` (m) with class ``labels`` (uint8,
    255 = unknown), ``semantic_cost`` Cs and ``geometric_cost`` Cg (each in [0, 1]; Cg is NaN
    where no terrain point lay within the association radius) and ``match_distance`` (m, inf
    where unmatched). ``stamp_ns`` is the RGB-D frame's stamp, ``terrain_stamp_ns`` that of the
    terrain cloud it was fused with."""

    stamp_ns: int
    terrain_stamp_ns: int
    frame_id: str
    points: np.ndarray
    labels: np.ndarray
    semantic_cost: np.ndarray
    geometric_cost: np.ndarray
    match_distance: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.points)
        if self.points.shape != (n, 3):
            raise ValueError("fused points must be (N, 3)")
        for name in ("labels", "semantic_cost", "geometric_cost", "match_distance"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"fused field {name} must have one value per point")

    def __len__(self) -> int:
        return len(self.points)

    @property
    def matched(self) -> np.ndarray:
        """(N,) bool: the point has a geometric cost."""
        return np.isfinite(self.geometric_cost)

    def cost(self, weight: float) -> np.ndarray:
        """C = w·Cs + (1 − w)·Cg per point (NaN where unmatched)."""
        return blend_cost(self.semantic_cost, self.geometric_cost, weight)

    def transformed(self, transform: np.ndarray) -> FusedCloud:
        """The same points moved by a rigid 4x4 ``transform`` (e.g. an ICP correction)."""
        t = np.asarray(transform, dtype=np.float64)
        if np.array_equal(t, np.eye(4)):
            return self
        return FusedCloud(
            self.stamp_ns,
            self.terrain_stamp_ns,
            self.frame_id,
            apply(t, self.points),
            self.labels,
            self.semantic_cost,
            self.geometric_cost,
            self.match_distance,
        )


def blend_cost(semantic_cost, geometric_cost, weight: float) -> np.ndarray:
    """C = w·Cs + (1 − w)·Cg (the paper's fusion; w = 0 geometry only, w = 1 semantics only)."""
    w = float(weight)
    if not 0.0 <= w <= 1.0:
        raise ValueError(f"weight must lie in [0, 1], got {w}")
    return w * np.asarray(semantic_cost, np.float64) + (1.0 - w) * np.asarray(
        geometric_cost, np.float64
    )


def semantic_cost(labels, table: SemanticCostTable | None = None) -> np.ndarray:
    """Cs (N,) float64 of class ids ``labels`` from the cost ``table`` (255 -> ``unknown``)."""
    lut = (table or SemanticCostTable()).lut()
    return lut[np.asarray(labels, dtype=np.int64) & 0xFF]


def associate(
    query: np.ndarray,
    reference: np.ndarray | cKDTree,
    radius_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest ``reference`` point of each ``query`` point (both (·, 3), same frame, m).

    ``reference`` may be a prebuilt ``cKDTree``. Returns (index (N,) int64, -1 where none lies
    within ``radius_m``; distance (N,) m, inf where none).
    """
    q = np.asarray(query, dtype=np.float64).reshape(-1, 3)
    tree = reference if isinstance(reference, cKDTree) else cKDTree(
        np.asarray(reference, dtype=np.float64).reshape(-1, 3)
    )
    if len(q) == 0 or tree.n == 0:
        return np.full(len(q), -1, np.int64), np.full(len(q), np.inf)
    dist, idx = tree.query(q, k=1, distance_upper_bound=float(radius_m))
    found = np.isfinite(dist)
    idx = np.where(found, idx, -1).astype(np.int64)
    return idx, np.where(found, dist, np.inf)


def fuse_keyframe(
    semantic: SemanticCloud,
    terrain: TerrainCloud,
    terrain_cost: np.ndarray,
    params: AssociationParams | None = None,
    costs: SemanticCostTable | None = None,
) -> FusedCloud:
    """Fuse one semantic cloud with one terrain cloud (same frame) into a :class:`FusedCloud`.

    ``terrain_cost`` (M,) is Cg of each terrain point (NaN = unknown); a terrain point with a
    NaN cost counts as no match. The k-d tree is built on the terrain points inside the
    semantic cloud's bounding box grown by the radius (the camera sees a small part of the
    360° terrain cloud; the nearest neighbours within the radius are the same).
    """
    p = params or AssociationParams()
    if semantic.frame_id != terrain.frame_id:
        raise ValueError(
            f"semantic cloud is in {semantic.frame_id!r}, terrain cloud in {terrain.frame_id!r}"
        )
    cg_terrain = np.asarray(terrain_cost, dtype=np.float64).reshape(-1)
    if len(cg_terrain) != len(terrain):
        raise ValueError("terrain_cost must have one value per terrain point")
    sem = np.asarray(semantic.points, dtype=np.float64).reshape(-1, 3)
    ter = np.asarray(terrain.points, dtype=np.float64).reshape(-1, 3)
    if len(sem):
        lo, hi = column_range(sem)
        inside = np.isfinite(cg_terrain)
        for k in range(3):  # column by column: no (M, 3) temporaries
            t = ter[:, k]
            inside &= (t >= lo[k] - p.radius_m) & (t <= hi[k] + p.radius_m)
        near = np.flatnonzero(inside)
    else:
        near = np.zeros(0, np.int64)
    idx, dist = associate(sem, cKDTree(ter[near]), p.radius_m)
    cg = np.full(len(sem), np.nan)
    hit = idx >= 0
    cg[hit] = cg_terrain[near[idx[hit]]]
    labels = np.asarray(semantic.labels, dtype=np.uint8)
    return FusedCloud(
        stamp_ns=int(semantic.stamp_ns),
        terrain_stamp_ns=int(terrain.stamp_ns),
        frame_id=semantic.frame_id,
        points=sem,
        labels=labels,
        semantic_cost=semantic_cost(labels, costs),
        geometric_cost=cg,
        match_distance=dist,
    )


class _Stamped(Protocol):
    @property
    def stamp_ns(self) -> int: ...


A = TypeVar("A", bound=_Stamped)
B = TypeVar("B", bound=_Stamped)


def pair_keyframes(
    frames: Iterable[A],
    clouds: Iterable[B],
    max_dt_s: float,
    dropped: dict[str, int] | None = None,
) -> Iterator[tuple[A, B]]:
    """Pair each frame (e.g. a semantic cloud) with the cloud (e.g. a terrain result) nearest
    in time; both streams in stamp order (``stamp_ns``). Frames without one within ``max_dt_s``
    are dropped and counted in ``dropped["no terrain cloud in time"]``. Holds at most two
    clouds."""
    max_dt = int(round(max_dt_s * 1e9))
    window: deque[B] = deque()
    c_iter = iter(clouds)
    exhausted = False
    for f in frames:
        while not exhausted and (not window or window[-1].stamp_ns < f.stamp_ns):
            try:
                window.append(next(c_iter))
            except StopIteration:
                exhausted = True
        while len(window) >= 2 and window[1].stamp_ns <= f.stamp_ns:
            window.popleft()
        best = min(window, key=lambda r: abs(r.stamp_ns - f.stamp_ns), default=None)
        if best is None or abs(best.stamp_ns - f.stamp_ns) > max_dt:
            if dropped is not None:
                key = "no terrain cloud in time"
                dropped[key] = dropped.get(key, 0) + 1
            continue
        yield f, best
