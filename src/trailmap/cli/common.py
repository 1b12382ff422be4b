"""What every command shares: the typer app, the consoles, the one error path (user mistakes
become one ``error:`` line and a non-zero exit code), the common options and the progress
display of the pipeline's stages."""

from __future__ import annotations

import errno
import functools
import os
import sys
from pathlib import Path
from typing import Annotated, Any, ClassVar

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from typer.core import TyperCommand, TyperGroup

from trailmap.cli.loading import hold_loading_handlers, release_loading_handlers
from trailmap.errors import ConfigKeyError, TrailmapError

# torch's OpenMP threads spin while idle by default; on a shared few-core machine that slows
# everything else (and torch itself) down. Set before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _flags_without_type(params: list) -> list:
    """``params`` with on/off flags shown without a value placeholder (``--recover``, not
    ``--recover <bool>``) in the help."""
    for param in params:
        if getattr(param, "is_flag", False):
            param.display_type_rich = _no_type
    return params


def _no_type(ctx: Any) -> None:
    return None


class _Command(TyperCommand):
    """A command whose help shows flags without a value placeholder."""

    def get_params(self, ctx: Any) -> list:
        return _flags_without_type(super().get_params(ctx))


class _Group(TyperGroup):
    """The command group with the CLI's one error path for usage mistakes: click's usage errors
    (unknown option, bad value, missing argument) become one ``error:`` line naming the
    command's ``--help``, exit code 2, instead of a boxed panel. A ``--help`` with no command
    prints the help."""

    def get_params(self, ctx: Any) -> list:
        return _flags_without_type(super().get_params(ctx))

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True,
             **extra: Any) -> Any:
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except typer.TyperException as exc:  # click's UsageError, BadParameter, FileError ...
            if type(exc).__name__ == "NoArgsIsHelpError":  # typer's own test (no public name)
                if exc.format_message():  # the help text; a rich help is printed already
                    typer.echo(exc.format_message(), err=True)
                raise SystemExit(2) from None
            _error_line(_usage_line(exc))
            code = exc.exit_code if exc.exit_code else 2
        except typer.Abort:
            console.print("[yellow]interrupted[/]", highlight=False)
            code = 130
        else:
            if not standalone_mode:
                return rv
            code = rv if isinstance(rv, int) else 0
        if not standalone_mode:
            raise SystemExit(code)
        sys.exit(code)


def _usage_line(exc: typer.TyperException) -> str:
    """``<what> (see `trailmap CMD --help`)`` for a click error, on one line."""
    # typer reports a Literal option's bad value through pydantic ("Value error, ...")
    what = " ".join(exc.format_message().split()).rstrip(".").replace("Value error, ", "")
    ctx = getattr(exc, "ctx", None)
    where = ctx.command_path if ctx is not None else "trailmap"
    return f"{what} (see `{where} --help`)"


class CommandApp(typer.Typer):
    """A typer app (the CLI or a group of its commands) with the CLI's group and command
    classes: one error path, flags shown without a value placeholder."""

    def __init__(self, **kwargs: Any) -> None:
        kwargs.setdefault("cls", _Group)
        kwargs.setdefault("no_args_is_help", True)
        kwargs.setdefault("add_completion", False)
        kwargs.setdefault("pretty_exceptions_enable", False)
        super().__init__(**kwargs)

    def command(self, *args: Any, **kwargs: Any):
        kwargs.setdefault("cls", _Command)
        return super().command(*args, **kwargs)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        """Run the CLI; a Ctrl-C or SIGTERM while typer builds and parses the command (before
        the command's own handling starts, see :func:`user_errors`) exits 130 (143) without a
        traceback, as during the imports."""
        held = hold_loading_handlers()
        try:
            return super().__call__(*args, **kwargs)
        finally:
            release_loading_handlers(held)


app = CommandApp(
    name="trailmap",
    help="Traversability maps and safe waypoints from recorded hiking-trail robot logs.",
)
console = Console(stderr=True)
out = Console()

