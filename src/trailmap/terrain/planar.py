"""The planar step of the terrain analysis (terrain.md §5.5-§5.9), and its small helpers.

On the vehicle-centred grid of ``planar_voxel_width``² cells (``planar_voxel_size`` m, map
axes): the z samples of each cell's 3x3 neighbourhood, the ground elevation (minimum or
quantile), the dynamic-obstacle counters (§6), the output points with their height above the
ground and the optional no-data obstacles. Coordinates are local (map minus the analyser's
origin, m) unless said otherwise; heights and relative z are relative to the sensor origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trailmap.terrain.params import TerrainParams

_SENTINEL_Z = 1000.0  # min-ground search start value of the C++ node (cmu_compat)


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


class PlanarAnalysis:
    """The per-scan planar step (§5.5-§5.9): :meth:`run` on the gathered points of one scan."""

    def __init__(self, params: TerrainParams) -> None:
        p = self.params = params
        self._PW = p.planar_voxel_width
        self._ph = p.planar_half_width
        # Dynamic-obstacle angle tests as slopes (§6): elevation, vertical field of view.
        self.tan_dy_obs = np.tan(np.radians(p.min_dy_obs_angle))
        self._tan_vfov = np.tan(np.radians([p.min_dy_obs_vfov, p.max_dy_obs_vfov]))

    def run(
        self,
        work: np.ndarray,
        v: np.ndarray,
        rot: np.ndarray,
        scan_high: np.ndarray | None,
        origin: np.ndarray,
        no_data: bool,
    ) -> tuple[np.ndarray, np.ndarray, PlanarGrid]:
        """Planar samples, dynamic obstacles, ground, output and no-data points (§5.5-§5.9).

        ``work``: (3, n) gathered points (local frame); ``v``: the sensor (local frame);
        ``rot``: map <- sensor rotation; ``scan_high``: (3, m) offsets from the sensor of the
        cropped scan's points above the dynamic-obstacle angle (None: no check); ``origin``:
        the local origin (map, m); ``no_data``: emit the no-data obstacles (if enabled).
        Returns the output points (map frame, m), their heights above ground (m) and the
        grid's diagnostics.
        """
        p = self.params
        PW, ph, ps = self._PW, self._ph, p.planar_voxel_size
        # Points are indexed on the grid padded by one cell: (k + 1) * pad + l + 1 for
        # -1 <= k, l <= PW (a cell's 3x3 neighbourhood reaches the pad), n_pad for the rest.
        pad = PW + 2
        n_pad = pad * pad
        d = work - v[:, None]
        k = cell_index(d[0], ps, ph)
        ll = cell_index(d[1], ps, ph)
        inpad = (k >= -1) & (k <= PW)
        inpad &= ll >= -1
        inpad &= ll <= PW
        k += 1
        k *= pad
        k += ll
        k += 1
        pidx = np.where(inpad, k, n_pad)
        inband = d[2] > p.min_rel_z
        inband &= d[2] < p.max_rel_z
        del k, inpad
        sample = np.where(inband, pidx, n_pad)

        # §5.5 + §5.7: samples of each cell's 3x3 neighbourhood and the ground elevation.
        counts = _box3_sum(np.bincount(sample, minlength=n_pad + 1)[:n_pad].reshape(pad, pad))
        if not p.use_sorting:
            own_min = np.full(n_pad + 1, np.inf)
            np.minimum.at(own_min, sample, work[2])
            ground = _box3_min(own_min[:n_pad].reshape(pad, pad))
        else:
            sm = sample < n_pad
            pk, pl = np.divmod(sample[sm], pad)
            ground = self._quantile_ground(work[2, sm], pk - 1, pl - 1)
        del sample
        ground = np.where(counts > 0, ground, -origin[2])  # no samples: ground z = 0 (never used)
        if p.cmu_compat and not p.use_sorting:
            ground = np.where(ground + origin[2] >= _SENTINEL_Z, -origin[2], ground)

        # §5.6 dynamic-obstacle counters.
        dyn = np.zeros((PW, PW))
        if p.clear_dy_obs:
            dyn = self._dyn_counters(d, pidx, rot, scan_high)

        # §5.8 output: points in the band, in cells with enough samples and no dynamic obstacle
        # (look-up tables on the padded grid; the pad and the bin n_pad never pass).
        ok_lut = np.zeros(n_pad + 1, dtype=bool)
        ok_cells = counts >= p.min_block_point_num
        if p.clear_dy_obs:
            ok_cells &= dyn < p.min_dy_obs_point_num
        ok_lut[:n_pad].reshape(pad, pad)[1:-1, 1:-1] = ok_cells
        ground_lut = np.zeros(n_pad + 1)
        ground_lut[:n_pad].reshape(pad, pad)[1:-1, 1:-1] = ground
        ok = ok_lut.take(pidx)
        ok &= inband
        idx = np.flatnonzero(ok)
        h = work[2].take(idx)
        h -= ground_lut.take(pidx.take(idx))
        if p.consider_drop:
            np.abs(h, out=h)
        ok = (h >= 0) & (h < p.vehicle_height)
        out_xyz = np.take(work, idx[ok], axis=1).T + origin
        out_h = h[ok]

        # §5.9 no-data obstacles.
        if p.no_data_obstacle and no_data:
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

        grid = PlanarGrid(
            counts=counts,
            ground=ground + origin[2],
            dyn=dyn,
            vehicle=v + origin,
            cell_size=ps,
        )
        return out_xyz, out_h, grid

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
        pidx: np.ndarray,
        rot: np.ndarray,
        scan_high: np.ndarray | None,
    ) -> np.ndarray:
        """(PW, PW) dynamic-obstacle counters per planar cell (terrain.md §6, passes A and B).

        ``d``: (3, n) offsets from the sensor (map axes) of the gathered points, ``pidx`` their
        cell on the padded grid (see :meth:`_planar`; pad cells and the bin beyond count
        nowhere); ``scan_high``: offsets of the current scan's points above the angle
        min_dy_obs_angle (pass B).
        The angle tests ``atan2(y, x) > theta`` (x >= 0, |theta| < 90 deg) are evaluated as
        ``y > x * tan(theta)``.
        """
        p = self.params
        PW, ph, ps = self._PW, self._ph, p.planar_voxel_size
        pad = PW + 2
        tan_a = self.tan_dy_obs
        tan_lo, tan_hi = self._tan_vfov
        r = d[0] * d[0]
        r += d[1] * d[1]
        np.sqrt(r, out=r)
        far = r > p.min_dy_obs_dis
        # alpha > min_dy_obs_angle: elevation seen from min_dy_obs_rel_z below the sensor.
        r *= tan_a
        cand = d[2] - p.min_dy_obs_rel_z > r
        cand &= far
        cand = np.flatnonzero(cand)
        # Sensor-frame z and horizontal norm of R^T v (undo yaw, then pitch, then roll).
        dc = np.take(d, cand, axis=1)
        zs = rot[0, 2] * dc[0] + rot[1, 2] * dc[1] + rot[2, 2] * dc[2]
        hs = np.sqrt(np.maximum(np.einsum("ij,ij->j", dc, dc) - zs * zs, 0.0))
        inview = ((zs > hs * tan_lo) & (zs < hs * tan_hi)) | (np.abs(zs) < p.abs_dy_obs_rel_z_thre)
        incr = np.zeros(d.shape[1])
        incr[cand] = inview
        incr[~far] = p.min_dy_obs_point_num
        dyn = np.bincount(pidx, weights=incr, minlength=pad * pad + 1)[: pad * pad]
        dyn = dyn.reshape(pad, pad)[1:-1, 1:-1].copy()
        # Pass B: cells in which the current scan sees something above min_dy_obs_rel_z.
        if scan_high is not None and scan_high.shape[1]:
            k = cell_index(scan_high[0], ps, ph)
            ll = cell_index(scan_high[1], ps, ph)
            ing = (k >= 0) & (k < PW) & (ll >= 0) & (ll < PW)
            dyn[k[ing], ll[ing]] = 0.0
        return dyn

