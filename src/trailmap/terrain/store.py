"""The stored points of the terrain analysis' bucket array (terrain.md §5.1-§5.4).

Flat (4, M) arrays (x, y, z in the analyser's local frame, m; observation time, s since the
first scan): raw points of buckets not maintained since they arrived, with each point's
bucket slot (i * 21 + j), and down-sampled points sorted by their leaf key (slot, then 5 cm
leaf). Maintenance is incremental: a stored point is its own leaf's mean, so only the leaves
that receive raw points are averaged again (found by binary search in the sorted keys); the
rest are only checked against the crop band, the decay and clearing. A leaf's mean sums its
stored point first, then its raw points in arrival order (as PCL averages the bucket cloud),
so the result does not depend on the sort; the raw points are grouped by one ``np.sort`` of
their keys packed with their index (see :func:`_sort_leaves`), and the stored points of a
bucket are one run of the sorted keys (the gather and the maintenance take runs, not masks).
"""

from __future__ import annotations

import numpy as np

from trailmap.terrain.params import TerrainParams

_LEAF_BITS = 14  # bits per axis of a leaf index in a leaf key (kept modulo 2**14)
_LEAF_MASK = (1 << _LEAF_BITS) - 1
_SLOT_SHIFT = 3 * _LEAF_BITS  # leaf key = slot << 42 | leaf z, y, x


