"""An independent model of CMU's ``terrainAnalysis`` node (terrain.md §4-§6), for parity checks.

Written from the specification, not from :mod:`trailmap.terrain`: a 21 x 21 list of per-bucket
arrays in *map* coordinates, the array centre starting at the map origin and rolled by the
node's ``while`` loops, every maintained bucket down-sampled afresh (``np.unique`` of its 5 cm
leaves), ``atan2`` angle tests in degrees, the planar samples dilated by nine shifted
accumulations. Where the node stores float32 values that decide something, so does this model:
observation times (the points' intensity slot) and the buckets' last-maintenance times are
rounded to float32. Positions stay float64 unless ``float32_positions``: then the scan's
points and the pose are rounded to float32 on input, as the node receives them (its float32
arithmetic beyond that is not modelled). Launch-file behaviour with the minimum ground
(``use_sorting`` false); no clearing, no no-data obstacles.

Also here: :func:`agreement`, the fraction of points two terrain clouds share.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from trailmap.terrain.params import TerrainParams

W, HW = 21, 10  # buckets per axis, half-width
PW, PH = 51, 25  # planar cells per axis, half-width


def cxx_index(d: np.ndarray, size: float, half: int) -> np.ndarray:
    """The node's cell index: ``int((d + s/2) / s) + h``, minus one if ``d + s/2 < 0``."""
    a = np.asarray(d, dtype=np.float64) + size / 2
    return np.trunc(a / size).astype(np.int64) + half - (a < 0)


