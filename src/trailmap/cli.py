"""trailmap command line: a thin typer layer over :mod:`trailmap.pipeline`.

Each command parses its options, loads the config, calls one pipeline method and prints a
summary. User mistakes (TrailmapError) become one ``error:`` line and a non-zero exit code.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path
from typing import Annotated, ClassVar

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from trailmap.errors import TrailmapError
from trailmap.robot import DEFAULT_PROFILE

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
PoseSource = Annotated[
    str | None,
    typer.Option("--pose-source", help="where the robot poses come from: auto (default; "
                 "Odometry, then TF, then PoseStamped / PoseWithCovarianceStamped), a topic, "
                 "tf, or tf:PARENT:CHILD (e.g. tf:odom:base_link)"),
]
LidarModel = Annotated[
    str | None,
    typer.Option("--lidar-model", help="LiDAR of raw velodyne_msgs/VelodyneScan packets, e.g. "
                 "HDL-32E, VLP-16, VLP-32C (default: detected from the packets)"),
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
    robot: Annotated[str, typer.Option(help="robot profile name or YAML")] = DEFAULT_PROFILE,
    dataset: Annotated[
        Path | None,
        typer.Option(help="also export RGB frames + labels as a YOLO segmentation dataset here"),
    ] = None,
    lidar_packets: Annotated[
        bool,
        typer.Option("--lidar-packets", help="record the HDL-32E as raw velodyne_msgs/"
                     "VelodyneScan packets on /velodyne_packets instead of PointCloud2"),
    ] = False,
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
    if lidar_packets:
        from pydantic import ValidationError

        from trailmap.configfile import validation_message

        try:
            sim = type(sim).model_validate(
                {**sim.model_dump(), "lidar": {**sim.lidar.model_dump(), "packets": True}})
        except ValidationError as exc:
            raise TrailmapError(validation_message("--lidar-packets", exc)) from None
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
    robot: Annotated[str, typer.Option(help="robot profile for missing TF")] = DEFAULT_PROFILE,
    pose_source: PoseSource = None,
    lidar_model: LidarModel = None,
    as_json: Annotated[
        bool,
        typer.Option("--json", help="print the whole report as JSON (schema: "
                     "src/trailmap/data/info.schema.json)"),
    ] = False,
) -> None:
    """Topics, rates, detected roles, encodings, pose coverage and warnings of a log."""
    from trailmap.io import info_json, print_info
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
    kwargs = dict(recover=recover, base_frame=profile.base_frame,
                  fallback_extrinsics=profile.extrinsics(), pose_source=pose_source,
                  lidar_model=lidar_model)
    log = logs if len(logs) > 1 else logs[0]
    if as_json:
        print(json.dumps(info_json(log, overrides, **kwargs), indent=1))
    else:
        print_info(log, out, overrides, **kwargs)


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
        Path | None,
        typer.Option(help="model: trailnet .pt, YOLO .pt or .onnx (default: the shipped trailnet)"),
    ] = None,
    backend: Annotated[str, typer.Option(help="trailnet | labels | yolo | onnx")] = "trailnet",
    split: Annotated[str, typer.Option(help="dataset split: train | val | test | all")] = "test",
    every: Annotated[int, typer.Option(min=1, help="recordings: every n-th RGB frame")] = 5,
    rgb_topic: RgbTopic = None,
    labels_topic: LabelsTopic = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="also write metrics")] = None,
) -> None:
    """Per-class IoU, mIoU and pixel accuracy of a segmenter on labelled data."""
    from trailmap.config import load_config
    from trailmap.perception.dataset import is_export
    from trailmap.perception.metrics import (
        evaluate_dataset,
        evaluate_segmenter,
        labelled_frames,
        metrics_table,
    )
    from trailmap.perception.segmenter import make_segmenter

    cfg = load_config().with_options(segmenter__backend=backend, segmenter__model=model)
    model = cfg.segmenter.model
    segmenter = make_segmenter(cfg.segmenter)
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
                labelled_frames(data, every, topic_overrides(rgb=rgb_topic, labels=labels_topic)),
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



# -- the pipeline commands ---------------------------------------------------------------------
CacheDir = Annotated[
    Path | None,
    typer.Option(
        "--cache-dir",
        help="stage cache folder (default: $TRAILMAP_CACHE_DIR, else .trailmap-cache/ beside "
        "the output)",
    ),
]
NoCache = Annotated[bool, typer.Option("--no-cache", help="keep no stage cache for this run")]
Force = Annotated[
    list[str] | None,
    typer.Option(
        "--force",
        help="recompute this stage and everything after it (perception, terrain, fusion, "
        "registration, map); repeatable",
    ),
]


class _Progress:
    """One progress line per stage (rich bars on a terminal, periodic plain lines otherwise)."""

    def __init__(self) -> None:
        from rich.progress import MofNCompleteColumn

        self.live = console.is_terminal
        self.bar = Progress(
            TextColumn("[bold]{task.description:<13}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[unit]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
            transient=False,
        )
        self.tasks: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.last_line: dict[str, float] = {}

    def __enter__(self):
        if self.live:
            self.bar.start()
        return self

    def __exit__(self, *exc) -> None:
        if self.live:
            self.bar.stop()

    def _plain(self, stage: str, force: bool = False) -> None:
        import time

        now = time.monotonic()
        if force or now - self.last_line.get(stage, 0.0) >= 10.0:
            self.last_line[stage] = now
            task = self.bar.tasks[self.tasks[stage]]
            total = "?" if task.total is None else int(task.total)
            console.print(f"{stage}: {int(task.completed)}/{total} {task.fields['unit']}",
                          highlight=False)

    def start(self, stage: str, total, unit: str) -> None:
        self.tasks[stage] = self.bar.add_task(stage, total=total, unit=unit)
        if not self.live:
            self._plain(stage, force=True)

    def advance(self, stage: str, n: int = 1) -> None:
        task = self.tasks.get(stage)
        if task is not None:
            self.bar.advance(task, n)
            if not self.live:
                self._plain(stage)

    def cached(self, stage: str, items: int, unit: str) -> None:
        console.print(f"{stage}: {items} {unit} from cache", highlight=False)

    printed: ClassVar[set[str]] = set()  # notes shown live are not repeated in the summary

    def note(self, text: str) -> None:
        self.printed.add(text)
        console.print(f"[yellow]note:[/] {text}", highlight=False, soft_wrap=True)

    def done(self, stage: str) -> None:
        task = self.tasks.get(stage)
        if task is not None:
            t = self.bar.tasks[task]
            self.bar.update(task, total=t.completed)
            if not self.live:
                self._plain(stage, force=True)


def _pipeline(cfg, output: Path | None, cache_dir: Path | None, no_cache: bool, force, progress):
    from trailmap.pipeline import Pipeline, StageCache

    root = None if no_cache else (cache_dir or StageCache.default_root(output))
    return Pipeline(cfg, cache=root, force=force or (), progress=progress)


def _config(path: Path | None, **options):
    from trailmap.config import load_config

    return load_config(path).with_options(**options)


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
    pose_source: PoseSource = None,
    lidar_model: LidarModel = None,
    recover: Recover = False,
    cache_dir: CacheDir = None,
    no_cache: NoCache = False,
    force: Force = None,
) -> None:
    """CMU terrain analysis of the LiDAR scans only: terrain clouds (height above ground)."""
    cfg = _config(config)
    out_path = out_path or Path("out") / logs[0].stem / "terrain.mcap"
    overrides = topic_overrides(lidar=lidar_topic, odometry=odometry_topic)
    with _Progress() as progress, _pipeline(cfg, out_path, cache_dir, no_cache, force,
                                            progress) as pipe:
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
        if line not in _Progress.printed:
            console.print(f"[yellow]note:[/] {line}", highlight=False)
    for line in run.truth_lines:
        out.print(f"ground truth: {line}")
    out.print(f"wrote {run.out}")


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
    seed: Annotated[int | None, typer.Option(help="seed of the RRT* sampler (config: 0)")] = None,
    out_dir: Annotated[
        Path | None,
        typer.Option("--out", help="plan folder to write (default: plan/ beside the map folder)"),
    ] = None,
    time_budget: Annotated[
        float | None,
        typer.Option(
            "--time-budget",
            min=0.001,
            help="search time limit in s (config: 10; none when only --iterations is given)",
        ),
    ] = None,
    iterations: Annotated[
        int | None,
        typer.Option(
            min=1, help="sample limit (config: 100000); alone it gives a repeatable plan"
        ),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(help="pipeline config YAML (planner, waypoints and follower sections)"),
    ] = None,
    cache_dir: CacheDir = None,
    no_cache: NoCache = False,
) -> None:
    """Plan waypoints from the start to a goal on a traversability map (RRT*), with MCAP + PNG."""
    from trailmap.planning.stage import GoalUnreachableError, unreachable_message

    limits: dict[str, object] = {"planner__seed": seed}
    if iterations is not None:
        limits["planner__max_iterations"] = iterations
    cfg = _config(config, **limits)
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

    with console.status(f"loading the map {map_dir}") as status, _pipeline(
        cfg, map_dir, cache_dir, no_cache, None, None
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
        typer.Option(min=0.0, max=1.0, help="semantic weight w stored with the map (config: 0.75)"),
    ] = None,
    segmenter: Annotated[
        str | None,
        typer.Option(help="trailnet | labels (ground-truth label topic) | yolo | onnx"),
    ] = None,
    model: Annotated[
        Path | None, typer.Option(help="segmentation model (default: the shipped trailnet.pt)")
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
    cfg = _config(config, fusion__weight=weight, segmenter__backend=segmenter,
                  segmenter__model=model)
    overrides = topic_overrides(
        lidar=lidar_topic,
        rgb=rgb_topic,
        depth=depth_topic,
        camera_info=camera_info_topic,
        depth_info=depth_info_topic,
        odometry=odometry_topic,
        labels=labels_topic,
    )
    with _Progress() as progress, _pipeline(cfg, out_dir, cache_dir, no_cache, force,
                                            progress) as pipe:
        result = pipe.build_map(logs if len(logs) > 1 else logs[0], out_dir,
                                overrides=overrides, recover=recover,
                                pose_source=pose_source, lidar_model=lidar_model)
    _print_build(result)


def _print_build(result) -> None:
    r = result.report
    icp = r["icp"]
    drops = ", ".join(f"{n} {why}" for why, n in r["frames_dropped"].items())
    if not icp["enabled"]:
        icp_line = "disabled (odometry only)"
    else:
        fit = "-" if icp["mean_fitness"] is None else f"{icp['mean_fitness']:.3f}"
        rmse = "-" if icp["mean_rmse"] is None else f"{icp['mean_rmse']:.3f}"
        icp_line = f"{icp['accepted']} of {icp['runs']} accepted, mean fitness {fit}, RMSE {rmse} m"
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
        ("ICP", icp_line),
        ("final correction", f"{icp['final_correction_m']:.3f} m, "
         f"{icp['final_correction_deg']:.2f} deg"),
        ("segmenter", r["segmenter"]),
        ("from cache", ", ".join(cached) if cached else "nothing"),
        ("time", f"{r['wall_s']:.1f} s ("
         + ", ".join(f"{k} {v:.1f}" for k, v in r["stage_seconds"].items()) + ")"),
    ):  # fmt: skip
        table.add_row(name, value)
    out.print(table)
    for line in result.notes:
        if line not in _Progress.printed:
            console.print(f"[yellow]note:[/] {line}", highlight=False)
    names = ", ".join(p.name for p in result.outputs)
    out.print(f"wrote {result.out_dir}/ ({names})")


@app.command("sweep-weights")
@user_errors
def sweep_weights(
    log_or_map: Annotated[
        Path, typer.Argument(help="a recording (its map is built or taken from the cache) or a "
                             "map folder")
    ],
    weights: Annotated[
        str, typer.Option(help="comma-separated fusion weights w in [0, 1]")
    ] = "0,0.25,0.5,0.75,1",
    runs: Annotated[int, typer.Option(min=1, help="runs (seeds) per weight")] = 5,
    route: Annotated[
        str | None, typer.Option(help="a route of the recording's simulated world (start and "
                                 "goal: its ends), e.g. path1")
    ] = None,
    start: Annotated[
        tuple[float, float, float] | None,
        typer.Option("--start", metavar="X Y Z", help="start in the map frame (m)"),
    ] = None,
    goal: Annotated[
        tuple[float, float, float] | None,
        typer.Option("--goal", metavar="X Y Z", help="goal in the map frame (m)"),
    ] = None,
    jobs: Annotated[int, typer.Option(min=1, help="local worker processes")] = 1,
    seed: Annotated[int | None, typer.Option(help="seed of the first run (config: 0)")] = None,
    iterations: Annotated[
        int, typer.Option(min=100, help="RRT* samples per run (no time limit: repeatable)")
    ] = 6000,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="sweep folder to write")] = Path(
        "out/sweep"),
    config: Annotated[Path | None, typer.Option(help="pipeline config YAML")] = None,
    segmenter: Annotated[
        str | None, typer.Option(help="segmenter for a recording's map (config: trailnet)")
    ] = None,
    cache_dir: CacheDir = None,
    no_cache: NoCache = False,
) -> None:
    """The paper's Table I study: plan and drive at each weight w, several seeds each."""
    try:
        ws = [float(w) for w in weights.split(",") if w.strip()]
    except ValueError:
        raise TrailmapError(f"--weights {weights!r}: give numbers, e.g. 0,0.5,1") from None
    cfg = _config(config, segmenter__backend=segmenter)
    with _Progress() as progress, _pipeline(cfg, out_dir, cache_dir, no_cache, None,
                                            progress) as pipe:
        progress.start("sweep", len(ws) * runs, "runs")

        def tick(done: int, total: int) -> None:
            progress.advance("sweep")

        result = pipe.sweep(log_or_map, out_dir, weights=ws, runs=runs, route=route,
                            start=start, goal=goal, seed=seed, iterations=iterations,
                            jobs=jobs, progress=tick)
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


