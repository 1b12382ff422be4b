"""trailmap command line: a thin typer layer over the pipeline stages.

Each command parses its options, loads the config, calls one stage function and prints a
summary. User mistakes (TrailmapError) become one ``error:`` line and a non-zero exit code.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from trailmap.errors import TrailmapError

# torch's OpenMP threads spin while idle by default; on a shared few-core machine that slows
# everything else (and torch itself) down. Set before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

app = typer.Typer(
    name="trailmap",
    help="Traversability maps and safe waypoints from recorded hiking-trail robot logs.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console(stderr=True)
out = Console()

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_WORLD = REPO_ROOT / "configs" / "worlds" / "trail_park.yaml"
DEFAULT_MODEL = REPO_ROOT / "data" / "samples" / "models" / "trailnet.pt"


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", help="print the version and exit")] = False,
) -> None:
    """trailmap: offline traversability mapping and waypoint planning for trail robots."""
    from trailmap.runtime import tune_allocator

    tune_allocator()
    if version:
        from trailmap import __version__

        out.print(f"trailmap {__version__}")
        raise typer.Exit(0)


def user_errors(fn):
    """Turn TrailmapError and Ctrl-C into one line on stderr and an exit code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except TrailmapError as exc:
            console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(exc.exit_code) from None
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/]: partial outputs were removed")
            raise typer.Exit(130) from None

    return wrapper


# Topic-role overrides shared by every command that reads a log (see trailmap.io.roles).
LidarTopic = Annotated[str | None, typer.Option("--lidar-topic", help="PointCloud2 topic")]
RgbTopic = Annotated[str | None, typer.Option("--rgb-topic", help="RGB image topic")]
DepthTopic = Annotated[str | None, typer.Option("--depth-topic", help="depth image topic")]
CameraInfoTopic = Annotated[
    str | None, typer.Option("--camera-info-topic", help="CameraInfo of the RGB image")
]
DepthInfoTopic = Annotated[
    str | None, typer.Option("--depth-info-topic", help="CameraInfo of the depth image")
]
OdometryTopic = Annotated[str | None, typer.Option("--odometry-topic", help="nav_msgs/Odometry")]
LabelsTopic = Annotated[
    str | None, typer.Option("--labels-topic", help="ground-truth class image topic")
]
Recover = Annotated[
    bool,
    typer.Option("--recover", help="read what is readable from a damaged log and report the loss"),
]


def topic_overrides(**roles: str | None) -> dict[str, str]:
    """Role -> topic for the roles the user set."""
    return {role: topic for role, topic in roles.items() if topic}


def progress_bar() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>5.1f}%"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    )