# the flag that sets each config key (or argument of the core) that an error of the core names
CONFIG_FLAGS = {
    "force": "--force",
    "segmenter.backend": "--segmenter",
    "segmenter.model": "--model",
    "fusion.weight": "--weight",
    "planner.seed": "--seed",
    "planner.max_iterations": "--iterations",
    "planner.time_budget_s": "--time-budget",
    "sweep.weights": "--weights",
    "sweep.runs": "--runs",
    "sweep.iterations": "--iterations",
    "sweep.route": "--route",
    "sweep.start": "--start",
    "sweep.goal": "--goal",
}
DEFAULT_WORLD = "trail_park"
"""The shipped world of ``trailmap simulate`` (a name; see :mod:`trailmap.resources`)."""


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


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, a service manager, a job's time limit), raised in the main thread like
    Ctrl-C so that the same clean-up runs."""


def _terminate(signum: int, frame: Any) -> None:
    raise Terminated()


def _resend_lost_interrupt(hook):
    """A ``sys.unraisablehook`` that sends a Ctrl-C or SIGTERM to this process again when its
    exception was raised where Python cannot propagate it (a weakref callback or finalizer the
    garbage collector ran) and would otherwise be printed and lost; the handler runs again at
    the main thread's next step. Anything else goes to ``hook``."""
    import signal
    import threading

    def unraisable(info) -> None:
        if isinstance(info.exc_value, KeyboardInterrupt):
            sig = signal.SIGTERM if isinstance(info.exc_value, Terminated) else signal.SIGINT
            if threading.current_thread() is threading.main_thread():
                # raised here, the handler would run inside this hook, where its exception is
                # lost too: send it from another thread, once this hook has returned
                threading.Thread(target=signal.raise_signal, args=(sig,), daemon=True).start()
            else:
                signal.raise_signal(sig)
            return
        hook(info)

    return unraisable


def user_errors(fn):
    """The error path of every command: a user mistake (TrailmapError, a pydantic validation
    error of a value, an OS error naming a file) becomes one ``error:`` line on stderr and exit
    code 2; Ctrl-C exits 130 and SIGTERM 143, both after the unfinished outputs were discarded.
    Anything else is a bug and keeps its traceback (exit 1)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        import signal
        import threading

        previous = None
        hook = sys.unraisablehook
        if threading.current_thread() is threading.main_thread():
            release_loading_handlers()  # the command handles the signals from here on
            previous = signal.signal(signal.SIGTERM, _terminate)
            sys.unraisablehook = _resend_lost_interrupt(hook)
        try:
            return _run_command(fn, args, kwargs)
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
            sys.unraisablehook = hook

    return wrapper


_NO_ROOM = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


def _run_command(fn, args, kwargs):
    """``fn(*args, **kwargs)`` with user mistakes and interrupts turned into exit codes."""
    from pydantic import ValidationError

    from trailmap.fileio import forget_checks

    forget_checks()  # what earlier commands of this process saw at their outputs
    try:
        return fn(*args, **kwargs)
    except ConfigKeyError as exc:
        _error_line(exc.render(CONFIG_FLAGS))
        raise typer.Exit(exc.exit_code) from None
    except TrailmapError as exc:
        _error_line(str(exc))
        raise typer.Exit(exc.exit_code) from None
    except ValidationError as exc:
        from trailmap.configfile import validation_message

        _error_line(validation_message("options", exc))
        raise typer.Exit(2) from None
    except OSError as exc:
        what = exc.strerror or type(exc).__name__
        where = f"{exc.filename}: " if exc.filename else ""
        if exc.errno in _NO_ROOM:  # a full disk or quota, a file-size limit
            disk = "there" if where else "on the disk of the outputs or of the stage cache"
            _error_line(f"{where}{what}: free space {disk} (`trailmap cache --prune` removes "
                        "stage-cache entries) or write to another disk (--cache-dir, --out); "
                        "a rerun continues from what is cached")
            raise typer.Exit(2) from None
        if exc.filename is None:
            raise
        _error_line(f"{where}{what} (check the path and its permissions)")
        raise typer.Exit(2) from None
    except KeyboardInterrupt as exc:
        _interrupted(exc)
    except ImportError as exc:  # Ctrl-C inside an extension module's initialisation
        cause = exc.__cause__ or exc.__context__
        if not isinstance(cause, KeyboardInterrupt):
            raise
        _interrupted(cause)


def _interrupted(exc: KeyboardInterrupt) -> None:
    what = "terminated" if isinstance(exc, Terminated) else "interrupted"
    console.print(f"[yellow]{what}[/]: unfinished outputs were discarded", highlight=False)
    raise typer.Exit(143 if isinstance(exc, Terminated) else 130) from None


def _error_line(text: str) -> None:
    from rich.markup import escape  # the text is literal: 'trailmap[bench]' is no markup

    console.print(f"[bold red]error:[/] {escape(' '.join(text.split()))}", highlight=False,
                  soft_wrap=True)


# Help panels: every command groups its options the same way.
INPUTS, TOPICS, SETTINGS, OUTPUTS, CACHE = "Inputs", "Topics", "Stage settings", "Outputs", "Cache"
WHERE = "Where it runs"


def field_default(model: type, name: str) -> Any:
    """The default of a pydantic model's field, for a help text (the one place it is set)."""
    return model.model_fields[name].default


