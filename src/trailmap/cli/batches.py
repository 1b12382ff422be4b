"""`trailmap batch`: many logs, one map folder each, on local processes or a Ray cluster."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from trailmap.cli.common import (
    OUTPUTS,
    WHERE,
    CacheDir,
    ConfigFile,
    ExecutorName,
    Jobs,
    NoCache,
    RayAddress,
    Recover,
    app,
    available_cpus,
    check_jobs,
    check_paths,
    console,
    load_cli_config,
    open_task_pool,
    out,
    progress_bar,
    user_errors,
)
from trailmap.errors import TasksFailedError, TrailmapError


@app.command(epilog="Example: trailmap batch drives/*.mcap --out out/batch --jobs 2")
@user_errors
def batch(
    logs: Annotated[list[Path], typer.Argument(
        help="logs, one map each (an MCAP or ROS1 bag file, or a ROS2 bag folder)")],
    out_dir: Annotated[
        Path, typer.Option("--out", "-o", rich_help_panel=OUTPUTS,
                           help="batch folder: a map folder per log and the summary "
                           "(batch.md / .csv / .json); an earlier batch's is resumed")
    ] = Path("out/batch"),
    config: ConfigFile = None,
    jobs: Jobs = 1,
    executor: ExecutorName = "local",
    ray_address: RayAddress = None,
    cpus_per_log: Annotated[
        float, typer.Option(min=0.1, rich_help_panel=WHERE,
                            help="CPUs a log's task asks of Ray (>= 2: its branches side by "
                            "side)")
    ] = 1.0,
    recover: Recover = False,
    cache_dir: CacheDir = None,
    no_cache: NoCache = False,
) -> None:
    """Build the map of each log (a failed log is reported, the batch goes on)."""
    from trailmap.pipeline import StageCache
    from trailmap.pipeline.commands.batch import batch as run_batch

    if executor == "local":
        jobs = check_jobs(jobs)
        cpus_per_log = max(1, available_cpus() // jobs)
    elif jobs != 1:
        raise TrailmapError("--jobs: only with --executor local (Ray places the tasks: see "
                            "--cpus-per-log)")
    check_paths([out_dir], [*logs, config], cache_dir=cache_dir, no_cache=no_cache,
                cache_beside=out_dir)
    cfg = load_cli_config(config)
    root = None if no_cache else (cache_dir or StageCache.default_root(out_dir))
    pool = open_task_pool(executor, jobs, ray_address, cpus_per_log)
    try:
        with progress_bar() as bar:
            task = bar.add_task(f"batch ({pool.label})", total=len(logs))

            def on_row(row, done: int, total: int) -> None:
                bar.advance(task)
                if row.status == "failed":
                    console.print(f"[yellow]note:[/] {escape(row.name)}: failed "
                                  f"({escape(row.reason)})",
                                  highlight=False)

            result = run_batch(cfg, logs, out_dir, pool=pool, cache_root=root,
                               cpus_per_log=cpus_per_log, recover=recover, on_row=on_row)
    finally:
        pool.close()
    table = Table(title=f"batch of {len(result.rows)} logs ({result.executor}, "
                  f"{result.wall_s:.1f} s)", show_edge=False)
    table.add_column("log", overflow="fold")
    for col in ("status", "duration s", "map points", "APE m", "classes %", "wall s"):
        table.add_column(col, justify="right")
    for r in result.rows:
        table.add_row(
            r.name, r.status, "-" if r.duration_s is None else f"{r.duration_s:.1f}",
            "-" if r.map_points is None else str(r.map_points),
            "-" if r.ape_m is None else f"{r.ape_m:.3f}",
            "-" if r.map_class_accuracy is None else f"{100 * r.map_class_accuracy:.1f}",
            "-" if r.wall_s is None else f"{r.wall_s:.1f}")
    out.print(table)
    out.print(f"wrote {out_dir}/ (a map folder per log, "
              f"{', '.join(p.name for p in result.files)})")
    if result.failed:
        raise TasksFailedError(f"{len(result.failed)} of {len(result.rows)} logs failed "
                               f"(reasons in {out_dir}/batch.md); the other maps are written")