@app.command()
@user_errors
def simulate(
    out_paths: Annotated[
        list[Path] | None,
        typer.Option(
            "--out",
            "-o",
            help="output log: .mcap, .bag, or a folder for rosbag2; repeat to "
            "write the same messages in several formats",
        ),
    ] = None,
    world: Annotated[Path, typer.Option(help="world YAML")] = DEFAULT_WORLD,
    route: Annotated[str, typer.Option(help="route of the world to drive")] = "path1",
    seed: Annotated[int, typer.Option(help="seed of the sensor noise, wander and drift")] = 0,
    duration: Annotated[
        float | None, typer.Option(help="seconds to drive (default: the whole route)", min=0.1)
    ] = None,
    fmt: Annotated[
        str | None,
        typer.Option("--format", help="mcap | ros1 | ros2 (default: from each --out path)"),
    ] = None,
    sim_config: Annotated[
        Path | None,
        typer.Option("--sim-config", help="YAML with sensor/drive settings (see configs/sim/)"),
    ] = None,
    robot: Annotated[str, typer.Option(help="robot profile name or YAML")] = "husky_hdl32e_zed2i",
    dataset: Annotated[
        Path | None,
        typer.Option(help="also export RGB frames + labels as a YOLO segmentation dataset here"),
    ] = None,
) -> None:
    """Drive a route of a simulated hiking-trail world and record its sensors to logs."""
    from trailmap.io.writer import format_from_path
    from trailmap.robot import load_profile
    from trailmap.sim import load_sim_config
    from trailmap.sim.config import load_world
    from trailmap.sim.record import Output
    from trailmap.sim.record import simulate as run_simulation
    from trailmap.sim.world import build_world

    if fmt is not None and fmt not in ("mcap", "ros1", "ros2"):
        raise TrailmapError(f"--format {fmt!r}: use mcap, ros1 or ros2")
    out_paths = out_paths or []
    if not out_paths and dataset is None:
        raise TrailmapError("nothing to write: give --out FILE (and/or --dataset DIR)")
    if fmt is not None and len(out_paths) > 1:
        raise TrailmapError("--format applies to a single --out; name each output by extension")
    outputs = [Output(p, fmt or format_from_path(p)) for p in out_paths]
    world_cfg = load_world(world)
    sim = load_sim_config(sim_config)
    profile = load_profile(robot)
    with console.status("building world"):
        built = build_world(world_cfg)
        built.route(route)
    with progress_bar() as bar:
        task = bar.add_task(f"simulating {route}", total=1.0)

        def tick(done: float, total: float) -> None:
            bar.update(task, completed=done / max(total, 1e-9))

        summary = run_simulation(built, sim, profile, route, seed, duration, outputs, dataset, tick)
    table = Table(title=f"simulated {summary.route} (seed {seed})", show_edge=False)
    table.add_column("topic")
    table.add_column("messages", justify="right")
    for topic, n in sorted(summary.counts.items()):
        table.add_row(topic, str(n))
    if summary.outputs:
        out.print(table)
    pts = summary.lidar_points
    lidar = f"; {sum(pts) / len(pts):.0f} LiDAR points per turn" if pts else ""
    out.print(
        f"{summary.duration_s:.1f} s driven in {summary.wall_s:.1f} s "
        f"({summary.realtime_factor:.2f}x real time){lidar}"
    )
    for p in summary.outputs:
        out.print(f"wrote {p}")
    for p in summary.ground_truth:
        out.print(f"ground truth in {p}")
    if dataset:
        out.print(f"dataset: {summary.dataset_frames} frames added to {dataset}")


@app.command()
@user_errors
def info(
    logs: Annotated[
        list[Path],
        typer.Argument(
            help="log(s): .mcap, .bag (or split bags / a folder of them), rosbag2 folder"
        ),
    ],
    lidar_topic: LidarTopic = None,
    rgb_topic: RgbTopic = None,
    depth_topic: DepthTopic = None,
    camera_info_topic: CameraInfoTopic = None,
    depth_info_topic: DepthInfoTopic = None,
    odometry_topic: OdometryTopic = None,
    labels_topic: LabelsTopic = None,
    recover: Recover = False,
    robot: Annotated[str, typer.Option(help="robot profile for missing TF")] = (
        "husky_hdl32e_zed2i"
    ),
) -> None:
    """Topics, rates, detected roles, encodings, pose coverage and warnings of a log."""
    from trailmap.io import print_info
    from trailmap.robot import load_profile

    profile = load_profile(robot)
    overrides = topic_overrides(
        lidar=lidar_topic,
        rgb=rgb_topic,
        depth=depth_topic,
        camera_info=camera_info_topic,
        depth_info=depth_info_topic,
        odometry=odometry_topic,
        labels=labels_topic,
    )
    fallback = profile.extrinsics()
    print_info(
        logs if len(logs) > 1 else logs[0],
        out,
        overrides,
        recover=recover,
        base_frame=profile.base_frame,
        fallback_extrinsics=fallback,
    )