@app.command("cache")
@user_errors
def cache_cmd(
    cache_dir: Annotated[
        Path | None,
        typer.Option("--cache-dir", help="cache folder (default: $TRAILMAP_CACHE_DIR, else "
                     "./.trailmap-cache)"),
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
    """List the stage cache's entries (stage, log, items, size, age) or prune them."""
    from trailmap.pipeline import STAGES, StageCache

    if stage is not None and stage not in STAGES:
        raise TrailmapError(f"--stage {stage}: use one of {', '.join(STAGES)}")
    root = cache_dir or StageCache.default_root(Path.cwd() / "x")
    cache = StageCache(root)
    if prune:
        n, size = cache.prune(older_than_s=None if older_than is None else older_than * 86400,
                              stage=stage, incomplete_only=incomplete)
        out.print(f"removed {n} entries ({size / 1e6:.1f} MB) from {root}")
        return
    cols = ("stage", "key", "log", "items", "state", "size", "age")
    rows = []
    total = 0
    for e in cache.entries():
        i = e.info()
        if (stage and i.stage != stage) or (incomplete and i.complete):
            continue
        total += i.size_bytes
        age = i.age_s
        rows.append((i.stage, i.key[:12], i.log, str(i.items),
                     "complete" if i.complete else f"partial ({i.chunks} chunks)",
                     f"{i.size_bytes / 1e6:.1f} MB",
                     f"{age / 86400:.1f} d" if age > 86400 else f"{age / 3600:.1f} h"))
    if out.is_terminal:
        table = Table(title=f"stage cache {root}", show_edge=False)
        for col in cols:
            table.add_column(col, justify="right" if col in ("items", "size", "age") else "left")
        for row in rows:
            table.add_row(*row)
        out.print(table)
    else:  # piped or redirected: tab-separated, nothing cut
        print("\t".join(cols))
        for row in rows:
            print("\t".join(row))
    out.print(f"{total / 1e6:.1f} MB in {root}")


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
