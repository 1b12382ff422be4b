"""The world's top-down ground truth: class and height per cell, a signed distance to the
trail edges (world frame, metres)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from trailmap.classes import TrailClass
from trailmap.sim.config import WorldConfig
from trailmap.sim.heightfield import HeightField
from trailmap.sim.meshes import raycasting_scene
from trailmap.sim.noise import smooth_noise
from trailmap.sim.trails import TrailIndex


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


def build_raster(
    cfg: WorldConfig,
    hf: HeightField,
    index: TrailIndex,
    meshes: dict[int, tuple[np.ndarray, np.ndarray]],
    rng: np.random.Generator,
):
    """The ground-truth raster at ``cfg.raster_resolution``: bare-ground class from the trails
    (edges wobbled by smooth noise), the top surface from vertical rays cast onto ``meshes``."""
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

