"""Clean-room numpy reimplementation of CMU's ``terrainAnalysis`` node (terrain.md §1-§8).

:class:`TerrainAnalyzer` is fed one registered scan at a time (points in the ``map`` frame, the
time-matched *sensor* pose map <- sensor, the scan stamp) and returns the terrain cloud: a subset
of its stored, 5 cm down-sampled points with their height above the locally estimated ground
(metres, the ROS node's ``intensity``). Frames: REP-103 (x forward, y left, z up); all grids are
aligned with the map axes; all "relative z" values are relative to the sensor origin.

The stored points live in :class:`~trailmap.terrain.store.BucketStore` (flat arrays of raw
and down-sampled points, incremental maintenance); the 21 x 21 bucket array itself is only the
per-slot counters/timers and the integer grid shift kept here; the per-scan planar step
(samples, ground, dynamic obstacles, output) is :class:`~trailmap.terrain.planar.PlanarAnalysis`.
There are no per-bucket or per-point Python loops.

Decisions on the subtleties of terrain.md §11 (and a few more):

1. Planar cells are vehicle-centred (not world-aligned) and move with every scan: replicated,
   including the C++ index convention ``trunc((d + s/2)/s) + h``, minus one if ``d + s/2 < 0``
   (one lower than ``floor`` when the quotient is exactly a negative integer).
2. Bucket binning vs. the shifted array: replicated exactly. Points are binned relative to the
   exact vehicle position at insertion, buckets are identified by ``slot + shift`` (world bucket
   coordinates), the shift follows the C++ ``while`` loops (evaluated in closed form) and rows
   or columns leaving the 21 x 21 array are dropped. As in the node, the array centre starts
   at the map origin and is rolled to the first pose, whatever that is: which scans roll the
   array, and so the gathered region's edge beyond ~3.5 m, depend on the absolute position
   (the results are invariant to whole-metre translations between starts on the same side
   of the origin, more than one bucket from it per axis).
3. Down-sampling (PCL ``VoxelGrid`` semantics) averages x, y, z *and* the observation time per
   5 cm leaf; it is applied per bucket (the stored point and the raw points of a leaf each
   count once, as when PCL filters the bucket cloud); decay, crop band and clearing are
   evaluated only at bucket maintenance; the insert counters and maintenance timers belong to
   array *slots* and do not move with the shifted contents. Leaf indices are
   ``floor(map coordinate / leaf)`` (world-aligned, as in PCL), computed from the local
   coordinates plus the origin; a mean keeps its leaf's key (PCL would recompute the leaf from
   the mean, which differs only where rounding puts a mean exactly on a leaf border).
4. Precision: positions are float64 around a local origin = the first pose's x, y, z rounded
   to whole metres (UTM-sized coordinates are fine), and the ground is a true minimum. Times
   are stored as the node stores them, in float32: the observation times (also their leaf
   means) and the buckets' last-maintenance times, so that decay and time-triggered
   maintenance fall on the same scans as in the node (with stamps 0.1 s apart, t - t_obs and
   t - last hit the 2 s thresholds exactly, where a float64 time would decide otherwise).
   With ``cmu_compat`` the node's float32 *positions* and its sentinel are reproduced as
   well: points and pose quantised to float32 in map coordinates, float32 leaf indices, the
   1000 m sentinel of the min-ground search (absolute ground z >= 1000 m -> ground 0, nothing
   is output). Intermediate arithmetic stays float64 (not a bit-exact emulation).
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

import numpy as np

from trailmap.geometry import transform_from_rpy
from trailmap.terrain.params import TerrainParams
from trailmap.terrain.planar import PlanarAnalysis, PlanarGrid, cell_index
from trailmap.terrain.store import BucketStore
from trailmap.types import TerrainCloud


def _as_pose(sensor_pose) -> np.ndarray:
    p = np.asarray(sensor_pose, dtype=np.float64)
    if not np.isfinite(p).all():
        raise ValueError("sensor_pose must be finite")
    if p.shape == (4, 4):
        return p
    if p.shape == (6,):
        return transform_from_rpy(p[:3], p[3], p[4], p[5])
    raise ValueError("sensor_pose must be a 4x4 transform or (x, y, z, roll, pitch, yaw)")


class TerrainAnalyzer:
    """Stateful terrain analysis: call :meth:`process` once per scan, in time order.

    The stored points are a :class:`BucketStore` (local frame: map minus :attr:`origin`); the
    analyser keeps the grid shift, the per-slot counters and timers, the time base, the
    clearing and no-data state, and runs :class:`PlanarAnalysis` on the gathered points.
    """

    def __init__(self, params: TerrainParams | None = None, frame_id: str = "map") -> None:
        self.params = params or TerrainParams()
        self.frame_id = frame_id
        p = self.params
        self._W = p.terrain_voxel_width
        self._hw = p.terrain_half_width
        self._store = BucketStore(p)
        self._planar = PlanarAnalysis(p)
        self._clearing_dis = p.clearing_dis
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
        self._store.clear()
        self._insert_count = np.zeros(n, dtype=np.int64)
        self._last_maint = np.zeros(n)
        self._init_stamp: int | None = None
        self._last_stamp: int | None = None
        self._last_pos: np.ndarray | None = None
        self._clearing_pending = False
        self._nd_state = 0
        self._nd_xy = np.zeros(2)

    _STATE_ARRAYS = ("_shift", "_insert_count", "_last_maint", "_nd_xy")
    _STORE_ARRAYS = (("_R", "R"), ("_Rslot", "Rslot"), ("_D", "D"), ("_Dkey", "Dkey"))
    _STATE_OPTIONAL = ("_origin", "_last_pos", "_init_stamp", "_last_stamp")

    def state(self) -> dict[str, np.ndarray]:
        """Everything :meth:`process` carries from one scan to the next, as numpy arrays:
        :meth:`restore` on a fresh analyser with the same params continues bit-identically."""
        out = {k: np.array(getattr(self, k), copy=True) for k in self._STATE_ARRAYS}
        for k, a in self._STORE_ARRAYS:
            out[k] = np.array(getattr(self._store, a), copy=True)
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
        for k, a in self._STORE_ARRAYS:
            setattr(self._store, a, np.array(state[k], copy=True))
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
        s = self._store.points()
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
        # The array starts centred on the map origin and rolls to the first pose (as the node).
        glob = self._rolled(pos[:2], np.zeros(2, dtype=np.int64))
        self._shift = glob - np.round(self._origin[:2] / s).astype(np.int64)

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
        t_store = float(np.float32(t))  # the node stores it in the float intensity field

        # §4 crop. Local coordinates = map - origin (exact for whole-metre origins at map
        # scale); offsets from the sensor d = local - v give r and dz.
        loc = np.subtract(pts.T, origin[:, None], out=np.empty((3, len(pts))))
        d = np.subtract(loc, v[:, None], out=np.empty_like(loc))
        r = d[0] * d[0]
        r += d[1] * d[1]
        np.sqrt(r, out=r)
        kr = p.dis_ratio_z * r
        keep = r < p.crop_radius
        keep &= d[2] > p.min_rel_z - kr
        keep &= d[2] < p.max_rel_z + kr
        del kr
        scan = np.compress(keep, loc, axis=1)
        scan_d = scan - v[:, None]  # = compress(keep, d), bit for bit
        # Pass B of the dynamic-obstacle check (§6) needs only the scan's elevated points.
        scan_high = None
        if p.clear_dy_obs:
            rk = np.compress(keep, r)
            rk *= self._planar.tan_dy_obs
            scan_high = np.compress(scan_d[2] - p.min_dy_obs_rel_z > rk, scan_d, axis=1)
            del rk

        # §5.1 roll the bucket array (contents move, counters/timers stay with the slots).
        W, hw = self._W, self._hw
        new_shift = self._rolled(v[:2], self._shift)
        delta = new_shift - self._shift
        self._shift = new_shift
        if delta.any():
            self._store.roll(delta)

        # §5.2 insert the cropped scan, binned relative to the exact vehicle position.
        vs = p.terrain_voxel_size
        ci = cell_index(scan_d[0], vs, hw)
        cj = cell_index(scan_d[1], vs, hw)
        del scan_d
        ok = (ci >= 0) & (ci < W)
        ok &= cj >= 0
        ok &= cj < W
        del loc, d, r, keep
        scan_slot = ci * W
        scan_slot += cj
        if not ok.all():
            scan_slot[~ok] = W * W  # outside the bucket array: dropped
        self._insert_count += np.bincount(scan_slot, minlength=W * W + 1)[: W * W]

        # §5.3 bucket maintenance.
        maint = (self._insert_count >= p.voxel_point_update_thre) | (
            t - self._last_maint >= p.voxel_time_update_thre
        )
        if self._clearing_pending:
            maint[:] = True
        clearing = self._clearing_dis if self._clearing_pending else None
        self._store.maintain(scan, scan_slot, t_store, t, v, maint, origin, clearing)
        self._insert_count[maint] = 0
        # The node keeps terrainVoxelUpdateTime as float: the timer is rounded to float32 (the
        # elapsed time is then evaluated in float64, as in the C++ expression).
        self._last_maint[maint] = np.float32(t)

        # §5.4 gather the central 11 x 11 buckets; §5.5-§5.9 the planar analysis.
        work = self._store.gather()
        out_xyz, out_h, self.last_grid = self._planar.run(
            work, v, rot, scan_high, origin, self._nd_state == 2
        )
        self._clearing_pending = False
        return TerrainCloud(stamp_ns=stamp_ns, frame_id=self.frame_id, points=out_xyz, height=out_h)