class NodeReference:
    """terrain.md §4-§6 step by step, one scan per :meth:`process` call (offline: every scan
    with its time-matched pose)."""

    def __init__(self, p: TerrainParams | None = None, float32_positions: bool = False) -> None:
        self.p = p or TerrainParams()
        self.float32_positions = float32_positions
        assert not self.p.use_sorting and not self.p.no_data_obstacle
        assert (self.p.terrain_voxel_width, self.p.planar_voxel_width) == (W, PW)
        self.buckets = [[np.empty((0, 4)) for _ in range(W)] for _ in range(W)]
        self.count = np.zeros((W, W), dtype=np.int64)
        self.last = np.zeros((W, W), dtype=np.float32)  # terrainVoxelUpdateTime (float)
        self.sx = self.sy = 0
        self.t0: int | None = None

    def process(self, pts: np.ndarray, pose: np.ndarray, stamp_ns: int) -> np.ndarray:
        """(K, 4) output: map x, y, z (m) and intensity (height above ground, m)."""
        p = self.p
        lo, hi, ratio = p.min_rel_z, p.max_rel_z, p.dis_ratio_z
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        if self.float32_positions:
            pts = pts.astype(np.float32).astype(np.float64)
            pose = np.asarray(pose).astype(np.float32).astype(np.float64)
        vx, vy, vz = (float(c) for c in pose[:3, 3])
        rot = np.asarray(pose[:3, :3], dtype=np.float64)
        self.t0 = stamp_ns if self.t0 is None else self.t0
        t = (stamp_ns - self.t0) * 1e-9
        # §4 crop; the intensity slot takes the time (float32).
        r = np.hypot(pts[:, 0] - vx, pts[:, 1] - vy)
        dz = pts[:, 2] - vz
        keep = (r < 11.0) & (dz > lo - ratio * r) & (dz < hi + ratio * r)
        scan = np.column_stack([pts[keep], np.full(int(keep.sum()), float(np.float32(t)))])
        # §5.1 roll the array (point lists move; counters and timers stay in place).
        b = self.buckets
        while vx - self.sx < -1.0:
            b.insert(0, [np.empty((0, 4)) for _ in range(W)])
            b.pop()
            self.sx -= 1
        while vx - self.sx > 1.0:
            b.pop(0)
            b.append([np.empty((0, 4)) for _ in range(W)])
            self.sx += 1
        while vy - self.sy < -1.0:
            for row in b:
                row.insert(0, np.empty((0, 4)))
                row.pop()
            self.sy -= 1
        while vy - self.sy > 1.0:
            for row in b:
                row.pop(0)
                row.append(np.empty((0, 4)))
            self.sy += 1
        # §5.2 insert, binned relative to the vehicle.
        bi = cxx_index(scan[:, 0] - vx, 1.0, HW)
        bj = cxx_index(scan[:, 1] - vy, 1.0, HW)
        inside = (bi >= 0) & (bi < W) & (bj >= 0) & (bj < W)
        slot = (bi * W + bj)[inside]
        order = np.argsort(slot, kind="stable")  # arrival order within a bucket
        grouped = scan[inside][order]
        slots, first, n_new = np.unique(slot[order], return_index=True, return_counts=True)
        for sl, f, n in zip(slots.tolist(), first.tolist(), n_new.tolist(), strict=True):
            i, j = divmod(sl, W)
            b[i][j] = np.concatenate([b[i][j], grouped[f : f + n]])
            self.count[i, j] += n
        # §5.3 maintenance: down-sample, crop band, decay.
        inv = 1.0 / p.scan_voxel_size
        for i in range(W):
            for j in range(W):
                if self.count[i, j] < p.voxel_point_update_thre and (
                    t - float(self.last[i, j]) < p.voxel_time_update_thre
                ):
                    continue
                q = b[i][j]
                if len(q):
                    leaf = np.floor(q[:, :3] * inv).astype(np.int64)
                    leaf -= leaf.min(axis=0)
                    span = leaf.max(axis=0) + 1
                    key = (leaf[:, 0] * span[1] + leaf[:, 1]) * span[2] + leaf[:, 2]
                    _, grp = np.unique(key, return_inverse=True)
                    grp = grp.reshape(-1)
                    n = np.bincount(grp).astype(np.float64)
                    q = np.column_stack([np.bincount(grp, q[:, c]) / n for c in range(4)])
                    q[:, 3] = q[:, 3].astype(np.float32)  # the intensity field is float
                    rr = np.hypot(q[:, 0] - vx, q[:, 1] - vy)
                    dzq = q[:, 2] - vz
                    ok = (dzq > lo - ratio * rr) & (dzq < hi + ratio * rr)
                    ok &= (t - q[:, 3] < p.decay_time) | (rr < p.no_decay_dis)
                    b[i][j] = q[ok]
                self.count[i, j] = 0
                self.last[i, j] = np.float32(t)
        # §5.4 gather the central 11 x 11 buckets.
        g0, g1 = HW - p.gather_half_width, HW + p.gather_half_width + 1
        work = np.concatenate([b[i][j] for i in range(g0, g1) for j in range(g0, g1)])[:, :3]
        # §5.5 planar samples with the 3 x 3 dilation; §5.7 minimum ground.
        d = work - (vx, vy, vz)
        k = cxx_index(d[:, 0], p.planar_voxel_size, PH)
        ll = cxx_index(d[:, 1], p.planar_voxel_size, PH)
        in_grid = (k >= 0) & (k < PW) & (ll >= 0) & (ll < PW)
        band = (d[:, 2] > lo) & (d[:, 2] < hi)
        n_samples = np.zeros((PW, PW), dtype=np.int64)
        ground = np.full((PW, PW), np.inf)
        for a in (-1, 0, 1):
            for c in (-1, 0, 1):
                ka, lc = k + a, ll + c
                s = band & (ka >= 0) & (ka < PW) & (lc >= 0) & (lc < PW)
                np.add.at(n_samples, (ka[s], lc[s]), 1)
                np.minimum.at(ground, (ka[s], lc[s]), work[s, 2])
        # §6 dynamic obstacles.
        dyn = np.zeros((PW, PW), dtype=np.int64)
        if p.clear_dy_obs:
            rxy = np.hypot(d[:, 0], d[:, 1])
            alpha = np.degrees(np.arctan2(d[:, 2] - p.min_dy_obs_rel_z, rxy))
            vs = d @ rot  # rows: R^T v, the offsets in the sensor frame
            beta = np.degrees(np.arctan2(vs[:, 2], np.hypot(vs[:, 0], vs[:, 1])))
            seen = ((beta > p.min_dy_obs_vfov) & (beta < p.max_dy_obs_vfov)) | (
                np.abs(vs[:, 2]) < p.abs_dy_obs_rel_z_thre
            )
            far = rxy > p.min_dy_obs_dis
            inc = np.where(far, (alpha > p.min_dy_obs_angle) & seen, p.min_dy_obs_point_num)
            np.add.at(dyn, (k[in_grid], ll[in_grid]), inc[in_grid].astype(np.int64))
            ds = scan[:, :3] - (vx, vy, vz)
            ks = cxx_index(ds[:, 0], p.planar_voxel_size, PH)
            ls = cxx_index(ds[:, 1], p.planar_voxel_size, PH)
            rs = np.hypot(ds[:, 0], ds[:, 1])
            a_s = np.degrees(np.arctan2(ds[:, 2] - p.min_dy_obs_rel_z, rs))
            s = (ks >= 0) & (ks < PW) & (ls >= 0) & (ls < PW) & (a_s > p.min_dy_obs_angle)
            dyn[ks[s], ls[s]] = 0
        # §5.8 output.
        kc, lc = np.clip(k, 0, PW - 1), np.clip(ll, 0, PW - 1)
        out = band & in_grid & (n_samples[kc, lc] >= p.min_block_point_num)
        if p.clear_dy_obs:
            out &= dyn[kc, lc] < p.min_dy_obs_point_num
        h = work[:, 2] - ground[kc, lc]
        if p.consider_drop:
            h = np.abs(h)
        out &= (h >= 0) & (h < p.vehicle_height)
        return np.column_stack([work[out], h[out]])


def agreement(a_xyz, a_h, b_xyz, b_h, tol_m: float = 1e-3, tol_h: float = 1e-3) -> float:
    """Fraction of points two terrain clouds share: pairs of mutual nearest neighbours within
    ``tol_m`` (m) whose heights differ by less than ``tol_h`` (m), over the larger cloud."""
    a_xyz, b_xyz = np.asarray(a_xyz, float), np.asarray(b_xyz, float)
    n = max(len(a_xyz), len(b_xyz))
    if n == 0:
        return 1.0
    if min(len(a_xyz), len(b_xyz)) == 0:
        return 0.0
    fast = {"balanced_tree": False, "compact_nodes": False}
    da, ia = cKDTree(b_xyz, **fast).query(a_xyz, distance_upper_bound=tol_m)  # a -> nearest b
    _, ib = cKDTree(a_xyz, **fast).query(b_xyz, distance_upper_bound=tol_m)  # b -> nearest a
    near = np.flatnonzero(da < tol_m)  # (no neighbour within tol_m: index len(b))
    ia = ia[near]
    mutual = ib[ia] == near
    close_h = np.abs(np.asarray(a_h)[near] - np.asarray(b_h)[ia]) < tol_h
    ok = mutual & close_h
    return float(np.count_nonzero(ok)) / n
