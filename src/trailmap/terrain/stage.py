"""Terrain stage: LiDAR scans + trajectory -> terrain clouds with geometric cost, in the map frame.

For each scan (sensor frame, e.g. ``velodyne``): de-skew it with the per-point times when it has
them (else transform it with the pose at its stamp), hand it with the time-matched sensor pose
to :class:`TerrainAnalyzer`, attach Cg = :func:`geometric_cost` of the heights, and (with
:class:`ScanSample`) keep the de-skewed scan itself, voxel means in the map frame, as the
registration's source. Nothing is dropped silently: scans outside the trajectory's time span,
empty scans, state resets (pose jumps) and missing time fields are counted in
:class:`StageReport` and logged at the end.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from trailmap.errors import InputError
from trailmap.geometry import apply
from trailmap.records import ScanSample, TerrainResult, millimetre_cloud
from trailmap.terrain.analysis import TerrainAnalyzer
from trailmap.terrain.cost import geometric_cost
from trailmap.terrain.deskew import deskew_scan, sensor_pose_at
from trailmap.terrain.params import TerrainParams
from trailmap.types import LidarScan, Trajectory

log = logging.getLogger(__name__)


@dataclass
class StageReport:
    """Counts over one run of the stage.

    Every input scan is either ``processed`` or skipped for ``no_pose`` (stamp outside the
    trajectory); ``empty``, ``deskewed``, ``not_deskewed`` (no time field), ``time_clamped``
    (point times partly outside the trajectory) and ``resets`` qualify processed scans.
    """

    scans: int = 0
    processed: int = 0
    no_pose: int = 0
    empty: int = 0
    resets: int = 0
    deskewed: int = 0
    not_deskewed: int = 0
    time_clamped: int = 0
    non_finite_points: int = 0
    notices: list[str] = field(default_factory=list)

    def notice(self, text: str) -> None:
        """Record a notice once."""
        if text not in self.notices:
            self.notices.append(text)
            log.info("terrain: %s", text)

    def summary(self) -> str:
        """One line for the log / CLI."""
        return (
            f"terrain: {self.processed}/{self.scans} scans processed, {self.no_pose} without "
            f"pose, {self.empty} empty, {self.resets} resets, {self.deskewed} deskewed, "
            f"{self.not_deskewed} not deskewed, {self.non_finite_points} non-finite points dropped"
        )


class TerrainStage:
    """The terrain stage one scan at a time: :meth:`process` each scan in time order.

    ``trajectory``: base_link in the map/odom frame; ``T_base_sensor``: base_link <- sensor
    (4x4). ``deskew``: None (auto) or True = de-skew every scan that has per-point times and
    count/notice those that have none (they use the pose at the stamp); False = never de-skew.
    ``scan_sample``: keep each scan's voxel means in the result (``TerrainResult.scan``, the
    registration source); None: do not. ``millimetre_clouds``: the result's terrain cloud in
    whole millimetres (:func:`~trailmap.records.millimetre_cloud`: what the stage cache
    keeps, float32 where that holds them) and no Cg (``cost`` None: a third fewer bytes),
    for a result sent between processes to a build that reads it as the cache gives it back.
    :attr:`report` holds the counts; :attr:`analyser_cpu_s` the CPU seconds of this thread in
    the analyser itself (the rest of :meth:`process` is pose lookup, deskew and the scan
    sample). :meth:`state` / :meth:`restore` carry the analyser's state across processes (the
    stage cache resumes from them).
    """

    def __init__(
        self,
        trajectory: Trajectory,
        T_base_sensor: np.ndarray,
        params: TerrainParams | None = None,
        deskew: bool | None = None,
        scan_sample: ScanSample | None = None,
        millimetre_clouds: bool = False,
    ) -> None:
        self.params = params or TerrainParams()
        self.scan_sample = scan_sample
        self.millimetre_clouds = millimetre_clouds
        self.trajectory = trajectory
        self.t_bs = np.asarray(T_base_sensor, dtype=np.float64)
        if self.t_bs.shape != (4, 4):
            raise ValueError("T_base_sensor must be a 4x4 transform")
        self.deskew = deskew
        self.report = StageReport()
        self.analyzer = TerrainAnalyzer(self.params, frame_id="map")
        self.analyser_cpu_s = 0.0

    def state(self) -> dict[str, np.ndarray]:
        return self.analyzer.state()

    def restore(self, state: dict[str, np.ndarray]) -> None:
        self.analyzer.restore(state)

    def process(self, scan: LidarScan) -> TerrainResult | None:
        """The terrain result of one scan (sensor frame), or None when it has no pose."""
        report, trajectory, t_bs, analyzer = self.report, self.trajectory, self.t_bs, self.analyzer
        deskew, params = self.deskew, self.params
        report.scans += 1
        stamp = int(scan.stamp_ns)
        if not bool(trajectory.covers([stamp])[0]):
            report.no_pose += 1
            report.notice("scans outside the trajectory's time span were skipped")
            return None
        pts = np.asarray(scan.points, dtype=np.float64).reshape(-1, 3)
        n_in = len(pts)
        finite = None  # all finite (the common case: one flat check, no per-row mask)
        if not np.isfinite(pts).all():
            finite = np.isfinite(pts[:, 0] + pts[:, 1] + pts[:, 2])
            pts = pts[finite]
        n_bad = n_in - len(pts)
        report.non_finite_points += n_bad
        pose = sensor_pose_at(trajectory, stamp, t_bs)
        use_time = deskew is not False and scan.time is not None
        if deskew is not False and scan.time is None:
            report.not_deskewed += 1
            report.notice("scans without a per-point time field were not deskewed")
        if use_time and len(pts):
            tt = np.asarray(scan.time, dtype=np.float64).reshape(-1)
            if len(tt) != n_in:
                raise InputError(
                    f"LiDAR scan at {stamp} has {len(tt)} point times for {n_in} points"
                )
            if finite is not None:
                tt = tt[finite]
            fin = tt[np.isfinite(tt)]
            if (
                len(fin)
                and not trajectory.covers(
                    [stamp + int(fin.min() * 1e9), stamp + int(fin.max() * 1e9)]
                ).all()
            ):
                report.time_clamped += 1
                report.notice("point times beyond the trajectory span used its end poses")
            pts_map = deskew_scan(pts, tt, stamp, trajectory, t_bs)
            report.deskewed += 1
        else:
            pts_map = apply(pose, pts)
        c0 = time.thread_time()
        cloud = analyzer.process(pts_map, pose, stamp)
        self.analyser_cpu_s += time.thread_time() - c0
        if self.millimetre_clouds:
            cloud = millimetre_cloud(cloud)
        if analyzer.last_reset:
            report.resets += 1
            report.notice(f"terrain state reset ({analyzer.last_reset_reason}) at stamp {stamp}")
        if len(pts) == 0:
            report.empty += 1
        report.processed += 1
        return TerrainResult(
            stamp_ns=stamp,
            cloud=cloud,
            cost=None if self.millimetre_clouds else geometric_cost(cloud.height, params.cost),
            sensor_pose=pose,
            deskewed=bool(use_time and len(pts)),
            reset=analyzer.last_reset,
            n_points=len(pts),
            scan=None if self.scan_sample is None else self.scan_sample.of(pts_map, pose[:3, 3]),
        )


class TerrainStageRun(Iterator[TerrainResult]):
    """Iterator over :class:`TerrainResult`; :attr:`report` is updated as it goes."""

    def __init__(self, gen: Iterator[TerrainResult], report: StageReport) -> None:
        self._gen = gen
        self.report = report

    def __iter__(self) -> TerrainStageRun:
        return self

    def __next__(self) -> TerrainResult:
        return next(self._gen)


def run_terrain_stage(
    scans: Iterable[LidarScan],
    trajectory: Trajectory,
    T_base_sensor: np.ndarray,
    params: TerrainParams | None = None,
    deskew: bool | None = None,
    progress: Callable[[int], None] | None = None,
) -> TerrainStageRun:
    """Run the terrain analysis over ``scans`` (time order) and yield one result per usable scan
    (a :class:`TerrainStage` over an iterable). ``progress`` is called with the number of scans
    consumed so far. The returned iterator's ``report`` holds the counts."""
    stage = TerrainStage(trajectory, T_base_sensor, params, deskew)
    return TerrainStageRun(_run(scans, stage, progress), stage.report)


def _run(
    scans: Iterable[LidarScan], stage: TerrainStage, progress: Callable[[int], None] | None
) -> Iterator[TerrainResult]:
    for scan in scans:
        try:
            result = stage.process(scan)
            if result is not None:
                yield result
        finally:
            if progress is not None:
                progress(stage.report.scans)
    log.info(stage.report.summary())
