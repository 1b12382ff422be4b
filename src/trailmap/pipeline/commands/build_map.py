"""``trailmap build-map``: a log -> the global traversability map folder."""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from trailmap.evaluation.build_truth import evaluate_build, find_build_truth
from trailmap.pipeline import outputs
from trailmap.pipeline.context import RunContext
from trailmap.pipeline.executor import Executor, LocalExecutor
from trailmap.pipeline.graph import checked_model
from trailmap.pipeline.keys import graph_keys
from trailmap.pipeline.opened_log import open_run_log
from trailmap.pipeline.report import BuildResult, build_report

__all__ = ["BUILD_STAGES", "build_map"]

BUILD_STAGES = ("perception", "terrain", "fusion", "registration", "map")


def build_map(
    ctx: RunContext,
    log: str | Path | list[Path],
    out_dir: str | Path | None = None,
    *,
    overrides: Mapping[str, str] | None = None,
    recover: bool = False,
    pose_source: str | None = None,
    lidar_model: str | None = None,
    executor: Executor | None = None,
) -> BuildResult:
    """Build the global traversability map of ``log`` into the map folder ``out_dir``
    (None: compute and return it without writing). Needs the camera (rgb, depth), the
    LiDAR and a pose source (``pose_source``: see ``trailmap.io.POSE_SOURCE_HELP``; default
    auto); a log without one raises a one-line InputError naming what is missing.
    ``lidar_model`` names the LiDAR of a packet-only log (default: from the packets);
    ``executor`` runs the stage graph (default: a :class:`LocalExecutor`)."""
    from trailmap.io.logbase import display_name
    from trailmap.io.reader import detect_format

    t_start = time.perf_counter()
    cfg = ctx.config
    if out_dir is not None:
        outputs.check_output_folder(out_dir, "map", ctx.overwrite)
    paths = [Path(p) for p in (log if isinstance(log, list | tuple) else [log])]
    for path in paths:
        detect_format(path)  # a missing log is said before the model is loaded
    checked_model(cfg.segmenter.model)  # a bad model fails before any reading
    executor = executor or LocalExecutor()
    # the model loads (torch's import, the checkpoint) while the log's index and trajectory
    # are read, unless the cache suggests a rebuild; a bad model is raised before the first
    # frame is
    executor.prepare(ctx, BUILD_STAGES, log_name=display_name(paths))
    truth = find_build_truth(log)  # None unless a recording with ground truth
    lg = open_run_log(ctx, log, overrides, recover, ("rgb", "depth", "lidar"),
                      ctx.graph["perception"].topics + ctx.graph["terrain"].topics,
                      pose_source, lidar_model)
    with lg.reader:
        keys = graph_keys(ctx.graph, cfg, lg.key_inputs(None), BUILD_STAGES)
        run = executor.run(ctx, lg, keys, BUILD_STAGES)
        odometry = lg.trajectory if truth is not None else None
    regs, tmap, stats = run.registrations, run.map, run.map_stats
    assert regs is not None and tmap is not None and stats is not None and run.fusion
    kf_terrain = run.fusion["terrain_stamps"]

    # the report and the outputs at the run's w
    report, keyframes = build_report(ctx, lg, run.summaries, run.fusion, regs, tmap, stats)
    # fusion and registration ran beside the sensor branches (a cold build) or after them
    report["fusion_beside_branches"] = run.fusion_beside_branches
    report["duration_s"] = lg.reader.duration_s  # the log's span (s)
    report["truth"] = None
    if truth is not None:  # against the ground truth
        with ctx.clock.stage("truth"):
            judged = evaluate_build(
                truth, odometry, kf_terrain,
                np.stack([regs[s].correction for s in kf_terrain]), tmap.points, tmap.labels)
        report["truth"] = {**judged.report, "lines": judged.lines}
    report["cache"] = {"root": None if ctx.cache.ephemeral else str(ctx.cache.root),
                       "keys": keys}
    written: list[Path] = []
    if out_dir is not None:
        report["out_dir"] = str(out_dir)
        with ctx.clock.stage("write"):
            ctx.progress.start("write", None, "files")
            meta = {"log": lg.reader.name, "segmenter": report["segmenter"],
                    "mapping": cfg.mapping.model_dump(mode="json"),
                    "frames_used": report["frames_used"]}
            full = {**report, "stage_seconds": ctx.stage_seconds(),
                    "wall_s": time.perf_counter() - t_start, "keyframes": keyframes}
            written = outputs.write_map_folder(
                out_dir, tmap, stamp_ns=int(stats["last_stamp_ns"]), meta=meta,
                report=outputs.strict_json(full), config=cfg.model_dump(mode="json"),
                overwrite=ctx.overwrite,
            )
            ctx.progress.done("write")
    report["outputs"] = [str(p) for p in written]
    report["stage_seconds"] = ctx.stage_seconds()
    report["wall_s"] = time.perf_counter() - t_start
    return BuildResult(report, tmap, dict(ctx.counters), written, list(report["notes"]))
