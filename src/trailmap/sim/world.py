"""The procedural hiking-trail world: terrain, trails, obstacles and its ground truth.

Everything is in the world frame (ENU, metres; the simulated odometry frame starts aligned with
it). :func:`build_world` is deterministic from the :class:`~trailmap.sim.config.WorldConfig`
(including its seed). Geometry is kept as triangle meshes, one per class, for ray casting; the
ground truth is a top-down raster of class and height.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from trailmap.classes import TrailClass
from trailmap.sim.config import HazardConfig, WorldConfig, WorldVariation

TRAIL_SPACING = 0.1  # m between centre-line samples

# Which object kinds can a wheeled robot drive over.
TRAVERSABLE_KINDS = frozenset({"root"})


@dataclass(frozen=True)
class Polyline:
    """A densely sampled 2-D curve: ``xy`` (M, 2), arc length ``s`` (M,), unit tangents."""

    xy: np.ndarray
    s: np.ndarray

    @cached_property
    def tangent(self) -> np.ndarray:
        d = np.gradient(self.xy, axis=0)
        return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)

    @property
    def normal(self) -> np.ndarray:
        """Left normals (tangent rotated +90 deg)."""
        t = self.tangent
        return np.stack([-t[:, 1], t[:, 0]], axis=1)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray | float) -> np.ndarray:
        """Positions at arc lengths ``s`` (clamped), linear interpolation."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        return np.stack([np.interp(s, self.s, self.xy[:, i]) for i in range(2)], axis=-1)

    def heading(self, s: np.ndarray | float) -> np.ndarray:
        t = self.tangent
        tx = np.interp(np.clip(s, 0, self.length), self.s, t[:, 0])
        ty = np.interp(np.clip(s, 0, self.length), self.s, t[:, 1])
        return np.arctan2(ty, tx)


def resample(points: np.ndarray, spacing: float) -> Polyline:
    """Resample a polyline at constant arc-length spacing."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    points = points[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    n = max(int(np.ceil(s[-1] / spacing)) + 1, 2)
    q = np.linspace(0.0, s[-1], n)
    xy = np.stack([np.interp(q, s, points[:, i]) for i in range(2)], axis=1)
    return Polyline(xy=xy, s=q)


def catmull_rom(control: np.ndarray, spacing: float = TRAIL_SPACING) -> Polyline:
    """Centripetal Catmull-Rom spline through ``control`` points (K, 2), resampled."""
    p = np.asarray(control, dtype=float)
    if len(p) == 2:
        return resample(p, spacing)
    ext = np.vstack([2 * p[0] - p[1], p, 2 * p[-1] - p[-2]])
    out = []
    u = np.linspace(0.0, 1.0, 40, endpoint=False)[:, None]
    for i in range(1, len(ext) - 2):
        p0, p1, p2, p3 = ext[i - 1], ext[i], ext[i + 1], ext[i + 2]
        t0 = 0.0
        t1 = t0 + np.linalg.norm(p1 - p0) ** 0.5
        t2 = t1 + np.linalg.norm(p2 - p1) ** 0.5
        t3 = t2 + np.linalg.norm(p3 - p2) ** 0.5
        t = t1 + u * (t2 - t1)
        a1 = (t1 - t) / (t1 - t0) * p0 + (t - t0) / (t1 - t0) * p1
        a2 = (t2 - t) / (t2 - t1) * p1 + (t - t1) / (t2 - t1) * p2
        a3 = (t3 - t) / (t3 - t2) * p2 + (t - t2) / (t3 - t2) * p3
        b1 = (t2 - t) / (t2 - t0) * a1 + (t - t0) / (t2 - t0) * a2
        b2 = (t3 - t) / (t3 - t1) * a2 + (t - t1) / (t3 - t1) * a3
        out.append((t2 - t) / (t2 - t1) * b1 + (t - t1) / (t2 - t1) * b2)
    out.append(p[-1][None])
    return resample(np.vstack(out), spacing)


@dataclass(frozen=True)
class Trail:
    """A trail's centre line with its width (m) and rough-trail flag per sample."""

    name: str
    line: Polyline
    width: np.ndarray
    rough: np.ndarray


