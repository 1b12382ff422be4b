"""Rigid-transform and voxel helpers (REP-103: x forward, y left, z up; quaternions as x, y, z,
w; voxels ``floor(p / size)`` of the points' frame, metres)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def transform_from(translation, quaternion_xyzw) -> np.ndarray:
    """4x4 homogeneous transform from a translation (m) and a unit quaternion (x, y, z, w)."""
    t = np.eye(4)
    t[:3, :3] = Rotation.from_quat(np.asarray(quaternion_xyzw, dtype=float)).as_matrix()
    t[:3, 3] = np.asarray(translation, dtype=float)
    return t


def transform_from_rpy(translation, roll: float, pitch: float, yaw: float) -> np.ndarray:
    """4x4 transform from a translation (m) and fixed-axis roll, pitch, yaw (rad, R = Rz Ry Rx)."""
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    t[:3, 3] = np.asarray(translation, dtype=float)
    return t


def quaternion_of(transform: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a 4x4 transform's rotation."""
    return Rotation.from_matrix(np.asarray(transform)[:3, :3]).as_quat()


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def invert(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    inv = np.eye(4)
    r = transform[:3, :3]
    inv[:3, :3] = r.T
    inv[:3, 3] = -r.T @ transform[:3, 3]
    return inv


_BITS = 21
_OFFSET = 1 << (_BITS - 1)  # voxel indices in [-2^20, 2^20): ±104 km at 0.1 m


def column_range(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(each column's minimum, each column's maximum) of ``a`` (N, k), N > 0, one column at
    a time (numpy's ``a.min(axis=0)`` over a few columns is many times slower)."""
    cols = [a[:, k] for k in range(a.shape[1])]
    return np.array([c.min() for c in cols]), np.array([c.max() for c in cols])


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Packed int64 key of the voxel ``floor(p / voxel_size)`` of each (N, 3) point (m)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ijk = np.floor(pts / float(voxel_size)).astype(np.int64)
    if len(ijk) and (ijk.min() < -_OFFSET or ijk.max() >= _OFFSET):
        raise ValueError(
            f"points lie beyond ±{_OFFSET * voxel_size:.0f} m of the map origin; "
            "the map frame is not an odometry frame"
        )
    u = ijk + _OFFSET
    return (u[:, 0] << (2 * _BITS)) | (u[:, 1] << _BITS) | u[:, 2]


def voxel_column_bounds(i: np.ndarray, j_lo: int, j_hi: int) -> tuple[np.ndarray, np.ndarray]:
    """[start, end) of the packed keys (:func:`voxel_keys`) of the voxels with x index ``i``
    (each of an array), y index ``j_lo`` to ``j_hi`` and any z: one run of a sorted key array
    per x index. Indices are clipped to the packed range."""
    i = np.clip(np.asarray(i, np.int64), -_OFFSET, _OFFSET - 1) + _OFFSET
    j_lo = min(max(int(j_lo), -_OFFSET), _OFFSET - 1) + _OFFSET
    j_hi = min(max(int(j_hi), -_OFFSET), _OFFSET - 1) + _OFFSET
    top = i << (2 * _BITS)
    return top | (j_lo << _BITS), top + ((j_hi + 1) << _BITS)  # past j_hi: the next x's start


def voxel_means(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Voxel-grid downsampling: the mean of the points in each occupied voxel, (M, 3)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return pts.copy()
    _, inv, cnt = np.unique(voxel_keys(pts, voxel_size), return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    sums = np.stack([np.bincount(inv, weights=pts[:, i]) for i in range(3)], axis=1)
    return sums / cnt[:, None]


def voxel_means_around(points: np.ndarray, voxel_size: float, centre: np.ndarray,
                       r_min: float, r_max: float) -> np.ndarray:
    """:func:`voxel_means` of the points (N, 3, m) ``r_min`` to ``r_max`` (m) from ``centre``
    (3,), the same values in the same order, in one compiled pass over the points
    (:func:`trailmap.kernels.voxel_sums`) instead of a mask, a copy and a sort: for a whole
    LiDAR scan (the terrain stage's scan sample), where that is 3-4x faster. Compiling costs
    a process about 0.3 s once; small clouds are cheaper with :func:`voxel_means`."""
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    from trailmap.kernels import voxel_sums

    centre = np.asarray(centre, dtype=np.float64).reshape(3)
    keys, sums, cnt, m = voxel_sums(pts, float(voxel_size), _OFFSET, _BITS, centre,
                                    float(r_min) ** 2, float(r_max) ** 2)
    if m < 0:
        voxel_keys(pts, voxel_size)  # raises its error
    order = np.argsort(keys)
    return sums[order] / cnt[order][:, None]


def resample_path(path: np.ndarray, ds: float) -> tuple[np.ndarray, np.ndarray]:
    """Points along the polyline every ``ds`` metres, its vertices kept: (arc (M,), pts (M, 3))."""
    p = np.asarray(path, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError("path must be a non-empty (K, 3) array")
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.r_[True, seg > 1e-9]
    p = p[keep]
    s_v = np.r_[0.0, np.cumsum(seg[seg > 1e-9])]
    if len(p) == 1:
        return np.zeros(1), p.copy()
    s = np.union1d(np.arange(0.0, s_v[-1], ds), s_v)
    pts = np.stack([np.interp(s, s_v, p[:, i]) for i in range(3)], axis=1)
    return s, pts
