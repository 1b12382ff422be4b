"""The global voxel map: registered fused points integrated into voxels of the ``map`` frame.

Each voxel (edge ``voxel_size_m``, cells ``floor(p / s)`` of the map frame = the odometry
frame, metres) keeps running sums, hence means, of x, y, z, the semantic cost Cs and the
geometric cost Cg (Cg over matched points only), the class votes (majority label) and the number
of fused points it received (observations). Integration is vectorised: the voxel keys of a
keyframe are packed into int64, grouped with ``np.unique`` and looked up in a sorted key index
with ``np.searchsorted``; per-voxel sums are ``np.bincount``s. New keys go to a second, small
sorted index that is merged into the first when it outgrows 32·√n keys (n voxels): adding a
cloud costs that small index's size and the cloud's, and the merges O(n) once in many clouds,
where inserting into one index would copy all of it for every cloud (on a drive that keeps
reaching new ground, a cost per scan that grows with the drive). Memory grows with the number of
occupied voxels (the mapped area), not with the log's length.

:class:`VoxelPoints` is the same index with positions only (the ICP registration map).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import ClassVar

import numpy as np

from trailmap.classes import NUM_VOTES, VOTE_INDEX, VOTE_LABEL
from trailmap.geometry import voxel_column_bounds, voxel_keys, voxel_means
from trailmap.mapping.fusion import FusedCloud
from trailmap.mapping.params import MappingParams
from trailmap.types import TraversabilityMap

__all__ = ["GlobalMap", "VoxelPoints", "build_global_map", "voxel_keys", "voxel_means"]

_Fields = dict[str, tuple[tuple[int, ...], type]]  # name -> (trailing shape, dtype)


def _rows_of(keys: np.ndarray, rows: np.ndarray, query: np.ndarray, out: np.ndarray) -> None:
    """``out[i]`` = the row of ``query[i]`` where the sorted ``keys`` (rows ``rows``) hold it;
    the other entries of ``out`` are left as they are."""
    if len(keys) == 0 or len(query) == 0:
        return
    pos = np.minimum(np.searchsorted(keys, query), len(keys) - 1)
    hit = keys[pos] == query
    out[hit] = rows[pos[hit]]


def _column_rows(keys: np.ndarray, rows: np.ndarray, start: np.ndarray, end: np.ndarray
                 ) -> np.ndarray:
    """The rows of the sorted ``keys`` in the runs [``start``, ``end``) (unordered)."""
    lo, hi = np.searchsorted(keys, start), np.searchsorted(keys, end)
    n = hi - lo
    at = np.repeat(lo - np.r_[0, np.cumsum(n)[:-1]], n) + np.arange(int(n.sum()))
    return rows[at]


class _VoxelStore:
    """Sorted packed voxel keys -> rows of per-voxel accumulator arrays (rows in first-seen
    order, capacity doubled as needed). The keys are in two sorted indexes: the main one and
    the keys added since it was last merged with them (see the module's docstring); which
    index holds a key changes nothing that the store gives."""

    _FIELDS: ClassVar[_Fields] = {}
    # the new keys' index is merged into the main one past max(_NEW_MIN, _NEW_SCALE·√n) keys
    _NEW_MIN: ClassVar[int] = 4096
    _NEW_SCALE: ClassVar[int] = 32

    def __init__(self, voxel_size_m: float) -> None:
        if not voxel_size_m > 0:
            raise ValueError("voxel_size_m must be positive")
        self.voxel_size = float(voxel_size_m)
        self._sorted = np.empty(0, np.int64)  # keys, ascending
        self._order = np.empty(0, np.int64)  # row of each sorted key
        self._new_sorted = np.empty(0, np.int64)  # keys added since the last merge, ascending
        self._new_order = np.empty(0, np.int64)
        self._n = 0
        self._arrays = {k: np.zeros((64, *shape), dt) for k, (shape, dt) in self._FIELDS.items()}

    def __len__(self) -> int:
        return self._n

    def state(self) -> dict[str, np.ndarray]:
        """The store as numpy arrays (one index); :meth:`restore` continues bit-identically."""
        self._merge()
        return {"sorted": self._sorted.copy(), "order": self._order.copy(),
                **{f"a.{k}": self._view(k).copy() for k in self._arrays}}

    def restore(self, state: dict[str, np.ndarray]) -> None:
        self._sorted = np.array(state["sorted"], np.int64)
        self._order = np.array(state["order"], np.int64)
        self._new_sorted, self._new_order = np.empty(0, np.int64), np.empty(0, np.int64)
        self._arrays = {k: np.array(state[f"a.{k}"], a.dtype) for k, a in self._arrays.items()}
        self._n = len(self._sorted)
        self._reserve(max(self._n, 64))

    def _merge(self) -> None:
        """Move the new keys' index into the main one."""
        if len(self._new_sorted) == 0:
            return
        pos = np.searchsorted(self._sorted, self._new_sorted)
        self._sorted = np.insert(self._sorted, pos, self._new_sorted)
        self._order = np.insert(self._order, pos, self._new_order)
        self._new_sorted, self._new_order = np.empty(0, np.int64), np.empty(0, np.int64)

    def _view(self, name: str) -> np.ndarray:
        return self._arrays[name][: self._n]

    def _reserve(self, n: int) -> None:
        cap = len(next(iter(self._arrays.values())))
        if n <= cap:
            return
        cap = max(n, 2 * cap)
        for k, a in self._arrays.items():
            grown = np.zeros((cap, *a.shape[1:]), a.dtype)
            grown[: self._n] = a[: self._n]
            self._arrays[k] = grown

    def _locate(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows (one per distinct voxel of ``points``, new voxels created) and each point's index
        into them."""
        ukeys, inv = np.unique(voxel_keys(points, self.voxel_size), return_inverse=True)
        rows = np.full(len(ukeys), -1, np.int64)
        _rows_of(self._sorted, self._order, ukeys, rows)
        new = np.flatnonzero(rows < 0)
        if len(new) and len(self._new_sorted):  # not in the main index: in the new keys'?
            found = rows[new]
            _rows_of(self._new_sorted, self._new_order, ukeys[new], found)
            rows[new] = found
            new = new[found < 0]
        if len(new):
            rows[new] = np.arange(self._n, self._n + len(new))
            pos = np.searchsorted(self._new_sorted, ukeys[new])
            self._new_sorted = np.insert(self._new_sorted, pos, ukeys[new])
            self._new_order = np.insert(self._new_order, pos, rows[new])
            self._reserve(self._n + len(new))
            self._n += len(new)
            if len(self._new_sorted) > max(self._NEW_MIN,
                                           self._NEW_SCALE * math.isqrt(len(self._sorted))):
                self._merge()
        return rows, inv.reshape(-1)


class VoxelPoints(_VoxelStore):
    """Voxel means of points (m), e.g. the registered LiDAR points ICP aligns against."""

    _FIELDS: ClassVar[_Fields] = {"xyz": ((3,), np.float64), "count": ((), np.int64)}

    def add(self, points: np.ndarray) -> None:
        """Integrate (N, 3) points (map frame)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) == 0:
            return
        rows, inv = self._locate(pts)
        m = len(rows)
        self._arrays["count"][rows] += np.bincount(inv, minlength=m)
        for i in range(3):
            self._arrays["xyz"][rows, i] += np.bincount(inv, weights=pts[:, i], minlength=m)

    def means(self) -> np.ndarray:
        """(M, 3) voxel means."""
        return self._view("xyz") / self._view("count")[:, None]

    def within(self, centre, radius_m: float) -> np.ndarray:
        """Voxel means within ``radius_m`` (3-D) of ``centre`` (3,), in the store's row order.
        Only the voxels of the columns (x, y indices) that the ball reaches are looked at, a
        run of the sorted keys per x index, so the cost follows the ball, not the map."""
        c = np.asarray(centre, dtype=np.float64)[:3]
        r, v = float(radius_m), self.voxel_size
        # a voxel's mean lies in its voxel: one voxel of margin for the roundings
        i_lo, i_hi = math.floor((c[0] - r) / v) - 1, math.floor((c[0] + r) / v) + 1
        j_lo, j_hi = math.floor((c[1] - r) / v) - 1, math.floor((c[1] + r) / v) + 1
        if i_hi - i_lo > 4096 or self._n < 4096:  # a ball as wide as the map: every voxel
            pts = self.means()
        else:
            start, end = voxel_column_bounds(np.arange(i_lo, i_hi + 1), j_lo, j_hi)
            rows = np.sort(np.concatenate([
                _column_rows(self._sorted, self._order, start, end),
                _column_rows(self._new_sorted, self._new_order, start, end)]))
            pts = self._arrays["xyz"][rows] / self._arrays["count"][rows][:, None]
        d2 = ((pts - c) ** 2).sum(axis=1)
        return pts[d2 <= r * r]


class GlobalMap(_VoxelStore):
    """The accumulating traversability map (frame ``map`` = the odometry frame, metres)."""

    _FIELDS: ClassVar[_Fields] = {
        "xyz": ((3,), np.float64),
        "cs": ((), np.float64),
        "cg": ((), np.float64),
        "n_cg": ((), np.int64),
        "count": ((), np.int64),
        "votes": ((NUM_VOTES,), np.int32),
    }

    def __init__(self, voxel_size_m: float = 0.1, frame_id: str = "map") -> None:
        super().__init__(voxel_size_m)
        self.frame_id = frame_id
        self.points_integrated = 0

    def integrate(self, cloud: FusedCloud) -> int:
        """Add a (registered) fused cloud; returns the number of voxels it created.

        Non-finite points are ignored; Cg enters the voxel's mean only where it is finite.
        """
        if cloud.frame_id != self.frame_id:
            raise ValueError(f"fused cloud is in {cloud.frame_id!r}, the map in {self.frame_id!r}")
        ok = np.isfinite(cloud.points).all(axis=1) & np.isfinite(cloud.semantic_cost)
        pts = cloud.points[ok]
        if len(pts) == 0:
            return 0
        before = self._n
        rows, inv = self._locate(pts)
        m = len(rows)
        a = self._arrays
        cg = cloud.geometric_cost[ok]
        matched = np.isfinite(cg)
        a["count"][rows] += np.bincount(inv, minlength=m)
        for i in range(3):
            a["xyz"][rows, i] += np.bincount(inv, weights=pts[:, i], minlength=m)
        a["cs"][rows] += np.bincount(inv, weights=cloud.semantic_cost[ok], minlength=m)
        a["cg"][rows] += np.bincount(inv[matched], weights=cg[matched], minlength=m)
        a["n_cg"][rows] += np.bincount(inv[matched], minlength=m)
        vote = VOTE_INDEX[np.asarray(cloud.labels[ok], dtype=np.int64) & 0xFF]
        a["votes"][rows] += np.bincount(inv * NUM_VOTES + vote, minlength=m * NUM_VOTES).reshape(
            m, NUM_VOTES
        ).astype(np.int32)
        self.points_integrated += len(pts)
        return self._n - before

    @property
    def voxels_without_geometry(self) -> int:
        """Voxels that have not (yet) received a geometric cost."""
        return int(np.count_nonzero(self._view("n_cg") == 0))

    def export(
        self, params: MappingParams, *, weight: float, start: np.ndarray | None = None
    ) -> TraversabilityMap:
        """:meth:`to_map` with the unmatched-point rule and minimum count of ``params``."""
        return self.to_map(
            weight=weight,
            start=start,
            unmatched=params.association.unmatched,
            unmatched_geometric_cost=params.association.unmatched_geometric_cost,
            min_observations=params.min_observations,
        )

    def to_map(
        self,
        *,
        weight: float,
        start: np.ndarray | None = None,
        unmatched: str = "drop",
        unmatched_geometric_cost: float = 0.5,
        min_observations: int = 1,
    ) -> TraversabilityMap:
        """The map as a :class:`TraversabilityMap`: one point per voxel (its mean position),
        mean Cs and Cg, majority label, observation count. Voxels with fewer than
        ``min_observations`` points are left out; voxels without any geometric cost are left
        out (``unmatched="drop"``) or get ``unmatched_geometric_cost`` (``"fill"``)."""
        if unmatched not in ("drop", "fill"):
            raise ValueError(f"unmatched must be 'drop' or 'fill', got {unmatched!r}")
        count = self._view("count")
        n_cg = self._view("n_cg")
        keep = count >= int(min_observations)
        if unmatched == "drop":
            keep &= n_cg > 0
        cnt = count[keep]
        ncg = n_cg[keep]
        has = ncg > 0
        cg = np.full(len(cnt), float(unmatched_geometric_cost))
        cg[has] = self._view("cg")[keep][has] / ncg[has]
        votes = self._view("votes")[keep]
        return TraversabilityMap(
            points=self._view("xyz")[keep] / cnt[:, None],
            semantic_cost=np.clip(self._view("cs")[keep] / cnt, 0.0, 1.0),
            geometric_cost=np.clip(cg, 0.0, 1.0),
            labels=VOTE_LABEL[np.argmax(votes, axis=1)] if len(votes) else np.zeros(0, np.uint8),
            observations=cnt.astype(np.int64),
            weight=float(weight),
            frame_id=self.frame_id,
            start=None if start is None else np.asarray(start, dtype=np.float64),
        )


def build_global_map(
    clouds: Iterable[FusedCloud],
    params: MappingParams | None = None,
    *,
    weight: float,
    start: np.ndarray | None = None,
) -> TraversabilityMap:
    """Integrate registered fused clouds (map frame) into a voxel map and export it."""
    p = params or MappingParams()
    gmap = GlobalMap(p.voxel_size_m)
    for c in clouds:
        gmap.integrate(c)
    return gmap.export(p, weight=weight, start=start)
