"""Records that more than one stage package passes on: what the terrain stage keeps of a scan
for registration (:class:`ScanSample`) and its result per scan (:class:`TerrainResult`), read by
mapping (registration, fusion), evaluation and the pipeline's codecs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trailmap.geometry import voxel_means_around
from trailmap.types import TerrainCloud

__all__ = ["MM_PER_M", "ScanSample", "TerrainResult", "millimetre_cloud"]

MM_PER_M = 1000  # the stage cache keeps terrain clouds in integer millimetres
_FLOAT32_MM_M = 8192.0  # within it of the origin a float32 holds every whole millimetre


def millimetre_cloud(cloud: TerrainCloud) -> TerrainCloud:
    """``cloud`` with points and heights rounded to the nearest whole millimetre (as the stage
    cache keeps them), as float32 where every value is within 8 km of zero (then the
    millimetres are exactly recoverable from it: ``rint(v * 1000)``), else float64."""
    from trailmap.kernels import whole_millimetres

    out = []
    for v in (np.asarray(cloud.points, np.float64), np.asarray(cloud.height, np.float64)):
        v, top = whole_millimetres(np.ascontiguousarray(v), float(MM_PER_M))
        small = v.size == 0 or top < _FLOAT32_MM_M
        out.append(v.astype(np.float32) if small else v)
    return TerrainCloud(cloud.stamp_ns, cloud.frame_id, out[0], out[1])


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
        return voxel_means_around(points_map, self.voxel_m, sensor, self.min_range_m,
                                  self.max_range_m).astype(np.float32)


@dataclass(frozen=True)
class TerrainResult:
    """Terrain analysis of one scan: cloud (map frame, height above ground in m) and Cg in [0, 1].

    ``sensor_pose``: map <- sensor at the stamp; ``deskewed``: per-point motion compensation was
    applied; ``reset``: the analyser state was reset before this scan (pose jump / time jump);
    ``n_points``: finite input points. ``scan``: (M, 3) float32 voxel means of this scan alone,
    de-skewed, in the map frame as odometry placed it (:class:`ScanSample`; None when the stage
    was not asked to keep it). The terrain ``cloud`` accumulates many scans (the analyser's
    rolling terrain map); ``scan`` is one sweep, so it carries this stamp's odometry error only.
    ``cost``: Cg per cloud point; None in a result sent from the terrain stage's process (a
    build reads such results as the cache gives them back, which computes Cg from the heights:
    ``trailmap.pipeline.codecs.terrain_as_stored``).
    """

    stamp_ns: int
    cloud: TerrainCloud
    cost: np.ndarray | None
    sensor_pose: np.ndarray
    deskewed: bool
    reset: bool
    n_points: int
    scan: np.ndarray | None = None
