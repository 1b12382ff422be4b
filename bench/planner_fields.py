"""Generated traversability fields for bench_planner.py (map frame, metres).

Each field is a jittered grid of points of a given spacing on gently rolling ground with a trail
(T = 1), grass (T = 0.55: w = 0.75 with Cs = 0.6, Cg = 0), rough patches (T = 0.3) and
impassable disks (T = 0), kept clear of the start and goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class Field:
    """One benchmark field and the planner settings used on it."""

    name: str
    size_m: float  # square side
    spacing_m: float  # grid spacing of the points
    trail: str  # "straight", "winding", "zigzag", "switchback"
    trail_width_m: float
    obstacles: int  # number of impassable disks
    rough: int  # number of rough patches
    step_m: float
    weight: float  # W in the edge cost
    seed: int = 7

    @property
    def start(self) -> tuple[float, float]:
        m = 0.05 * self.size_m
        return (m, m)

    @property
    def goal(self) -> tuple[float, float]:
        m = 0.95 * self.size_m
        return (m, m)


FIELDS = (
    Field("dense-20m-0.1", 20.0, 0.1, "winding", 1.5, 12, 4, 2.0, 1.0),
    Field("demo-60m-0.25", 60.0, 0.25, "winding", 2.0, 40, 8, 3.0, 1.0),
    Field("forest-100m-0.5", 100.0, 0.5, "zigzag", 3.0, 160, 10, 4.0, 2.0),
    Field("survey-200m-1", 200.0, 1.0, "winding", 4.0, 30, 12, 5.0, 2.0),
    Field("survey-300m-1", 300.0, 1.0, "switchback", 4.0, 60, 20, 5.0, 2.0),
    Field("large-150m-0.25", 150.0, 0.25, "straight", 3.0, 90, 12, 4.0, 1.0),
)


def _trail_line(f: Field) -> np.ndarray:
    s = np.linspace(0.0, 1.0, 800)
    (x0, y0), (x1, y1) = f.start, f.goal
    L = f.size_m
    base = np.c_[x0 + (x1 - x0) * s, y0 + (y1 - y0) * s]
    n = np.array([1.0, -1.0]) / np.sqrt(2.0)  # normal to the diagonal
    if f.trail == "straight":
        off = 0.04 * L * np.sin(2 * np.pi * s)
    elif f.trail == "winding":
        off = 0.12 * L * np.sin(4 * np.pi * s) - 0.06 * L * np.sin(7 * np.pi * s)
    elif f.trail == "zigzag":
        off = 0.15 * L * (2 * np.abs(2 * ((3 * s) % 1.0) - 1) - 1) * np.sin(np.pi * s)
    elif f.trail == "switchback":
        off = 0.25 * L * np.sin(6 * np.pi * s) * np.sin(np.pi * s)
    else:
        raise ValueError(f.trail)
    return base + off[:, None] * n


def make_field(f: Field) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) and traversability (N,) of field ``f``."""
    rng = np.random.default_rng(f.seed)
    xs = np.arange(0.0, f.size_m + 1e-9, f.spacing_m)
    gx, gy = np.meshgrid(xs, xs)
    xy = np.c_[gx.ravel(), gy.ravel()] + rng.uniform(-0.3, 0.3, (gx.size, 2)) * f.spacing_m
    L = f.size_m
    z = 1.5 * np.sin(xy[:, 0] / (0.12 * L)) * np.cos(xy[:, 1] / (0.16 * L)) + 0.01 * xy[:, 0]
    trail = _trail_line(f)
    on_trail = cKDTree(trail).query(xy)[0] < 0.5 * f.trail_width_m
    t = np.where(on_trail, 1.0, 0.55)
    if f.rough:
        c = rng.uniform(0.0, L, (f.rough, 2))
        r = rng.uniform(0.03, 0.08, f.rough) * L
        d, j = cKDTree(c).query(xy, k=min(4, f.rough))
        d, j = d.reshape(len(xy), -1), j.reshape(len(xy), -1)
        t[(d < r[j]).any(axis=1) & ~on_trail] = 0.3
    if f.obstacles:
        c = rng.uniform(0.0, L, (f.obstacles, 2))
        r = rng.uniform(0.005, 0.02, f.obstacles) * L + 0.5
        d, j = cKDTree(c).query(xy, k=min(4, f.obstacles))
        d, j = d.reshape(len(xy), -1), j.reshape(len(xy), -1)
        blocked = (d < r[j]).any(axis=1)
        for p in (f.start, f.goal):
            blocked &= np.hypot(xy[:, 0] - p[0], xy[:, 1] - p[1]) > 0.04 * L + 2.0
        t[blocked] = 0.0
    return np.c_[xy, z], t
