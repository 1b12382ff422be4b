"""``trailmap build-map LOG``: one pass over a log, every stage through its own entry point, one
global traversability map folder out (what ``trailmap plan`` reads).

Stages (each takes and returns typed values, so that a content-keyed cache can wrap it):

1. io: :func:`~trailmap.io.iter_sensor_frames` reads RGB-D frames and LiDAR scans in one pass;
   a small demultiplexer hands each kind to its stage;
2. perception: :func:`~trailmap.perception.stage.run_perception_stage` -> semantic clouds;
3. terrain: :func:`~trailmap.terrain.stage.run_terrain_stage` -> terrain clouds with Cg;
4. pairing: :func:`pair_keyframes`: each RGB-D frame with the terrain cloud nearest in time;
5. registration: :func:`~trailmap.mapping.registration.run_registration_stage` (ICP of the
   terrain cloud, odometry guess);
6. fusion: :func:`~trailmap.mapping.fusion.fuse_keyframe` (Cs, Cg kept apart), moved by the
   keyframe's correction;
7. map: :class:`~trailmap.mapping.global_map.GlobalMap` -> a
   :class:`~trailmap.types.TraversabilityMap` saved with
   :func:`~trailmap.mapping.store.save_map`, plus ``map.png`` (classes), ``map_traversability.png``
   (T at the run's w) and ``build.json`` (this report, per-keyframe registration).

Frames: ``map`` = the odometry frame (REP-105); ``start`` = the first odometry pose.
Memory stays bounded by the map's area: clouds are streamed, only the voxel maps persist.
"""

from __future__ import annotations

import time
from collections import defaultdict, deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from itertools import tee
from pathlib import Path
from typing import Any

import numpy as np

from trailmap.config import PipelineConfig
from trailmap.errors import InputError
from trailmap.fileio import write_json
from trailmap.io import (
    RGBDReport,
    ScanReport,
    iter_sensor_frames,
    load_tf,
    load_trajectory,
    open_log,
    resolve_extrinsic,
    roles_for,
    sensor_frame,
)
from trailmap.mapping.fusion import FusedCloud, fuse_keyframe
from trailmap.mapping.global_map import GlobalMap
from trailmap.mapping.registration import Registration, run_registration_stage
from trailmap.mapping.store import MCAP_NAME, META_NAME, NPZ_NAME, PLY_NAME, save_map
from trailmap.perception.segmenter import Segmenter, make_segmenter
from trailmap.perception.stage import PerceptionResult, run_perception_stage, with_poses
from trailmap.robot import load_profile
from trailmap.terrain.stage import TerrainResult, run_terrain_stage
from trailmap.types import LidarScan, RGBDFrame, TraversabilityMap

__all__ = [
    "BUILD_JSON",
    "CLASS_PNG",
    "TRAVERSABILITY_PNG",
    "BuildReport",
    "IcpStats",
    "Keyframe",
    "KeyframeRecord",
    "build_map",
    "pair_keyframes",
]

CLASS_PNG = "map.png"
TRAVERSABILITY_PNG = "map_traversability.png"
BUILD_JSON = "build.json"
TRAVERSABLE_T = 0.5  # the summary's "traversable" share counts points with T >= this
_BUFFER_LIMIT = 100  # items of one kind held while the other stage reads ahead


@dataclass(frozen=True)
class Keyframe:
    """An RGB-D frame's perception result with the terrain result nearest in time."""

    perception: PerceptionResult
    terrain: TerrainResult

    @property
    def stamp_ns(self) -> int:
        return self.perception.stamp_ns


@dataclass(frozen=True)
class KeyframeRecord:
    """Per-keyframe numbers: point counts, the registration's fitness, RMSE (m), whether ICP
    was accepted and why not, and the correction (4x4, map <- odometry-placed)."""

    stamp_ns: int
    terrain_stamp_ns: int
    semantic_points: int
    matched_points: int
    fitness: float
    rmse: float
    accepted: bool
    reason: str
    reused: bool
    correction: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class IcpStats:
    """ICP over the distinct registered clouds: runs, accepted, rejections by reason, mean
    fitness and RMSE (m) of the accepted runs, largest accepted step (m, deg) and the final
    correction's size against pure odometry (m, deg)."""

    registrations: int
    runs: int
    accepted: int
    rejected: dict[str, int]
    mean_fitness: float
    mean_rmse: float
    max_step_m: float
    max_step_deg: float
    final_correction_m: float
    final_correction_deg: float


