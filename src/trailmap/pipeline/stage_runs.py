"""The stage runs: each stage of :data:`~trailmap.pipeline.graph.GRAPH` between the stage
packages and the cache. A run takes the run's context (config, cache, counters, progress),
its cache entry (and the chunks already in it) and, where a stage keeps state, resumes from the
entry's last snapshot; it encodes with the stage's declared codec. An executor
(:mod:`trailmap.pipeline.executor`) decides where and in which order they run."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from typing import Any

import numpy as np

from trailmap.io import EncodedRGBDFrame
from trailmap.mapping.fusion import FusedCloud, fuse_keyframe, pair_keyframes, semantic_cost
from trailmap.mapping.global_map import GlobalMap
from trailmap.mapping.registration import Registration, RegistrationStage
from trailmap.pipeline.cache import CacheCorruption, CacheEntry
from trailmap.pipeline.chunked import ChunkedRun, resume_point
from trailmap.pipeline.codecs import FusedKeyframe
from trailmap.pipeline.context import RunContext
from trailmap.pipeline.graph import scan_sample, semantic_cloud_params
from trailmap.pipeline.opened_log import OpenedLog
from trailmap.records import TerrainResult
from trailmap.runtime import StageProcess
from trailmap.terrain.stage import StageReport, TerrainStage
from trailmap.types import LidarScan, RGBDFrame, SemanticCloud, TerrainCloud, TraversabilityMap

__all__ = [
    "fusion_from_cache",
    "fusion_run",
    "global_map",
    "perception_run",
    "prepared_map",
    "registration_finish",
    "registration_from_cache",
    "registration_run",
    "terrain_run",
    "without_cloud",
]


def perception_run(ctx: RunContext, lg: OpenedLog, entry: CacheEntry, chunks: int,
                   names: list[str], segmenter: Any = None) -> ChunkedRun:
    """The perception stage over the log's RGB-D frames, fed encoded (keyframes by motion,
    within the trajectory), resumed after the entry's complete chunks; ``segmenter``: one
    already loaded (None: made here from the config). Only the keyframes are decoded: a frame
    the selection passes over is never looked at (a corrupt one among them counts as not a
    keyframe), and a keyframe that does not decode (counted corrupt) is taken back from the
    selection, which then chooses as if that frame had not been in the log."""
    from trailmap.perception.segmenter import make_segmenter
    from trailmap.perception.stage import KeyframeSelector, perceive_frame

    cfg = ctx.config
    trajectory = lg.trajectory
    cam = lg.extrinsic("camera", "zed2i_left_camera_optical_frame")
    sc = semantic_cloud_params(cfg, lg.profile)
    segmenter = segmenter or make_segmenter(cfg.segmenter)
    counter = ctx.counters["perception"]
    select = KeyframeSelector.from_params(sc)  # every frame unless configured

    def keyframe(enc: EncodedRGBDFrame) -> tuple[RGBDFrame, np.ndarray] | None:
        """(the frame decoded, T_map_base) of a keyframe within the trajectory (advancing the
        selection), else None."""
        stamp = [enc.stamp_ns]
        if not bool(trajectory.covers(stamp)[0]):
            return None
        t_mb = trajectory.transforms_at(stamp)[0]
        if not select.accept(t_mb):
            return None
        frame = enc.decode()
        if frame is None:
            select.retract()
            return None
        return frame, t_mb

    def compute(enc: EncodedRGBDFrame) -> SemanticCloud | None:
        taken = keyframe(enc)
        if taken is None:
            return None
        counter.computed += 1
        return perceive_frame(taken[0], taken[1], segmenter, cam.transform, sc).cloud

    keyframes = {"distance_m": sc.keyframe_distance_m, "angle_deg": sc.keyframe_angle_deg,
                 "enabled": sc.keyframe_selection}
    decl = ctx.graph["perception"]
    return ChunkedRun(entry, "perception", chunks, names, compute,
                      lambda enc: keyframe(enc) is not None, decl.codec.encode,
                      chunk_items=decl.chunk_items, decodes=True,
                      summary={"extrinsic": cam.source, "segmenter": segmenter.fingerprint(),
                               "keyframe_selection": lambda: {
                                   **keyframes, "used": select.accepted,
                                   "skipped": select.skipped}})


def terrain_run(ctx: RunContext, lg: OpenedLog, entry: CacheEntry, chunks: int,
                names: list[str], *, deskew: bool | None,
                worker: StageProcess | None = None) -> ChunkedRun:
    """The terrain stage over the log's scans, resumed from the entry's last state
    snapshot; ``worker``: the TerrainStage built in that process of its own (the parallel
    build's LiDAR branch, which then holds the GIL only to decode and store)."""
    trajectory = lg.trajectory
    ext = lg.extrinsic("lidar", "velodyne")
    args = (trajectory, ext.transform, ctx.config.terrain, deskew, scan_sample(ctx.config))
    # from the worker, the clouds come in whole millimetres as the cache keeps them (float32
    # near the origin) and without Cg (computed from the heights wherever a result is read
    # as the cache gives it back): 40 % of the float64 bytes through the pipe and held here
    stage: Any = worker.build(TerrainStage, *args, True) if worker else TerrainStage(*args)
    counter = ctx.counters["terrain"]

    def report() -> StageReport:
        return worker.attribute("report") if worker else stage.report

    ctx.clock.parts["terrain analyser"] = (
        "terrain", lambda: worker.attribute("analyser_cpu_s") if worker else stage.analyser_cpu_s)

    chunks, names, arrays = resume_point(entry, chunks, names)
    if arrays is not None:
        stage.restore({k: v for k, v in arrays.items() if k != "_report"})
        restored = StageReport(**json.loads(str(arrays["_report"])))
        if worker:
            worker.set_attribute("report", restored)
        else:
            stage.report = restored

    def compute(scan: LidarScan) -> TerrainResult | None:
        result = stage.process(scan)
        counter.computed += result is not None
        return result

    def covered(scan: LidarScan) -> bool:
        return bool(trajectory.covers([int(scan.stamp_ns)])[0])

    def snapshot_state() -> dict[str, np.ndarray]:
        return {**stage.state(),
                "_report": np.array(json.dumps(dataclasses.asdict(report())))}

    decl = ctx.graph["terrain"]
    return ChunkedRun(entry, "terrain", chunks, names, compute, covered, decl.codec.encode,
                      chunk_items=decl.chunk_items, state=snapshot_state,
                      summary={"extrinsic": ext.source, "lidar_topic": lg.roles["lidar"],
                                "report": lambda: dataclasses.asdict(report())},
                      background=True)  # its codec sorts each chunk's points: beside the stage


def fusion_from_cache(ctx: RunContext, key: str, p_entry: CacheEntry, t_entry: CacheEntry,
                      log_name: str, log_s: float | None = None) -> dict[str, Any]:
    """The fusion stage over the perception and terrain entries (its own entry when complete);
    returns its summary: pair each semantic cloud with the terrain cloud nearest in time and
    associate."""
    done = ctx.done("fusion", key)
    if done is not None:
        ctx.take_cached("fusion", done)
        return done.summary
    entry, chunks, names = ctx.entry("fusion", key, log_name, log_s)
    cost = ctx.config.terrain.cost
    dropped: dict[str, int] = {}
    perception = ctx.read_entry(p_entry, ctx.graph["perception"].codec.decode)
    terrain = ctx.read_entry(t_entry, lambda a: ctx.graph["terrain"].codec.decode(a, cost))
    pairs = pair_keyframes(perception, terrain, ctx.config.mapping.association.max_pair_dt_s,
                           dropped)
    ctx.progress.start("fusion", int(p_entry.manifest["items"]), ctx.graph["fusion"].unit)
    feed, finish = fusion_run(ctx, entry, chunks, names)
    for pair in pairs:
        feed(pair)
    return finish(dropped)


def fusion_run(ctx: RunContext, entry: CacheEntry, chunks: int, names: list[str]
               ) -> tuple[Callable[[tuple], None], Callable[[dict[str, int]], dict]]:
    """(feed, finish) of the fusion stage: ``feed`` fuses one (semantic cloud, terrain
    result) pair (pairs in stamp order; the first chunks already in the entry are passed
    over), ``finish(dropped)`` stores the rest and returns the stage's summary."""
    mp = ctx.config.mapping
    counter = ctx.counters["fusion"]
    records: list[dict[str, Any]] = []

    def compute(pair) -> FusedKeyframe:
        semantic, terrain_result = pair
        counter.computed += 1
        with ctx.clock.stage("fusion"):
            fused = fuse_keyframe(semantic, terrain_result.cloud, terrain_result.cost,
                                  mp.association)
        return FusedKeyframe(fused.stamp_ns, fused.terrain_stamp_ns, fused.points,
                             fused.labels, fused.geometric_cost, fused.match_distance)

    decl = ctx.graph["fusion"]
    run = ChunkedRun(entry, "fusion", chunks, names, compute, lambda _p: True,
                     decl.codec.encode, chunk_items=decl.chunk_items)
    if run.skip:
        counter.cached += run.skip
        ctx.progress.cached("fusion", run.skip, "keyframes resumed")

    def feed(pair) -> None:
        semantic, terrain_result = pair
        records.append({"stamp_ns": int(semantic.stamp_ns),
                        "terrain_stamp_ns": int(terrain_result.stamp_ns),
                        "semantic_points": len(semantic)})
        ctx.progress.advance("fusion")
        run.feed(pair)

    def finish(dropped: dict[str, int]) -> dict[str, Any]:
        stamps = sorted({r["terrain_stamp_ns"] for r in records})
        summary = run.finish({"keyframes": records, "dropped": dropped,
                              "terrain_stamps": stamps})
        ctx.progress.done("fusion")
        return summary

    return feed, finish


def registration_from_cache(ctx: RunContext, key: str, t_entry: CacheEntry, log_name: str,
                            log_s: float | None = None) -> dict[int, Registration]:
    """The registration stage over the terrain entry (its own entry when complete); returns
    every scan's registration by stamp."""
    decl = ctx.graph["registration"]
    done = ctx.done("registration", key)
    if done is not None:
        regs = list(ctx.read_entry(done, decl.codec.decode))
        ctx.counters["registration"].cached += len(regs)
        ctx.progress.cached("registration", len(regs), decl.unit)
        return {r.stamp_ns: r for r in regs}
    entry, chunks, names = ctx.entry("registration", key, log_name, log_s)
    cost = ctx.config.terrain.cost
    clouds = ctx.read_entry(t_entry, lambda a: ctx.graph["terrain"].codec.decode(a, cost))
    ctx.progress.start("registration", int(t_entry.manifest["items"]), decl.unit)
    run = registration_run(ctx, entry, chunks, names)
    for result in clouds:
        run.feed(result)
        ctx.progress.advance("registration")
    return registration_finish(ctx, run, entry)


def registration_run(ctx: RunContext, entry: CacheEntry, chunks: int, names: list[str],
                     worker: StageProcess | None = None) -> ChunkedRun:
    """The registration stage over every terrain result in stamp order, resumed from the
    entry's last state snapshot. Every scan, not only those of the fused RGB-D frames: the
    sweeps registered before a scan are its target, and registering at the LiDAR's rate
    keeps that map dense and the steps small whatever keyframe selection fuses (see
    docs/pipeline.md). ``worker``: a RegistrationStage in a process of its own (a cold
    build's, see :class:`~trailmap.pipeline.branches.Join`)."""
    chunks, names, arrays = resume_point(entry, chunks, names)
    params = ctx.config.mapping.registration
    stage = worker or RegistrationStage(params)
    if arrays is not None:
        stage.restore(arrays)
    counter = ctx.counters["registration"]
    # with the scan as source the stage reads stamp, sensor pose and scan sample only:
    # the terrain cloud stays here instead of being sent to the worker
    slim = worker is not None and params.source == "scan"

    def compute(result: TerrainResult) -> Registration:
        counter.computed += 1
        with ctx.clock.stage("registration"):
            return stage.process(without_cloud(result) if slim else result)

    decl = ctx.graph["registration"]
    run = ChunkedRun(entry, "registration", chunks, names, compute, lambda _r: True,
                     decl.codec.encode, chunk_items=decl.chunk_items, state=stage.state)
    if run.skip:
        counter.cached += run.skip
        ctx.progress.cached("registration", run.skip, "scans resumed")
    return run


def registration_finish(ctx: RunContext, run: ChunkedRun, entry: CacheEntry
                        ) -> dict[int, Registration]:
    """Store the rest of a registration run; every scan's registration by stamp, as the cache
    gives it back."""
    run.finish({})
    ctx.progress.done("registration")
    decode = ctx.graph["registration"].codec.decode
    return {r.stamp_ns: r for r in ctx.read_entry(entry, decode)}


def global_map(ctx: RunContext, key: str, fusion_key: str, regs: dict[int, Registration],
               sensor: dict[str, dict[str, Any]], log_name: str, log_s: float | None = None
               ) -> tuple[TraversabilityMap, dict[str, Any]]:
    """The map stage: every fused keyframe, moved by its scan's correction, into the global
    voxel map (Cs from the labels and the cost table); returns the map at the config's w and
    its build figures."""
    mp = ctx.config.mapping
    w = ctx.config.fusion.weight
    decl = ctx.graph["map"]
    entry = ctx.done("map", key)
    if entry is not None:
        try:
            arrays = next(entry.iter_chunks())
            ctx.counters["map"].cached += 1
            ctx.progress.cached("map", 1, decl.unit)
            return decl.codec.decode(arrays, w)
        except CacheCorruption as exc:
            ctx.damaged("map", exc.path, exc.why)
    entry, _chunks, _names = ctx.entry("map", key, log_name, log_s)
    entry.truncate(0)
    f_entry = ctx.cache.entry("fusion", fusion_key)
    ctx.progress.start("map", int(f_entry.manifest["items"]), ctx.graph["fusion"].unit)
    gmap = GlobalMap(mp.voxel_size_m)
    fused_points = unmatched = 0
    last = int(sensor["perception"]["start_ns"])
    with ctx.clock.stage("map"):
        for kf in ctx.read_entry(f_entry, ctx.graph["fusion"].codec.decode):
            cloud = FusedCloud(kf.stamp_ns, kf.terrain_stamp_ns, "map", kf.points,
                               kf.labels, semantic_cost(kf.labels, mp.semantic_cost),
                               kf.geometric_cost, kf.match_distance)
            gmap.integrate(cloud.transformed(regs[kf.terrain_stamp_ns].correction))
            fused_points += len(kf)
            unmatched += int(np.count_nonzero(~np.isfinite(kf.geometric_cost)))
            last = max(last, kf.stamp_ns)
            ctx.progress.advance("map")
        start = np.asarray(sensor["perception"]["start_pose"], dtype=np.float64)
        tmap = gmap.export(mp, weight=w, start=start)
    ctx.counters["map"].computed += 1
    stats = {"voxels": len(gmap), "voxels_without_geometry": gmap.voxels_without_geometry,
             "fused_points": fused_points, "unmatched_points": unmatched,
             "last_stamp_ns": last}
    name = entry.write_chunk(0, decl.codec.encode(tmap, stats))
    entry.finish([name], 1, {})
    ctx.progress.done("map")
    return tmap, stats


def prepared_map(ctx: RunContext, points, traversability, params, labels):
    """:func:`~trailmap.planning.rrt_star.prepare_map` through the cache (stage
    ``planning``: one entry per map content, w and preparation settings); the ``prepare``
    callback of :func:`~trailmap.planning.stage.run_plan`."""
    from trailmap.planning.rrt_star import prepare_map, prepared_map_key

    decl = ctx.graph["planning"]
    key = prepared_map_key(points, traversability, params, labels)
    counter = ctx.counters["planning"]
    with ctx.writing({"planning": key}, ("planning",)):  # sweep workers share the entries
        entry = ctx.cache.entry("planning", key)
        if entry.complete and "planning" not in ctx.force:
            try:
                pmap = decl.codec.decode(next(entry.iter_chunks()))
                counter.cached += 1
                return pmap
            except CacheCorruption as exc:
                ctx.damaged("planning", exc.path, exc.why)
        pmap = prepare_map(points, traversability, params, labels)
        counter.computed += 1
        entry.clear()
        entry.start({"log": "map"})
        entry.finish([entry.write_chunk(0, decl.codec.encode(pmap))], 1, {})
    return pmap


def without_cloud(result: TerrainResult) -> TerrainResult:
    """``result`` with an empty terrain cloud (what registration from the scan sample sends)."""
    cloud = TerrainCloud(result.stamp_ns, result.cloud.frame_id, np.zeros((0, 3)), np.zeros(0))
    return dataclasses.replace(result, cloud=cloud, cost=np.zeros(0))