@app.command()
@user_errors
def terrain(
    logs: Annotated[list[Path], typer.Argument(help="log(s) with LiDAR scans and odometry")],
    out_path: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="terrain MCAP to write (default: out/<log>/terrain.mcap)"),
    ] = None,
    config: Annotated[Path | None, typer.Option(help="pipeline config YAML")] = None,
    deskew: Annotated[
        bool | None,
        typer.Option("--deskew/--no-deskew", help="default: deskew when scans have a time field"),
    ] = None,
    truth: Annotated[
        bool,
        typer.Option(
            "--truth/--no-truth", help="compare with the simulator's ground truth if present"
        ),
    ] = True,
    lidar_topic: LidarTopic = None,
    odometry_topic: OdometryTopic = None,
    recover: Recover = False,
) -> None:
    """CMU terrain analysis of the LiDAR scans only: terrain clouds (height above ground)."""
    from trailmap.config import load_config
    from trailmap.robot import load_profile
    from trailmap.terrain.run import run_terrain

    cfg = load_config(config)
    profile = load_profile(cfg.robot)
    log = logs if len(logs) > 1 else logs[0]
    out_path = out_path or Path("out") / logs[0].stem / "terrain.mcap"
    overrides = {
        **cfg.topics.overrides(),
        **topic_overrides(lidar=lidar_topic, odometry=odometry_topic),
    }
    check = None
    if truth:
        from trailmap.evaluation.terrain_truth import TerrainTruthCheck
        from trailmap.sim.truth import load_ground_truth

        try:
            gt = load_ground_truth(logs[0])
            check = TerrainTruthCheck(gt, threshold=cfg.terrain.cost.threshold)
        except TrailmapError:
            check = None
    with progress_bar() as bar:
        task = bar.add_task("terrain analysis", total=None)
        summary = run_terrain(
            log,
            out_path,
            cfg.terrain,
            profile,
            overrides,
            deskew=deskew,
            recover=recover,
            progress=lambda n, total: bar.update(task, completed=n, total=total or None),
            on_result=check.add if check else None,
        )
    stage = summary.stage
    out.print(
        f"{stage.processed} of {stage.scans} scans analysed "
        f"(lidar {summary.lidar_topic}, extrinsic from {summary.extrinsic_source}); "
        f"{summary.points:,} terrain points, {100 * summary.fraction_above:.1f} % "
        f"above {summary.threshold} m"
    )
    for line in [*summary.scans.lines(), *stage.notices, *summary.lines]:
        console.print(f"[yellow]note:[/] {line}")
    if check is not None:
        for line in check.report().lines():
            out.print(f"ground truth: {line}")
    out.print(f"wrote {summary.out}")


@app.command("train-seg")
@user_errors
def train_seg(
    dataset: Annotated[
        Path, typer.Argument(help="Roboflow / YOLO segmentation export (data.yaml)")
    ],
    out_model: Annotated[Path, typer.Option("--out", "-o", help="model checkpoint to write")] = (
        Path("trailnet.pt")
    ),
    epochs: Annotated[int | None, typer.Option(min=1, help="training epochs")] = None,
    batch_size: Annotated[int | None, typer.Option(min=1)] = None,
    seed: Annotated[int | None, typer.Option()] = None,
    resume: Annotated[bool, typer.Option(help="continue from <out>.state.pt")] = False,
    config: Annotated[
        Path | None,
        typer.Option(
            help="YAML with training settings (the `train:` keys of configs/default.yaml)"
        ),
    ] = None,
) -> None:
    """Train the trailnet segmentation network on a YOLO segmentation dataset."""
    from pydantic import ValidationError

    from trailmap.configfile import load_yaml, validation_message
    from trailmap.perception.metrics import metrics_table
    from trailmap.perception.params import TrainParams
    from trailmap.perception.train import train_segmenter

    values = load_yaml(config).get("train", {}) if config else {}
    values.update(
        {
            k: v
            for k, v in {
                "epochs": epochs,
                "batch_size": batch_size,
                "seed": seed,
                "resume": resume,
            }.items()
            if v is not None
        }
    )
    try:
        params = TrainParams.model_validate(values)
    except ValidationError as exc:
        raise TrailmapError(validation_message(config or "options", exc)) from None
    with progress_bar() as bar:
        task = bar.add_task("loading", total=None)

        def tick(ev) -> None:
            if ev.phase == "load":
                bar.update(task, description="loading images", completed=ev.step, total=ev.steps)
            elif ev.phase == "train":
                loss = f" loss {ev.loss:.3f}" if ev.loss is not None else ""
                bar.update(
                    task,
                    description=f"epoch {ev.epoch}/{ev.epochs}{loss}",
                    completed=(ev.epoch - 1) * ev.steps + ev.step,
                    total=ev.epochs * ev.steps,
                )
            elif ev.phase == "val" and ev.metrics is not None:
                bar.console.print(f"epoch {ev.epoch}: val mIoU {ev.metrics.miou:.3f}")

        report = train_segmenter(dataset, out_model, params, tick)
    for name, metrics in (("valid", report.valid), ("test", report.test)):
        if metrics is not None:
            out.print(metrics_table(metrics, title=f"{name} split"))
    out.print(f"{report.num_params:,} parameters; model written to {report.model_path}")


