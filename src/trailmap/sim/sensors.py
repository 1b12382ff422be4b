"""Sensor models rendered by ray casting: Velodyne HDL-32E and the ZED 2i left camera.

The LiDAR fires its 32 lasers column by column while the robot moves, so each point is expressed
in the sensor frame *at its own firing time*, as a real driver publishes it (motion skew). The
camera casts one ray per pixel and derives depth (optical z, metres), a ground-truth class image
and a textured, shaded colour image from the same hits.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from trailmap.classes import NUM_CLASSES, UNKNOWN, TrailClass
from trailmap.sim.config import AppearanceConfig, CameraConfig, LidarConfig
from trailmap.sim.world import World
from trailmap.types import CameraIntrinsics, Trajectory


class NoisePool:
    """Fast reproducible noise: slices of one pre-drawn buffer at random offsets."""

    def __init__(self, rng: np.random.Generator, size: int = 1 << 22) -> None:
        self.rng = rng
        self._normal = rng.standard_normal(size, dtype=np.float32)
        self._uniform = rng.random(size, dtype=np.float32)

    def _slice(self, buf: np.ndarray, n: int) -> np.ndarray:
        if n > len(buf):
            raise ValueError("noise request larger than the pool")
        start = int(self.rng.integers(0, len(buf) - n + 1))
        return buf[start : start + n]

    def normal(self, loc=0.0, scale=1.0, size=None):
        n = int(np.prod(size)) if size is not None else 1
        return (loc + scale * self._slice(self._normal, n)).reshape(
            size if size is not None else ()
        )

    def random(self, size=None):
        n = int(np.prod(size)) if size is not None else 1
        return self._slice(self._uniform, n).reshape(size if size is not None else ())


# LiDAR reflectivity per class (0..1) for the intensity channel.
REFLECTIVITY = np.array([0.35, 0.55, 0.25, 0.2, 0.7, 0.3, 0.4, 0.3], np.float32)


def classify_hits(world: World, geometry_ids: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Class id per ray hit: object meshes by geometry id, terrain by the ground raster."""
    miss = len(world.geometry_class) - 1
    cls = world.geometry_class[np.minimum(geometry_ids.astype(np.int64), miss)]
    terrain = cls == -1
    if terrain.any():
        cls[terrain] = world.raster.ground_class_at(points[terrain, 0], points[terrain, 1])
    return cls.astype(np.uint8)