@dataclass(frozen=True)
class BuildReport:
    """What a build-map run read, used, dropped (by reason), computed and wrote.

    ``stage_seconds``: exclusive wall time per stage (read = log reading and decoding);
    ``traversable_fraction``: share of map points with T(w) >= 0.5 at the run's ``weight``.
    """

    log: str
    out_dir: Path
    topics: dict[str, str]
    extrinsics: dict[str, str]
    segmenter: str
    weight: float
    frames_read: int
    frames_used: int
    frames_dropped: dict[str, int]
    scans_read: int
    scans_analysed: int
    scans_fused: int
    scans_dropped: dict[str, int]
    fused_points: int
    unmatched_points: int
    voxels: int
    map_points: int
    voxels_without_geometry: int
    traversable_fraction: float
    icp: IcpStats
    stage_seconds: dict[str, float]
    wall_s: float
    outputs: list[Path]
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["out_dir"] = str(self.out_dir)
        d["outputs"] = [str(p) for p in self.outputs]
        return d


class StageClock:
    """Exclusive wall time per stage: time inside a nested stage is not counted twice."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self._stack: list[float] = []

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        self._stack.append(0.0)
        try:
            yield
        finally:
            child = self._stack.pop()
            dt = time.perf_counter() - t0
            self.seconds[name] += dt - child
            if self._stack:
                self._stack[-1] += dt

    def wrap(self, items: Iterable, name: str) -> Iterator:
        """``items`` with the time spent producing each one charged to ``name``."""
        it = iter(items)
        while True:
            with self.stage(name):
                try:
                    item = next(it)
                except StopIteration:
                    return
            yield item


class _Demux:
    """Splits the one-pass sensor stream into RGB-D frames and LiDAR scans for two lazy
    consumers. While one consumer reads ahead the other kind is buffered, at most
    ``limit`` items (the oldest are then dropped and counted: a long gap of one sensor)."""

    def __init__(self, source: Iterable[RGBDFrame | LidarScan], limit: int = _BUFFER_LIMIT):
        self._src = iter(source)
        self._queues: dict[type, deque] = {RGBDFrame: deque(), LidarScan: deque()}
        self._done = False
        self.limit = limit
        self.overflow: dict[type, int] = {RGBDFrame: 0, LidarScan: 0}

    def _take(self, kind: type):
        wanted = self._queues[kind]
        while not wanted:
            if self._done:
                return None
            try:
                item = next(self._src)
            except StopIteration:
                self._done = True
                return None
            item_kind = LidarScan if isinstance(item, LidarScan) else RGBDFrame
            queue = self._queues[item_kind]
            queue.append(item)
            if item_kind is not kind and len(queue) > self.limit:
                queue.popleft()
                self.overflow[item_kind] += 1
        return wanted.popleft()

    def frames(self) -> Iterator[RGBDFrame]:
        while (item := self._take(RGBDFrame)) is not None:
            yield item

    def scans(self) -> Iterator[LidarScan]:
        while (item := self._take(LidarScan)) is not None:
            yield item


def pair_keyframes(
    perception: Iterable[PerceptionResult],
    terrain: Iterable[TerrainResult],
    max_dt_s: float,
    dropped: dict[str, int] | None = None,
) -> Iterator[Keyframe]:
    """Pair each perception result with the terrain result nearest in time (both streams in
    stamp order); frames without one within ``max_dt_s`` are dropped and counted in
    ``dropped["no terrain cloud in time"]``. Holds at most two terrain results."""
    max_dt = int(round(max_dt_s * 1e9))
    window: deque[TerrainResult] = deque()
    t_iter = iter(terrain)
    exhausted = False
    for p in perception:
        while not exhausted and (not window or window[-1].stamp_ns < p.stamp_ns):
            try:
                window.append(next(t_iter))
            except StopIteration:
                exhausted = True
        while len(window) >= 2 and window[1].stamp_ns <= p.stamp_ns:
            window.popleft()
        best = min(window, key=lambda r: abs(r.stamp_ns - p.stamp_ns), default=None)
        if best is None or abs(best.stamp_ns - p.stamp_ns) > max_dt:
            if dropped is not None:
                key = "no terrain cloud in time"
                dropped[key] = dropped.get(key, 0) + 1
            continue
        yield Keyframe(p, best)


def _icp_stats(regs: list[Registration]) -> IcpStats:
    distinct = [r for r in regs if not r.reused]
    runs = [r for r in distinct if r.ran_icp]
    ok = [r for r in distinct if r.accepted]
    rejected: dict[str, int] = {}
    for r in distinct:
        if r.reason not in ("ok", "first", "disabled"):
            rejected[r.reason] = rejected.get(r.reason, 0) + 1
    last = distinct[-1] if distinct else None
    nan = float("nan")
    return IcpStats(
        registrations=len(distinct),
        runs=len(runs),
        accepted=len(ok),
        rejected=rejected,
        mean_fitness=float(np.mean([r.fitness for r in ok])) if ok else nan,
        mean_rmse=float(np.mean([r.rmse for r in ok])) if ok else nan,
        max_step_m=max((r.step_translation_m for r in ok), default=0.0),
        max_step_deg=max((r.step_rotation_deg for r in ok), default=0.0),
        final_correction_m=last.correction_translation_m if last else 0.0,
        final_correction_deg=last.correction_rotation_deg if last else 0.0,
    )


def _render(folder: Path, tmap: TraversabilityMap) -> list[Path]:
    """Top-down PNGs of the map: class colours and T at the map's w, with the start."""
    from trailmap.planning.render import render_plan_png

    start = None if tmap.start is None else tmap.start[:3, 3]
    extent = float(np.ptp(tmap.points[:, :2], axis=0).max()) if len(tmap) else 0.0
    resolution = min(0.1, max(0.02, extent / 800.0))  # small maps get finer pixels
    outputs = []
    for name, colour_by in ((CLASS_PNG, "labels"), (TRAVERSABILITY_PNG, "traversability")):
        render_plan_png(
            folder / name,
            tmap.points,
            traversability=tmap.traversability(),
            labels=tmap.labels,
            colour_by=colour_by,
            start=start,
            resolution_m=resolution,
        )
        outputs.append(folder / name)
    return outputs


