"""`trailmap simulate` and `trailmap info`: recordings made and inspected."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from trailmap.cli.common import (
    DEFAULT_WORLD,
    INPUTS,
    OUTPUTS,
    SETTINGS,
    CameraInfoTopic,
    DepthInfoTopic,
    DepthTopic,
    LabelsTopic,
    LidarModel,
    LidarTopic,
    OdometryTopic,
    Overwrite,
    PoseSource,
    Recover,
    RgbTopic,
    app,
    check_paths,
    console,
    out,
    progress_bar,
    shipped_help,
    topic_overrides,
    user_errors,
)
from trailmap.errors import TrailmapError
from trailmap.io.reader import LogFormat
from trailmap.robot import DEFAULT_PROFILE

Robot = Annotated[str, typer.Option(
    rich_help_panel=INPUTS, help=shipped_help("robot", "robot profile (sensor extrinsics where "
                                              "the log has no TF, footprint)"))]


@app.command(epilog="Example: trailmap simulate --route path1 --seed 1 --duration 25 "
             "--out data/run.mcap")
@user_errors
def simulate(
    out_paths: Annotated[
        list[Path] | None,
        typer.Option("--out", "-o", rich_help_panel=OUTPUTS,
                     help="output log: .mcap, .bag, or a folder for rosbag2; repeat to write the "
                     "same messages in several formats"),
    ] = None,
    overwrite: Overwrite = False,
    dataset: Annotated[
        Path | None,
        typer.Option(rich_help_panel=OUTPUTS, help="also export RGB frames + labels as a YOLO "
                     "segmentation dataset here (a new folder or an earlier export)"),
    ] = None,
    world: Annotated[str, typer.Option(rich_help_panel=INPUTS,
                                       help=shipped_help("world", "world"))] = DEFAULT_WORLD,
    world_seed: Annotated[
        int | None,
        typer.Option(rich_help_panel=INPUTS, min=0,
                     help="generate a park from this seed and the world file (see "
                     "WorldVariation for the ranges); default: the world file as it is"),
    ] = None,
    route: Annotated[str, typer.Option(rich_help_panel=INPUTS,
                                       help="route of the world to drive")] = "path1",
    robot: Robot = DEFAULT_PROFILE,
    sim_config: Annotated[
        str | None,
        typer.Option("--sim-config", rich_help_panel=INPUTS,
                     help=shipped_help("sim", "sensor and drive settings", "default")),
    ] = None,
    seed: Annotated[int, typer.Option(rich_help_panel=SETTINGS,
                                      help="seed of the sensor noise, wander and drift")] = 0,
    duration: Annotated[
        float | None, typer.Option(rich_help_panel=SETTINGS, min=0.1,
                                   help="seconds to drive (default: the whole route)")
    ] = None,
    fmt: Annotated[
        LogFormat | None,
        typer.Option("--format", rich_help_panel=OUTPUTS,
                     help="log format (default: from each --out path)"),
    ] = None,
    lidar_packets: Annotated[
        bool,
        typer.Option("--lidar-packets", rich_help_panel=SETTINGS,
                     help="record the HDL-32E as raw velodyne_msgs/VelodyneScan packets on "
                     "/velodyne_packets instead of PointCloud2"),
    ] = False,
    compressed_images: Annotated[
        bool,
        typer.Option("--compressed-images", rich_help_panel=SETTINGS,
                     help="record the ZED images as image_transport's compressed transports do "
                     "(RGB JPEG on .../compressed, depth on .../compressedDepth, labels PNG): "
                     "about an eighth of the raw images' bytes"),
    ] = False,
    out_and_back: Annotated[
        bool,
        typer.Option("--out-and-back", rich_help_panel=SETTINGS,
                     help="past the route's end, turn in place and drive it back, again and "
                     "again, until --duration (drives longer than the route)"),
    ] = False,
) -> None:
    """Drive a route of a simulated hiking-trail world and record its sensors to logs."""
    from trailmap.io.writer import format_from_path
    from trailmap.robot import load_profile
    from trailmap.sim import load_sim_config
    from trailmap.sim.config import load_world
    from trailmap.sim.record import Output, check_simulation_outputs
    from trailmap.sim.record import simulate as run_simulation
    from trailmap.sim.variation import generate_world
    from trailmap.sim.world import build_world

    out_paths = out_paths or []
    if not out_paths and dataset is None:
        raise TrailmapError("nothing to write: give --out FILE (and/or --dataset DIR)")
    if fmt is not None and len(out_paths) > 1:
        raise TrailmapError("--format applies to a single --out; name each output by extension")
    outputs = [Output(p, fmt or format_from_path(p)) for p in out_paths]
    # inputs given as files (a shipped name is no path of the user's)
    given = [p for p in (world, sim_config, robot) if p is not None and Path(p).exists()]
    check_paths([*out_paths, dataset], given)
    check_simulation_outputs(outputs, dataset, overwrite=overwrite)
    world_cfg = load_world(world)
    if world_seed is not None:
        world_cfg = generate_world(world_cfg, world_seed)
    sim = load_sim_config(sim_config)
    if lidar_packets:
        from pydantic import ValidationError

        from trailmap.configfile import validation_message

        try:
            sim = type(sim).model_validate(
                {**sim.model_dump(), "lidar": {**sim.lidar.model_dump(), "packets": True}})
        except ValidationError as exc:
            raise TrailmapError(validation_message("--lidar-packets", exc)) from None
    if compressed_images:
        sim = sim.model_copy(
            update={"camera": sim.camera.model_copy(update={"compressed": True})})
    if out_and_back:
        if duration is None:
            raise TrailmapError("--out-and-back needs --duration SECONDS (the drive's length)")
        sim = sim.model_copy(update={"drive": sim.drive.model_copy(update={"out_and_back": True})})
    profile = load_profile(robot)
    with console.status("building world"):
        built = build_world(world_cfg)
        built.route(route)
    with progress_bar() as bar:
        task = bar.add_task(f"simulating {route}", total=1.0)

        def tick(done: float, total: float) -> None:
            bar.update(task, completed=done / max(total, 1e-9))

        summary = run_simulation(built, sim, profile, route, seed, duration, outputs, dataset,
                                 tick, overwrite=overwrite)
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


@app.command(epilog="Example: trailmap info run.mcap (or --json for the whole report)")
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
    robot: Robot = DEFAULT_PROFILE,
    pose_source: PoseSource = None,
    lidar_model: LidarModel = None,
    as_json: Annotated[
        bool,
        typer.Option("--json", rich_help_panel=OUTPUTS, help="print the whole report as JSON "
                     "(its JSON schema: trailmap.io.info_schema(), shipped as "
                     "trailmap/data/info.schema.json)"),
    ] = False,
) -> None:
    """Topics, rates, detected roles, encodings, pose coverage and warnings of a log."""
    from trailmap.fileio import strict_json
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
        print(json.dumps(strict_json(info_json(log, overrides, **kwargs)), indent=1,
                         allow_nan=False))
    else:
        print_info(log, out, overrides, **kwargs)
