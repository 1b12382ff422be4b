"""Semantic point cloud of one RGB-D frame (DESIGN.md §1, steps 2-7), vectorised numpy.

Frames: the depth camera's optical frame (z forward, x right, y down) -> ``base_link``
(REP-103: x forward, y left, z up) via ``T_base_camera`` -> ``map`` via ``T_map_base``.
Units: metres. Label ids as in :mod:`trailmap.classes` (255 = unknown).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
from scipy.spatial import cKDTree

from trailmap.classes import NUM_VOTES, UNKNOWN, VOTE_INDEX, VOTE_LABEL
from trailmap.perception.params import SemanticCloudParams
from trailmap.types import CameraIntrinsics, SemanticCloud

_DENSE_CELLS = 1 << 22  # voxel-key tables up to this size replace np.unique's sort


@lru_cache(maxsize=8)
def _rays(h: int, w: int, fx: float, fy: float, cx: float, cy: float
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-pixel x/z, y/z and |ray|/z of a pinhole camera, flattened row-major (float64)."""
    xr = (np.arange(w, dtype=np.float64) - cx) / fx
    yr = (np.arange(h, dtype=np.float64) - cy) / fy
    xx = np.broadcast_to(xr[None, :], (h, w)).ravel()
    yy = np.broadcast_to(yr[:, None], (h, w)).ravel()
    norm = np.sqrt(xx * xx + yy * yy + 1.0)
    for a in (xx, yy, norm):
        a.setflags(write=False)
    return xx, yy, norm


def scaled_intrinsics(intrinsics: CameraIntrinsics, width: int, height: int
                      ) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of ``intrinsics`` for an image of ``width`` x ``height`` pixels."""
    if intrinsics.width in (0, width) and intrinsics.height in (0, height):
        return intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    sx, sy = width / intrinsics.width, height / intrinsics.height
    return (intrinsics.fx * sx, intrinsics.fy * sy,
            (intrinsics.cx + 0.5) * sx - 0.5, (intrinsics.cy + 0.5) * sy - 0.5)


def depth_in_metres(depth: np.ndarray) -> np.ndarray:
    """Depth image as float metres; integer images (16UC1, OpenNI mode) are millimetres."""
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    if np.issubdtype(depth.dtype, np.integer):
        return depth.astype(np.float32) * np.float32(0.001)
    return depth


def _backproject_cols(depth: np.ndarray, intrinsics: CameraIntrinsics, min_range: float,
                      max_range: float, range_metric: str,
                      up: tuple[np.ndarray, float, float] | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(3, N) optical-frame points (float64, one contiguous row per axis) and pixel indices.

    ``up`` = (a, b, h_max) additionally keeps only points with a . p + b <= h_max (the height
    cut, a . p + b being z in base_link), before the columns are built.
    """
    h, w = depth.shape
    fx, fy, cx, cy = scaled_intrinsics(intrinsics, w, h)
    xr, yr, norm = _rays(h, w, float(fx), float(fy), float(cx), float(cy))
    z = depth.ravel()
    with np.errstate(invalid="ignore"):
        idx = np.flatnonzero(np.isfinite(z) & (z > 0))
    zv = np.take(z, idx).astype(np.float64)
    r = zv * np.take(norm, idx) if range_metric == "euclidean" else zv
    inside = (r >= min_range) & (r <= max_range)
    idx, zv = idx[inside], zv[inside]
    x, y = np.take(xr, idx), np.take(yr, idx)
    if up is not None:
        a, b, hmax = up
        below = zv * (a[0] * x + a[1] * y + a[2]) + b <= hmax
        idx, zv, x, y = idx[below], zv[below], x[below], y[below]
    cols = np.empty((3, len(idx)), dtype=np.float64)
    np.multiply(x, zv, out=cols[0])
    np.multiply(y, zv, out=cols[1])
    cols[2] = zv
    return cols, idx