def build_map(
    log: Path | list[Path],
    cfg: PipelineConfig,
    out_dir: Path,
    *,
    overrides: Mapping[str, str] | None = None,
    segmenter_override: Segmenter | None = None,
    progress: Callable[[int, int | None], None] | None = None,
    recover: bool = False,
) -> BuildReport:
    """Build the global traversability map of ``log`` into the map folder ``out_dir``.

    ``cfg`` supplies every setting (segmenter, semantic cloud, terrain, ``mapping``, the
    fusion weight w stored with the map); ``overrides`` maps roles to topics;
    ``segmenter_override`` replaces the configured segmenter; ``progress(done, total)`` counts
    RGB-D frames. Both the camera (rgb, depth) and the LiDAR are required: a log without one
    raises a one-line :class:`InputError` naming the missing role, as does a missing model.
    """
    t_start = time.perf_counter()
    clock = StageClock()
    mp = cfg.mapping
    segmenter = segmenter_override or make_segmenter(cfg.segmenter)
    profile = load_profile(cfg.robot)
    sc_params = cfg.semantic_cloud
    if "robot_height" not in sc_params.model_fields_set:
        sc_params = sc_params.model_copy(update={"robot_height": profile.height})
    fallback = profile.extrinsics()

    reader = open_log(log, recover=recover)
    with reader:
        with clock.stage("read"):
            roles = roles_for(reader, overrides)
            for role in ("rgb", "depth", "lidar", "odometry"):
                roles.require(role)
            if segmenter.name == "labels":
                roles.require(
                    "labels", "or use --segmenter trailnet ('labels' reads ground-truth images)"
                )
            trajectory, pose_report = load_trajectory(reader, roles)
            tf = load_tf(reader, roles, dynamic=False)
        base = profile.base_frame
        lidar_frame = sensor_frame(reader, roles["lidar"], "velodyne")
        depth_frame = sensor_frame(reader, roles["depth"], "zed2i_left_camera_optical_frame")
        lidar_ext = resolve_extrinsic(tf, base, lidar_frame, fallback, role="lidar")
        cam_ext = resolve_extrinsic(tf, base, depth_frame, fallback, role="camera")
        rgb_total = reader.topics[roles["rgb"]].count if roles["rgb"] in reader.topics else None

        rgbd_report, scan_report = RGBDReport(), ScanReport()
        stream = iter_sensor_frames(
            reader, roles, trajectory=trajectory, rgbd_report=rgbd_report,
            scan_report=scan_report,
        )
        demux = _Demux(clock.wrap(stream, "read"))
        terrain_run = run_terrain_stage(demux.scans(), trajectory, lidar_ext.transform, cfg.terrain)
        tick = (lambda n: progress(n, rgb_total)) if progress is not None else None

        perception = run_perception_stage(
            with_poses(demux.frames(), trajectory), segmenter, cam_ext.transform, sc_params, tick
        )
        dropped_pairing: dict[str, int] = {}
        keyframes = pair_keyframes(
            clock.wrap(perception, "perception"),
            clock.wrap(terrain_run, "terrain"),
            mp.association.max_pair_dt_s,
            dropped_pairing,
        )
        # registration needs only the terrain part; tee in lockstep holds one keyframe
        kf_a, kf_b = tee(keyframes)
        registrations = clock.wrap(
            run_registration_stage((k.terrain for k in kf_b), mp.registration), "registration"
        )
        gmap = GlobalMap(mp.voxel_size_m)
        records: list[KeyframeRecord] = []
        regs: list[Registration] = []
        fused_points = unmatched = 0
        last_stamp = trajectory.start_ns
        for kf, reg in zip(kf_a, registrations, strict=True):
            with clock.stage("fusion"):
                terrain = kf.terrain
                fused: FusedCloud = fuse_keyframe(
                    kf.perception.cloud, terrain.cloud, terrain.cost, mp.association,
                    mp.semantic_cost,
                ).transformed(reg.correction)
            with clock.stage("map"):
                gmap.integrate(fused)
            n_match = int(fused.matched.sum())
            fused_points += len(fused)
            unmatched += len(fused) - n_match
            regs.append(reg)
            last_stamp = max(last_stamp, kf.stamp_ns)
            records.append(KeyframeRecord(
                kf.stamp_ns, terrain.stamp_ns, len(fused), n_match, reg.fitness, reg.rmse,
                reg.accepted, reg.reason, reg.reused,
                tuple(tuple(float(v) for v in row) for row in reg.correction),
            ))
        terrain_report = terrain_run.report

    if not records:
        raise InputError(
            f"{reader.name}: no RGB-D frame could be fused: {rgbd_report.frames} frames, "
            f"{terrain_report.processed} terrain clouds, none within "
            f"{mp.association.max_pair_dt_s} s of each other"
        )
    start = trajectory.transforms_at([trajectory.start_ns])[0]
    with clock.stage("map"):
        tmap = gmap.export(mp, weight=cfg.fusion.weight, start=start)
    if len(tmap) == 0:
        raise InputError(
            f"{reader.name}: the map is empty: {fused_points} fused points, {unmatched} without "
            f"a terrain point within {mp.association.radius_m} m"
        )

    icp = _icp_stats(regs)
    t = tmap.traversability()
    frames_dropped = {
        "RGB without depth": rgbd_report.unpaired_rgb,
        "outside pose coverage": rgbd_report.outside_pose,
        "before camera_info": rgbd_report.no_camera_info,
        "late": rgbd_report.late,
        "corrupt": rgbd_report.corrupt,
        "sensor gap (buffer)": demux.overflow[RGBDFrame],
        **dropped_pairing,
    }
    scans_dropped = {
        "outside pose coverage": scan_report.outside_pose + terrain_report.no_pose,
        "corrupt": scan_report.corrupt,
        "late": scan_report.late,
        "sensor gap (buffer)": demux.overflow[LidarScan],
    }
    notes = [*pose_report.lines(), *rgbd_report.lines(),
             *scan_report.lines(), *terrain_report.notices]
    if icp.rejected:
        notes.append("ICP rejected (odometry kept): " + ", ".join(
            f"{n} {k}" for k, n in icp.rejected.items()))
    outputs: list[Path] = []
    report_args: dict[str, Any] = dict(
        log=reader.name,
        out_dir=Path(out_dir),
        topics=dict(roles.topics),
        extrinsics={"lidar": lidar_ext.source, "camera": cam_ext.source},
        segmenter=segmenter.fingerprint(),
        weight=float(cfg.fusion.weight),
        frames_read=rgbd_report.rgb,
        frames_used=len(records),
        frames_dropped={k: int(v) for k, v in frames_dropped.items() if v},
        scans_read=scan_report.messages,
        scans_analysed=terrain_report.processed,
        scans_fused=len({r.terrain_stamp_ns for r in records}),
        scans_dropped={k: int(v) for k, v in scans_dropped.items() if v},
        fused_points=fused_points,
        unmatched_points=unmatched,
        voxels=len(gmap),
        map_points=len(tmap),
        voxels_without_geometry=gmap.voxels_without_geometry,
        traversable_fraction=float(np.mean(t >= TRAVERSABLE_T)),
        icp=icp,
        notes=notes,
    )
    with clock.stage("write"):
        meta = {
            "log": reader.name,
            "segmenter": segmenter.fingerprint(),
            "mapping": mp.model_dump(mode="json"),
            "frames_used": len(records),
            "icp_mean_fitness": icp.mean_fitness,
        }
        folder = save_map(tmap, out_dir, stamp_ns=last_stamp, meta=meta)
        outputs.extend(folder / n for n in (NPZ_NAME, PLY_NAME, MCAP_NAME, META_NAME))
        outputs.extend(_render(folder, tmap))
        outputs.append(folder / BUILD_JSON)
    report = BuildReport(
        **report_args,
        stage_seconds={k: round(v, 3) for k, v in clock.seconds.items()},
        wall_s=time.perf_counter() - t_start,
        outputs=outputs,
    )
    data = report.as_dict()
    data["keyframes"] = [asdict(r) for r in records]
    write_json(folder / BUILD_JSON, data)
    return report