def field_choices(model: type, name: str) -> tuple[str, ...]:
    """The values a pydantic model's Literal field accepts (None of an optional left out)."""
    from typing import Literal, get_args, get_origin

    def values(tp: Any) -> tuple[str, ...]:
        if get_origin(tp) is Literal:
            return tuple(str(v) for v in get_args(tp))
        return tuple(v for arg in get_args(tp) for v in values(arg))

    return values(model.model_fields[name].annotation)


def choice_type(values: tuple[str, ...]) -> Any:
    """A Literal of ``values``: typer checks it and the help lists the choices."""
    from typing import Literal

    return Literal[values]


def shipped_help(kind: str, what: str, default: str | None = None) -> str:
    """Help of an option that takes a YAML file or a shipped name (:mod:`trailmap.resources`)."""
    from trailmap.resources import shipped_names

    names = ", ".join(shipped_names(kind))  # type: ignore[arg-type]
    tail = f" (default: {default})" if default else ""
    return f"{what}: a YAML file or a shipped name: {names}{tail}"


# Topic-role overrides shared by every command that reads a log (see trailmap.io.roles).
def _topic(role: str, what: str) -> typer.models.OptionInfo:
    from trailmap.io.roles import ROLE_FLAGS, ROLE_TYPES

    types = " or ".join(sorted(t.rsplit("/", 1)[-1] for t in ROLE_TYPES[role]))
    return typer.Option(ROLE_FLAGS[role], rich_help_panel=TOPICS,
                        help=f"{what} topic, {types} (default: detected)")


LidarTopic = Annotated[str | None, _topic("lidar", "LiDAR")]
RgbTopic = Annotated[str | None, _topic("rgb", "RGB image")]
DepthTopic = Annotated[str | None, _topic("depth", "depth image")]
CameraInfoTopic = Annotated[str | None, _topic("camera_info", "RGB camera info")]
DepthInfoTopic = Annotated[str | None, _topic("depth_info", "depth camera info")]
OdometryTopic = Annotated[str | None, _topic("odometry", "odometry (robot pose)")]
LabelsTopic = Annotated[str | None, _topic("labels", "ground-truth class image")]


def _pose_source_help() -> str:
    from trailmap.io.roles import POSE_SOURCE_HELP

    return (f"where the robot poses come from: {POSE_SOURCE_HELP} (default: auto, the first "
            "of Odometry, TF, PoseStamped, PoseWithCovarianceStamped)")


PoseSource = Annotated[
    str | None, typer.Option("--pose-source", rich_help_panel=INPUTS, help=_pose_source_help()),
]


def _lidar_models() -> str:
    from trailmap.io.velodyne import LIDAR_MODELS

    return ", ".join(LIDAR_MODELS)


LidarModel = Annotated[
    str | None,
    typer.Option("--lidar-model", rich_help_panel=INPUTS,
                 help="LiDAR of raw velodyne_msgs/VelodyneScan packets: auto or one of "
                 f"{_lidar_models()} (default: detected from the packets), or a calibration "
                 "file (.yaml, the ROS velodyne driver's format) for the detected model"),
]
Recover = Annotated[
    bool,
    typer.Option("--recover", rich_help_panel=INPUTS,
                 help="read what is readable from a damaged log and report the loss"),
]