class BucketStore:
    """Raw and down-sampled points of the bucket array (see the module docstring).

    ``R``/``Rslot``: raw points (arrival order) and their slots; ``D``/``Dkey``: down-sampled
    points and their leaf keys (ascending). The per-slot counters and timers, and the grid
    shift, stay with the analyser.
    """

    def __init__(self, params: TerrainParams) -> None:
        self.params = params
        self._W = params.terrain_voxel_width
        hw, g = params.terrain_half_width, params.gather_half_width
        self._inv_leaf = 1.0 / params.scan_voxel_size
        si, sj = np.divmod(np.arange(self._W * self._W), self._W)
        self._central = (np.abs(si - hw) <= g) & (np.abs(sj - hw) <= g)
        # First slot of each row of the central block; slot boundaries in the leaf keys.
        self._central_rows = np.arange(hw - g, hw + g + 1) * self._W + hw - g
        self._central_width = 2 * g + 1
        self._slot_starts = np.arange(self._W * self._W + 1, dtype=np.int64) << _SLOT_SHIFT
        self.clear()

    def clear(self) -> None:
        """Forget every stored point."""
        self.R = np.empty((4, 0))
        self.Rslot = np.empty(0, dtype=np.int64)
        self.D = np.empty((4, 0))
        self.Dkey = np.empty(0, dtype=np.int64)

    def points(self) -> np.ndarray:
        """(4, n) all stored points (raw, then down-sampled)."""
        return np.concatenate([self.R, self.D], axis=1)

    def roll(self, delta: np.ndarray) -> None:
        """Move the contents by the grid shift ``delta`` (buckets); drop what leaves the array."""
        self.R, self.Rslot = _shift(self.R, self.Rslot, delta, self._W)
        self.D, self.Dkey = _shift(self.D, self.Dkey, delta, self._W, _SLOT_SHIFT)

    def gather(self) -> np.ndarray:
        """(3, n) points of the central buckets (§5.4; down-sampled: one run of slots a row)."""
        parts = [np.compress(self._central[self.Rslot], self.R[:3], axis=1)]
        b = self._slot_bounds(self.Dkey)
        lo, hi = b[self._central_rows], b[self._central_rows + self._central_width]
        parts += [self.D[:3, i:j] for i, j in zip(lo.tolist(), hi.tolist(), strict=True)]
        return np.concatenate(parts, axis=1)

    def _slot_bounds(self, key: np.ndarray) -> np.ndarray:
        """(W*W + 1,) start of each slot's run in the sorted leaf keys ``key`` (and the end)."""
        return np.searchsorted(key, self._slot_starts)

    def maintain(
        self,
        scan: np.ndarray,
        scan_slot: np.ndarray,
        t_store: float,
        t: float,
        v: np.ndarray,
        maint: np.ndarray,
        origin: np.ndarray,
        clearing_dis: float | None,
    ) -> None:
        """Insert the scan; down-sample, crop, decay and clear the maintained buckets (§5.3).

        ``scan``: (3, n) cropped points (local frame), ``scan_slot`` their bucket slot (W * W:
        outside the array, dropped), ``t_store`` their observation time as stored; ``t``: the
        scan's time (s), ``v``: the sensor (local frame), ``maint``: (W * W,) the maintained
        slots, ``origin``: the local origin (map, m), ``clearing_dis``: the radius (m) of a
        pending clearing (None: none).

        Down-sampling (PCL ``VoxelGrid`` per bucket) is incremental: the stored points are
        already one per (slot, leaf), so only the leaves that receive raw points are averaged
        (the stored point first, then the raw points in arrival order, each with weight one, as
        PCL averages the bucket cloud); every other stored point is its own leaf's mean and stays
        as it is.
        """
        p = self.params
        # Raw points of the maintained buckets; the others keep theirs (old first, then new).
        # The maintained ones are averaged at once: x, y, z in ``raw`` (old raw points, then
        # the scan's); their times are the old points' and the scan's ``t_store``.
        old_m, old_keep, old_slot_m, old_slot_keep = _split(self.R, self.Rslot, maint)
        ext = np.append(maint, False)  # slot W * W: outside the array
        in_m = ext.take(scan_slot)
        ext[:-1] = ~maint
        in_rest = ext.take(scan_slot)
        n_o = 0 if old_m is None else old_m.shape[1]
        k_m = int(np.count_nonzero(in_m))
        raw = np.empty((3, n_o + k_m))
        if n_o:
            raw[:, :n_o] = old_m[:3]
        if k_m:
            for row in range(3):
                np.compress(in_m, scan[row], out=raw[row, n_o:])
        e1 = np.empty(0, dtype=np.int64)
        raw_slot = _cat(old_slot_m, scan_slot[in_m] if k_m else None, e1)
        k_r = int(np.count_nonzero(in_rest))
        new_keep = None
        if k_r:
            new_keep = np.empty((4, k_r))
            np.compress(in_rest, scan, axis=1, out=new_keep[:3])
            new_keep[3] = t_store
        self.R = _cat(old_keep, new_keep, np.empty((4, 0)))
        self.Rslot = _cat(old_slot_keep, scan_slot[in_rest] if k_r else None, e1)
        del in_m, in_rest
        D, Dkey = self.D, self.Dkey

        # Leaves of the raw points, grouped; a group's stored point (if any) by binary search.
        n_raw = raw.shape[1]
        if n_raw:
            leaf = _leaf_index(raw, self._inv_leaf, origin, p.cmu_compat)
            order, first = _sort_leaves(raw_slot, leaf, self._W * self._W)
            starts = np.flatnonzero(first)
            g = len(starts)
            at = order[starts]
            ukey = _keys_of(raw_slot.take(at), np.take(leaf, at, axis=1))  # ascending
            gid = np.cumsum(first, dtype=np.int64)
            gid -= 1
            group = np.empty(n_raw, dtype=np.int64)
            group[order] = gid  # each raw point's group (in arrival order)
            del order, first, gid, leaf, at
            pos = np.searchsorted(Dkey, ukey)
            if len(Dkey):
                hit = Dkey.take(np.minimum(pos, len(Dkey) - 1)) == ukey
            else:
                hit = np.zeros(g, dtype=bool)
            hit_group = np.flatnonzero(hit)
            hit_pos = pos[hit_group]
            # Means per leaf, summed in the bucket cloud's order: the stored point, then the
            # raw points in arrival order (np.add.at adds in index order).
            cnt = np.diff(np.append(starts, n_raw)).astype(np.float64)
            cnt[hit_group] += 1.0
            means = np.zeros((4, g))
            for row in range(4):
                m = means[row]
                if len(hit_group):
                    m[hit_group] = D[row].take(hit_pos)
                # in index order, after the stored point
                if row < 3:
                    np.add.at(m, group, raw[row])
                else:
                    if n_o:
                        np.add.at(m, group[:n_o], old_m[3])
                    if k_m:
                        np.add.at(m, group[n_o:], t_store)
                m /= cnt
                if row == 3:  # the node's mean time is stored in the float intensity field
                    m[:] = m.astype(np.float32)
                if len(hit_group):
                    D[row, hit_pos] = m.take(hit_group)
            del group
            fresh = np.flatnonzero(~hit)
            new_pts = np.take(means, fresh, axis=1)
            new_key = ukey.take(fresh)
            new_pos = pos.take(fresh)
        else:
            new_pts = np.empty((4, 0))
            new_key = np.empty(0, dtype=np.int64)
            new_pos = np.empty(0, dtype=np.int64)

        # Crop band, decay and clearing of the maintained stored points and the new leaves.
        runs = np.diff(self._slot_bounds(Dkey))
        mslot = np.repeat(maint, runs)  # stored points of the maintained buckets
        n_m = int(np.count_nonzero(mslot))
        if 2 * n_m >= len(Dkey):  # mostly maintained: evaluate all, keep the others
            keep = self._kept(D, t, v, clearing_dis)
            if n_m < len(Dkey):
                keep |= ~mslot
        else:
            keep = np.ones(len(Dkey), dtype=bool)
            if n_m:
                idx = np.flatnonzero(mslot)
                keep[idx] = self._kept(np.take(D, idx, axis=1), t, v, clearing_dis)
        keep_new = self._kept(new_pts, t, v, clearing_dis)
        if not keep_new.all():
            new_pts = np.compress(keep_new, new_pts, axis=1)
            new_key, new_pos = new_key[keep_new], new_pos[keep_new]
        if not keep.all() or len(new_key):
            D, Dkey = _merge_sorted(D, Dkey, keep, new_pts, new_key, new_pos)
        self.D, self.Dkey = D, Dkey

    def _kept(
        self, a: np.ndarray, t: float, v: np.ndarray, clearing_dis: float | None
    ) -> np.ndarray:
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
        if clearing_dis is not None:
            keep &= r >= clearing_dis
        return keep


