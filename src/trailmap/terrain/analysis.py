"""Clean-room numpy reimplementation of CMU's ``terrainAnalysis`` node (terrain.md §1-§8).

:class:`TerrainAnalyzer` is fed one registered scan at a time (points in the ``map`` frame, the
time-matched *sensor* pose map <- sensor, the scan stamp) and returns the terrain cloud: a subset
of its stored, 5 cm down-sampled points with their height above the locally estimated ground
(metres, the ROS node's ``intensity``). Frames: REP-103 (x forward, y left, z up); all grids are
aligned with the map axes; all "relative z" values are relative to the sensor origin.

State is held in flat (4, M) arrays (x, y, z in a local frame, observation time): one for raw
points of buckets not yet maintained since they arrived, with each point's bucket slot
(i * 21 + j), and one for down-sampled points, sorted by their leaf key (slot, then 5 cm leaf).
The 21 x 21 bucket array itself is only the per-slot counters/timers and the integer grid
shift; there are no per-bucket or per-point Python loops. Maintenance is incremental: a stored
point is its own leaf's mean, so only the leaves that receive raw points are averaged again
(found by binary search in the sorted keys); the rest are only checked against the crop band,
the decay and clearing.

Decisions on the subtleties of terrain.md §11 (and a few more):

1. Planar cells are vehicle-centred (not world-aligned) and move with every scan: replicated,
   including the C++ index convention ``trunc((d + s/2)/s) + h``, minus one if ``d + s/2 < 0``
   (one lower than ``floor`` when the quotient is exactly a negative integer).
2. Bucket binning vs. the shifted array: replicated exactly. Points are binned relative to the
   exact vehicle position at insertion, buckets are identified by ``slot + shift`` (world bucket
   coordinates), the shift follows the C++ ``while`` loops (evaluated in closed form) and rows
   or columns leaving the 21 x 21 array are dropped. The grid start differs by mode: by default
   the array centre starts at the local origin (below), so results are *exactly* invariant to
   whole-metre translations of world and trajectory; with ``cmu_compat`` it starts at the map
   origin and is rolled to the first pose as the C++ node does (then the grid edge beyond
   ~3.5 m depends on the absolute position, as in the original).
3. Down-sampling (PCL ``VoxelGrid`` semantics) averages x, y, z *and* the observation time per
   5 cm leaf; it is applied per bucket (the stored point and the raw points of a leaf each
   count once, as when PCL filters the bucket cloud); decay, crop band and clearing are
   evaluated only at bucket maintenance; the insert counters and maintenance timers belong to
   array *slots* and do not move with the shifted contents. Leaf indices are
   ``floor(map coordinate / leaf)`` (world-aligned, as in PCL), computed from the local
   coordinates plus the origin; a mean keeps its leaf's key (PCL would recompute the leaf from
   the mean, which differs only where rounding puts a mean exactly on a leaf border).
4. Precision: everything is float64 around a local origin = the first pose's x, y, z rounded to
   whole metres (UTM-sized coordinates are fine), and the ground is a true minimum. With
   ``cmu_compat`` the float32 *storage* effects are reproduced: points and pose quantised to
   float32 in map coordinates, float32 observation times, the 1000 m sentinel of the
   min-ground search (absolute ground z >= 1000 m -> ground 0, nothing is output) and the
   map-origin grid start. Intermediate arithmetic stays float64 (not a bit-exact emulation).
5. The crop / maintenance band widens with distance (dis_ratio_z), the sample / output band does
   not: replicated (points stored between the two bands are never output).
6. Output = stored down-sampled points (several per 0.2 m cell), plus optional no-data points;
   aggregating them per cell is the mapping stage's job. Cells without output are unknown.
7. Offline operation: every scan is processed (no "newest scan per 10 ms spin"), and the same
   time-matched pose (at the scan stamp) is used for the crop and for the processing, whereas
   the online node uses whatever odometry arrived last. The odometry-callback duties (no-data
   state machine) run once per scan with that pose.
8. Height semantics are unchanged (slopes and roughness read as height; see terrain.md §11.8).

Further choices: angle tests ``atan2(y, x) > theta`` are evaluated as ``y > x * tan(theta)``
(equal up to rounding); the order of the output points is not the C++ bucket order (the set
and the values are the same); empty cells' ground stays at absolute z = 0 as in the C++ node.

Project extras: a clearing request is the ``clearing_radius`` argument of :meth:`process` (it
replaces ``clearing_dis`` for later requests, like ``/map_clearing``); a sensor jump larger than
``max_pose_jump_m`` or a stamp going backwards resets the whole state (reported through
:attr:`TerrainAnalyzer.last_reset`); non-finite input points are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trailmap.geometry import transform_from_rpy
from trailmap.terrain.params import TerrainParams
from trailmap.types import TerrainCloud

_SENTINEL_Z = 1000.0  # min-ground search start value of the C++ node (cmu_compat)
_LEAF_BITS = 14  # bits per axis of a leaf index in a leaf key (kept modulo 2**14)
_LEAF_MASK = (1 << _LEAF_BITS) - 1
_SLOT_SHIFT = 3 * _LEAF_BITS  # leaf key = slot << 42 | leaf z, y, x


@dataclass(frozen=True)
class PlanarGrid:
    """Per-scan diagnostics on the vehicle-centred planar grid (planar_voxel_width² cells).

    ``counts``: z samples in each cell's 3x3 neighbourhood; ``ground``: ground elevation
    (absolute map z, m); ``dyn``: dynamic-obstacle counters; ``vehicle``: sensor position
    (map, m) the grid is centred on; cell (k, l) centre = vehicle_xy + ((k, l) - half) * size.
    """

    counts: np.ndarray
    ground: np.ndarray
    dyn: np.ndarray
    vehicle: np.ndarray
    cell_size: float


def cell_index(d: np.ndarray, size: float, half: int) -> np.ndarray:
    """C++ cell index of horizontal offsets ``d`` (m) for cells of ``size`` and half-width ``half``.

    ``trunc((d + size/2) / size) + half``, minus one if ``d + size/2 < 0``.
    """
    x = np.asarray(d, dtype=np.float64) + 0.5 * size
    if size != 1.0:
        x /= size
    f = np.floor(x)
    idx = f.astype(np.int64)
    idx += half
    exact = x == f
    if exact.any():
        idx -= exact & (x < 0)
    return idx


def ground_from_grouped(
    z_sorted: np.ndarray, starts: np.ndarray, counts: np.ndarray, params: TerrainParams
) -> np.ndarray:
    """Ground elevation per cell from samples grouped by cell and sorted ascending within.

    ``starts``/``counts`` give each cell's slice of ``z_sorted``; cells need ``counts >= 1``.
    Quantile mode: sample ``int(quantile_z * n)`` (clamped), capped at min + max_ground_lift
    when limit_ground_lift; min mode: the minimum.
    """
    zmin = z_sorted[starts]
    if not params.use_sorting:
        return zmin.copy()
    q = np.floor(params.quantile_z * counts).astype(np.int64)
    q = np.clip(q, 0, counts - 1)
    g = z_sorted[starts + q]
    if params.limit_ground_lift:
        g = np.minimum(g, zmin + params.max_ground_lift)
    return g


def ground_elevation(samples, params: TerrainParams) -> float:
    """Ground elevation (m) of one planar cell from its z samples (terrain.md §5.7)."""
    z = np.sort(np.asarray(samples, dtype=np.float64).reshape(-1))
    if len(z) == 0:
        raise ValueError("a cell needs at least one sample")
    return float(ground_from_grouped(z, np.array([0]), np.array([len(z)]), params)[0])


def no_data_edges(unsupported: np.ndarray, skip_num: int) -> np.ndarray:
    """Edge values of the no-data cells (terrain.md §8), in-place row-major erosion."""
    edge = unsupported.astype(np.int64)
    if skip_num <= 0 or not unsupported.any():
        return edge
    n0, n1 = edge.shape
    e = edge.tolist()
    marked = [tuple(ij) for ij in np.argwhere(unsupported).tolist()]
    for _ in range(skip_num):
        for i, j in marked:
            v = e[i][j]
            smaller = False
            for a in range(max(i - 1, 0), min(i + 2, n0)):
                row = e[a]
                for b in range(max(j - 1, 0), min(j + 2, n1)):
                    if row[b] < v:
                        smaller = True
                        break
                if smaller:
                    break
            if not smaller:
                e[i][j] = v + 1
    return np.asarray(e, dtype=np.int64)


def _as_pose(sensor_pose) -> np.ndarray:
    p = np.asarray(sensor_pose, dtype=np.float64)
    if not np.isfinite(p).all():
        raise ValueError("sensor_pose must be finite")
    if p.shape == (4, 4):
        return p
    if p.shape == (6,):
        return transform_from_rpy(p[:3], p[3], p[4], p[5])
    raise ValueError("sensor_pose must be a 4x4 transform or (x, y, z, roll, pitch, yaw)")


def _box3_sum(a: np.ndarray) -> np.ndarray:
    """3x3 neighbourhood sum of a (n+2, n+2) padded array -> (n, n)."""
    n = a.shape[0] - 2
    out = np.zeros((n, n), dtype=a.dtype)
    for da in range(3):
        for db in range(3):
            out += a[da : da + n, db : db + n]
    return out


def _box3_min(a: np.ndarray) -> np.ndarray:
    """3x3 neighbourhood minimum of a (n+2, n+2) padded array -> (n, n)."""
    n = a.shape[0] - 2
    out = a[0:n, 0:n].copy()
    for da in range(3):
        for db in range(3):
            if da or db:
                np.minimum(out, a[da : da + n, db : db + n], out=out)
    return out


class TerrainAnalyzer:
    """Stateful terrain analysis: call :meth:`process` once per scan, in time order.

    Stored points are kept as (4, M) arrays of x, y, z (local frame, m) and observation time
    (s since the first scan), with the bucket slot (i * 21 + j) of each point.
    """

    def __init__(self, params: TerrainParams | None = None, frame_id: str = "map") -> None:
        self.params = params or TerrainParams()
        self.frame_id = frame_id
        p = self.params
        self._W = p.terrain_voxel_width
        self._hw = p.terrain_half_width
        self._PW = p.planar_voxel_width
        self._ph = p.planar_half_width
        self._inv_leaf = 1.0 / p.scan_voxel_size
        si, sj = np.divmod(np.arange(self._W * self._W), self._W)
        g = p.gather_half_width
        self._central = (np.abs(si - self._hw) <= g) & (np.abs(sj - self._hw) <= g)
        self._clearing_dis = p.clearing_dis
        # Dynamic-obstacle angle tests as slopes (§6): elevation, vertical field of view.
        self._tan_dy_obs = np.tan(np.radians(p.min_dy_obs_angle))
        self._tan_vfov = np.tan(np.radians([p.min_dy_obs_vfov, p.max_dy_obs_vfov]))
        self.n_resets = 0
        self.last_reset = False
        self.last_reset_reason: str | None = None
        self.last_grid: PlanarGrid | None = None
        self.reset()

    # ------------------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget everything (stored points, grid shift, time base, no-data state)."""
        n = self._W * self._W
        self._origin: np.ndarray | None = None
        self._shift = np.zeros(2, dtype=np.int64)
        # Raw points of buckets not maintained since they arrived (arrival order) with their
        # bucket slot, and down-sampled points sorted by their leaf key (slot, then leaf).
        self._R = np.empty((4, 0))
        self._Rslot = np.empty(0, dtype=np.int64)
        self._D = np.empty((4, 0))
        self._Dkey = np.empty(0, dtype=np.int64)
        self._insert_count = np.zeros(n, dtype=np.int64)
        self._last_maint = np.zeros(n)
        self._init_stamp: int | None = None
        self._last_stamp: int | None = None
        self._last_pos: np.ndarray | None = None
        self._clearing_pending = False
        self._nd_state = 0
        self._nd_xy = np.zeros(2)

    _STATE_ARRAYS = ("_shift", "_R", "_Rslot", "_D", "_Dkey", "_insert_count", "_last_maint",
                     "_nd_xy")  # fmt: skip
    _STATE_OPTIONAL = ("_origin", "_last_pos", "_init_stamp", "_last_stamp")

    def state(self) -> dict[str, np.ndarray]:
        """Everything :meth:`process` carries from one scan to the next, as numpy arrays:
        :meth:`restore` on a fresh analyser with the same params continues bit-identically."""
        out = {k: np.array(getattr(self, k), copy=True) for k in self._STATE_ARRAYS}
        for k in self._STATE_OPTIONAL:
            v = getattr(self, k)
            out[k] = np.array([] if v is None else v, dtype=np.float64 if k in (
                "_origin", "_last_pos") else np.int64)
        out["_scalars"] = np.array([float(self._clearing_dis), float(self._clearing_pending),
                                    float(self._nd_state), float(self.n_resets)])
        return out

    def restore(self, state: dict[str, np.ndarray]) -> None:
        """Continue from a :meth:`state` snapshot."""
        for k in self._STATE_ARRAYS:
            setattr(self, k, np.array(state[k], copy=True))
        for k in self._STATE_OPTIONAL:
            v = np.asarray(state[k])
            if v.size == 0:
                setattr(self, k, None)
            elif k in ("_init_stamp", "_last_stamp"):
                setattr(self, k, int(v.reshape(-1)[0]) if v.ndim else int(v))
            else:
                setattr(self, k, v.astype(np.float64).copy())
        dis, pending, nd, resets = (float(x) for x in state["_scalars"])
        self._clearing_dis = dis
        self._clearing_pending = bool(pending)
        self._nd_state = int(nd)
        self.n_resets = int(resets)

    @property
    def origin(self) -> np.ndarray | None:
        """Local origin (map, m): the first pose rounded to whole metres."""
        return None if self._origin is None else self._origin.copy()

    @property
    def grid_shift(self) -> tuple[int, int]:
        """Integer shift of the bucket array (map frame, in buckets)."""
        o = np.zeros(2) if self._origin is None else self._origin[:2]
        s = self.params.terrain_voxel_size
        return (int(self._shift[0] + round(o[0] / s)), int(self._shift[1] + round(o[1] / s)))

    def stored_points(self) -> tuple[np.ndarray, np.ndarray]:
        """All stored points (map frame, m) and their observation times (s since first scan)."""
        if self._origin is None:
            return np.empty((0, 3)), np.empty(0)
        s = np.concatenate([self._R, self._D], axis=1)
        return s[:3].T + self._origin, s[3].copy()

    def request_clearing(self, radius: float | None = None) -> None:
        """Clear stored points within ``radius`` (default clearing_dis) at the next scan."""
        if radius is not None:
            self._clearing_dis = float(radius)
        self._clearing_pending = True
        self._nd_state = 0

    def _init_origin(self, pos: np.ndarray) -> None:
        self._origin = np.round(pos)
        s = self.params.terrain_voxel_size
        if self.params.cmu_compat:
            # The C++ array starts centred on the map origin and rolls to the first pose.
            glob = self._rolled(pos[:2], np.zeros(2, dtype=np.int64))
            self._shift = glob - np.round(self._origin[:2] / s).astype(np.int64)
        else:
            self._shift = np.zeros(2, dtype=np.int64)

    def _rolled(self, v: np.ndarray, shift: np.ndarray) -> np.ndarray:
        """Shift after the C++ roll loops (closed form): |v - shift * size| <= size per axis."""
        s = self.params.terrain_voxel_size
        out = shift.copy()
        for a in range(2):
            if v[a] - s * out[a] < -s:
                out[a] = int(np.floor(v[a] / s + 1.0))
            elif v[a] - s * out[a] > s:
                out[a] = int(np.ceil(v[a] / s - 1.0))
        return out

    # ---------------------------------------------------------------------------- process
    def process(
        self,
        points_map,
        sensor_pose,
        stamp_ns: int,
        clearing_radius: float | None = None,
    ) -> TerrainCloud:
        """Process one registered scan; return the terrain cloud (frame ``map``).

        ``points_map``: (N, 3) points in the map frame (m), non-finite rows are dropped;
        ``sensor_pose``: 4x4 map <- sensor transform or (x, y, z, roll, pitch, yaw);
        ``stamp_ns``: scan stamp (ns); ``clearing_radius``: request a clearing of this radius
        (m) at this scan. The cloud's ``height`` is the height above ground (m).
        """
        p = self.params
        stamp_ns = int(stamp_ns)
        T = _as_pose(sensor_pose)
        pts = np.asarray(points_map, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(pts).all():
            pts = pts[np.isfinite(pts).all(axis=1)]
        pos = T[:3, 3].copy()
        rot = T[:3, :3]
        if p.cmu_compat:
            pts = pts.astype(np.float32).astype(np.float64)
            pos = pos.astype(np.float32).astype(np.float64)

        # Pose jump / time reversal -> reset (project extra).
        self.last_reset = False
        self.last_reset_reason = None
        if self._last_pos is not None:
            reason = None
            jump = float(np.linalg.norm(pos - self._last_pos))
            if p.max_pose_jump_m is not None and jump > p.max_pose_jump_m:
                reason = f"pose jump of {jump:.1f} m"
            elif self._last_stamp is not None and stamp_ns < self._last_stamp:
                reason = "stamp went backwards"
            if reason is not None:
                pending, self._clearing_pending = self._clearing_pending, False
                self.reset()
                self._clearing_pending = pending
                self.n_resets += 1
                self.last_reset = True
                self.last_reset_reason = reason
        self._last_pos = pos.copy()
        self._last_stamp = stamp_ns
        if self._origin is None:
            self._init_origin(pos)
        origin = self._origin
        assert origin is not None
        v = pos - origin

        # Clearing request and odometry-callback duties (no-data state machine).
        if clearing_radius is not None:
            self.request_clearing(clearing_radius)
        if self._nd_state == 0:
            self._nd_xy = v[:2].copy()
            self._nd_state = 1
        elif self._nd_state == 1 and np.hypot(*(v[:2] - self._nd_xy)) >= p.no_decay_dis:
            self._nd_state = 2

        # Time base (s since the first scan).
        if self._init_stamp is None:
            self._init_stamp = stamp_ns
        t = (stamp_ns - self._init_stamp) * 1e-9
        t_store = float(np.float32(t)) if p.cmu_compat else t

        # §4 crop. Local coordinates = map - origin (exact for whole-metre origins at map
        # scale); offsets from the sensor d = local - v give r and dz.
        loc = np.subtract(pts.T, origin[:, None], out=np.empty((3, len(pts))))
        d = loc - v[:, None]
        r = np.sqrt(d[0] * d[0] + d[1] * d[1])
        keep = (r < p.crop_radius) & (d[2] > p.min_rel_z - p.dis_ratio_z * r)
        keep &= d[2] < p.max_rel_z + p.dis_ratio_z * r
        scan = np.compress(keep, loc, axis=1)
        scan_d = np.compress(keep, d, axis=1)
        # Pass B of the dynamic-obstacle check (§6) needs only the scan's elevated points.
        scan_high = None
        if p.clear_dy_obs:
            rk = np.compress(keep, r)
            scan_high = scan_d[:, scan_d[2] - p.min_dy_obs_rel_z > rk * self._tan_dy_obs]
        del loc, d, r, keep

        # §5.1 roll the bucket array (contents move, counters/timers stay with the slots).
        W, hw = self._W, self._hw
        new_shift = self._rolled(v[:2], self._shift)
        delta = new_shift - self._shift
        self._shift = new_shift
        if delta.any():
            self._R, self._Rslot = _shift(self._R, self._Rslot, delta, W)
            self._D, self._Dkey = _shift(self._D, self._Dkey, delta, W, _SLOT_SHIFT)

        # §5.2 insert the cropped scan, binned relative to the exact vehicle position.
        vs = p.terrain_voxel_size
        cij = cell_index(scan_d[:2], vs, hw)
        ok = (cij[0] >= 0) & (cij[0] < W) & (cij[1] >= 0) & (cij[1] < W)
        new = np.empty((4, int(ok.sum())))
        if ok.all():
            new[:3] = scan
        else:
            np.compress(ok, scan, axis=1, out=new[:3])
            cij = cij[:, ok]
        new[3] = t_store
        ci, cj = cij
        new_slot = ci * W + cj
        self._insert_count += np.bincount(new_slot, minlength=W * W)

        # §5.3 bucket maintenance.
        maint = (self._insert_count >= p.voxel_point_update_thre) | (
            t - self._last_maint >= p.voxel_time_update_thre
        )
        if self._clearing_pending:
            maint[:] = True
        self._maintain(new, new_slot, t, v, maint)
        self._insert_count[maint] = 0
        self._last_maint[maint] = t

        # §5.4 gather the central 11 x 11 buckets.
        work = np.concatenate(
            [
                np.compress(self._central[self._Rslot], self._R[:3], axis=1),
                np.compress(self._central[self._Dkey >> _SLOT_SHIFT], self._D[:3], axis=1),
            ],
            axis=1,
        )

        out_xyz, out_h = self._planar(work, v, rot, scan_high, origin)
        self._clearing_pending = False
        return TerrainCloud(stamp_ns=stamp_ns, frame_id=self.frame_id, points=out_xyz, height=out_h)

    # ----------------------------------------------------------------------- maintenance
    def _maintain(
        self, new: np.ndarray, new_slot: np.ndarray, t: float, v: np.ndarray, maint: np.ndarray
    ) -> None:
        """Insert the scan; down-sample, crop, decay and clear the maintained buckets (§5.3).

        Down-sampling (PCL ``VoxelGrid`` per bucket) is incremental: the stored points are
        already one per (slot, leaf), so only the leaves that receive raw points are averaged
        (the stored point first, then the raw points, each with weight one, as PCL averages
        the bucket cloud); every other stored point is its own leaf's mean and stays as it is.
        """
        p = self.params
        mr = maint[self._Rslot]
        mn = maint[new_slot]
        # Raw points of the maintained buckets; the others keep theirs (old first, then new).
        raw = np.concatenate([_columns(self._R, mr), _columns(new, mn)], axis=1)
        raw_slot = np.concatenate([self._Rslot[mr], new_slot[mn]])
        stay_r, stay_n = ~mr, ~mn
        self._R = np.concatenate([_columns(self._R, stay_r), _columns(new, stay_n)], axis=1)
        self._Rslot = np.concatenate([self._Rslot[stay_r], new_slot[stay_n]])
        D, Dkey = self._D, self._Dkey

        # Leaves of the raw points, grouped; a group's stored point (if any) by binary search.
        n_raw = raw.shape[1]
        if n_raw:
            rkey = _leaf_keys(raw, raw_slot, self._inv_leaf, self._origin, p.cmu_compat)
            order = np.argsort(rkey)
            sk = rkey[order]
            first = np.empty(n_raw, dtype=bool)
            first[0] = True
            np.not_equal(sk[1:], sk[:-1], out=first[1:])
            starts = np.flatnonzero(first)
            ukey = sk[starts]
            gid = np.cumsum(first, dtype=np.int64)
            gid -= 1
            del sk, first
            g = len(ukey)
            pos = np.searchsorted(Dkey, ukey)
            if len(Dkey):
                hit = Dkey[np.minimum(pos, len(Dkey) - 1)] == ukey
            else:
                hit = np.zeros(g, dtype=bool)
            hit_group = np.flatnonzero(hit)
            hit_pos = pos[hit_group]
            # Means per leaf: stored point first, then the raw points; sums in index order.
            members = np.concatenate([np.take(D, hit_pos, axis=1), np.take(raw, order, axis=1)], 1)
            member_gid = np.concatenate([hit_group, gid])
            del order, gid
            cnt = np.diff(np.append(starts, n_raw)).astype(np.float64)
            cnt[hit_group] += 1.0
            means = np.empty((4, g))
            for row in range(4):
                means[row] = np.bincount(member_gid, weights=members[row], minlength=g)
            means /= cnt
            del members, member_gid
            if len(hit_group):
                D[:, hit_pos] = means[:, hit_group]
            fresh = np.flatnonzero(~hit)
            new_pts = np.take(means, fresh, axis=1)
            new_key = ukey[fresh]
            new_pos = pos[fresh]
        else:
            new_pts = np.empty((4, 0))
            new_key = np.empty(0, dtype=np.int64)
            new_pos = np.empty(0, dtype=np.int64)

        # Crop band, decay and clearing of the maintained stored points and the new leaves.
        drop = maint[Dkey >> _SLOT_SHIFT]
        drop &= ~self._kept(D, t, v)
        keep_new = self._kept(new_pts, t, v)
        if not keep_new.all():
            new_pts, new_key, new_pos = new_pts[:, keep_new], new_key[keep_new], new_pos[keep_new]
        if drop.any() or len(new_key):
            D, Dkey = _merge_sorted(D, Dkey, ~drop, new_pts, new_key, new_pos)
        self._D, self._Dkey = D, Dkey

    def _kept(self, a: np.ndarray, t: float, v: np.ndarray) -> np.ndarray:
        """Stored points (4, n) that survive the crop band, the decay and a pending clearing."""
        p = self.params
        r = a[0] - v[0]
        r *= r
        dy = a[1] - v[1]
        dy *= dy
        r += dy
        np.sqrt(r, out=r)
        dz = a[2] - v[2]
        keep = dz > p.min_rel_z - p.dis_ratio_z * r
        keep &= dz < p.max_rel_z + p.dis_ratio_z * r
        dt = np.subtract(t, a[3], out=dy)
        keep &= (dt < p.decay_time) | (r < p.no_decay_dis)
        if self._clearing_pending:
            keep &= r >= self._clearing_dis
        return keep

    # ------------------------------------------------------------------- planar analysis
    def _planar(
        self,
        work: np.ndarray,
        v: np.ndarray,
        rot: np.ndarray,
        scan_high: np.ndarray | None,
        origin: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Planar samples, dynamic obstacles, ground, output and no-data points (§5.5-§5.9).

        ``work``: (3, n) gathered points (local frame); ``scan_high``: (3, m) offsets from the
        sensor of the cropped scan's points above the dynamic-obstacle angle (None: no check).
        """
        p = self.params
        PW, ph, ps = self._PW, self._ph, p.planar_voxel_size
        n_cells = PW * PW
        d = work - v[:, None]
        k, ll = cell_index(d[:2], ps, ph)
        inband = (d[2] > p.min_rel_z) & (d[2] < p.max_rel_z)
        ingrid = (k >= 0) & (k < PW) & (ll >= 0) & (ll < PW)
        cell = k * PW + ll

        # §5.5 + §5.7: samples of each cell's 3x3 neighbourhood and the ground elevation.
        pad = PW + 2
        sm = inband & (k >= -1) & (k <= PW) & (ll >= -1) & (ll <= PW)
        zs = work[2, sm]
        pk, pl = k[sm] + 1, ll[sm] + 1
        pidx = pk * pad + pl
        counts = _box3_sum(np.bincount(pidx, minlength=pad * pad).reshape(pad, pad))
        if not p.use_sorting:
            own_min = np.full(pad * pad, np.inf)
            np.minimum.at(own_min, pidx, zs)
            ground = _box3_min(own_min.reshape(pad, pad))
        else:
            ground = self._quantile_ground(zs, pk - 1, pl - 1)
        ground = np.where(counts > 0, ground, -origin[2])  # no samples: ground z = 0 (never used)
        if p.cmu_compat and not p.use_sorting:
            ground = np.where(ground + origin[2] >= _SENTINEL_Z, -origin[2], ground)
        counts_f = counts.reshape(-1)
        ground_f = ground.reshape(-1)

        # §5.6 dynamic-obstacle counters.
        dyn = np.zeros(n_cells)
        if p.clear_dy_obs:
            dyn = self._dyn_counters(d, ingrid, cell, rot, scan_high)

        # §5.8 output.
        om = inband & ingrid
        idx = np.flatnonzero(om)
        c = cell[idx]
        ok = counts_f[c] >= p.min_block_point_num
        if p.clear_dy_obs:
            ok &= dyn[c] < p.min_dy_obs_point_num
        idx, c = idx[ok], c[ok]
        h = work[2, idx] - ground_f[c]
        if p.consider_drop:
            h = np.abs(h)
        ok = (h >= 0) & (h < p.vehicle_height)
        out_xyz = np.take(work, idx[ok], axis=1).T + origin
        out_h = h[ok]

        # §5.9 no-data obstacles.
        if p.no_data_obstacle and self._nd_state == 2:
            edge = no_data_edges(counts < p.min_block_point_num, p.no_data_block_skip_num)
            kk, lc = np.nonzero(edge > p.no_data_block_skip_num)
            if len(kk):
                cx = v[0] + (kk - ph) * ps
                cy = v[1] + (lc - ph) * ps
                off = np.array([[-0.05, -0.05], [-0.05, 0.05], [0.05, -0.05], [0.05, 0.05]])
                nd = np.empty((len(kk), 4, 3))
                nd[:, :, 0] = cx[:, None] + off[:, 0]
                nd[:, :, 1] = cy[:, None] + off[:, 1]
                nd[:, :, 2] = v[2]
                out_xyz = np.concatenate([out_xyz, nd.reshape(-1, 3) + origin])
                out_h = np.concatenate([out_h, np.full(4 * len(kk), p.vehicle_height)])

        self.last_grid = PlanarGrid(
            counts=counts,
            ground=ground + origin[2],
            dyn=dyn.reshape(PW, PW),
            vehicle=v + origin,
            cell_size=ps,
        )
        return out_xyz, out_h

    def _quantile_ground(self, zs: np.ndarray, k: np.ndarray, ll: np.ndarray) -> np.ndarray:
        """Quantile ground per cell from the 3x3-dilated samples (sorting mode)."""
        PW = self._PW
        ground = np.zeros(PW * PW)
        if len(zs) == 0:
            return ground.reshape(PW, PW)
        o = np.argsort(zs, kind="stable")
        zs, k, ll = zs[o], k[o], ll[o]
        tk = (k[:, None] + np.array([-1, -1, -1, 0, 0, 0, 1, 1, 1])).reshape(-1)
        tl = (ll[:, None] + np.array([-1, 0, 1, -1, 0, 1, -1, 0, 1])).reshape(-1)
        ing = (tk >= 0) & (tk < PW) & (tl >= 0) & (tl < PW)
        tcell = (tk[ing] * PW + tl[ing]).astype(np.int16 if PW * PW < 32768 else np.int64)
        zrep = np.repeat(zs, 9)[ing]
        o2 = np.argsort(tcell, kind="stable")  # radix sort; z stays ascending within a cell
        z_sorted = zrep[o2]
        cnt = np.bincount(tcell, minlength=PW * PW)
        starts = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        nz = cnt > 0
        ground[nz] = ground_from_grouped(z_sorted, starts[nz], cnt[nz], self.params)
        return ground.reshape(PW, PW)

    def _dyn_counters(
        self,
        d: np.ndarray,
        ingrid: np.ndarray,
        cell: np.ndarray,
        rot: np.ndarray,
        scan_high: np.ndarray | None,
    ) -> np.ndarray:
        """Dynamic-obstacle counters per planar cell (terrain.md §6, passes A and B).

        ``d``: (3, n) offsets from the sensor (map axes) of the gathered points, ``ingrid`` /
        ``cell`` their planar cell (valid where ``ingrid``); ``scan_high``: offsets of the
        current scan's points above the angle min_dy_obs_angle (pass B).
        The angle tests ``atan2(y, x) > theta`` (x >= 0, |theta| < 90 deg) are evaluated as
        ``y > x * tan(theta)``.
        """
        p = self.params
        PW, ph, ps = self._PW, self._ph, p.planar_voxel_size
        n_cells = PW * PW
        tan_a = self._tan_dy_obs
        tan_lo, tan_hi = self._tan_vfov
        r = np.sqrt(d[0] * d[0] + d[1] * d[1])
        far = r > p.min_dy_obs_dis
        # alpha > min_dy_obs_angle: elevation seen from min_dy_obs_rel_z below the sensor.
        cand = far & (d[2] - p.min_dy_obs_rel_z > r * tan_a)
        cand &= ingrid
        cand = np.flatnonzero(cand)
        # Sensor-frame z and horizontal norm of R^T v (undo yaw, then pitch, then roll).
        dc = d[:, cand]
        zs = rot[0, 2] * dc[0] + rot[1, 2] * dc[1] + rot[2, 2] * dc[2]
        hs = np.sqrt(np.maximum(np.einsum("ij,ij->j", dc, dc) - zs * zs, 0.0))
        inview = ((zs > hs * tan_lo) & (zs < hs * tan_hi)) | (np.abs(zs) < p.abs_dy_obs_rel_z_thre)
        incr = np.zeros(d.shape[1])
        incr[cand] = inview
        incr[~far] = p.min_dy_obs_point_num
        bins = np.where(ingrid, cell, n_cells)  # points outside the grid count nowhere
        dyn = np.bincount(bins, weights=incr, minlength=n_cells + 1)[:n_cells]
        # Pass B: cells in which the current scan sees something above min_dy_obs_rel_z.
        if scan_high is not None and scan_high.shape[1]:
            k, ll = cell_index(scan_high[:2], ps, ph)
            ing = (k >= 0) & (k < PW) & (ll >= 0) & (ll < PW)
            dyn[k[ing] * PW + ll[ing]] = 0.0
        return dyn


def _columns(a: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Columns of ``a`` where ``mask`` is True (``a`` itself when all are)."""
    return a if mask.all() else np.compress(mask, a, axis=1)


def _shift(
    a: np.ndarray, ids: np.ndarray, delta: np.ndarray, w: int, slot_shift: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Move contents by the grid shift ``delta``; drop those that leave the array.

    ``ids``: each column's slot (``slot_shift`` 0) or leaf key (slot in the bits above
    ``slot_shift``). Slots that stay inside all move by the same offset, so sorted ids stay
    sorted.
    """
    if len(ids) == 0:
        return a, ids
    slot = ids >> slot_shift
    si = slot // w - delta[0]
    sj = slot % w - delta[1]
    inside = np.flatnonzero((si >= 0) & (si < w) & (sj >= 0) & (sj < w))
    moved = ids[inside]
    moved -= (int(delta[0]) * w + int(delta[1])) << slot_shift
    return np.take(a, inside, axis=1), moved


def _leaf_keys(
    a: np.ndarray,
    slot: np.ndarray,
    inv_leaf: float,
    origin: np.ndarray | None = None,
    float32: bool = False,
) -> np.ndarray:
    """Leaf key ``slot << 42 | leaf z, y, x (14 bits each)`` of (4, K) local points.

    Leaf index ``floor(map_coord * inv_leaf)`` per axis with map_coord = local + ``origin``
    (world-aligned leaves; in float32 when ``float32``, like PCL), kept modulo 2**14: unique
    within a bucket, whose points span a few metres (the parameters are checked for it).
    Within a slot, keys order leaves by z, y, x as PCL does (up to the modulo wrap).
    """
    f = a[:3] + (0.0 if origin is None else origin[:, None])
    if float32:
        f = (f.astype(np.float32) * np.float32(inv_leaf)).astype(np.float64)
    else:
        f *= inv_leaf
    np.floor(f, out=f)
    leaf = f.astype(np.int64)
    leaf &= _LEAF_MASK
    key = slot << _SLOT_SHIFT
    key |= leaf[2] << (2 * _LEAF_BITS)
    key |= leaf[1] << _LEAF_BITS
    key |= leaf[0]
    return key


def _merge_sorted(
    a: np.ndarray,
    key: np.ndarray,
    keep: np.ndarray,
    b: np.ndarray,
    bkey: np.ndarray,
    pos: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Columns of ``a`` where ``keep``, with columns ``b`` inserted before positions ``pos``.

    ``key``/``bkey`` are the columns' sort keys (``bkey`` ascending, ``pos`` from a
    searchsorted in ``key``), so the result stays sorted.
    """
    kept = np.flatnonzero(keep)
    m, k = len(kept), len(bkey)
    dst_b = np.searchsorted(kept, pos)
    dst_b += np.arange(k)
    is_a = np.ones(m + k, dtype=bool)
    is_a[dst_b] = False
    src = np.empty(m + k, dtype=np.int64)
    src[is_a] = kept
    src[dst_b] = np.arange(len(key), len(key) + k)
    both = np.concatenate([a, b], axis=1) if k else a
    return np.take(both, src, axis=1), np.concatenate([key, bkey])[src]
