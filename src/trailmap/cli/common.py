"""What every command shares: the typer app, the consoles, the one error path (user mistakes
become one ``error:`` line and a non-zero exit code), the common options and the progress
display of the pipeline's stages."""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Annotated, ClassVar

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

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

REPO_ROOT = Path(__file__).resolve().parents[3]
DEFAULT_WORLD = REPO_ROOT / "configs" / "worlds" / "trail_park.yaml"


def _print_version(value: bool) -> None:
    if value:
        from trailmap import __version__

        out.print(f"trailmap {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", is_eager=True, callback=_print_version,
                     help="print the version and exit"),
    ] = False,
) -> None:
    """trailmap: offline traversability mapping and waypoint planning for trail robots."""
    from trailmap.runtime import tune_allocator

    tune_allocator()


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