@app.command("eval-seg")
@user_errors
def eval_seg(
    data: Annotated[
        Path,
        typer.Argument(
            help="a YOLO segmentation dataset folder, or a recording with a labels topic"
        ),
    ],
    model: Annotated[
        Path, typer.Option(help="model: trailnet .pt, YOLO .pt or .onnx")
    ] = DEFAULT_MODEL,
    backend: Annotated[str, typer.Option(help="trailnet | labels | yolo | onnx")] = "trailnet",
    split: Annotated[str, typer.Option(help="dataset split: train | val | test | all")] = "test",
    every: Annotated[int, typer.Option(min=1, help="recordings: every n-th RGB frame")] = 5,
    rgb_topic: RgbTopic = None,
    labels_topic: LabelsTopic = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="also write metrics")] = None,
) -> None:
    """Per-class IoU, mIoU and pixel accuracy of a segmenter on labelled data."""
    from trailmap.perception.dataset import is_export
    from trailmap.perception.metrics import evaluate_dataset, evaluate_segmenter, metrics_table
    from trailmap.perception.params import SegmenterParams
    from trailmap.perception.segmenter import make_segmenter

    segmenter = make_segmenter(SegmenterParams(backend=backend, model=model))
    with progress_bar() as bar:
        task = bar.add_task("segmenting", total=None)

        def tick(*args) -> None:
            bar.update(task, advance=1)

        if is_export(data):
            metrics = evaluate_dataset(segmenter, data, split, progress=tick)
            title = f"{data} [{split}]"
        else:
            metrics = evaluate_segmenter(
                segmenter,
                _labelled_frames(data, every, topic_overrides(rgb=rgb_topic, labels=labels_topic)),
                progress=tick,
            )
            title = str(data)
    out.print(metrics_table(metrics, title=title))
    if json_out:
        json_out.write_text(
            json.dumps(
                {
                    "data": str(data),
                    "split": split,
                    "model": str(model),
                    "backend": backend,
                    **metrics.as_dict(),
                },
                indent=1,
            )
        )
        out.print(f"metrics written to {json_out}")


def _labelled_frames(log: Path, every: int, overrides: dict[str, str]):
    """(rgb, labels) of every n-th RGB-D frame of a recording that has a labels topic."""
    from trailmap.io import iter_rgbd_frames, open_log, roles_for

    with open_log(log) as reader:
        roles = roles_for(reader, overrides)
        roles.require("labels", "eval-seg needs ground-truth label images")
        for i, frame in enumerate(iter_rgbd_frames(reader, roles)):
            if i % every == 0 and frame.labels is not None:
                yield frame.rgb, frame.labels


