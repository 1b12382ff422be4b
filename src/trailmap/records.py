"""Records that more than one stage package passes on: what the terrain stage keeps of a scan
for registration (:class:`ScanSample`) and its result per scan (:class:`TerrainResult`), read by
mapping (registration, fusion), evaluation and the pipeline's codecs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trailmap.geometry import voxel_means
from trailmap.types import TerrainCloud

__all__ = ["ScanSample", "TerrainResult"]


@dataclass(frozen=True)
class ScanSample:
    """What of the de-skewed scan a :class:`TerrainResult` keeps for registration: voxel means
    (edge ``voxel_m``, voxels of the map frame) of the points ``min_range_m`` to
    ``max_range_m`` from the sensor (3-D, m; the lower bound drops the robot's own body)."""

    voxel_m: float
    min_range_m: float
    max_range_m: float

    def of(self, points_map: np.ndarray, sensor: np.ndarray) -> np.ndarray:
        """(M, 3) float32 voxel means of ``points_map`` (N, 3, map frame) around ``sensor``
        (3,, map frame: the sensor at the scan's stamp)."""
        d = points_map - sensor
        d2 = np.einsum("ij,ij->i", d, d)
        keep = (d2 >= self.min_range_m ** 2) & (d2 <= self.max_range_m ** 2)
        return voxel_means(points_map[keep], self.voxel_m).astype(np.float32)


@dataclass(frozen=True)
class TerrainResult:
    """Terrain analysis of one scan: cloud (map frame, height above ground in m) and Cg in [0, 1].

    ``sensor_pose``: map <- sensor at the stamp; ``deskewed``: per-point motion compensation was
    applied; ``reset``: the analyser state was reset before this scan (pose jump / time jump);
    ``n_points``: finite input points. ``scan``: (M, 3) float32 voxel means of this scan alone,
    de-skewed, in the map frame as odometry placed it (:class:`ScanSample`; None when the stage
    was not asked to keep it). The terrain ``cloud`` accumulates many scans (the analyser's
    rolling terrain map); ``scan`` is one sweep, so it carries this stamp's odometry error only.
    """

    stamp_ns: int
    cloud: TerrainCloud
    cost: np.ndarray
    sensor_pose: np.ndarray
    deskewed: bool
    reset: bool
    n_points: int
    scan: np.ndarray | None = None