@dataclass(frozen=True)
class WorldObject:
    """One object of the ground truth (position of its base on the ground, world frame)."""

    kind: str  # tree, bush, rock, hazard_rock, log, root, bench, sign
    class_id: int
    x: float
    y: float
    z: float
    height: float  # top above the local ground, m
    radius: float  # horizontal extent (bounding radius), m
    traversable: bool
    trail: str | None = None
    s: float | None = None
    axis: tuple[float, float, float] | None = None  # unit axis of cylinders (trunks, roots)

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class HeightField:
    """Terrain height z(x, y) on a regular grid (m); ``z`` is (ny, nx), row = y."""

    x0: float
    y0: float
    resolution: float
    z: np.ndarray

    def height_at(self, x, y) -> np.ndarray:
        """Bilinear terrain height at world positions (clamped to the grid)."""
        fx = np.clip(
            (np.asarray(x, np.float64) - self.x0) / self.resolution, 0, self.z.shape[1] - 1.000001
        )
        fy = np.clip(
            (np.asarray(y, np.float64) - self.y0) / self.resolution, 0, self.z.shape[0] - 1.000001
        )
        ix, iy = fx.astype(np.int64), fy.astype(np.int64)
        ax, ay = fx - ix, fy - iy
        z = self.z
        return (z[iy, ix] * (1 - ax) + z[iy, ix + 1] * ax) * (1 - ay) + (
            z[iy + 1, ix] * (1 - ax) + z[iy + 1, ix + 1] * ax
        ) * ay

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (N, 3) and triangles (M, 3) of the height field."""
        ny, nx = self.z.shape
        xs = self.x0 + np.arange(nx) * self.resolution
        ys = self.y0 + np.arange(ny) * self.resolution
        gx, gy = np.meshgrid(xs, ys)
        verts = np.stack([gx.ravel(), gy.ravel(), self.z.ravel()], axis=1)
        idx = np.arange(nx * ny).reshape(ny, nx)
        a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
        c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
        tris = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
        return verts, tris


def _sample(image: np.ndarray, fx: np.ndarray, fy: np.ndarray, interpolation: int) -> np.ndarray:
    """``image`` at fractional pixel positions (OpenCV remap: SIMD, borders clamped)."""
    n = len(fx)
    width = 1024
    rows = -(-n // width) or 1
    mx = np.zeros(rows * width, np.float32)
    my = np.zeros(rows * width, np.float32)
    mx[:n], my[:n] = fx, fy
    out = cv2.remap(
        image,
        mx.reshape(rows, width),
        my.reshape(rows, width),
        interpolation,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return out.ravel()[:n]


@dataclass(frozen=True)
class GroundTruthRaster:
    """Top-down ground truth on cells of ``resolution`` m; cell (i, j) centre is
    (x0 + (j + 0.5) res, y0 + (i + 0.5) res). ``top_class``/``height`` include objects;
    ``ground_class``/``ground_height`` are the bare terrain."""

    x0: float
    y0: float
    resolution: float
    ground_class: np.ndarray
    top_class: np.ndarray
    ground_height: np.ndarray
    height: np.ndarray
    trail_sdf: np.ndarray  # signed distance to the nearest trail edge (m, < 0 on the trail)
    rough: np.ndarray  # nearest trail sample is rough trail

    def ground_class_at(self, x, y) -> np.ndarray:
        """Bare-ground class at world positions, with sub-cell trail edges (bilinear SDF)."""
        fx = ((np.asarray(x, np.float64) - self.x0) / self.resolution - 0.5).astype(np.float32)
        fy = ((np.asarray(y, np.float64) - self.y0) / self.resolution - 0.5).astype(np.float32)
        sdf = _sample(self.trail_sdf, fx, fy, cv2.INTER_LINEAR)
        rough = _sample(self.rough.view(np.uint8), fx, fy, cv2.INTER_NEAREST)
        out = np.full(sdf.shape, TrailClass.GRASS, np.uint8)
        on_trail = sdf < 0
        out[on_trail] = TrailClass.TRAIL
        out[on_trail & (rough > 0)] = TrailClass.ROUGH_TRAIL
        return out

    def cell(self, x, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row, column and in-bounds mask for world positions."""
        j = np.floor((np.asarray(x) - self.x0) / self.resolution).astype(np.int64)
        i = np.floor((np.asarray(y) - self.y0) / self.resolution).astype(np.int64)
        ok = (i >= 0) & (j >= 0) & (i < self.top_class.shape[0]) & (j < self.top_class.shape[1])
        return (
            np.clip(i, 0, self.top_class.shape[0] - 1),
            np.clip(j, 0, self.top_class.shape[1] - 1),
            ok,
        )


