"""``trailmap terrain``: the terrain stage alone, a log -> terrain clouds (MCAP)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from trailmap.evaluation.ground_truth import find_truth
from trailmap.io import ScanReport
from trailmap.io.writer import check_output_log
from trailmap.pipeline import outputs
from trailmap.pipeline.context import RunContext
from trailmap.pipeline.executor import Executor, LocalExecutor
from trailmap.pipeline.keys import graph_keys
from trailmap.pipeline.opened_log import open_run_log
from trailmap.pipeline.report import TerrainRun, report_lines
from trailmap.records import TerrainResult

__all__ = ["terrain"]


def terrain(
    ctx: RunContext,
    log: str | Path | list[Path],
    out: str | Path | None = None,
    *,
    overrides: Mapping[str, str] | None = None,
    deskew: bool | None = None,
    recover: bool = False,
    truth: bool = True,
    on_result: Callable[[TerrainResult], None] | None = None,
    pose_source: str | None = None,
    lidar_model: str | None = None,
    executor: Executor | None = None,
) -> TerrainRun:
    """The terrain stage alone; the terrain clouds written to ``out`` (MCAP) when given.
    With ``truth`` and a recording with ground truth, the figures against it. ``executor`` runs
    the stage graph (default: a :class:`~trailmap.pipeline.executor.LocalExecutor`)."""
    cfg = ctx.config
    decl = ctx.graph["terrain"]
    if out is not None:
        check_output_log(out, "mcap", overwrite=ctx.overwrite)
    executor = executor or LocalExecutor()
    executor.prepare(ctx, ("terrain",))
    lg = open_run_log(ctx, log, overrides, recover, ("lidar",), decl.topics, pose_source,
                      lidar_model)
    with lg.reader:
        keys = graph_keys(ctx.graph, cfg, lg.key_inputs(deskew), ("terrain",))
        summary = executor.run(ctx, lg, keys, ("terrain",), deskew=deskew).summaries["terrain"]
        trajectory = lg.trajectory
    entry = ctx.cache.entry("terrain", keys["terrain"])
    threshold = cfg.terrain.cost.threshold
    check = None
    if truth:
        from trailmap.evaluation.terrain_truth import TerrainTruthCheck

        found = find_truth(log)
        check = None if found is None else TerrainTruthCheck(found, threshold=threshold)
    run = TerrainRun(lg.reader.name, None, summary["lidar_topic"], summary["extrinsic"],
                     summary["scans"], summary["report"], threshold=threshold)
    run.notes = [*summary.get("read_lines", []), *summary["pose_lines"],
                 *report_lines(ScanReport, summary["scans"]),
                 *summary["report"]["notices"], *ctx.notes]

    def each(result: TerrainResult) -> None:
        run.points += len(result.cloud)
        run.above_threshold += int(np.count_nonzero(result.cloud.height > threshold))
        if check is not None:
            check.add(result)
        if on_result is not None:
            on_result(result)

    results = ctx.read_entry(entry, lambda a: decl.codec.decode(a, cfg.terrain.cost))
    if out is not None:
        with ctx.clock.stage("write"):
            run.out = outputs.write_terrain_mcap(out, results, trajectory, each,
                                                 overwrite=ctx.overwrite)
    else:
        for r in results:
            each(r)
    if check is not None:
        run.truth_lines = check.report().lines()
    return run