@app.command()
@user_errors
def plan(
    goal: Annotated[
        tuple[float, float, float],
        typer.Option(
            "--goal", metavar="X Y Z", help="goal in the map frame (m)", show_default=False
        ),
    ],
    map_dir: Annotated[
        Path,
        typer.Option("--map", help="map folder written by `trailmap build-map` (or its map.npz)"),
    ] = Path("out/map"),
    start: Annotated[
        tuple[float, float, float] | None,
        typer.Option(
            "--start", metavar="X Y Z", help="start in the map frame (m); default: the map's start"
        ),
    ] = None,
    weight: Annotated[
        float | None,
        typer.Option(min=0.0, max=1.0, help="semantic weight w (default: the map's w)"),
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option(help="seed of the RRT* sampler (default: the config's, 0)"),
    ] = None,
    out_dir: Annotated[
        Path | None, typer.Option("--out", help="output folder (default: the map folder)")
    ] = None,
    time_budget: Annotated[
        float | None,
        typer.Option(
            "--time-budget",
            min=0.001,
            help="search time limit in s (default: the config's, 10; none when only "
            "--iterations is given)",
        ),
    ] = None,
    iterations: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="sample limit (default: the config's, 100000); alone it gives a repeatable plan",
        ),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(help="pipeline config YAML (planner, waypoints and follower sections)"),
    ] = None,
) -> None:
    """Plan waypoints from the start to a goal on a traversability map (RRT*), with MCAP + PNG."""
    from trailmap.config import load_config
    from trailmap.mapping.store import load_map, load_map_meta, map_folder
    from trailmap.planning.pipeline import (
        GoalUnreachableError,
        run_plan,
        unreachable_message,
        write_plan_outputs,
    )

    cfg = load_config(config)
    # the options the user gave override the config's planner section
    limits: dict[str, object] = {}
    if seed is not None:
        limits["seed"] = seed
    if iterations is not None:
        limits["max_iterations"] = iterations
        limits["time_budget_s"] = time_budget
    elif time_budget is not None:
        limits["time_budget_s"] = time_budget
    params = cfg.planner.model_copy(update=limits)
    with console.status(f"loading the map {map_dir}") as status:
        tmap = load_map(map_dir)
        stamp_ns = int(load_map_meta(map_dir).get("stamp_ns", 0) or 0)
        outcome = run_plan(
            tmap,
            goal,
            start,
            weight,
            planner=params,
            waypoints=cfg.waypoints,
            follower=cfg.follower,
            stamp_ns=stamp_ns,
            progress=lambda msg: status.update(msg),
        )
        status.update("writing outputs")
        target = out_dir if out_dir is not None else map_folder(map_dir)
        paths = write_plan_outputs(outcome, tmap, target)
    p = outcome.plan
    first = p.timing.first_solution_s

    def xyz(v) -> str:
        return "(" + ", ".join(f"{round(float(c), 2) + 0.0:.2f}" for c in v) + ")"

    verdict = "goal reached" if p.reached else "goal NOT reached"
    table = Table(
        title=f"plan ({verdict}, w = {outcome.weight:g}, seed {params.seed})",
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


@app.command("build-map")
@user_errors
def build_map(
    logs: Annotated[
        list[Path], typer.Argument(help="log(s) with RGB-D images, LiDAR scans and odometry")
    ],
    out_dir: Annotated[
        Path, typer.Option("--out", "-o", help="map folder to write (what `trailmap plan` reads)")
    ] = Path("out/map"),
    config: Annotated[Path | None, typer.Option(help="pipeline config YAML")] = None,
    weight: Annotated[
        float | None,
        typer.Option(min=0.0, max=1.0, help="semantic weight w stored with the map (default 0.75)"),
    ] = None,
    segmenter: Annotated[
        str | None,
        typer.Option(help="trailnet | labels (ground-truth label topic) | yolo | onnx"),
    ] = None,
    model: Annotated[
        Path | None, typer.Option(help=f"segmentation model (default {DEFAULT_MODEL.name})")
    ] = None,
    lidar_topic: LidarTopic = None,
    rgb_topic: RgbTopic = None,
    depth_topic: DepthTopic = None,
    camera_info_topic: CameraInfoTopic = None,
    depth_info_topic: DepthInfoTopic = None,
    odometry_topic: OdometryTopic = None,
    labels_topic: LabelsTopic = None,
    recover: Recover = False,
) -> None:
    """Fuse semantics and terrain geometry of a log into one global traversability map."""
    from trailmap.config import load_config
    from trailmap.mapping.build import TRAVERSABLE_T
    from trailmap.mapping.build import build_map as run_build
    from trailmap.perception.segmenter import make_segmenter

    cfg = load_config(config)
    seg = cfg.segmenter
    seg = seg.model_copy(update={"backend": segmenter or seg.backend})
    if model is not None or (seg.backend == "trailnet" and seg.model is None):
        seg = seg.model_copy(update={"model": model or DEFAULT_MODEL})
    update: dict[str, object] = {"segmenter": seg}
    if weight is not None:
        update["fusion"] = cfg.fusion.model_copy(update={"weight": weight})
    cfg = cfg.model_copy(update=update)
    overrides = {
        **cfg.topics.overrides(),
        **topic_overrides(
            lidar=lidar_topic,
            rgb=rgb_topic,
            depth=depth_topic,
            camera_info=camera_info_topic,
            depth_info=depth_info_topic,
            odometry=odometry_topic,
            labels=labels_topic,
        ),
    }
    seg_impl = make_segmenter(cfg.segmenter)  # a missing model fails here, before any reading
    with progress_bar() as bar:
        task = bar.add_task("building the map", total=None)
        report = run_build(
            logs if len(logs) > 1 else logs[0],
            cfg,
            out_dir,
            overrides=overrides,
            segmenter_override=seg_impl,
            progress=lambda n, total: bar.update(task, completed=n, total=total),
            recover=recover,
        )
    icp = report.icp
    drops = ", ".join(f"{n} {why}" for why, n in report.frames_dropped.items())
    table = Table(
        title=f"map of {report.log} (w = {report.weight:g})", show_header=False, show_edge=False
    )
    table.add_column("", style="bold")
    table.add_column("", justify="right")
    for name, value in (
        (
            "RGB-D frames",
            f"{report.frames_used} of {report.frames_read} fused"
            + (f" ({drops} dropped)" if drops else ""),
        ),
        (
            "LiDAR scans",
            f"{report.scans_analysed} of {report.scans_read} analysed, {report.scans_fused} fused",
        ),
        (
            "map points",
            f"{report.map_points:,} ({report.voxels_without_geometry:,} voxels "
            "without geometry left out)",
        ),
        (f"traversable (T >= {TRAVERSABLE_T:g})", f"{100 * report.traversable_fraction:.1f} %"),
        (
            "ICP",
            f"{icp.accepted} of {icp.runs} accepted, mean fitness {icp.mean_fitness:.3f}, "
            f"RMSE {icp.mean_rmse:.3f} m",
        ),
        ("final correction", f"{icp.final_correction_m:.3f} m, {icp.final_correction_deg:.2f} deg"),
        ("segmenter", report.segmenter),
        (
            "time",
            f"{report.wall_s:.1f} s ("
            + ", ".join(f"{k} {v:.1f}" for k, v in report.stage_seconds.items())
            + ")",
        ),
    ):
        table.add_row(name, value)
    out.print(table)
    for line in report.notes:
        console.print(f"[yellow]note:[/] {line}", highlight=False)
    out.print(f"wrote {report.out_dir}/ ({', '.join(p.name for p in report.outputs)})")


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
