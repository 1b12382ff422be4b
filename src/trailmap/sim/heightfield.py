"""The world's terrain: a height field z(x, y) on a regular grid (world frame, metres).

Built from the config's hills and random hills (scaled to the maximum slope), then carved by
the trails (a shallow depression, grass and rough-trail roughness).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trailmap.sim.config import WorldConfig
from trailmap.sim.trails import TrailIndex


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


def build_heightfield(cfg: WorldConfig, rng: np.random.Generator) -> HeightField:
    """The bare terrain of ``cfg``: its hills and random hills, scaled to stay below
    ``terrain.max_slope_deg``."""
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


def carve_trails(
    hf: HeightField, index: TrailIndex, cfg: WorldConfig, rng: np.random.Generator
) -> HeightField:
    """``hf`` with the trails pressed in (a smooth depression up to 0.2 m beyond their edges),
    grass roughness off the trails and rough-trail roughness on rough stretches."""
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