@dataclass
class World:
    """A built world: config, terrain, trails, routes, objects, meshes and ground truth."""

    config: WorldConfig
    heightfield: HeightField
    trails: dict[str, Trail]
    routes: dict[str, Polyline]
    objects: list[WorldObject]
    meshes: dict[int, tuple[np.ndarray, np.ndarray]]  # class id (or -1 terrain) -> (V, T)
    raster: GroundTruthRaster
    textures: np.ndarray  # (C, 256, 256) float32 tileable noise in [0, 1]
    _scene: object = field(default=None, repr=False)
    geometry_class: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __getstate__(self) -> dict:
        """Picklable (for a renderer process): the Open3D scene is rebuilt on first use."""
        state = dict(self.__dict__)
        state["_scene"] = None
        state.pop("texture_levels", None)
        return state

    @cached_property
    def texture_levels(self) -> np.ndarray:
        """Textures quantised to 32 levels (int32), for colour lookup tables."""
        return np.minimum((self.textures * 32).astype(np.int32), 31)

    @property
    def scene(self) -> o3d.t.geometry.RaycastingScene:
        """Open3D ray-casting scene; geometry id -> class via ``geometry_class`` (-1 = terrain)."""
        if self._scene is None:
            self._scene, self.geometry_class = raycasting_scene(self.meshes)
        return self._scene

    def route(self, name: str) -> Polyline:
        try:
            return self.routes[name]
        except KeyError:
            known = ", ".join(sorted(self.routes))
            from trailmap.errors import InputError

            raise InputError(f"unknown route {name!r}; this world has: {known}") from None


# --------------------------------------------------------------------------------------------
# mesh primitives (numpy)


def _o3d_arrays(mesh: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).copy()


def _rotation_to(axis: np.ndarray) -> np.ndarray:
    """Rotation taking +z onto unit vector ``axis``."""
    z = np.array([0.0, 0.0, 1.0])
    a = axis / np.linalg.norm(axis)
    v = np.cross(z, a)
    c = float(z @ a)
    if np.linalg.norm(v) < 1e-9:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * (1 / (1 + c))


def cylinder(p0, p1, radius: float, resolution: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder from point ``p0`` to ``p1``."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    v, t = _o3d_arrays(
        o3d.geometry.TriangleMesh.create_cylinder(radius, np.linalg.norm(axis), resolution, 1)
    )
    v = v @ _rotation_to(axis).T + (p0 + p1) / 2
    return v, t


def ellipsoid(
    center, radii, rng: np.random.Generator, bumpiness: float = 0.0, subdivisions: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """A (bumpy) ellipsoid around ``center`` with semi-axes ``radii``."""
    v, t = _o3d_arrays(o3d.geometry.TriangleMesh.create_icosahedron(1.0))
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(t))
    mesh = mesh.subdivide_loop(subdivisions)
    v, t = _o3d_arrays(mesh)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    if bumpiness:
        v *= 1 + bumpiness * rng.uniform(-1, 1, (len(v), 1))
    return v * np.asarray(radii) + np.asarray(center), t