def _split(
    a: np.ndarray, slot: np.ndarray, maint: np.ndarray
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """Columns of ``a`` (and their ``slot``) in maintained slots and the rest (None: none)."""
    if len(slot) == 0:
        return None, None, None, None
    m = maint.take(slot)
    n_m = int(np.count_nonzero(m))
    if n_m == len(slot):
        return a, None, slot, None
    if n_m == 0:
        return None, a, None, slot
    rest = ~m
    return np.compress(m, a, axis=1), np.compress(rest, a, axis=1), slot[m], slot[rest]


def _cat(a: np.ndarray | None, b: np.ndarray | None, empty: np.ndarray) -> np.ndarray:
    """``a`` and ``b`` joined along their last axis (None: absent; both absent: ``empty``)."""
    if a is None or b is None:
        if a is None and b is None:
            return empty
        return a if b is None else b
    return np.concatenate([a, b], axis=-1)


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
    inside = (si >= 0) & (si < w)
    inside &= sj >= 0
    inside &= sj < w
    moved = ids[inside]
    moved -= (int(delta[0]) * w + int(delta[1])) << slot_shift
    return np.compress(inside, a, axis=1), moved


def _leaf_index(
    a: np.ndarray, inv_leaf: float, origin: np.ndarray | None = None, float32: bool = False
) -> np.ndarray:
    """(3, K) leaf indices of (4, K) local points, relative and modulo 2**14 (int64).

    Leaf index ``floor(map_coord * inv_leaf)`` per axis with map_coord = local + ``origin``
    (world-aligned leaves; in float32 when ``float32``, like PCL), taken relative to the
    origin's leaf minus 2**13 and kept modulo 2**14: unique within a bucket, whose points
    span a few metres (the parameters are checked for it), and without a wrap within
    2**13 leaves (409.6 m at 5 cm) of the origin (the sort of :func:`_sort_leaves` is fastest
    without one; a wrap is handled).
    """
    o = np.zeros(3) if origin is None else origin
    f = a[:3] + o[:, None]
    if float32:
        f = (f.astype(np.float32) * np.float32(inv_leaf)).astype(np.float64)
    else:
        f *= inv_leaf
    np.floor(f, out=f)
    leaf = f.astype(np.int64)
    base = np.floor(o * inv_leaf).astype(np.int64) - (1 << (_LEAF_BITS - 1))
    leaf -= base[:, None]
    leaf &= _LEAF_MASK
    return leaf


def _keys_of(slot: np.ndarray, leaf: np.ndarray) -> np.ndarray:
    """Leaf key ``slot << 42 | leaf z, y, x (14 bits each)`` of slots and (3, K) leaf indices.

    Within a slot, keys order leaves by z, y, x as PCL does (up to the modulo wrap).
    """
    key = slot << _SLOT_SHIFT
    key |= leaf[2] << (2 * _LEAF_BITS)
    key |= leaf[1] << _LEAF_BITS
    key |= leaf[0]
    return key


def _compact_axis(c: np.ndarray) -> tuple[np.ndarray, int]:
    """Order-preserving compaction of one axis of leaf indices (0 .. 2**14 - 1): ``c`` minus
    its minimum, or, where the values straddle the modulo wrap (indices on both sides of a
    multiple of 2**14 * leaf), the two clusters [0, A] and [B, 2**14) moved together.
    Returns the compacted values (int64) and their maximum."""
    lo, hi = int(c.min()), int(c.max())
    half = 1 << (_LEAF_BITS - 1)
    if hi - lo < half:
        return c - lo, hi - lo
    high = c >= half
    a_max = int(np.max(c, where=~high, initial=0))
    b_min = int(np.min(c, where=high, initial=_LEAF_MASK))
    gap = b_min - a_max - 1
    out = c - high * gap if gap > 0 else c.copy()
    return out, int(out.max())


def _sort_leaves(slot: np.ndarray, leaf: np.ndarray, n_slots: int) -> tuple[np.ndarray, np.ndarray]:
    """Stable order of points by leaf key (:func:`_keys_of`) and the group starts in it.

    Returns ``order`` (points sorted by key, ties in index order) and ``first`` (True where a
    new key starts in the sorted sequence). The keys are re-packed for the sort: each leaf
    axis compacted (:func:`_compact_axis`, order-preserving) in as many bits as its span
    needs, then the point index, so that one ``np.sort`` of int64 (much faster than
    ``argsort``) gives both the order and the groups. Where that does not fit 63 bits, a
    stable ``argsort`` of the keys is used.
    """
    n = len(slot)
    comp = [_compact_axis(leaf[ax]) for ax in range(3)]
    bits = [int(m).bit_length() for _, m in comp]
    sbits = max(n_slots - 1, 1).bit_length()
    ibits = max(n - 1, 1).bit_length()
    if sbits + sum(bits) + ibits > 63:
        key = _keys_of(slot, leaf)
        order = np.argsort(key, kind="stable")
        sk = key.take(order)
        first = np.empty(n, dtype=bool)
        first[0] = True
        np.not_equal(sk[1:], sk[:-1], out=first[1:])
        return order, first
    packed = slot.copy()
    for ax in (2, 1, 0):  # z, y, x
        packed <<= bits[ax]
        packed |= comp[ax][0]
    del comp
    packed <<= ibits
    packed |= np.arange(n, dtype=np.int64)
    packed.sort()
    order = packed & ((1 << ibits) - 1)
    packed >>= ibits
    first = np.empty(n, dtype=bool)
    first[0] = True
    np.not_equal(packed[1:], packed[:-1], out=first[1:])
    return order, first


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
    k = len(bkey)
    if k == 0:
        return np.compress(keep, a, axis=1), key[keep]
    # Destination of b's columns: kept columns of a before pos, plus the earlier b columns.
    kept_before = np.cumsum(keep, dtype=np.int64)
    m = int(kept_before[-1]) if len(kept_before) else 0
    dst_b = np.zeros(k, dtype=np.int64) if m == 0 else np.where(
        pos > 0, kept_before.take(np.maximum(pos - 1, 0)), 0)
    dst_b += np.arange(k)
    is_a = np.ones(m + k, dtype=bool)
    is_a[dst_b] = False
    out = np.empty((a.shape[0], m + k), dtype=a.dtype)
    for row in range(a.shape[0]):
        o = out[row]
        o[is_a] = np.compress(keep, a[row])
        o[dst_b] = b[row]
    okey = np.empty(m + k, dtype=key.dtype)
    okey[is_a] = key[keep]
    okey[dst_b] = bkey
    return out, okey