def backproject(depth: np.ndarray, intrinsics: CameraIntrinsics, min_range: float = 0.0,
                max_range: float = np.inf, range_metric: str = "euclidean"
                ) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole back-projection X = (u - cx) Z / fx, Y = (v - cy) Z / fy of valid pixels.

    Returns (N, 3) float64 points in the camera optical frame and their flat pixel indices
    (v * W + u). Invalid depth (NaN, +-inf, <= 0) is dropped; kept range is
    [min_range, max_range] (inclusive, m), Euclidean from the optical centre or along z.
    """
    cols, idx = _backproject_cols(depth_in_metres(depth), intrinsics, min_range, max_range,
                                  range_metric)
    return cols.T.copy(), idx


def _transform_cols(t: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (3, N) column points (elementwise: faster than a 3xN matmul)."""
    out = np.empty_like(cols)
    for i in range(3):
        row = out[i]
        np.multiply(cols[0], t[i, 0], out=row)
        row += t[i, 1] * cols[1]
        row += t[i, 2] * cols[2]
        row += t[i, 3]
    return out


def _voxel_index(cols: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Voxel id per point of (3, N) columns (0..M-1, in key order) and point count per voxel."""
    cells = [np.floor(cols[i] * (1.0 / voxel_size)).astype(np.int64) for i in range(3)]
    lo = [int(c.min()) for c in cells]
    ext = [int(c.max()) - lo[i] + 1 for i, c in enumerate(cells)]
    key = ((cells[0] - lo[0]) * ext[1] + (cells[1] - lo[1])) * ext[2] + (cells[2] - lo[2])
    ncell = ext[0] * ext[1] * ext[2]
    if ncell <= _DENSE_CELLS:  # bounded frame: O(N + cells) table instead of a sort
        hist = np.bincount(key, minlength=ncell)
        occupied = np.flatnonzero(hist)
        lut = np.empty(ncell, dtype=np.int64)
        lut[occupied] = np.arange(len(occupied))
        return lut[key], hist[occupied]
    _, inv, count = np.unique(key, return_inverse=True, return_counts=True)
    return inv.ravel(), count


def _voxel_cols(cols: np.ndarray, labels: np.ndarray, voxel_size: float,
                confidence: np.ndarray | None):
    inv, count = _voxel_index(cols, voxel_size)
    m = len(count)
    centroids = np.empty((m, 3), dtype=np.float64)
    for i in range(3):
        centroids[:, i] = np.bincount(inv, weights=cols[i], minlength=m) / count
    pair = inv * NUM_VOTES + np.take(VOTE_INDEX, np.asarray(labels, dtype=np.uint8))
    votes = np.bincount(pair, minlength=m * NUM_VOTES).reshape(m, NUM_VOTES)
    win = votes.argmax(axis=1)
    out_labels = VOTE_LABEL[win]
    out_conf = None
    if confidence is not None:
        csum = np.bincount(pair, weights=confidence, minlength=m * NUM_VOTES).reshape(m, NUM_VOTES)
        rows = np.arange(m)
        out_conf = (csum[rows, win] / votes[rows, win]).astype(np.float32)
    return centroids, out_labels, out_conf, count


def voxel_downsample(points: np.ndarray, labels: np.ndarray, voxel_size: float,
                     confidence: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """Voxel grid (edge ``voxel_size`` m, aligned to the frame's origin): centroid per voxel.

    Each voxel gets its majority label (ties -> the lowest class id; unknown loses ties) and the
    mean confidence of its points carrying that label. Returns (centroids (M, 3), labels (M,)
    uint8, confidence (M,) float32 or None, point count (M,)), voxels in key order.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0 or voxel_size <= 0:
        conf = None if confidence is None else np.asarray(confidence, np.float32)
        return points, np.asarray(labels, np.uint8), conf, np.ones(len(points), np.int64)
    return _voxel_cols(np.ascontiguousarray(points.T), labels, voxel_size, confidence)


def statistical_outlier_mask(points: np.ndarray, k: int = 10, alpha: float = 2.0) -> np.ndarray:
    """Two-sided statistical outlier removal: boolean mask of the points to keep.

    d_i = mean distance of point i to its k nearest neighbours (itself excluded); mu, sigma =
    mean and sample standard deviation (ddof=1, as PCL) of d over the cloud; keep i when
    mu - alpha sigma <= d_i <= mu + alpha sigma. Clouds with k or fewer points are kept whole.
    """
    n = len(points)
    if n <= k:
        return np.ones(n, dtype=bool)
    dist, _ = cKDTree(points).query(points, k=k + 1)
    d = dist[:, 1:].mean(axis=1)
    mu, sigma = d.mean(), d.std(ddof=1)
    return (d >= mu - alpha * sigma) & (d <= mu + alpha * sigma)


def build_semantic_cloud(depth: np.ndarray, labels: np.ndarray, confidence: np.ndarray | None,
                         intrinsics: CameraIntrinsics, T_base_camera: np.ndarray,
                         T_map_base: np.ndarray, stamp_ns: int,
                         params: SemanticCloudParams | None = None) -> SemanticCloud:
    """Labelled cloud of one RGB-D frame in the ``map`` frame.

    ``depth``: (h, w) metres in the depth camera's optical frame (NaN/inf/0 invalid; integer
    images are millimetres); ``intrinsics``: that camera's K (scaled if its size differs from
    the depth image's); ``labels``/``confidence``: the segmentation (any size, resized with
    nearest neighbour to the depth size); ``T_base_camera``: 4x4 optical frame -> base_link;
    ``T_map_base``: 4x4 base_link -> map at ``stamp_ns``. Steps: back-project, range cut,
    height cut along the robot's up axis (z_base <= robot_height), label lookup, voxel centroids
    with majority label, two-sided statistical outlier removal. Points are float64 (N, 3).
    """
    p = params or SemanticCloudParams()
    depth = depth_in_metres(depth)
    h, w = depth.shape
    labels = np.asarray(labels)
    if labels.shape[:2] != (h, w):
        labels = cv2.resize(labels.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
    if confidence is not None:
        confidence = np.asarray(confidence, dtype=np.float32)
        if confidence.shape[:2] != (h, w):
            confidence = cv2.resize(confidence, (w, h), interpolation=cv2.INTER_NEAREST)
    t_bc = np.asarray(T_base_camera, dtype=np.float64)
    t_mc = np.asarray(T_map_base, dtype=np.float64) @ t_bc
    # height along the robot's up axis: z in base_link = T_bc[2, :3] . p_cam + T_bc[2, 3]
    up = (t_bc[2, :3], float(t_bc[2, 3]), p.robot_height) if p.height_filter else None
    cols, idx = _backproject_cols(depth, intrinsics, p.min_range, p.max_range, p.range_metric,
                                  up)
    lab = np.take(labels.ravel(), idx).astype(np.uint8, copy=False)
    conf = None if confidence is None else np.take(confidence.ravel(), idx)
    if p.drop_unknown:
        known = lab != UNKNOWN
        cols, lab = cols[:, known], lab[known]
        conf = None if conf is None else conf[known]
    cols = _transform_cols(t_mc, cols)  # optical frame -> map
    if len(lab) and p.voxel_size > 0:
        pts, lab, conf, _ = _voxel_cols(cols, lab, p.voxel_size, conf)
    else:
        pts = np.ascontiguousarray(cols.T)
    if p.sor and len(pts):
        keep = statistical_outlier_mask(pts, p.sor_k, p.sor_alpha)
        pts, lab = pts[keep], lab[keep]
        conf = None if conf is None else conf[keep]
    return SemanticCloud(stamp_ns=int(stamp_ns), frame_id="map", points=pts, labels=lab,
                         confidence=conf)
