"""Trails and routes of the simulated world: centre-line curves, widths, a nearest-trail index.

World frame (ENU, metres). A trail's centre line is a Catmull-Rom spline through its control
points, resampled every ``TRAIL_SPACING`` m; a route is its trails' centre lines end to end.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from trailmap.sim.config import WorldConfig

TRAIL_SPACING = 0.1  # m between centre-line samples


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


def build_trails(cfg: WorldConfig, rng: np.random.Generator) -> dict[str, Trail]:
    """The config's trails by name: centre line, width per sample (drawn between the
    config's limits) and rough-trail flags."""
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


def build_routes(cfg: WorldConfig, trails: dict[str, Trail]) -> dict[str, Polyline]:
    """Each route of the config: its trails' centre lines end to end, resampled."""
    routes = {}
    for name, names in cfg.routes.items():
        pts = [trails[n].line.xy for n in names]
        routes[name] = resample(np.vstack(pts), TRAIL_SPACING)
    return routes


class TrailIndex:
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

