"""`trailmap terrain`, `trailmap build-map` and `trailmap cache`: the map pipeline."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from trailmap.cli.common import (
    CACHE,
    OUTPUTS,
    SETTINGS,
    CacheDir,
    CameraInfoTopic,
    CliProgress,
    ConfigFile,
    DepthInfoTopic,
    DepthTopic,
    Force,
    LabelsTopic,
    LidarModel,
    LidarTopic,
    NoCache,
    OdometryTopic,
    Overwrite,
    PoseSource,
    Recover,
    RgbTopic,
    app,
    check_paths,
    choice_type,
    console,
    field_choices,
    field_default,
    load_cli_config,
    open_pipeline,
    out,
    topic_overrides,
    user_errors,
)
from trailmap.config import FusionConfig
from trailmap.errors import TrailmapError
from trailmap.mapping.params import RegistrationParams
from trailmap.perception.params import SegmenterParams

BACKENDS = field_choices(SegmenterParams, "backend")
REGISTRATIONS = ("off", *(e.replace("_", "-") for e in field_choices(RegistrationParams,
                                                                      "estimator")))


@app.command(epilog="Example: trailmap terrain run.mcap --out out/run/terrain.mcap")
@user_errors
def terrain(
    logs: Annotated[list[Path], typer.Argument(help="log(s) with LiDAR scans and odometry")],
    out_path: Annotated[
        Path | None,
        typer.Option("--out", "-o", rich_help_panel=OUTPUTS,
                     help="terrain MCAP to write (default: out/<log>/terrain.mcap)"),
    ] = None,
    overwrite: Overwrite = False,
    config: ConfigFile = None,
    deskew: Annotated[
        bool | None,
        typer.Option("--deskew/--no-deskew", rich_help_panel=SETTINGS,
                     help="default: deskew when scans have a time field"),
    ] = None,
    truth: Annotated[
        bool,
        typer.Option("--truth/--no-truth", rich_help_panel=OUTPUTS,
                     help="compare with the simulator's ground truth if present"),
    ] = True,
    lidar_topic: LidarTopic = None,
    odometry_topic: OdometryTopic = None,
    pose_source: PoseSource = None,
    lidar_model: LidarModel = None,
    recover: Recover = False,
    cache_dir: CacheDir = None,
    no_cache: NoCache = False,
    force: Force = None,
) -> None:
    """CMU terrain analysis of the LiDAR scans only: terrain clouds (height above ground)."""
    out_path = out_path or Path("out") / logs[0].stem / "terrain.mcap"
    check_paths([out_path], [*logs, config], cache_dir=cache_dir, no_cache=no_cache,
                cache_beside=out_path)
    cfg = load_cli_config(config)
    overrides = topic_overrides(lidar=lidar_topic, odometry=odometry_topic)
    with CliProgress() as progress, open_pipeline(cfg, out_path, cache_dir, no_cache, force,
                                            progress, overwrite) as pipe:
        run = pipe.terrain(logs if len(logs) > 1 else logs[0], out_path, overrides=overrides,
                           deskew=deskew, recover=recover, truth=truth,
                           pose_source=pose_source, lidar_model=lidar_model)
    stage = run.stage
    out.print(
        f"{stage['processed']} of {stage['scans']} scans analysed "
        f"(lidar {run.lidar_topic}, extrinsic from {run.extrinsic_source}); "
        f"{run.points:,} terrain points, {100 * run.fraction_above:.1f} % "
        f"above {run.threshold} m"
    )
    for line in run.notes:
        if line not in CliProgress.printed:
            console.print(f"[yellow]note:[/] {line}", highlight=False)
    for line in run.truth_lines:
        out.print(f"ground truth: {line}")
    out.print(f"wrote {run.out}")


@app.command("build-map", epilog="Example: trailmap build-map run.mcap --out out/map "
             "(then: trailmap plan --map out/map --goal X Y Z)")
@user_errors
def build_map(
    logs: Annotated[
        list[Path], typer.Argument(help="log(s) with RGB-D images, LiDAR scans and odometry")
    ],
    out_dir: Annotated[
        Path, typer.Option("--out", "-o", rich_help_panel=OUTPUTS,
                           help="map folder to write (what `trailmap plan` reads)")
    ] = Path("out/map"),
    overwrite: Overwrite = False,
    config: ConfigFile = None,
    weight: Annotated[
        float | None,
        typer.Option(min=0.0, max=1.0, rich_help_panel=SETTINGS,
                     help="semantic weight w stored with the map (default: "
                     f"{field_default(FusionConfig, 'weight'):g})"),
    ] = None,
    segmenter: Annotated[
        choice_type(BACKENDS) | None,
        typer.Option(rich_help_panel=SETTINGS, help="segmenter backend; labels: the log's "
                     "ground-truth label topic (default: "
                     f"{field_default(SegmenterParams, 'backend')})"),
    ] = None,
    model: Annotated[
        Path | None, typer.Option(rich_help_panel=SETTINGS,
                                  help="segmentation model (default: the shipped trailnet.pt)")
    ] = None,
    registration: Annotated[
        choice_type(REGISTRATIONS) | None,
        typer.Option(rich_help_panel=SETTINGS, help="scan-to-map ICP; point-to-point is the "
                     "paper's (default: "
                     f"{field_default(RegistrationParams, 'estimator').replace('_', '-')})"),
    ] = None,
    lidar_topic: LidarTopic = None,
    rgb_topic: RgbTopic = None,
    depth_topic: DepthTopic = None,
    camera_info_topic: CameraInfoTopic = None,
    depth_info_topic: DepthInfoTopic = None,
    odometry_topic: OdometryTopic = None,
    labels_topic: LabelsTopic = None,
    pose_source: PoseSource = None,
    lidar_model: LidarModel = None,
    recover: Recover = False,
    cache_dir: CacheDir = None,
    no_cache: NoCache = False,
    force: Force = None,
) -> None:
    """Fuse semantics and terrain geometry of a log into one global traversability map."""
    check_paths([out_dir], [*logs, config, model], cache_dir=cache_dir, no_cache=no_cache,
                cache_beside=out_dir)
    cfg = load_cli_config(config, fusion__weight=weight, segmenter__backend=segmenter,
                  segmenter__model=model, **_registration_options(registration))
    overrides = topic_overrides(
        lidar=lidar_topic,
        rgb=rgb_topic,
        depth=depth_topic,
        camera_info=camera_info_topic,
        depth_info=depth_info_topic,
        odometry=odometry_topic,
        labels=labels_topic,
    )
    with CliProgress() as progress, open_pipeline(cfg, out_dir, cache_dir, no_cache, force,
                                            progress, overwrite) as pipe:
        result = pipe.build_map(logs if len(logs) > 1 else logs[0], out_dir,
                                overrides=overrides, recover=recover,
                                pose_source=pose_source, lidar_model=lidar_model)
    _print_build(result)


def _registration_options(choice: str | None) -> dict:
    """``--registration`` as config overrides (``mapping.registration.enabled/estimator``)."""
    if choice is None:
        return {}
    name = choice.replace("-", "_")
    if name == "off":
        return {"mapping__registration__enabled": False}
    return {"mapping__registration__enabled": True, "mapping__registration__estimator": name}


def _sigma_text(sigma: dict | None) -> str:
    """', σ x/y/z a/b/c mm, yaw d°' of the median ICP standard deviations (None: unknown)."""
    if not sigma:
        return ""

    def mm(k: str) -> str:
        return "-" if sigma.get(k) is None else f"{1000 * sigma[k]:.1f}"

    yaw = "-" if sigma.get("yaw_deg") is None else f"{sigma['yaw_deg']:.3f}"
    return f", median σ x/y/z {mm('x_m')}/{mm('y_m')}/{mm('z_m')} mm, yaw {yaw}°"


def _print_build(result) -> None:
    r = result.report
    icp = r["icp"]
    drops = ", ".join(f"{n} {why}" for why, n in r["frames_dropped"].items())
    if not icp["enabled"]:
        icp_line = "disabled"
    else:
        fit = "-" if icp["mean_fitness"] is None else f"{icp['mean_fitness']:.3f}"
        rmse = "-" if icp["mean_rmse"] is None else f"{icp['mean_rmse']:.3f}"
        of = {"scan": " of the LiDAR sweeps", "terrain": " of the terrain clouds"}.get(
            icp.get("source"), "")
        between = icp.get("between_keyframes") or 0
        where = (f" ({between} of {icp['registrations']} between keyframes, not run)"
                 if between else "")
        icp_line = (f"{icp['estimator'].replace('_', '-')} ICP{of}{where}: {icp['accepted']} "
                    f"of {icp['runs']} accepted, mean fitness {fit}, RMSE {rmse} m"
                    + _sigma_text(icp.get("median_sigma")))
    cached = [f"{s} {c.cached}" for s, c in result.counters.items() if c.cached]
    table = Table(title=f"map of {r['log']} (w = {r['weight']:g})", show_header=False,
                  show_edge=False)
    table.add_column("", style="bold")
    table.add_column("", justify="right")
    for name, value in (
        ("RGB-D frames", f"{r['frames_used']} of {r['frames_read']} fused"
         + (f" ({drops} dropped)" if drops else "")),
        ("LiDAR scans", f"{r['scans_analysed']} of {r['scans_read']} analysed, "
         f"{r['scans_fused']} fused"),
        ("map points", f"{r['map_points']:,} ({r['voxels_without_geometry']:,} voxels "
         "without geometry left out)"),
        (f"traversable (T >= {r['traversable_threshold']:g})",
         f"{100 * r['traversable_fraction']:.1f} %"),
        ("registration", icp_line),
        *([] if not icp["enabled"] else [
            ("final correction", f"{icp['final_correction_m']:.3f} m, "
             f"{icp['final_correction_deg']:.2f} deg")]),
        ("segmenter", r["segmenter"]),
        ("from cache", ", ".join(cached) if cached else "nothing"),
        ("time", f"{r['wall_s']:.1f} s ("
         + ", ".join(f"{k} {v:.1f}" for k, v in r["stage_seconds"].items()) + ")"),
    ):  # fmt: skip
        table.add_row(name, value)
    out.print(table)
    for line in result.notes:
        if line not in CliProgress.printed:
            console.print(f"[yellow]note:[/] {line}", highlight=False)
    for line in (r.get("truth") or {}).get("lines", []):
        out.print(f"ground truth: {line}", highlight=False)
    names = ", ".join(p.name for p in result.outputs)
    out.print(f"wrote {result.out_dir}/ ({names})")


@app.command("cache", epilog="Example: trailmap cache --prune --older-than 30")
@user_errors
def cache_cmd(
    cache_dir: Annotated[
        Path | None,
        typer.Option("--cache-dir", rich_help_panel=CACHE,
                     help="cache folder (default: $TRAILMAP_CACHE_DIR, else ./.trailmap-cache)"),
    ] = None,
    prune: Annotated[bool, typer.Option("--prune", help="remove the matching entries")] = False,
    older_than: Annotated[
        float | None, typer.Option("--older-than", help="only entries older than this (days)")
    ] = None,
    stage: Annotated[str | None, typer.Option(help="only this stage's entries")] = None,
    incomplete: Annotated[
        bool, typer.Option("--incomplete", help="only unfinished entries (interrupted runs)")
    ] = False,
) -> None:
    """List the stage cache's entries (stage, log, items, size, size per minute of log, age)
    and each stage's total, or prune them."""
    from trailmap.pipeline import STAGES, StageCache

    if stage is not None and stage not in STAGES:
        raise TrailmapError(f"--stage {stage}: use one of {', '.join(STAGES)}")
    if older_than is not None and not (math.isfinite(older_than) and older_than >= 0):
        raise TrailmapError(f"--older-than {older_than}: give a number of days, 0 or more "
                            "(e.g. --older-than 30)")
    root = cache_dir or StageCache.default_root(Path.cwd() / "x")
    cache = StageCache(root)
    if prune:
        n, size = cache.prune(older_than_s=None if older_than is None else older_than * 86400,
                              stage=stage, incomplete_only=incomplete)
        out.print(f"removed {n} entries ({size / 1e6:.1f} MB) from {root}")
        return
    cols = ("stage", "key", "log", "items", "state", "size", "per log-min", "age")
    rows = []
    total = 0
    infos = [i for i in (e.info() for e in cache.entries())
             if not ((stage and i.stage != stage) or (incomplete and i.complete))]
    per_stage = _per_log_minute(infos)
    for i in infos:
        total += i.size_bytes
        age = i.age_s
        per_min = i.bytes_per_log_minute
        rows.append((i.stage, i.key[:12], i.log, str(i.items),
                     "complete" if i.complete else f"partial ({i.chunks} chunks)",
                     f"{i.size_bytes / 1e6:.1f} MB",
                     "-" if per_min is None else f"{per_min / 1e6:.1f} MB",
                     f"{age / 86400:.1f} d" if age > 86400 else f"{age / 3600:.1f} h"))
    if out.is_terminal:
        table = Table(title=f"stage cache {root}", show_edge=False)
        for col in cols:
            table.add_column(col, justify="right" if col in ("items", "size", "per log-min", "age")
                             else "left")
        for row in rows:
            table.add_row(*row)
        out.print(table)
    else:  # piped or redirected: tab-separated, nothing cut
        print("\t".join(cols))
        for row in rows:
            print("\t".join(row))
    for name, (size, per_min) in per_stage.items():
        rate = "" if per_min is None else f", {per_min / 1e6:.1f} MB per log-minute"
        out.print(f"{name}: {size / 1e6:.1f} MB{rate}", highlight=False)
    out.print(f"{total / 1e6:.1f} MB in {root}")


def _per_log_minute(infos) -> dict[str, tuple[int, float | None]]:
    """Each stage's (bytes, bytes per minute of log): the stage's entries with a known log
    duration, their bytes over their logs' minutes (an entry per log and setting counted once
    each; None when no entry knows its log's duration)."""
    out: dict[str, tuple[int, float | None]] = {}
    for name in dict.fromkeys(i.stage for i in infos):
        mine = [i for i in infos if i.stage == name]
        timed = [i for i in mine if i.log_s]
        minutes = sum(i.log_s for i in timed) / 60.0
        out[name] = (sum(i.size_bytes for i in mine),
                     sum(i.size_bytes for i in timed) / minutes if timed else None)
    return out
