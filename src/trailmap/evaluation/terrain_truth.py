"""Terrain analysis against the simulator's ground truth.

Two figures (issue: geometric terrain analysis): of the LiDAR terrain points on the true ground
within ``ground_radius`` (3.5 m) of the robot, the share with h ≤ threshold (0.1 m); and of the
points on rocks, trunks and structures taller than 0.2 m within ``obstacle_radius`` (5 m), the
share with h > threshold. A point is "on the true ground" when its raster cell holds no object
and it lies within ``surface_tol`` of the bare terrain; it is "on an obstacle" when its cell is
covered by such an object and it lies more than ``min_rise`` above the bare terrain (lower points
on an object's flank cannot rise above the threshold by construction).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from trailmap.records import TerrainResult
from trailmap.sim.truth import GROUND_CLASSES, OBSTACLE_CLASSES, GroundTruth


@dataclass(frozen=True)
class TerrainTruthReport:
    ground_points: int
    ground_ok: int
    obstacle_points: int
    obstacle_ok: int
    threshold: float

    @property
    def ground_fraction(self) -> float:
        return self.ground_ok / self.ground_points if self.ground_points else float("nan")

    @property
    def obstacle_fraction(self) -> float:
        return self.obstacle_ok / self.obstacle_points if self.obstacle_points else float("nan")

    def lines(self) -> list[str]:
        t = self.threshold
        return [
            f"true ground within 3.5 m: {100 * self.ground_fraction:.1f} % of "
            f"{self.ground_points} points have h <= {t} m (target >= 95 %)",
            f"obstacles > 0.2 m within 5 m: {100 * self.obstacle_fraction:.1f} % of "
            f"{self.obstacle_points} points have h > {t} m (target >= 95 %)",
        ]


class TerrainTruthCheck:
    """Accumulates the two figures over terrain results (map frame = the odometry frame)."""

    def __init__(self, truth: GroundTruth, *, threshold: float,
                 ground_radius: float = 3.5, obstacle_radius: float = 5.0,
                 min_object_height: float = 0.2, surface_tol: float = 0.08,
                 min_rise: float = 0.15) -> None:
        self.truth = truth
        self.threshold = threshold
        self.ground_radius, self.obstacle_radius = ground_radius, obstacle_radius
        self.min_object_height = min_object_height
        self.surface_tol, self.min_rise = surface_tol, min_rise
        self.counts = np.zeros(4, np.int64)

    def add(self, res: TerrainResult) -> None:
        r = self.truth.raster
        pts, h = res.cloud.points, res.cloud.height
        i, j, inside = r.lookup(pts[:, :2])
        dist = np.hypot(*(pts[:, :2] - res.sensor_pose[:2, 3]).T)
        rise = pts[:, 2] - r.ground_height[i, j]
        top = r.top_class[i, j]
        object_height = r.height[i, j] - r.ground_height[i, j]
        ground = inside & np.isin(top, GROUND_CLASSES) & (np.abs(rise) < self.surface_tol)
        ground &= dist <= self.ground_radius
        obstacle = inside & np.isin(top, OBSTACLE_CLASSES)
        obstacle &= (object_height > self.min_object_height) & (rise > self.min_rise)
        obstacle &= dist <= self.obstacle_radius
        t = self.threshold
        self.counts += [ground.sum(), (ground & (h <= t)).sum(), obstacle.sum(),
                        (obstacle & (h > t)).sum()]

    def report(self) -> TerrainTruthReport:
        return TerrainTruthReport(*(int(c) for c in self.counts), threshold=self.threshold)


def evaluate_terrain(results: Iterable[TerrainResult], truth: GroundTruth,
                     **kwargs) -> TerrainTruthReport:
    """Compare a stream of terrain results with the truth (see :class:`TerrainTruthCheck`)."""
    check = TerrainTruthCheck(truth, **kwargs)
    for res in results:
        check.add(res)
    return check.report()