def rotate(vectors: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(N, 3) float32 vectors rotated by a 3x3 matrix (OpenCV's SIMD transform, no BLAS)."""
    out = cv2.transform(vectors.reshape(-1, 1, 3), rot.astype(np.float32))
    return out.reshape(-1, 3)


def rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of two (N, 3) arrays."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


CAST_THREADS = 0  # Open3D's default (all cores); the camera renderer process sets 1


def _cast(world: World, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
    rays = np.empty((len(dirs), 6), np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = dirs
    out = world.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=CAST_THREADS)
    return {
        "t": out["t_hit"].numpy(),
        "gid": out["geometry_ids"].numpy(),
        "normal": out["primitive_normals"].numpy(),
    }


@dataclass(frozen=True)
class LidarScanData:
    """One HDL-32E turn: points (N, 3) float32 in the sensor frame at each firing time."""

    points: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    time: np.ndarray  # s since the scan's stamp (start of the turn)
    labels: np.ndarray  # ground-truth class per point (not published)


def laser_delays(cfg: LidarConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per ring: how much later than its firing's azimuth (rad, clockwise) and time (s) the
    laser fires in the HDL-32E packet model: laser id j at j * 1.152 us in a 46.08 us firing,
    its azimuth interpolated from the firing's and quantised to the packet's 0.01 deg (as
    velodyne-decoder and VeloView decode it)."""
    from trailmap.io.velodyne import BLOCK_US, HDL32E_LASER_OF_RING, LASER_US

    late_us = HDL32E_LASER_OF_RING.astype(np.float64) * LASER_US
    step_cdeg = round(cfg.azimuth_step_deg * 100)
    late_cdeg = np.round(step_cdeg * late_us / BLOCK_US)
    return np.radians(late_cdeg * 0.01), late_us * 1e-6


class Hdl32e:
    """Velodyne HDL-32E: ``rings`` lasers, clockwise rotation, one column per azimuth step."""

    def __init__(self, cfg: LidarConfig) -> None:
        self.cfg = cfg
        self.elevations = np.radians(cfg.elevations())
        self.columns = int(round(360.0 / cfg.azimuth_step_deg))
        # clockwise seen from above (decreasing azimuth), starting behind the robot
        az = np.pi - np.arange(self.columns) * 2 * np.pi / self.columns
        self.column_time = np.arange(self.columns) / self.columns / cfg.rate_hz
        # the hdl32e model: lasers fire one after the other (1.152 us) while the head turns,
        # as in the real HDL-32E (its packets carry one azimuth per firing of all 32)
        hdl = cfg.model() == "hdl32e"
        az_late, t_late = laser_delays(cfg) if hdl else (np.zeros(cfg.rings),) * 2
        azl = az[:, None] - az_late[None]
        ce, se = np.cos(self.elevations), np.sin(self.elevations)
        d = np.stack(
            [
                np.cos(azl) * ce[None],
                np.sin(azl) * ce[None],
                np.broadcast_to(se[None], (self.columns, cfg.rings)),
            ],
            axis=-1,
        )
        self.directions = d.reshape(-1, 3).astype(np.float32)  # column-major firing order
        self.ring = np.tile(np.arange(cfg.rings, dtype=np.uint16), self.columns)
        self.time = (self.column_time[:, None] + t_late[None]).reshape(-1).astype(np.float32)

    @property
    def points_per_turn(self) -> int:
        return self.columns * self.cfg.rings

    def scan(
        self,
        world: World,
        truth: Trajectory,
        t_base_sensor: np.ndarray,
        stamp_ns: int,
        rng: np.random.Generator,
    ) -> LidarScanData:
        """Render the turn that starts at ``stamp_ns`` (base_link poses from ``truth``)."""
        cfg = self.cfg
        stamps = stamp_ns + np.round(self.column_time * 1e9).astype(np.int64)
        t_ws = truth.transforms_at(stamps) @ t_base_sensor  # world <- sensor per column
        rot = t_ws[:, :3, :3]
        rot = rot.astype(np.float32)[:, None]  # (columns, 1, 3, 3)
        d = self.directions.reshape(self.columns, cfg.rings, 3)
        dirs_w = d[..., 0:1] * rot[..., 0] + d[..., 1:2] * rot[..., 1] + d[..., 2:3] * rot[..., 2]
        origins = np.repeat(t_ws[:, :3, 3], cfg.rings, axis=0)
        hit = _cast(world, origins, dirs_w.reshape(-1, 3))
        r = hit["t"]
        valid = np.isfinite(r) & (r >= cfg.min_range) & (r <= cfg.max_range)
        r_noisy = (r[valid] + rng.normal(0.0, cfg.range_noise, int(valid.sum()))).astype(np.float32)
        d_local = self.directions[valid]
        points = (d_local * r_noisy[:, None]).astype(np.float32)
        dirs_flat = dirs_w.reshape(-1, 3)
        world_pts = origins[valid] + dirs_flat[valid] * r[valid, None]
        labels = classify_hits(world, hit["gid"][valid], world_pts)
        cos_inc = np.abs(rowdot(hit["normal"], dirs_flat))[valid]
        refl = REFLECTIVITY[np.minimum(labels, NUM_CLASSES - 1)]
        intensity = np.clip(
            255 * refl * (0.3 + 0.7 * cos_inc) * np.exp(-r[valid] / 150)
            + rng.normal(0, 2.0, len(points)),
            0,
            255,
        ).astype(np.float32)
        return LidarScanData(points, intensity, self.ring[valid], self.time[valid], labels)


# Base colours (RGB 0..1) and an alternative shade per class; texture mixes between them.
_BASE = np.array(
    [
        [0.47, 0.55, 0.20],  # grass
        [0.50, 0.49, 0.46],  # rock
        [0.56, 0.44, 0.31],  # trail
        [0.36, 0.24, 0.15],  # root
        [0.55, 0.47, 0.37],  # structure (weathered wood)
        [0.31, 0.24, 0.18],  # tree trunk
        [0.22, 0.38, 0.14],  # vegetation
        [0.47, 0.39, 0.30],  # rough trail
    ],
    np.float32,
)
_ALT = np.array(
    [
        [0.62, 0.58, 0.30],
        [0.38, 0.38, 0.37],
        [0.48, 0.39, 0.29],
        [0.45, 0.32, 0.20],
        [0.45, 0.40, 0.33],
        [0.25, 0.20, 0.16],
        [0.32, 0.45, 0.18],
        [0.62, 0.60, 0.56],
    ],
    np.float32,
)
# texture scale (m per tile of 256 texels) and contrast per class
_SCALE = np.array([2.0, 3.0, 6.0, 1.0, 2.5, 2.0, 3.0, 1.2], np.float32)
_CONTRAST = np.array([0.35, 0.25, 0.15, 0.2, 0.2, 0.3, 0.35, 0.5], np.float32)
_SKY_TOP = np.array([0.42, 0.60, 0.88], np.float32)
_LEVELS = 32  # quantisation of the texture values


def _colour_lut(appearance: AppearanceConfig | None = None) -> np.ndarray:
    """Surface colour for every (class, fine texture level, grain level); ``appearance``
    scales the texture contrast and tints each class (None: the standard colours)."""
    q = (np.arange(_LEVELS, dtype=np.float32) + 0.5) / _LEVELS
    mix = np.clip(q * 1.6 - 0.3, 0, 1)[None, :, None, None]
    grain = q[None, None, :, None]
    base, alt, contrast = _BASE, _ALT, _CONTRAST
    if appearance is not None:
        contrast = contrast * np.float32(appearance.texture_contrast)
        if appearance.tint is not None:
            tint = np.asarray(appearance.tint, np.float32)
            base, alt = base * tint, alt * tint
    contrast = contrast[:, None, None, None]
    colour = base[:, None, None] * (1 - mix) + alt[:, None, None] * mix
    colour = colour * (1 - contrast / 2 + contrast * grain)
    gravel = np.broadcast_to(
        alt[TrailClass.ROUGH_TRAIL] * (0.8 + 0.4 * q[:, None]), (_LEVELS, _LEVELS, 3)
    )
    rough = colour[TrailClass.ROUGH_TRAIL]
    rough[:, q > 0.72] = gravel[:, q > 0.72]
    return np.ascontiguousarray(colour.reshape(-1, 3), dtype=np.float32)


_COLOUR_LUT = _colour_lut()
_SKY_HORIZON = np.array([0.80, 0.85, 0.90], np.float32)


def intrinsics_for(cfg: CameraConfig) -> CameraIntrinsics:
    """Pinhole intrinsics of the simulated camera from its size and horizontal field of view."""
    fx = (cfg.width / 2) / np.tan(np.radians(cfg.hfov_deg) / 2)
    k = np.array([[fx, 0, (cfg.width - 1) / 2], [0, fx, (cfg.height - 1) / 2], [0, 0, 1]])
    return CameraIntrinsics(cfg.width, cfg.height, k, np.zeros(5), "plumb_bob", cfg.frame_id)


@dataclass(frozen=True)
class CameraFrameData:
    """One rendered camera frame: RGB (H, W, 3) uint8, depth (H, W) float32 m (NaN invalid),
    ground-truth labels (H, W) uint8 (255 = sky/unknown)."""

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray


class ZedCamera:
    """ZED 2i left camera with depth registered to it."""

    def __init__(
        self,
        cfg: CameraConfig,
        sun_azimuth: float = 0.8,
        sun_elevation: float = 0.9,
        appearance: AppearanceConfig | None = None,
    ):
        """``appearance`` (a world's look: sun, light, haze, colours) overrides the sun."""
        self.cfg = cfg
        self.lut, self.scale = _COLOUR_LUT, _SCALE
        self.ambient, self.diffuse, self.haze = 0.5, 0.6, 90.0
        if appearance is not None:
            sun_azimuth, sun_elevation = appearance.sun_azimuth, appearance.sun_elevation
            self.lut = _colour_lut(appearance)
            self.scale = _SCALE * np.float32(appearance.texture_scale)
            self.ambient, self.diffuse = appearance.ambient, appearance.diffuse
            self.haze = appearance.haze_distance
        self.intrinsics = intrinsics_for(cfg)
        k = self.intrinsics
        u, v = np.meshgrid(np.arange(cfg.width), np.arange(cfg.height))
        d = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, float)], -1)
        rays = (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(-1, 3)
        self.rays_optical = np.ascontiguousarray(rays, dtype=np.float32)
        self.sun = np.array(
            [
                np.cos(sun_elevation) * np.cos(sun_azimuth),
                np.cos(sun_elevation) * np.sin(sun_azimuth),
                np.sin(sun_elevation),
            ],
            np.float32,
        )

    def render(
        self, world: World, t_world_cam: np.ndarray, rng: np.random.Generator, exposure: float = 1.0
    ) -> CameraFrameData:
        """Render depth, labels and colour from the camera pose ``t_world_cam`` (4x4)."""
        cfg = self.cfg
        dirs = rotate(self.rays_optical, t_world_cam[:3, :3])
        origin = t_world_cam[:3, 3].astype(np.float32)
        hit = _cast(world, origin, dirs)
        t = hit["t"]
        valid = np.isfinite(t)
        idx = np.flatnonzero(valid)
        pts = dirs[idx] * t[idx, None]
        pts += origin
        labels = np.full(len(t), UNKNOWN, np.uint8)
        labels[idx] = classify_hits(world, hit["gid"][idx], pts)

        # depth: optical z, noise growing with Z^2, dropouts and range limits -> NaN
        z = np.full(len(t), np.nan, np.float32)
        zv = t[idx] * self.rays_optical[idx, 2]
        zv += rng.normal(0.0, 1.0, len(zv)) * (cfg.depth_noise * zv * zv)
        keep = (zv >= cfg.min_depth) & (zv <= cfg.max_depth)
        keep &= rng.random(len(zv)) >= cfg.depth_dropout
        z[idx[keep]] = zv[keep]

        rgb = self._shade(world, pts, dirs, hit["normal"][idx], t[idx], labels[idx], idx)
        img = np.multiply(rgb, np.float32(255.0 * exposure), out=rgb)
        img += rng.normal(0.0, cfg.pixel_noise, rgb.shape)
        np.clip(img, 0, 255, out=img)
        shape = (cfg.height, cfg.width)
        img = cv2.GaussianBlur(img.astype(np.uint8).reshape(*shape, 3), (3, 3), 0.6)
        return CameraFrameData(img, z.reshape(shape), labels.reshape(shape))

    def _shade(self, world: World, pts, dirs, nrm, t, labels, idx) -> np.ndarray:
        """Colour (N, 3) float32 in [0, 1]: sky gradient, or textured, lit surface with haze."""
        out = np.empty((len(dirs), 3), np.float32)
        sky = np.ones(len(dirs), bool)
        sky[idx] = False
        elev = np.clip(dirs[sky, 2], 0, 1)[:, None]
        out[sky] = _SKY_HORIZON + (_SKY_TOP - _SKY_HORIZON) * elev
        if len(idx) == 0:
            return out
        cls = np.minimum(labels, NUM_CLASSES - 1).astype(np.int32)
        # rays hit the outside of closed meshes and the top of the terrain: the primitive
        # normal already faces the camera
        lambert = nrm[:, 0] * self.sun[0] + nrm[:, 1] * self.sun[1] + nrm[:, 2] * self.sun[2]
        horizontal = np.abs(nrm[:, 2]) > 0.6
        # planar texture coordinates: ground-like faces use (x, y), walls use (x + y, z)
        a = np.where(horizontal, pts[:, 0], pts[:, 0] + pts[:, 1])
        b = np.where(horizontal, pts[:, 1], pts[:, 2])
        a = np.where(cls == TrailClass.TREE_TRUNK, a * 4.0, a)  # bark: stretched along the trunk
        texq, size = world.texture_levels, world.textures.shape[1]
        inv = np.float32(size) / self.scale[cls]
        layer = (cls % texq.shape[0]) * size * size
        fine = texq.ravel()[
            layer
            + (
                ((b * inv).astype(np.int32) & (size - 1)) * size
                + ((a * inv).astype(np.int32) & (size - 1))
            )
        ]
        inv2 = np.float32(size / 0.4)
        layer2 = ((cls + 3) % texq.shape[0]) * size * size
        grain = texq.ravel()[
            layer2
            + (
                ((b * inv2).astype(np.int32) & (size - 1)) * size
                + ((a * inv2).astype(np.int32) & (size - 1))
            )
        ]
        colour = self.lut[(cls * _LEVELS + fine) * _LEVELS + grain]
        clear = np.exp(t * np.float32(-1.0 / self.haze))  # atmospheric transmission
        colour *= ((self.ambient + self.diffuse * np.clip(lambert, 0, 1)) * clear)[:, None]
        colour += _SKY_HORIZON * (1.0 - clear)[:, None]
        out[idx] = colour
        return out


def _camera_worker(
    world: World, cfg: CameraConfig, seed: np.random.SeedSequence, requests, results, threads: int
) -> None:
    """Renderer process: frames are rendered strictly in request order (deterministic noise)."""
    from trailmap.runtime import die_with_parent

    die_with_parent()  # never outlives a simulator that was killed
    global CAST_THREADS
    CAST_THREADS = threads
    camera = ZedCamera(cfg, appearance=world.config.appearance)
    noise = NoisePool(np.random.default_rng(seed))
    while True:
        item = requests.get()
        if item is None:
            return
        index, t_world_cam, exposure = item
        try:
            frame = camera.render(world, t_world_cam, noise, exposure)
            results.put((index, frame, None))
        except BaseException as exc:  # reported in the caller's process
            results.put((index, None, f"{type(exc).__name__}: {exc}"))
            return


class CameraRenderer:
    """Renders camera frames ahead of time in ``workers`` separate processes (Open3D's ray
    casting holds the GIL, so threads cannot overlap it with the LiDAR). Frame i goes to
    worker i mod workers, each with its own noise stream, so the output depends only on the
    seed; frames come back in submission order."""

    def __init__(
        self,
        world: World,
        cfg: CameraConfig,
        seed: np.random.SeedSequence,
        workers: int = 2,
        lookahead: int = 4,
        threads: int = 1,
    ) -> None:
        import multiprocessing as mp
        import signal

        from trailmap.runtime import signals_deferred

        ctx = mp.get_context("spawn")
        self._workers = []
        # the workers start with Ctrl-C blocked (the mask is inherited): SIGINT goes to the whole
        # process group, and only this process handles it (it ends the workers). A Ctrl-C
        # meanwhile (another thread of this process may take it) is acted on once every worker
        # is started and known here, so that close() waits for them: a worker still reading its
        # queues from the pipe when this process exits finds their semaphores gone. (SIGTERM is
        # not held back: a worker it ends stops reading that pipe, and the write to it blocks.)
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, set())
        try:
            with signals_deferred(("SIGINT",)):
                try:
                    for k, child_seed in enumerate(seed.spawn(workers)):
                        requests, results = ctx.Queue(), ctx.Queue(maxsize=lookahead + 1)
                        # (blocked after the queues: starting multiprocessing's resource
                        # tracker for them unblocks SIGINT)
                        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
                        process = ctx.Process(
                            target=_camera_worker,
                            name=f"trailmap-camera-{k}",
                            args=(world, cfg, child_seed, requests, results, threads),
                            daemon=True,
                        )
                        process.start()
                        self._workers.append((process, requests, results))
                finally:
                    signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        except BaseException:
            self.close()
            raise
        self._pending: list[tuple[int, np.ndarray, float]] = []
        self._submitted = 0
        self._sent = 0
        self._received = 0
        self.lookahead = lookahead * workers

    def submit(self, t_world_cam: np.ndarray, exposure: float) -> None:
        """Queue a frame (rendering starts once fewer than ``lookahead`` are in flight)."""
        self._pending.append((self._submitted, t_world_cam, exposure))
        self._submitted += 1
        self._pump()

    def _pump(self) -> None:
        while self._pending and self._sent - self._received < self.lookahead:
            item = self._pending.pop(0)
            self._workers[item[0] % len(self._workers)][1].put(item)
            self._sent += 1

    def next(self) -> CameraFrameData:
        """The next frame in submission order."""
        self._pump()
        process, _, results = self._workers[self._received % len(self._workers)]
        while True:
            try:
                index, frame, error = results.get(timeout=5.0)
                break
            except Exception:
                if not process.is_alive():
                    raise RuntimeError("a camera renderer process died") from None
        if error is not None:
            raise RuntimeError(f"camera renderer: {error}")
        if index != self._received:
            raise RuntimeError("camera frames out of order")
        self._received += 1
        self._pump()
        return frame

    def close(self) -> None:
        """Stop the renderer processes."""
        for process, requests, _ in self._workers:
            if process.is_alive():
                requests.put(None)
        for process, _, _ in self._workers:
            process.join(timeout=5.0)
            if process.is_alive():
                process.terminate()
                process.join()
