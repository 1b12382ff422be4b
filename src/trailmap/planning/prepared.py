"""The planning map: validated, voxel-downsampled, measured and indexed (map frame, metres).

:func:`prepare_map` turns map points and traversability into a :class:`PreparedMap` (the points
the search runs on, which of them may be vertices, the obstacle points at full resolution, the
measured spacing and free-space measure, the k-d trees and the edge-check raster)."""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from trailmap.planning.params import PlannerParams
from trailmap.planning.results import EmptyMapError, PlanningError

_ZETA = {2: math.pi, 3: 4.0 * math.pi / 3.0}  # volume of the unit d-ball
_RASTER_MAX_CELLS = 4_000_000  # edge-check raster size cap (coarser cells beyond)
_SPACING_SAMPLE = 20_000  # points used to measure the point spacing
KD_OPTIONS = {"balanced_tree": False, "compact_nodes": False}  # 2x faster builds, same answers

# --------------------------------------------------------------------------------------------
# map preparation


def prep_key(params: PlannerParams) -> dict:
    """The settings a :class:`PreparedMap` depends on (a prepared map serves only these)."""
    return {
        "voxel_size_m": params.voxel_size_m,
        "obstacle_threshold": params.obstacle_threshold,
        "edge_check": params.edge_check,
        "robot_half_width_m": params.robot_half_width_m,
        "clearance_m": params.clearance_m,
        "corridor_below_m": params.corridor_below_m,
        "corridor_above_m": params.corridor_above_m,
        "max_gap_m": params.max_gap_m,
        "rrt_dimension": params.rrt_dimension,
    }


