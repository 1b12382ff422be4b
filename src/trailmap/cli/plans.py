"""`trailmap plan` and `trailmap sweep-weights`: waypoints and the weight study."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from trailmap.cli.common import (
    INPUTS,
    OUTPUTS,
    SETTINGS,
    CacheDir,
    CliProgress,
    ConfigFile,
    ExecutorName,
    Jobs,
    NoCache,
    Overwrite,
    RayAddress,
    Recover,
    app,
    check_jobs,
    check_paths,
    check_point,
    choice_type,
    console,
    field_choices,
    field_default,
    load_cli_config,
    open_pipeline,
    open_task_pool,
    out,
    shipped_help,
    user_errors,
)
from trailmap.errors import TrailmapError
from trailmap.perception.params import SegmenterParams
from trailmap.planning.params import PlannerParams


@app.command(epilog="Example: trailmap plan --map out/map --goal -35.0 -37.6 2.0")
@user_errors
def plan(
    goal: Annotated[
        tuple[float, float, float],
        typer.Option("--goal", metavar="X Y Z", rich_help_panel=INPUTS,
                     help="goal in the map frame (m)", show_default=False),
    ],
    map_dir: Annotated[
        Path,
        typer.Option("--map", rich_help_panel=INPUTS,
                     help="map folder written by `trailmap build-map` (or its map.npz)"),
    ] = Path("out/map"),
    start: Annotated[
        tuple[float, float, float] | None,
        typer.Option("--start", metavar="X Y Z", rich_help_panel=INPUTS,
                     help="start in the map frame (m); default: the map's start"),
    ] = None,
    weight: Annotated[
        float | None,
        typer.Option(min=0.0, max=1.0, rich_help_panel=SETTINGS,
                     help="semantic weight w (default: the map's w)"),
    ] = None,
    seed: Annotated[
        int | None, typer.Option(rich_help_panel=SETTINGS,
                                 help="seed of the RRT* sampler (default: the config's "
                                 f"planner.seed, {field_default(PlannerParams, 'seed')})")
    ] = None,
    out_dir: Annotated[
        Path | None,
        typer.Option("--out", rich_help_panel=OUTPUTS,
                     help="plan folder to write (default: plan/ beside the map folder)"),
    ] = None,
    overwrite: Overwrite = False,
    time_budget: Annotated[
        float | None,
        typer.Option("--time-budget", min=0.001, rich_help_panel=SETTINGS,
                     help="search time limit in s (default: the config's planner.time_budget_s, "
                     f"{field_default(PlannerParams, 'time_budget_s'):g}; none when only "
                     "--iterations is given)"),
    ] = None,
    iterations: Annotated[
        int | None,
        typer.Option(min=1, rich_help_panel=SETTINGS, help="sample limit (default: the "
                     "config's planner.max_iterations, "
                     f"{field_default(PlannerParams, 'max_iterations')}); alone it gives a "
                     "repeatable plan"),
    ] = None,
    config: Annotated[
        str | None,
        typer.Option(rich_help_panel=SETTINGS,
                     help=shipped_help("config", "pipeline config (its planner, waypoints and "
                                       "follower sections)", "default")),
    ] = None,
    cache_dir: CacheDir = None,
    no_cache: NoCache = False,
) -> None:
    """Plan waypoints from the start to a goal on a traversability map (RRT*), with MCAP + PNG."""
    from trailmap.planning.stage import GoalUnreachableError, unreachable_message

    check_point("--goal", goal)
    check_point("--start", start)
    check_paths([out_dir], [map_dir, config])
    limits: dict[str, object] = {"planner__seed": seed}
    if iterations is not None:
        limits["planner__max_iterations"] = iterations
    cfg = load_cli_config(config, **limits)
    if iterations is not None:  # an iteration limit alone has no time limit
        cfg = cfg.model_copy(update={"planner": cfg.planner.model_copy(
            update={"time_budget_s": time_budget})})
    elif time_budget is not None:
        cfg = cfg.with_options(planner__time_budget_s=time_budget)
    import time

    last = [0.0]

    def improved(cost: float, path, t: float) -> None:
        now = time.monotonic()
        if now - last[0] >= (0.25 if console.is_terminal else 1.0):
            last[0] = now
            text = f"RRT*: best cost {cost:.2f} after {t:.2f} s"
            if console.is_terminal:
                status.update(text)
            else:
                console.print(text, highlight=False)

    with console.status(f"loading the map {map_dir}") as status, open_pipeline(
        cfg, map_dir, cache_dir, no_cache, None, None, overwrite
    ) as pipe:
        outcome, paths = pipe.plan(map_dir, goal, start, weight, out_dir,
                                   progress_text=status.update, on_improve=improved)
    p = outcome.plan
    first = p.timing.first_solution_s

    def xyz(v) -> str:
        return "(" + ", ".join(f"{round(float(c), 2) + 0.0:.2f}" for c in v) + ")"

    verdict = "goal reached" if p.reached else "goal NOT reached"
    table = Table(
        title=f"plan ({verdict}, w = {outcome.weight:g}, seed {cfg.planner.seed})",
        show_edge=False,
        show_header=False,
    )
    table.add_column("", style="bold")
    table.add_column("", justify="right")
    for name, value in (
        ("path length", f"{outcome.length_m:.2f} m"),
        ("on trail", f"{100.0 * outcome.on_trail_fraction:.1f} %"),
        ("estimated time", f"{outcome.time_s:.1f} s"),
        ("cost", f"{outcome.cost:.2f}"),
        ("waypoints", str(len(outcome.schedule.points))),
        ("iterations", str(outcome.iterations)),
        ("first solution", "-" if first is None else f"{first:.3f} s"),
        ("planning time", f"{p.timing.total_s:.2f} s"),
        ("stop reason", p.stop_reason),
        ("start", f"{xyz(p.start)} (snapped {p.start_snap_m:.2f} m)"),
        ("goal", f"{xyz(p.goal)} (snapped {p.goal_snap_m:.2f} m)"),
    ):
        table.add_row(name, value)
    out.print(table)
    for path in paths:
        out.print(f"wrote {path}")
    if not p.reached:
        raise GoalUnreachableError(unreachable_message(outcome))


@app.command("sweep-weights", epilog="Example: trailmap sweep-weights "
             "data/samples/trail_p1.mcap --route path1 --weights 0,0.5,1 --runs 3 --jobs 2")
@user_errors
def sweep_weights(
    log_or_map: Annotated[
        list[Path], typer.Argument(help="recording(s) (each map built or taken from the cache) "
                                   "or map folder(s); with several, a table per recording and "
                                   "a combined one")
    ],
    weights: Annotated[
        str | None, typer.Option(rich_help_panel=SETTINGS,
                                 help="comma-separated fusion weights w in [0, 1] (default: "
                                 "the config's sweep.weights)")
    ] = None,
    runs: Annotated[int | None, typer.Option(min=1, rich_help_panel=SETTINGS,
                                             help="runs (seeds) per weight (default: the "
                                             "config's sweep.runs)")] = None,
    route: Annotated[
        str | None, typer.Option(rich_help_panel=INPUTS, help="a route of the recording's "
                                 "simulated world (start and goal: its ends), e.g. path1")
    ] = None,
    start: Annotated[
        tuple[float, float, float] | None,
        typer.Option("--start", metavar="X Y Z", rich_help_panel=INPUTS,
                     help="start in the map frame (m)"),
    ] = None,
    goal: Annotated[
        tuple[float, float, float] | None,
        typer.Option("--goal", metavar="X Y Z", rich_help_panel=INPUTS,
                     help="goal in the map frame (m)"),
    ] = None,
    jobs: Jobs = 1,
    executor: ExecutorName = "local",
    ray_address: RayAddress = None,
    seed: Annotated[int | None, typer.Option(
        rich_help_panel=SETTINGS, help="seed of the first run (default: the config's "
        f"planner.seed, {field_default(PlannerParams, 'seed')})")] = None,
    iterations: Annotated[
        int | None, typer.Option(min=100, rich_help_panel=SETTINGS,
                                 help="RRT* samples per run (no time limit: repeatable; "
                                 "default: the config's sweep.iterations)")
    ] = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", rich_help_panel=OUTPUTS,
                                          help="sweep folder to write")] = Path("out/sweep"),
    overwrite: Overwrite = False,
    config: ConfigFile = None,
    segmenter: Annotated[
        choice_type(field_choices(SegmenterParams, "backend")) | None,
        typer.Option(rich_help_panel=SETTINGS, help="segmenter for a recording's map "
                     f"(default: {field_default(SegmenterParams, 'backend')})")
    ] = None,
    recover: Recover = False,
    cache_dir: CacheDir = None,
    no_cache: NoCache = False,
) -> None:
    """The paper's Table I study: plan and drive at each weight w, several seeds each."""
    check_point("--goal", goal)
    check_point("--start", start)
    jobs = check_jobs(jobs) if executor == "local" else jobs
    check_paths([out_dir], [*log_or_map, config], cache_dir=cache_dir, no_cache=no_cache,
                cache_beside=out_dir)
    try:
        ws = None if weights is None else [float(w) for w in weights.split(",") if w.strip()]
    except ValueError:
        raise TrailmapError(f"--weights {weights!r}: give numbers, e.g. 0,0.5,1") from None
    cfg = load_cli_config(config, segmenter__backend=segmenter)
    with CliProgress() as progress, open_pipeline(cfg, out_dir, cache_dir, no_cache, None,
                                            progress, overwrite) as pipe:
        def tick(done: int, total: int) -> None:  # the bar starts with the first run
            if "sweep" not in progress.tasks:
                progress.start("sweep", total, "runs")
            progress.advance("sweep")

        pool = open_task_pool(executor, jobs, ray_address)
        try:
            result = pipe.sweep(log_or_map[0] if len(log_or_map) == 1 else log_or_map,
                                out_dir, weights=ws, runs=runs, route=route, start=start,
                                goal=goal, seed=seed, iterations=iterations, pool=pool,
                                progress=tick, recover=recover)
        finally:
            pool.close()
        progress.done("sweep")
    table = Table(title=f"weight sweep ({result.runs[0].truth or 'map labels'})",
                  show_edge=False)
    for col in ("route", "w", "time s", "distance m", "on trail %", "failed"):
        table.add_column(col, justify="right")
    for s in result.summaries:
        def pm(m: str, s=s) -> str:
            return "-" if s.mean[m] is None else f"{s.mean[m]:.1f} ± {s.std[m]:.1f}"

        table.add_row(s.route, f"{s.weight:g}", pm("time_s"), pm("distance_m"),
                      pm("on_trail_pct"), f"{s.failed}/{s.runs}")
    out.print(table)
    for r in result.runs:
        if r.error:
            console.print(f"[yellow]note:[/] w = {r.weight:g} run {r.run}: {r.error}",
                          highlight=False)
    out.print(f"wrote {out_dir}/ ({', '.join(p.name for p in result.files)})")
