"""`trailmap cli-reference`: the command-line reference (docs/cli.md) generated from the typer
app, so that the manual lists exactly the commands and options the CLI has."""

from __future__ import annotations

from enum import Enum
from pathlib import PurePath
from typing import Any

import typer
import typer.main

from trailmap.cli.common import app

HEADER = """# Command-line reference

Every command, argument and option of `trailmap`, generated from the CLI itself by
`trailmap cli-reference > docs/cli.md` (`make docs`; a test fails when this page is stale).
`trailmap COMMAND --help` prints the same, grouped into panels. Options that take a file
of the package (`--config`, `--robot`, `--world`, `--sim-config`) also take a shipped name,
see [inputs](inputs.md#configs-robots-and-worlds).

**Exit codes.** 0 done; 2 a mistake in the input (a missing or damaged file, a wrong topic, an
unknown option or route, a bad config value, an unusable output path), told as one line on
stderr, `error: <what> (<what to do>)`, before any work starts where it can be known then; 3 a
goal the planner cannot reach (the partial plan is written); 130 Ctrl-C and 143 SIGTERM, both
after discarding the unfinished outputs; 1 a bug in trailmap, with its Python traceback.
With stderr not a terminal (a file, nohup, CI), progress is a plain line per stage every 10 s
(done/total, rate).
"""


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _default(param: Any) -> str:
    """The default as the help shows it: a name, a relative path, on/off for a flag."""
    value = param.default
    if getattr(param, "is_flag", False):
        if param.secondary_opts:
            return f"`{param.opts[0] if value else param.secondary_opts[0]}`" if (
                value is not None) else ""
        return "off" if not value else "on"
    if value is None or not getattr(param, "show_default", True) or param.required:
        return ""
    if isinstance(value, Enum):
        value = value.value
    if isinstance(value, (list, tuple)):
        return "`" + " ".join(str(v) for v in value) + "`"
    if isinstance(value, PurePath):
        value = value.as_posix()
    return f"`{value}`"


def _value(param: Any, ctx: Any) -> str:
    """The value an option takes (choices listed), its range; empty for a flag."""
    if getattr(param, "is_flag", False):
        return ""
    text = param.display_type(ctx).strip("<>")
    many = text.startswith("list[") and text.endswith("]")
    if many:
        text = text[5:-1].lower()
    text = text.removesuffix(" range")
    lo, hi = getattr(param, "min", None), getattr(param, "max", None)
    if lo is not None and hi is not None:
        text += f" in [{lo:g}, {hi:g}]"
    elif lo is not None:
        text += f" ≥ {lo:g}"
    elif hi is not None:
        text += f" ≤ {hi:g}"
    if param.param_type_name == "argument" and many:
        text += ", one or more"
    elif many or getattr(param, "multiple", False):
        text += ", repeatable"
    return _cell(text)


def _names(param: Any) -> str:
    if param.param_type_name == "argument":
        name = (param.metavar or param.name).upper()
        return f"`{name}{'...' if param.nargs == -1 else ''}`" + (
            " (required)" if param.required else "")
    names = [*param.opts, *param.secondary_opts]
    return ", ".join(f"`{n}`" for n in names) + (" (required)" if param.required else "")


def _command(path: str, cmd: Any, parent: Any) -> list[str]:
    ctx = typer.Context(cmd, info_name=path.split()[-1], parent=parent)
    args = [p for p in cmd.params if p.param_type_name == "argument"]
    usage = " ".join(["[OPTIONS]"] + [
        f"{(p.metavar or p.name).upper()}{'...' if p.nargs == -1 else ''}" if p.required
        else f"[{(p.metavar or p.name).upper()}]" for p in args])
    lines = [f"## {path}", "", _cell(cmd.help or ""), "", f"`{path} {usage}`", ""]
    params = [p for p in cmd.get_params(ctx) if not getattr(p, "hidden", False)
              and p.name != "help"]
    if params:
        lines += ["| argument / option | value | default | description |",
                  "| --- | --- | --- | --- |"]
        for p in params:
            lines.append(f"| {_names(p)} | {_value(p, ctx)} | {_default(p)} | "
                         f"{_cell(p.help or '')} |")
        lines.append("")
    if cmd.epilog:
        lines += [_cell(cmd.epilog), ""]
    return lines


def cli_markdown() -> str:
    """docs/cli.md: every command of the app (groups recursed), in the order of ``--help``."""
    root = typer.main.get_command(app)
    ctx = typer.Context(root, info_name="trailmap")
    lines = [HEADER]

    def walk(group: Any, path: str, gctx: Any) -> None:
        for name in group.list_commands(gctx):
            cmd = group.get_command(gctx, name)
            if cmd is None or cmd.hidden:
                continue
            sub = f"{path} {name}"
            if hasattr(cmd, "list_commands"):
                walk(cmd, sub, typer.Context(cmd, info_name=name, parent=gctx))
            else:
                lines.extend(_command(sub, cmd, gctx))

    walk(root, "trailmap", ctx)
    return "\n".join(lines).rstrip() + "\n"


@app.command("cli-reference", hidden=True)
def cli_reference() -> None:
    """Print the command-line reference (docs/cli.md) as Markdown."""
    typer.echo(cli_markdown(), nl=False)