@dataclass(frozen=True, eq=False)
class EdgeRaster:
    """Horizontal raster (map frame) that lets most edge samples skip the k-d trees.

    Cell (row iy, column ix) covers ``origin + h * [ix, ix + 1) x [iy, iy + 1)``. ``clear_lb``
    (ny * nx,) is a lower bound (m) on the horizontal distance from any point of the cell to
    the nearest obstacle point (any height; ``None`` without obstacles); heights in
    ``[cov_lo, cov_hi]`` are certainly within ``max_gap_m / 2`` of a planning point.
    ``near_point`` (ny * nx,) is a planning point in the nearest occupied cell (the one whose
    height ``cov_lo`` / ``cov_hi`` are built on): a sample outside the interval is still
    covered when it lies within ``max_gap_m / 2`` of that point, which settles almost every
    sample without a k-d tree query (``None`` in maps prepared before it existed).
    """

    origin: np.ndarray
    h: float
    shape: tuple[int, int]
    clear_lb: np.ndarray | None
    cov_lo: np.ndarray
    cov_hi: np.ndarray
    near_point: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class PreparedMap:
    """The map the search runs on (map frame, metres), its k-d trees and edge-check raster.

    ``points`` (M, 3), ``traversability`` (M,), ``labels`` (M,) or None: the planning points
    (the voxel copy of the input when ``voxel_size_m`` > 0). ``usable`` (M,) marks points that
    may be vertices: T above the obstacle threshold and, with the segment check, no obstacle
    point within ``clearance_m`` (in the vertical corridor). The obstacle points (T <= threshold)
    are those of the full-resolution input, ``obstacle_xy`` (K, 2) and ``obstacle_z`` (K,).
    ``area_m2``: the area the planning points cover (see :func:`covered_area`); ``spacing_m``:
    their point spacing, ``sqrt(area_m2 / M)`` (the pitch of a grid with as many points);
    ``free_measure``: ``area_m2`` times the usable share (times the usable points' height range
    for d = 3), the RRT* free-space measure.
    ``max_gap_m`` and ``clearance_m`` are the thresholds in force (given or derived).
    ``settings`` records the :class:`PlannerParams` fields the preparation depends on.

    :meth:`to_arrays` / :meth:`from_arrays` turn it into a dict of numpy arrays and back (for a
    content-keyed cache, e.g. ``np.savez``); the k-d trees are rebuilt on loading.
    """

    points: np.ndarray
    traversability: np.ndarray
    labels: np.ndarray | None
    usable: np.ndarray
    obstacle_xy: np.ndarray
    obstacle_z: np.ndarray
    spacing_m: float
    area_m2: float
    free_measure: float
    max_gap_m: float
    clearance_m: float
    settings: dict
    raster: EdgeRaster | None
    prepare_s: float = 0.0
    kd: cKDTree | None = field(default=None, repr=False)
    kd_xy: cKDTree | None = field(default=None, repr=False)
    obstacle_kd: cKDTree | None = field(default=None, repr=False)

    def __post_init__(self) -> None:  # the k-d trees, unless given already built
        if self.kd is None:
            object.__setattr__(self, "kd", cKDTree(self.points, **KD_OPTIONS))
        if self.kd_xy is None:
            object.__setattr__(self, "kd_xy", cKDTree(self.points[:, :2], **KD_OPTIONS))
        if self.obstacle_kd is None and len(self.obstacle_xy):
            object.__setattr__(self, "obstacle_kd", cKDTree(self.obstacle_xy, **KD_OPTIONS))

    def __len__(self) -> int:
        return len(self.points)

    def matches(self, params: PlannerParams) -> bool:
        """Whether this map was prepared with ``params``' preparation settings."""
        return self.settings == prep_key(params)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain numpy arrays (no object arrays: ``np.savez`` / ``np.load`` without pickle)."""
        out = {
            "points": self.points,
            "traversability": self.traversability,
            "usable": self.usable,
            "obstacle_xy": self.obstacle_xy,
            "obstacle_z": self.obstacle_z,
            "scalars": np.array(
                [
                    self.spacing_m,
                    self.area_m2,
                    self.free_measure,
                    self.max_gap_m,
                    self.clearance_m,
                    self.prepare_s,
                ]
            ),
            "settings": np.array(json.dumps(self.settings, sort_keys=True)),
        }
        if self.labels is not None:
            out["labels"] = self.labels
        r = self.raster
        if r is not None:
            out["raster_origin"] = r.origin
            out["raster_h_shape"] = np.array([r.h, r.shape[0], r.shape[1]])
            out["raster_cov_lo"] = r.cov_lo
            out["raster_cov_hi"] = r.cov_hi
            if r.near_point is not None:
                out["raster_near_point"] = r.near_point
            if r.clear_lb is not None:
                out["raster_clear_lb"] = r.clear_lb
        return out

    @classmethod
    def from_arrays(cls, arrays) -> PreparedMap:
        """Inverse of :meth:`to_arrays` (any mapping of the same keys, e.g. an ``NpzFile``)."""
        raster = None
        if "raster_origin" in arrays:
            hs = np.asarray(arrays["raster_h_shape"])
            raster = EdgeRaster(
                origin=np.asarray(arrays["raster_origin"], dtype=np.float64),
                h=float(hs[0]),
                shape=(int(hs[1]), int(hs[2])),
                clear_lb=(
                    np.asarray(arrays["raster_clear_lb"]) if "raster_clear_lb" in arrays else None
                ),
                cov_lo=np.asarray(arrays["raster_cov_lo"]),
                cov_hi=np.asarray(arrays["raster_cov_hi"]),
                near_point=(
                    np.asarray(arrays["raster_near_point"], dtype=np.intp)
                    if "raster_near_point" in arrays
                    else None
                ),
            )
        sc = np.asarray(arrays["scalars"], dtype=np.float64)
        return cls(
            points=np.asarray(arrays["points"], dtype=np.float64),
            traversability=np.asarray(arrays["traversability"], dtype=np.float64),
            labels=np.asarray(arrays["labels"]) if "labels" in arrays else None,
            usable=np.asarray(arrays["usable"], dtype=bool),
            obstacle_xy=np.asarray(arrays["obstacle_xy"], dtype=np.float64),
            obstacle_z=np.asarray(arrays["obstacle_z"], dtype=np.float64),
            spacing_m=float(sc[0]),
            area_m2=float(sc[1]),
            free_measure=float(sc[2]),
            max_gap_m=float(sc[3]),
            clearance_m=float(sc[4]),
            prepare_s=float(sc[5]),
            settings=json.loads(str(np.asarray(arrays["settings"]))),
            raster=raster,
        )




def prepared_map_key(
    points: np.ndarray,
    traversability: np.ndarray,
    params: PlannerParams,
    labels: np.ndarray | None = None,
) -> str:
    """Content key (sha256 hex) of what :func:`prepare_map` would make of these inputs: the
    arrays' bytes and the preparation settings of ``params`` (not seed, step, budget or
    anything else that only the search reads). For caching :meth:`PreparedMap.to_arrays`."""
    h = hashlib.sha256()
    for a in (points, traversability, labels):
        if a is None:
            h.update(b"none")
            continue
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    h.update(json.dumps(prep_key(params), sort_keys=True).encode())
    h.update(b"prepared-map-v2")
    return h.hexdigest()


def voxel_downsample(
    points: np.ndarray,
    traversability: np.ndarray,
    labels: np.ndarray | None,
    voxel_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Voxel grid of edge ``voxel_m``: centroid, minimum T and that point's label per voxel.

    Taking the minimum keeps obstacles (T = 0) from being averaged away into passable voxels.
    """
    keys = np.floor((points - points.min(axis=0)) / voxel_m).astype(np.int64)
    dims = keys.max(axis=0) + 1
    flat = keys[:, 0] + dims[0] * (keys[:, 1] + dims[1] * keys[:, 2])
    order = np.argsort(flat, kind="stable")  # by voxel
    fs = flat[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = fs[1:] != fs[:-1]
    starts = np.flatnonzero(first)
    group = np.cumsum(first) - 1  # voxel of each sorted point
    inverse = np.empty(len(order), dtype=np.intp)
    inverse[order] = group
    m = len(starts)
    counts = np.bincount(inverse, minlength=m)
    centroid = np.stack(
        [np.bincount(inverse, weights=points[:, i], minlength=m) for i in range(3)], axis=1
    )
    centroid /= counts[:, None]
    ts = traversability[order]
    t_min = np.minimum.reduceat(ts, starts).astype(np.float64)
    # the first point (in input order) of each voxel that has the minimum T
    at_min = np.flatnonzero(ts == t_min[group])
    keep = np.ones(len(at_min), dtype=bool)
    keep[1:] = group[at_min[1:]] != group[at_min[:-1]]
    rep = order[at_min[keep]]  # voxels in ascending order
    lab = None if labels is None else labels[rep]
    return centroid, t_min, lab


def _check_inputs(points, traversability, labels) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pts = np.asarray(points, dtype=np.float64)
    t = np.asarray(traversability, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise PlanningError(f"map points must be an (N, 3) array, got shape {pts.shape}")
    if len(pts) == 0:
        raise EmptyMapError("the map has no points: build the map first (trailmap build-map)")
    if t.shape != (len(pts),):
        raise PlanningError(
            f"traversability must have one value per map point ({len(pts)}), got {t.shape}"
        )
    if not np.isfinite(pts).all() or not np.isfinite(t).all():
        raise PlanningError("map points and traversability must be finite (no NaN / inf)")
    if t.min() < -1e-9 or t.max() > 1 + 1e-9:
        raise PlanningError(
            f"traversability must lie in [0, 1], got [{t.min():.3g}, {t.max():.3g}]"
        )
    t = np.clip(t, 0.0, 1.0)
    lab = None
    if labels is not None:
        lab = np.asarray(labels)
        if lab.shape != (len(pts),):
            raise PlanningError(
                f"labels must have one value per map point ({len(pts)}), got {lab.shape}"
            )
    return pts, t, lab


def measure_spacing(xy: np.ndarray, kd_xy: cKDTree | None = None) -> float:
    """Median horizontal nearest-neighbour distance (m) of the points ``xy`` (N, 2).

    Measured on up to 20 000 evenly strided points; coincident points are ignored.
    """
    n = len(xy)
    if n < 2:
        return 1.0
    kd_xy = kd_xy if kd_xy is not None else cKDTree(xy, **KD_OPTIONS)
    sub = xy[np.linspace(0, n - 1, min(n, _SPACING_SAMPLE)).astype(np.intp)]
    d, _ = kd_xy.query(sub, k=min(n, 4))
    d = d[:, 1:]
    d = np.where(d > 1e-9, d, np.inf).min(axis=1)
    d = d[np.isfinite(d)]
    return float(np.median(d)) if len(d) else 1.0


def covered_area(xy: np.ndarray, spacing: float) -> float:
    """Area (m^2) covered by the points ``xy`` (N, 2): occupied cells of edge 2 x ``spacing``.

    Cells twice the spacing wide are almost all occupied inside the mapped area, so the count
    does not depend on the density (a 1 m grid and a 0.25 m grid of the same ground agree to a
    few per cent, the rim of cells at the border).
    """
    c = 2.0 * spacing
    g = np.floor((xy - xy.min(axis=0)) / c).astype(np.int64)
    ny = int(g[:, 1].max()) + 1
    flat = g[:, 0] * ny + g[:, 1]
    cells = (int(g[:, 0].max()) + 1) * ny
    if cells <= 8 * len(flat):  # dense occupancy table, no sort
        occupied = np.count_nonzero(np.bincount(flat, minlength=cells))
    else:
        occupied = len(np.unique(flat))
    return float(occupied * c * c)


def rrt_radius_gamma(free_measure: float, dim: int, rewire_factor: float) -> float:
    """RRT* gamma (m): rewire_factor * (2 (1 + 1/d))^(1/d) * (mu_free / zeta_d)^(1/d)."""
    return rewire_factor * (2.0 * (1.0 + 1.0 / dim) * free_measure / _ZETA[dim]) ** (1.0 / dim)


def derived_max_gap(spacing: float, voxel_size_m: float) -> float:
    """Default ``max_gap_m`` (m) for a map of point spacing ``spacing`` (m)."""
    return max(0.8, 2.0 * voxel_size_m, 2.5 * spacing)


def derived_clearance(spacing: float, half_width: float) -> float:
    """Default clearance (m): the robot's half-width, or 0.75 x the spacing if that is more."""
    return max(half_width, 0.75 * spacing)


def prepare_map(
    points: np.ndarray,
    traversability: np.ndarray,
    params: PlannerParams | None = None,
    labels: np.ndarray | None = None,
) -> PreparedMap:
    """Validate, voxel-downsample, measure and index the map for planning (map frame, metres).

    Measures the point spacing, derives the gap and clearance thresholds not given in
    ``params``, marks the usable points, computes the free-space measure and builds the k-d
    trees and the edge-check raster. Vectorised throughout (numpy, scipy k-d trees and
    distance transforms).
    """
    params = params or PlannerParams()
    t0 = time.perf_counter()
    pts, t, lab = _check_inputs(points, traversability, labels)
    # obstacle points keep their full resolution: edges are checked against the real ones
    full_obstacle = t <= params.obstacle_threshold
    obst_xy = np.ascontiguousarray(pts[full_obstacle, :2])
    obst_z = pts[full_obstacle, 2].copy()
    if params.voxel_size_m > 0:
        pts, t, lab = voxel_downsample(pts, t, lab, params.voxel_size_m)
    usable = t > params.obstacle_threshold
    if not usable.any():
        raise EmptyMapError(
            f"no map point is traversable (all T <= {params.obstacle_threshold}): "
            "check the cost maps and the weight w"
        )
    kd_xy = cKDTree(pts[:, :2], **KD_OPTIONS)
    area = covered_area(pts[:, :2], measure_spacing(pts[:, :2], kd_xy))
    spacing = math.sqrt(area / len(pts))  # the grid pitch of an (irregular) point set
    max_gap = params.max_gap_m or derived_max_gap(spacing, params.voxel_size_m)
    clearance = params.clearance_m or derived_clearance(spacing, params.robot_half_width_m)
    raster = None
    okd = cKDTree(obst_xy, **KD_OPTIONS) if len(obst_xy) else None
    if params.edge_check == "segment":
        raster = _build_raster(pts, obst_xy, max_gap, clearance)
        if okd is not None:
            usable &= ~_near_obstacle(pts, okd, obst_z, raster, clearance, params)
    n_use = int(usable.sum())
    measure = area * n_use / len(pts)
    if params.rrt_dimension == 3:
        zu = pts[usable, 2]
        measure *= max(float(zu.max() - zu.min()), spacing)
    out = PreparedMap(
        points=pts,
        traversability=t,
        labels=lab,
        usable=usable,
        obstacle_xy=obst_xy,
        obstacle_z=obst_z,
        spacing_m=spacing,
        area_m2=area,
        free_measure=float(measure),
        max_gap_m=float(max_gap),
        clearance_m=float(clearance),
        settings=prep_key(params),
        raster=raster,
        kd_xy=kd_xy,
        obstacle_kd=okd,
    )
    object.__setattr__(out, "prepare_s", time.perf_counter() - t0)
    return out


def _build_raster(pts: np.ndarray, obst_xy: np.ndarray, max_gap: float, clearance: float):
    """The :class:`EdgeRaster` of the planning points and obstacle points (distance maps)."""
    gap_radius = 0.5 * max_gap
    allxy = pts[:, :2] if not len(obst_xy) else np.vstack([pts[:, :2], obst_xy])
    lo_xy = allxy.min(axis=0)
    extent = allxy.max(axis=0) - lo_xy
    h = 0.5 * min(gap_radius, clearance)
    h = max(h, math.sqrt(float(extent[0] + 1) * float(extent[1] + 1) / _RASTER_MAX_CELLS))
    nx, ny = (np.floor(extent / h).astype(int) + 1).tolist()
    diag = h * math.sqrt(2.0)

    def cells(xy):
        g = np.floor((xy - lo_xy) / h).astype(np.intp)
        np.clip(g[:, 0], 0, nx - 1, out=g[:, 0])
        np.clip(g[:, 1], 0, ny - 1, out=g[:, 1])
        return g[:, 1] * nx + g[:, 0]

    clear_lb = None
    if len(obst_xy):
        occ = np.ones(ny * nx, dtype=bool)
        occ[cells(obst_xy)] = False
        # cell-centre distance to the nearest obstacle cell; any two points of the two cells
        # are at least that minus one cell diagonal apart
        d = ndimage.distance_transform_edt(occ.reshape(ny, nx)).ravel()
        clear_lb = (d * h - diag).astype(np.float32) - np.float32(1e-4)
    # heights certainly within gap_radius of a planning point: the nearest occupied cell's
    # point is at most (centre distance + one diagonal) away horizontally from the whole cell
    cell_point = np.full(ny * nx, -1, dtype=np.intp)
    cell_point[cells(pts[:, :2])] = np.arange(len(pts))  # one planning point per cell
    empty = cell_point < 0
    d, idx = ndimage.distance_transform_edt(empty.reshape(ny, nx), return_indices=True)
    r_xy = d.ravel() * h + diag
    near_point = cell_point[(idx[0] * nx + idx[1]).ravel()]
    hz = np.sqrt(np.maximum(gap_radius**2 - r_xy**2, 0.0))
    ok = r_xy < gap_radius
    z = pts[near_point, 2]
    cov_lo = np.where(ok, z - hz, np.inf)
    cov_hi = np.where(ok, z + hz, -np.inf)
    return EdgeRaster(lo_xy, float(h), (ny, nx), clear_lb, cov_lo, cov_hi, near_point)


def _near_obstacle(pts, okd: cKDTree, obst_z, raster: EdgeRaster, clearance: float, params):
    """(M,) points with an obstacle point within ``clearance`` horizontally, in the corridor."""
    out = np.zeros(len(pts), dtype=bool)
    g = np.floor((pts[:, :2] - raster.origin) / raster.h).astype(np.intp)
    ny, nx = raster.shape
    np.clip(g[:, 0], 0, nx - 1, out=g[:, 0])
    np.clip(g[:, 1], 0, ny - 1, out=g[:, 1])
    maybe = np.flatnonzero(raster.clear_lb[g[:, 1] * nx + g[:, 0]] < clearance)
    if not len(maybe):
        return out
    zpad = np.append(obst_z, np.nan)
    for kk in (16, 256):
        k = min(kk, okd.n)
        d, j = okd.query(pts[maybe, :2], k=k, distance_upper_bound=clearance)
        d = d.reshape(len(maybe), k)
        found = np.isfinite(d)
        dz = zpad[j.reshape(len(maybe), k)] - pts[maybe, 2:3]
        near = found & (dz >= -params.corridor_below_m) & (dz <= params.corridor_above_m)
        near = near.any(axis=1)
        out[maybe] = near
        # all k found and none in the corridor: more may hide beyond k; ask again with more
        maybe = maybe[~near & found[:, -1]]
        if not len(maybe) or k == okd.n:
            return out
    out[maybe] = True  # > 256 obstacle points within the clearance: counted as near
    return out