def topic_overrides(**roles: str | None) -> dict[str, str]:
    """Role -> topic for the roles the user set."""
    return {role: topic for role, topic in roles.items() if topic}


class _LineProgress(Progress):
    """A rich progress bar that, when stderr is not a terminal (a file, nohup, CI), prints a
    plain line per task every 10 s instead (description, done/total, elapsed, rate)."""

    PERIOD_S = 10.0

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._printed_at: dict[int, float] = {}

    def _line(self, task_id, force: bool = False) -> None:
        import time

        if self.console.is_terminal:
            return
        now = time.monotonic()
        if not force and now - self._printed_at.get(task_id, 0.0) < self.PERIOD_S:
            return
        self._printed_at[task_id] = now
        task = self._tasks[task_id]
        elapsed = task.elapsed or 0.0
        if task.total is None:
            done = f"{task.completed:g}"
        elif task.total <= 1.0:
            done = f"{100 * task.completed / max(task.total, 1e-12):.0f} %"
        else:
            done = f"{task.completed:g}/{task.total:g}"
        rate = (f", {task.completed / elapsed:.2f}/s"
                if elapsed > 0 and task.completed and task.total and task.total > 1 else "")
        self.console.print(f"{task.description}: {done} ({elapsed:.0f} s{rate})",
                           highlight=False)

    def add_task(self, *args, **kwargs):
        import time

        task_id = super().add_task(*args, **kwargs)
        self._printed_at[task_id] = time.monotonic()  # the first line after PERIOD_S
        return task_id

    def update(self, task_id, **kwargs) -> None:
        super().update(task_id, **kwargs)
        self._line(task_id)

    def advance(self, task_id, advance: float = 1) -> None:
        super().advance(task_id, advance)
        self._line(task_id)

    def stop(self) -> None:
        import sys

        if sys.exc_info()[0] is None:  # the last state, unless an error ends the work
            for task_id in self._tasks:
                self._line(task_id, force=True)
        super().stop()


def progress_bar() -> Progress:
    """The progress bar of the commands outside the pipeline (simulate, train-seg, eval-seg)."""
    return _LineProgress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>5.1f}%"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
        redirect_stdout=False,
        redirect_stderr=False,
        disable=not console.is_terminal,  # plain lines instead (see _LineProgress)
    )


# -- the pipeline commands ---------------------------------------------------------------------
Jobs = Annotated[int, typer.Option(min=1, rich_help_panel=WHERE,
                                    help="local worker processes (--executor local)")]
ExecutorName = Annotated[
    choice_type(("local", "ray")),
    typer.Option("--executor", rich_help_panel=WHERE,
                 help="where the tasks run: local (--jobs processes here) or ray (a Ray "
                 "cluster; needs trailmap\\[ray])"),
]
RayAddress = Annotated[
    str | None,
    typer.Option("--ray-address", metavar="HOST:PORT", rich_help_panel=WHERE,
                 help="the Ray head (default: $RAY_ADDRESS, else a Ray instance started here "
                 "for the command)"),
]


def open_task_pool(executor: str, jobs: int, ray_address: str | None,
                   cpus_per_task: float = 1.0):
    """The task pool of ``--executor`` (connected and checked before any work)."""
    from trailmap.pipeline.pools import open_pool

    if executor != "ray" and ray_address is not None:
        raise TrailmapError("--ray-address: only with --executor ray")
    if executor == "ray":
        console.print("connecting to Ray" + (f" at {ray_address}" if ray_address else "")
                      + " ...", highlight=False)
    return open_pool(executor, jobs, ray_address, cpus_per_task)


