"""trailmap command line: a thin typer layer over the pipeline stages.

Each command parses its options, loads the config, calls one stage function and prints a
summary. User mistakes (TrailmapError) become one ``error:`` line and a non-zero exit code.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from trailmap.errors import TrailmapError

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
    fallback = {name: e.matrix() for name, e in profile.sensors.items()}
    print_info(
        logs if len(logs) > 1 else logs[0],
        out,
        overrides,
        recover=recover,
        base_frame=profile.base_frame,
        fallback_extrinsics=fallback,
    )


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
