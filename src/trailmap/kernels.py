"""Compiled hot loops of the per-scan point-cloud work (numba): the terrain stage's scan sample
(voxel means in a range of the sensor) and de-skewing, and the terrain cache codec's point pool
and height prediction.

Each kernel gives exactly what the numpy code it replaces gave (the same floating-point
operations in the same order; sums accumulated point by point in input order, as
``np.bincount`` accumulates them), in one pass over the points instead of a sort of them, and
without the GIL (the terrain codec runs in a thread beside the camera branch). Compiled code is
cached on disk beside this module (or in numba's user cache where that is read-only), so only
the first run on a machine compiles. Imported on first use (by :mod:`trailmap.geometry`,
:mod:`trailmap.terrain.deskew` and :mod:`trailmap.pipeline.codecs`), so a process that never
runs these loops does not load numba.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_JIT = {"cache": True, "nogil": True}

_EMPTY = -1  # a free slot of a hash table (the keys stored are >= 0)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)  # 2^64 / phi: multiplicative hashing


@numba.njit(**_JIT)
def table_capacity(n):
    """A power of two at least twice ``n`` (and at least 1024): a table that stays at most half
    full with ``n`` keys."""
    cap = 1024
    while cap < 2 * n:
        cap *= 2
    return cap


@numba.njit(**_JIT)
def _slot(key, mask):
    """The home slot of ``key`` in a table of ``mask + 1`` slots: the product's top bits,
    folded (a multiplicative hash)."""
    h = np.uint64(key) * _GOLDEN
    return np.int64(h ^ (h >> np.uint64(32))) & mask


@numba.njit(**_JIT)
def _find_or_add(table, key, next_id):
    """The id of ``key`` in ``table`` ((cap, 2): key, id; key -1 a free slot) and True when
    it was there; else it is stored with id ``next_id``: (``next_id``, False)."""
    mask = table.shape[0] - 1
    s = _slot(key, mask)
    while True:
        k = table[s, 0]
        if k == key:
            return table[s, 1], True
        if k == _EMPTY:
            table[s, 0] = key
            table[s, 1] = next_id
            return next_id, False
        s = (s + 1) & mask


def empty_table(cap: int) -> np.ndarray:
    """A hash table of ``cap`` (a power of two) free slots: (cap, 2) int64, key and id."""
    table = np.empty((cap, 2), np.int64)
    table[:, 0] = _EMPTY
    return table


@numba.njit(**_JIT)
def rehash(table, out):
    """``out`` (an empty table) with the keys and ids of ``table``."""
    for s in range(table.shape[0]):
        if table[s, 0] != _EMPTY:
            _find_or_add(out, table[s, 0], table[s, 1])
    return out


@numba.njit(**_JIT)
def pool_add(table, ordered, size, keys, index, start, prev_keys, prev_index, place, j):
    """Look ``keys[start:]`` up in the pool: each one's pool id into ``index``. A key not yet
    in the pool gets the next id (``size``, then on, in order of first appearance), goes into
    the table and is written to ``ordered`` (the pool's keys by id, room for ``size + n``).
    Stops when the table is 3/4 full. Returns (the pool's new size, the keys done, ``j``).

    A rolling cloud repeats most of the previous one's points in the previous one's order:
    ``prev_keys`` / ``prev_index`` are the previous cloud's keys and ids, ``j`` the place in it
    of the last key matched. A key equal to the previous cloud's next one takes its id without
    a look-up in the table (whose random reads miss the CPU's caches); a key found in the
    table moves ``j`` to its place in the previous cloud, ``place[id]`` (a place that does
    not hold that id there is stale: ``j`` stays). The ids are those of the table alone."""
    limit = (table.shape[0] * 3) // 4
    m = prev_keys.shape[0]
    for i in range(start, keys.shape[0]):
        key = keys[i]
        if j + 1 < m and prev_keys[j + 1] == key:
            j += 1
            index[i] = prev_index[j]
            continue
        if size >= limit:
            return size, i, j
        k, found = _find_or_add(table, key, size)
        if found:
            w = place[k]
            if 0 <= w < m and prev_index[w] == k:
                j = w
        else:
            ordered[size] = key
            size += 1
        index[i] = k
    return size, keys.shape[0], j


@numba.njit(**_JIT)
def unique_inverse(values):
    """The distinct ``values`` (n,) int64 in order of first appearance, and each value's
    index in them (n,): ``np.unique(values, return_inverse=True)`` but for the order, in one
    pass."""
    n = values.shape[0]
    table = np.full((table_capacity(n), 2), _EMPTY, np.int64)
    uniq = np.empty(n, np.int64)
    inverse = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        v = values[i]
        # the table holds keys >= 0: a value's bits moved up one, its sign in the lowest bit
        key = (v << 1) if v >= 0 else ((~v) << 1) | 1
        j, found = _find_or_add(table, key, m)
        if not found:
            uniq[m] = v
            m += 1
        inverse[i] = j
    return uniq[:m], inverse


@numba.njit(**_JIT)
def transform_rows(m, inverse, points):
    """Each point (N, 3) moved by its own rigid transform: row i of the output is R p + t
    with R, t the transform ``inverse[i]`` of ``m`` (12, U: R row-major, then t), each
    coordinate summed as ((R_0 x + R_1 y) + R_2 z) + t."""
    n = points.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        u = inverse[i]
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        for r in range(3):
            out[i, r] = ((m[4 * r, u] * x + m[4 * r + 1, u] * y) + m[4 * r + 2, u] * z) \
                + m[4 * r + 3, u]
    return out


@numba.njit(**_JIT)
def whole_millimetres(values, mm_per_m):
    """``rint(v * mm_per_m) / mm_per_m`` of each of ``values`` (any shape, float64, m) and the
    largest magnitude among them: the values to the nearest whole millimetre, in one pass."""
    flat = values.reshape(-1)
    out = np.empty(flat.shape[0])
    top = 0.0
    for i in range(flat.shape[0]):
        r = np.rint(flat[i] * mm_per_m) / mm_per_m
        out[i] = r
        a = abs(r)
        if a > top or a != a:  # NaN is the largest (as numpy's max gives it)
            top = a
    return out.reshape(values.shape), top


@numba.njit(**_JIT)
def cloud_heights(q, hq, sx, sy, cell_m, mm_per_m):
    """The terrain codec's height prediction of one cloud (``q`` (N, 3) int64 mm, ``hq`` (N,)
    int64 mm, the sensor at (``sx``, ``sy``) m): see ``codecs._cloud_heights``. Returns (lowest
    cell (2,), grid size (2,), ground (cells,) int64 mm, residual (N,) int64)."""
    n = q.shape[0]
    cx = np.empty(n, np.int64)
    cy = np.empty(n, np.int64)
    inner = np.empty(n, np.bool_)
    edge = 1.0 / (cell_m * mm_per_m)  # a millimetre, in cells
    lo = np.zeros(2, np.int64)
    size = np.zeros(2, np.int64)
    if n == 0:
        return lo, size, np.zeros(0, np.int64), np.zeros(0, np.int64)
    lo0 = lo1 = np.iinfo(np.int64).max
    hi0 = hi1 = np.iinfo(np.int64).min
    for i in range(n):
        x = (q[i, 0] / mm_per_m - sx) / cell_m + 0.5
        y = (q[i, 1] / mm_per_m - sy) / cell_m + 0.5
        fx = math.floor(x)
        fy = math.floor(y)
        a, b = np.int64(fx), np.int64(fy)
        cx[i], cy[i] = a, b
        x -= fx
        y -= fy
        inner[i] = (x > edge) and (x < 1.0 - edge) and (y > edge) and (y < 1.0 - edge)
        lo0, hi0 = min(lo0, a), max(hi0, a)
        lo1, hi1 = min(lo1, b), max(hi1, b)
    lo[0], lo[1] = lo0, lo1
    size[0], size[1] = hi0 - lo0 + 1, hi1 - lo1 + 1
    none = np.iinfo(np.int64).min
    top = np.full(size[0] * size[1], none, np.int64)
    top_inner = np.full(size[0] * size[1], none, np.int64)
    cell = np.empty(n, np.int64)
    for i in range(n):
        c = (cx[i] - lo0) * size[1] + (cy[i] - lo1)
        cell[i] = c
        g = q[i, 2] - hq[i]
        if g > top[c]:
            top[c] = g
        if inner[i] and g > top_inner[c]:
            top_inner[c] = g
    ground = np.empty(top.shape[0], np.int64)
    for c in range(top.shape[0]):
        ground[c] = top_inner[c] if top_inner[c] > none else (top[c] if top[c] > none else 0)
    residual = np.empty(n, np.int64)
    for i in range(n):
        residual[i] = hq[i] - abs(q[i, 2] - ground[cell[i]])
    return lo, size, ground, residual


@numba.njit(**_JIT)
def sq_norm(dx: float, dy: float, dz: float) -> float:
    """dx² + dy² + dz², summed as numpy's einsum sums a row of three, (dx² + dz²) + dy², so
    that distances here equal those of numpy code to the last bit."""
    return (dx * dx + dz * dz) + dy * dy


@numba.njit(**_JIT)
def voxel_sums(points, voxel_size, offset, bits, centre, r2_min, r2_max):
    """Per occupied voxel of the points (N, 3, m) whose squared distance from ``centre`` (3,)
    lies in [``r2_min``, ``r2_max``] (:func:`sq_norm`), the voxel ``floor(p / voxel_size)`` as
    ``geometry.voxel_keys`` computes and packs it: (packed keys (M,), coordinate sums (M, 3),
    counts (M,)) in order of first appearance, the sums point by point in input order (as
    ``np.bincount`` sums). M is -1 when a voxel index lies beyond ±``offset``."""
    n = points.shape[0]
    table = np.full((table_capacity(n), 2), _EMPTY, np.int64)
    keys = np.empty(n, np.int64)
    sums = np.zeros((n, 3))
    counts = np.zeros(n, np.int64)
    cx, cy, cz = centre[0], centre[1], centre[2]
    m = 0
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        d2 = sq_norm(x - cx, y - cy, z - cz)
        if not (d2 >= r2_min and d2 <= r2_max):
            continue
        a = np.int64(math.floor(x / voxel_size))
        b = np.int64(math.floor(y / voxel_size))
        c = np.int64(math.floor(z / voxel_size))
        if min(a, b, c) < -offset or max(a, b, c) >= offset:
            return keys[:0], sums[:0], counts[:0], -1
        key = ((a + offset) << (2 * bits)) | ((b + offset) << bits) | (c + offset)
        j, found = _find_or_add(table, key, m)
        if not found:
            keys[m] = key
            m += 1
        sums[j, 0] += x
        sums[j, 1] += y
        sums[j, 2] += z
        counts[j] += 1
    return keys[:m], sums[:m], counts[:m], m