def box(center, size, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box of ``size`` (x, y, z) rotated by ``yaw`` about z."""
    v, t = _o3d_arrays(o3d.geometry.TriangleMesh.create_box(*size))
    v = v - np.asarray(size) / 2
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return v @ rot.T + np.asarray(center), t


def merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate meshes."""
    if not parts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    verts, tris, offset = [], [], 0
    for v, t in parts:
        verts.append(v)
        tris.append(t + offset)
        offset += len(v)
    return np.concatenate(verts), np.concatenate(tris)


# --------------------------------------------------------------------------------------------
# building


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> np.ndarray:
    """Smooth value noise in [0, 1] of ``shape`` from a ``cells``-sized random lattice."""
    lattice = rng.random((cells + 1, cells + 1)).astype(np.float32)
    return cv2.resize(lattice, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC).clip(0, 1)


def tileable_textures(rng: np.random.Generator, count: int = 6, size: int = 256) -> np.ndarray:
    """Fractal noise tiles in [0, 1] that wrap around (sum of periodic octaves)."""
    out = np.zeros((count, size, size), np.float32)
    for c in range(count):
        acc = np.zeros((size, size), np.float32)
        amp, total = 1.0, 0.0
        for octave in (4, 8, 16, 32, 64):
            lattice = rng.random((octave, octave)).astype(np.float32)
            tiled = np.tile(lattice, (3, 3))
            up = cv2.resize(tiled, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
            acc += amp * up[size : 2 * size, size : 2 * size]
            total += amp
            amp *= 0.6
        acc /= total
        acc = (acc - acc.min()) / max(float(acc.max() - acc.min()), 1e-6)
        out[c] = acc
    return out


def _heightfield(cfg: WorldConfig, rng: np.random.Generator) -> HeightField:
    xmin, xmax, ymin, ymax = cfg.bounds
    res = cfg.terrain.resolution
    xs = np.arange(xmin, xmax + res / 2, res)
    ys = np.arange(ymin, ymax + res / 2, res)
    gx, gy = np.meshgrid(xs, ys)
    z = np.zeros_like(gx)
    hills = list(cfg.terrain.hills)
    t = cfg.terrain
    for _ in range(t.random_hills):
        hills.append(
            dict(
                x=rng.uniform(xmin, xmax),
                y=rng.uniform(ymin, ymax),
                height=rng.uniform(*t.random_hill_height) * rng.choice([-1, 1]),
                sigma=rng.uniform(*t.random_hill_sigma),
            )
        )
    for h in hills:
        h = h if isinstance(h, dict) else h.model_dump()
        z += h["height"] * np.exp(
            -((gx - h["x"]) ** 2 + (gy - h["y"]) ** 2) / (2 * h["sigma"] ** 2)
        )
    gyd, gxd = np.gradient(z, res)
    max_grad = float(np.hypot(gxd, gyd).max())
    limit = np.tan(np.radians(t.max_slope_deg)) * 0.97
    if max_grad > limit:
        z *= limit / max_grad
    return HeightField(x0=float(xs[0]), y0=float(ys[0]), resolution=res, z=z)


def _trails(cfg: WorldConfig, rng: np.random.Generator) -> dict[str, Trail]:
    trails = {}
    for tc in cfg.trails:
        line = catmull_rom(np.asarray(tc.points, dtype=float))
        lo, hi = tc.width
        wiggle = np.interp(line.s, np.linspace(0, line.length, 12), rng.random(12))
        width = lo + (hi - lo) * wiggle
        rough = np.zeros(len(line.s), bool)
        for a, b in tc.rough:
            rough |= (line.s >= a) & (line.s <= b)
        trails[tc.name] = Trail(tc.name, line, width, rough)
    return trails


def _routes(cfg: WorldConfig, trails: dict[str, Trail]) -> dict[str, Polyline]:
    routes = {}
    for name, names in cfg.routes.items():
        pts = [trails[n].line.xy for n in names]
        routes[name] = resample(np.vstack(pts), TRAIL_SPACING)
    return routes


class _TrailIndex:
    """Nearest trail sample for any position: distance, width, rough flag, trail, arc length."""

    def __init__(self, trails: dict[str, Trail]) -> None:
        self.xy = np.vstack([t.line.xy for t in trails.values()])
        self.width = np.concatenate([t.width for t in trails.values()])
        self.rough = np.concatenate([t.rough for t in trails.values()])
        self.tree = cKDTree(self.xy)

    def query(self, xy: np.ndarray):
        """Nearest samples of ``xy`` ((n, 2), m), in chunks on a thread per CPU. The threads
        are an executor's, not ``query(workers=-1)``'s: a Ctrl-C waits for the running chunks
        (a fraction of a second) instead of leaving threads on a tree that the interpreter's
        shutdown frees under them (a segmentation fault)."""
        from concurrent.futures import ThreadPoolExecutor

        xy = np.asarray(xy, dtype=np.float64)
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
        n = max(1, min(cpus, len(xy) // 50_000))
        if n == 1:
            d, i = self.tree.query(xy)
        else:
            with ThreadPoolExecutor(n, thread_name_prefix="trailmap-trail-index") as pool:
                parts = list(pool.map(self.tree.query, np.array_split(xy, n)))
            d = np.concatenate([p[0] for p in parts])
            i = np.concatenate([p[1] for p in parts])
        return d, self.width[i], self.rough[i]


def _carve_trails(
    hf: HeightField, index: _TrailIndex, cfg: WorldConfig, rng: np.random.Generator
) -> HeightField:
    ny, nx = hf.z.shape
    gx, gy = np.meshgrid(
        hf.x0 + np.arange(nx) * hf.resolution, hf.y0 + np.arange(ny) * hf.resolution
    )
    d, w, rough = index.query(np.stack([gx.ravel(), gy.ravel()], 1))
    d, w, rough = d.reshape(ny, nx), w.reshape(ny, nx), rough.reshape(ny, nx)
    t = cfg.terrain
    ramp = np.clip((w / 2 + 0.2 - d) / 0.3, 0.0, 1.0)
    inside = d < w / 2
    z = hf.z - t.trail_depression * (0.5 - 0.5 * np.cos(np.pi * ramp))
    z = z + np.where(inside, 0.0, rng.normal(0.0, t.grass_roughness, z.shape))
    z = z + np.where(inside & rough, rng.uniform(-1, 1, z.shape) * t.rough_trail_roughness, 0.0)
    return HeightField(hf.x0, hf.y0, hf.resolution, z)


def _hazard_pose(trail: Trail, h: HazardConfig) -> tuple[np.ndarray, float]:
    p = trail.line.at(h.s)
    return p, float(trail.line.heading(h.s))


def _place_objects(
    cfg: WorldConfig,
    hf: HeightField,
    trails: dict[str, Trail],
    index: _TrailIndex,
    rng: np.random.Generator,
):
    objects: list[WorldObject] = []
    parts: dict[int, list] = {int(c): [] for c in TrailClass if c != TrailClass.UNKNOWN}
    clear = [(c.x, c.y, c.radius) for c in cfg.clearings]

    def ground(x, y) -> float:
        return float(hf.height_at(x, y))

    # hazards on trails: impassable rocks and fallen trunks
    for h in cfg.hazards:
        trail = trails[h.trail]
        (x, y), heading = _hazard_pose(trail, h)
        g = ground(x, y)
        if h.kind == "rock":
            r = h.size * 0.75
            parts[TrailClass.ROCK].append(
                ellipsoid((x, y, g + h.size * 0.35), (r, r * 0.85, h.size * 0.65), rng, 0.12)
            )
            objects.append(
                WorldObject("hazard_rock", TrailClass.ROCK, x, y, g, h.size, r, False, h.trail, h.s)
            )
            clear.append((x, y, 3.5))
        else:
            length = 5.0
            radius = h.size / 2
            ang = heading + np.pi / 2 + rng.uniform(-0.25, 0.25)
            d = np.array([np.cos(ang), np.sin(ang)]) * length / 2
            z0 = ground(x - d[0], y - d[1]) + radius * 0.85
            z1 = ground(x + d[0], y + d[1]) + radius * 0.85
            parts[TrailClass.TREE_TRUNK].append(
                cylinder((x - d[0], y - d[1], z0), (x + d[0], y + d[1], z1), radius, 14)
            )
            objects.append(
                WorldObject(
                    "log",
                    TrailClass.TREE_TRUNK,
                    x,
                    y,
                    g,
                    radius * 1.85,
                    length / 2,
                    False,
                    h.trail,
                    h.s,
                )
            )
            clear.append((x, y, length / 2 + 3.0))

    # structures beside trails
    for sc in cfg.structures:
        trail = trails[sc.trail]
        p = trail.line.at(sc.s)
        heading = float(trail.line.heading(sc.s))
        n = np.array([-np.sin(heading), np.cos(heading)])
        x, y = p + n * sc.offset
        g = ground(x, y)
        if sc.kind == "bench":
            seat = box((x, y, g + 0.45), (1.6, 0.45, 0.06), heading)
            back = box((x - n[0] * 0.22, y - n[1] * 0.22, g + 0.75), (1.6, 0.05, 0.35), heading)
            legs = []
            for a in (-0.7, 0.7):
                for b in (-0.18, 0.18):
                    lx = x + np.cos(heading) * a - np.sin(heading) * b
                    ly = y + np.sin(heading) * a + np.cos(heading) * b
                    legs.append(box((lx, ly, g + 0.21), (0.08, 0.08, 0.5), heading))
            parts[TrailClass.STRUCTURE].append(merge([seat, back, *legs]))
            objects.append(
                WorldObject(
                    "bench", TrailClass.STRUCTURE, x, y, g, 0.93, 0.85, False, sc.trail, sc.s
                )
            )
        else:
            post = box((x, y, g + 0.9), (0.1, 0.1, 1.8), heading)
            board = box((x, y, g + 1.6), (0.7, 0.05, 0.45), heading)
            parts[TrailClass.STRUCTURE].append(merge([post, board]))
            objects.append(
                WorldObject(
                    "sign", TrailClass.STRUCTURE, x, y, g, 1.83, 0.36, False, sc.trail, sc.s
                )
            )
        clear.append((x, y, 1.5))

    # roots crossing trails (traversable bumps)
    for trail in trails.values():
        count = rng.poisson(cfg.density.roots_per_10m * trail.line.length / 10)
        for s in np.sort(rng.uniform(3.0, trail.line.length - 1.0, count)):
            p = trail.line.at(s)
            w = float(np.interp(s, trail.line.s, trail.width))
            ang = float(trail.line.heading(s)) + np.pi / 2 + rng.uniform(-0.5, 0.5)
            d = np.array([np.cos(ang), np.sin(ang)]) * (w / 2 + 0.35)
            r = rng.uniform(0.035, 0.06)
            a, b = p - d, p + d
            parts[TrailClass.ROOT].append(
                cylinder((*a, ground(*a) - r * 0.3), (*b, ground(*b) - r * 0.3), r, 8)
            )
            objects.append(
                WorldObject(
                    "root",
                    TrailClass.ROOT,
                    float(p[0]),
                    float(p[1]),
                    ground(*p),
                    r * 0.7,
                    w / 2 + 0.35,
                    True,
                    trail.name,
                    float(s),
                )
            )

    # surroundings: trees, bushes, rocks, off the trails and out of clearings
    xmin, xmax, ymin, ymax = cfg.bounds
    area = (xmax - xmin) * (ymax - ymin)
    placed = np.zeros((0, 3))  # x, y, radius

    def candidates(density: float, keepout: float, spacing: float):
        nonlocal placed
        n = rng.poisson(density * area / 100)
        xy = rng.uniform([xmin + 1, ymin + 1], [xmax - 1, ymax - 1], (n * 2, 2))
        d, _, _ = index.query(xy)
        ok = d > keepout
        for cx, cy, cr in clear:
            ok &= np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) > cr
        out = []
        for x, y in xy[ok]:
            if len(out) >= n:
                break
            if len(placed) and np.any(
                np.hypot(placed[:, 0] - x, placed[:, 1] - y) < placed[:, 2] + spacing
            ):
                continue
            out.append((x, y))
            placed = np.vstack([placed, [x, y, spacing]])
        return out

    dens = cfg.density
    for x, y in candidates(dens.trees_per_100m2, 2.4, 1.2):
        r = rng.uniform(0.12, 0.38)
        height = rng.uniform(6.0, 14.0)
        g = ground(x, y)
        lean = np.radians(rng.uniform(5, 14)) if rng.random() < dens.leaning_tree_fraction else 0.0
        az = rng.uniform(0, 2 * np.pi)
        top = np.array(
            [
                x + np.sin(lean) * np.cos(az) * height,
                y + np.sin(lean) * np.sin(az) * height,
                g + np.cos(lean) * height,
            ]
        )
        parts[TrailClass.TREE_TRUNK].append(cylinder((x, y, g - 0.3), top, r, 12))
        axis = (top - [x, y, g]) / np.linalg.norm(top - [x, y, g])
        objects.append(
            WorldObject(
                "tree",
                TrailClass.TREE_TRUNK,
                x,
                y,
                g,
                float(top[2] - g),
                r,
                False,
                axis=tuple(float(v) for v in axis),
            )
        )
    for x, y in candidates(dens.bushes_per_100m2, 1.6, 0.8):
        h = rng.uniform(0.4, 1.5)
        rx, ry = rng.uniform(0.35, 0.9, 2)
        g = ground(x, y)
        parts[TrailClass.VEGETATION].append(
            ellipsoid((x, y, g + h * 0.45), (rx, ry, h * 0.55), rng, 0.18, 1)
        )
        objects.append(WorldObject("bush", TrailClass.VEGETATION, x, y, g, h, max(rx, ry), False))
    for x, y in candidates(dens.rocks_per_100m2, 1.8, 0.8):
        h = rng.uniform(0.2, 0.8)
        r = h * rng.uniform(0.8, 1.4)
        g = ground(x, y)
        parts[TrailClass.ROCK].append(
            ellipsoid((x, y, g + h * 0.3), (r, r * 0.8, h * 0.7), rng, 0.15)
        )
        objects.append(WorldObject("rock", TrailClass.ROCK, x, y, g, h, r, False))
    meshes = {cid: merge(p) for cid, p in parts.items() if p}
    return objects, meshes


def _raster(
    cfg: WorldConfig,
    hf: HeightField,
    index: _TrailIndex,
    meshes: dict[int, tuple[np.ndarray, np.ndarray]],
    rng: np.random.Generator,
):
    xmin, xmax, ymin, ymax = cfg.bounds
    res = cfg.raster_resolution
    nx, ny = int(round((xmax - xmin) / res)), int(round((ymax - ymin) / res))
    cx = xmin + (np.arange(nx) + 0.5) * res
    cy = ymin + (np.arange(ny) + 0.5) * res
    gx, gy = np.meshgrid(cx, cy)
    d, w, rough = index.query(np.stack([gx.ravel(), gy.ravel()], 1))
    wobble = (smooth_noise(rng, (ny, nx), max(4, int((xmax - xmin) / 2))) - 0.5).ravel() * 0.16
    sdf = (d - w / 2 - wobble).astype(np.float32)
    on_trail = sdf < 0
    ground_class = np.full(nx * ny, TrailClass.GRASS, np.uint8)
    ground_class[on_trail] = TrailClass.TRAIL
    ground_class[on_trail & rough] = TrailClass.ROUGH_TRAIL
    ground_class = ground_class.reshape(ny, nx)
    ground_height = hf.height_at(gx, gy).astype(np.float32)

    scene, classes = raycasting_scene(meshes)
    top = 200.0
    rays = np.zeros((nx * ny, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = gx.ravel(), gy.ravel(), top, -1.0
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = hit["t_hit"].numpy()
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    gid[~np.isfinite(t_hit)] = len(classes) - 1
    obj_z = (top - t_hit).reshape(ny, nx)
    obj_class = classes[np.minimum(gid, len(classes) - 1)].reshape(ny, nx)
    above = np.isfinite(obj_z) & (obj_z > ground_height + 0.005)
    top_class = np.where(above, obj_class, ground_class).astype(np.uint8)
    height = np.where(above, obj_z, ground_height).astype(np.float32)
    return GroundTruthRaster(
        xmin,
        ymin,
        res,
        ground_class,
        top_class,
        ground_height,
        height,
        sdf.reshape(ny, nx),
        rough.reshape(ny, nx),
    )


def raycasting_scene(meshes: dict[int, tuple[np.ndarray, np.ndarray]]):
    """An Open3D scene of ``meshes`` and the class of each geometry id (last entry: a miss)."""
    scene = o3d.t.geometry.RaycastingScene()
    classes = []
    for cid, (v, t) in meshes.items():
        scene.add_triangles(
            o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(t.astype(np.uint32))
        )
        classes.append(cid)
    return scene, np.array([*classes, 255], dtype=np.int64)


def build_world(cfg: WorldConfig) -> World:
    """Build the world of ``cfg`` (deterministic from ``cfg.seed``)."""
    seeds = np.random.SeedSequence(cfg.seed).spawn(6)
    rng_terrain, rng_trails, rng_carve, rng_objects, rng_raster, rng_tex = (
        np.random.default_rng(s) for s in seeds
    )
    hf = _heightfield(cfg, rng_terrain)
    trails = _trails(cfg, rng_trails)
    index = _TrailIndex(trails)
    hf = _carve_trails(hf, index, cfg, rng_carve)
    objects, meshes = _place_objects(cfg, hf, trails, index, rng_objects)
    raster = _raster(cfg, hf, index, meshes, rng_raster)
    all_meshes = {-1: hf.mesh(), **meshes}
    return World(
        config=cfg,
        heightfield=hf,
        trails=trails,
        routes=_routes(cfg, trails),
        objects=objects,
        meshes=all_meshes,
        raster=raster,
        textures=tileable_textures(rng_tex),
    )


def _uniform(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(*lo_hi))


def _count(rng: np.random.Generator, lo_hi: tuple[int, int]) -> int:
    return int(rng.integers(lo_hi[0], lo_hi[1] + 1))


def generate_world(
    base: WorldConfig, world_seed: int, variation: WorldVariation | None = None
) -> WorldConfig:
    """A new park drawn from ``world_seed`` (>= 0) within the ranges of ``variation``.

    It keeps ``base``'s trail network and routes (same trail names, each trail still starting
    where the trail before it on a route ends, so every route of ``base`` exists), bounds and
    resolutions, and draws everything else: a quarter-turn / mirror of the whole park, moved
    interior control points and extra bends, trail widths, rough stretches, hazards and
    structures along the trails, hill heights and the number of seeded hills, object densities,
    the world seed of the procedural details (placement of trees, bushes, rocks and roots,
    terrain noise, textures) and the camera's appearance (sun azimuth uniform on the circle).
    Deterministic: the same ``base``, seed and ranges give the same config.
    """
    v = variation or WorldVariation()
    rng = np.random.default_rng(np.random.SeedSequence(world_seed))
    xmin, xmax, ymin, ymax = base.bounds
    centre = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
    square = np.isclose(xmax - xmin, ymax - ymin)
    quarter = int(rng.integers(4)) if square else 2 * int(rng.integers(2))
    mirror = bool(rng.integers(2))
    if not v.symmetry:
        quarter, mirror = 0, False
    c, s = np.round(np.cos(quarter * np.pi / 2)), np.round(np.sin(quarter * np.pi / 2))
    rot = np.array([[c, -s], [s, c]])
    margin = 3.0
    lo_xy = np.array([xmin + margin, ymin + margin])
    hi_xy = np.array([xmax - margin, ymax - margin])

    def place(p) -> np.ndarray:
        q = np.asarray(p, dtype=float) - centre
        if mirror:
            q = q * [1.0, -1.0]
        return q @ rot.T + centre

    # trail ends and shared points (junctions) only turn with the park: routes stay connected
    ends = [tuple(t.points[i]) for t in base.trails for i in (0, -1)]
    fixed = {p for p in ends} | {
        p for t in base.trails for p in t.points if sum(p in u.points for u in base.trails) > 1
    }
    trails, lengths = [], {}
    for tc in base.trails:
        pts = []
        for p in tc.points:
            q = place(p)
            if tuple(p) not in fixed:
                q = np.clip(q + rng.uniform(-v.point_jitter, v.point_jitter, 2), lo_xy, hi_xy)
            pts.append(q)
        bent = [pts[0]]
        for a, b in itertools.pairwise(pts):
            seg = b - a
            n = float(np.linalg.norm(seg))
            if rng.random() < 0.5 and n > 6.0:
                normal = np.array([-seg[1], seg[0]]) / n
                mid = (a + b) / 2 + normal * rng.uniform(-v.bend_offset, v.bend_offset)
                bent.append(np.clip(mid, lo_xy, hi_xy))
            bent.append(b)
        points = np.round(np.array(bent), 3)
        length = catmull_rom(points).length
        lengths[tc.name] = length
        low = _uniform(rng, v.width_low)
        rough = []
        for _ in range(_count(rng, v.rough_stretches)):
            span = min(_uniform(rng, v.rough_length), max(length - 10.0, 0.0))
            if span <= 0:
                continue
            a = float(rng.uniform(5.0, length - 5.0 - span))
            rough.append((round(a, 2), round(a + span, 2)))
        trails.append(
            dict(
                name=tc.name,
                points=[tuple(map(float, p)) for p in points],
                width=(round(low, 3), round(low + _uniform(rng, v.width_span), 3)),
                rough=sorted(rough),
            )
        )

    names = [t["name"] for t in trails]
    weights = np.array([lengths[n] for n in names]) / sum(lengths.values())
    taken: list[tuple[str, float]] = []  # (trail, s) of hazards and structures

    def spot(edge: float, gap: float) -> tuple[str, float] | None:
        for _ in range(50):
            name = names[int(rng.choice(len(names), p=weights))]
            if lengths[name] <= 2 * edge:
                continue
            at = float(rng.uniform(edge, lengths[name] - edge))
            if all(t != name or abs(at - u) >= gap for t, u in taken):
                taken.append((name, at))
                return name, round(at, 2)
        return None

    hazards = []
    for _ in range(_count(rng, v.hazards)):
        where = spot(10.0, 15.0)
        kind = "rock" if rng.random() < 0.5 else "log"
        size = _uniform(rng, v.hazard_rock_size if kind == "rock" else v.hazard_log_size)
        if where:
            hazards.append(dict(trail=where[0], s=where[1], kind=kind, size=round(size, 3)))
    structures = []
    for _ in range(_count(rng, v.structures)):
        where = spot(3.0, 6.0)
        kind = "bench" if rng.random() < 0.5 else "sign"
        side = 1.0 if rng.random() < 0.5 else -1.0
        offset = side * _uniform(rng, v.structure_offset)
        if where:
            structures.append(dict(trail=where[0], s=where[1], kind=kind, offset=round(offset, 3)))

    t = base.terrain
    hills = []
    for h in t.hills:
        x, y = place((h.x, h.y))
        hills.append(
            dict(x=float(x), y=float(y), height=round(h.height * _uniform(rng, v.hill_scale), 3),
                 sigma=h.sigma)
        )
    clearings = []
    for cl in base.clearings:
        x, y = place((cl.x, cl.y))
        clearings.append(dict(x=float(x), y=float(y), radius=cl.radius))
    d = base.density
    density = dict(
        trees_per_100m2=round(d.trees_per_100m2 * _uniform(rng, v.density_scale), 3),
        bushes_per_100m2=round(d.bushes_per_100m2 * _uniform(rng, v.density_scale), 3),
        rocks_per_100m2=round(d.rocks_per_100m2 * _uniform(rng, v.density_scale), 3),
        roots_per_10m=round(d.roots_per_10m * _uniform(rng, v.density_scale), 3),
        leaning_tree_fraction=round(_uniform(rng, v.leaning_tree_fraction), 3),
    )
    appearance = dict(
        sun_azimuth=round(float(rng.uniform(-np.pi, np.pi)), 4),
        sun_elevation=round(_uniform(rng, v.sun_elevation), 4),
        ambient=round(_uniform(rng, v.ambient), 4),
        diffuse=round(_uniform(rng, v.diffuse), 4),
        haze_distance=round(_uniform(rng, v.haze_distance), 2),
        texture_scale=round(_uniform(rng, v.texture_scale), 4),
        texture_contrast=round(_uniform(rng, v.texture_contrast), 4),
        tint=[
            tuple(float(g) for g in row)
            for row in np.round(1.0 + rng.uniform(-v.tint, v.tint, (8, 3)), 4)
        ],
    )
    return WorldConfig.model_validate(
        dict(
            name=f"{base.name}_w{world_seed}",
            seed=int(rng.integers(2**31)),
            bounds=base.bounds,
            terrain={
                **t.model_dump(),
                "hills": hills,
                "random_hills": _count(rng, v.random_hills),
            },
            trails=trails,
            routes=base.routes,
            hazards=hazards,
            structures=structures,
            clearings=clearings,
            density=density,
            raster_resolution=base.raster_resolution,
            appearance=appearance,
        )
    )