CacheDir = Annotated[
    Path | None,
    typer.Option(
        "--cache-dir", rich_help_panel=CACHE,
        help="stage cache folder (default: $TRAILMAP_CACHE_DIR, else .trailmap-cache/ beside "
        "the output)",
    ),
]
NoCache = Annotated[
    bool, typer.Option("--no-cache", rich_help_panel=CACHE, help="keep no stage cache for this run")
]
ConfigFile = Annotated[
    str | None,
    typer.Option("--config", rich_help_panel=SETTINGS,
                 help=shipped_help("config", "pipeline config", "default")),
]
Overwrite = Annotated[
    bool,
    typer.Option("--overwrite", rich_help_panel=OUTPUTS,
                 help="replace an existing output of the same kind (anything else at --out is "
                 "never replaced)"),
]
Force = Annotated[
    list[str] | None,
    typer.Option(
        "--force", rich_help_panel=CACHE,
        help="recompute this stage and everything after it (perception, terrain, fusion, "
        "registration, map); repeatable",
    ),
]


class CliProgress:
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
            elapsed = task.elapsed or 0.0
            rate = f", {task.completed / elapsed:.1f}/s" if elapsed > 0 and task.completed else ""
            console.print(f"{stage}: {int(task.completed)}/{total} {task.fields['unit']} "
                          f"({elapsed:.0f} s{rate})", highlight=False)

    def start(self, stage: str, total, unit: str) -> None:
        import time

        self.tasks[stage] = self.bar.add_task(stage, total=total, unit=unit)
        self.last_line[stage] = time.monotonic()  # plain lines: the first after 10 s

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
        from rich.markup import escape

        console.print(f"[yellow]note:[/] {escape(text)}", highlight=False, soft_wrap=True)

    def done(self, stage: str) -> None:
        task = self.tasks.get(stage)
        if task is not None:
            t = self.bar.tasks[task]
            self.bar.update(task, total=t.completed)
            if not self.live:
                self._plain(stage, force=True)


MAX_COORDINATE_M = 1e6
"""Largest |x|, |y|, |z| of a goal or start given on the command line (m): 1000 km from the
map's origin, beyond any recorded trail."""


def check_point(option: str, xyz: tuple[float, float, float] | None) -> None:
    """TrailmapError unless ``xyz`` is a finite point within :data:`MAX_COORDINATE_M`."""
    import math

    if xyz is not None and not all(math.isfinite(v) and abs(v) <= MAX_COORDINATE_M
                                   for v in xyz):
        raise TrailmapError(f"{option} {' '.join(f'{v:g}' for v in xyz)}: give a finite point "
                            f"in the map frame (metres, each coordinate within "
                            f"±{MAX_COORDINATE_M:g})")


def available_cpus() -> int:
    """The CPUs this process may run on."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, cpus or 1)


def check_jobs(jobs: int) -> int:
    """``jobs`` capped at the CPUs this process may run on, with a note when it is (the results
    do not depend on the number of worker processes)."""
    cpus = available_cpus()
    if jobs > cpus:
        console.print(f"[yellow]note:[/] --jobs {jobs}: {cpus} CPUs available here; running "
                      f"{cpus} worker processes", highlight=False)
    return min(jobs, cpus)


def check_paths(outputs: list[Path | None], inputs: list[Path | str | None], *,
                cache_dir: Path | None = None, no_cache: bool = True,
                cache_beside: Path | None = None) -> None:
    """Before any work: no output is (or holds, or lies inside) an input, and the stage cache
    (``cache_dir``, else its default beside ``cache_beside``) is not inside an output."""
    from trailmap.fileio import check_not_input
    from trailmap.pipeline import StageCache

    check_not_input(outputs, inputs)
    if no_cache:
        return
    root = Path(os.path.realpath(cache_dir or StageCache.default_root(cache_beside)))
    for o in outputs:
        if o is not None and root.is_relative_to(os.path.realpath(o)):
            raise TrailmapError(f"--cache-dir {cache_dir or root}: inside the output {o}, "
                                "which is replaced as a whole (give a cache folder outside "
                                "--out)")


def open_pipeline(cfg, output: Path | None, cache_dir: Path | None, no_cache: bool, force, progress,
              overwrite: bool = False):
    from trailmap.pipeline import Pipeline, StageCache

    root = None if no_cache else (cache_dir or StageCache.default_root(output))
    return Pipeline(cfg, cache=root, force=force or (), progress=progress, overwrite=overwrite)


def load_cli_config(path: str | Path | None, **options):
    from trailmap.config import load_config

    return load_config(path).with_options(**options)
