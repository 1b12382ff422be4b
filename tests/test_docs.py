"""The README and the manual agree with the CLI: every `trailmap ...` command line and every
option the README names exists in the typer app, the README stays a front door, and
docs/cli.md is the reference generated from the app as it is now."""

from __future__ import annotations

import re
import shlex

import typer.main

from trailmap.cli import app
from trailmap.cli.reference import cli_markdown

from .conftest import REPO

README = REPO / "README.md"


def _commands() -> dict[str, set[str]]:
    """'trailmap build-map' -> its option names, for every visible command (groups
    recursed)."""
    out: dict[str, set[str]] = {}

    def walk(group, path: str) -> None:
        out[path] = {o for p in group.params for o in (*p.opts, *p.secondary_opts)} | {"--help"}
        for name, cmd in group.commands.items():
            if cmd.hidden:
                continue
            if hasattr(cmd, "commands"):
                walk(cmd, f"{path} {name}")
            else:
                out[f"{path} {name}"] = {o for p in cmd.params
                                         for o in (*p.opts, *p.secondary_opts)} | {"--help"}

    walk(typer.main.get_command(app), "trailmap")
    return out


def _command_lines(text: str) -> list[str]:
    """`trailmap ...` in code blocks (comments cut) and in inline code."""
    lines, fenced = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif fenced and line.strip().startswith("trailmap "):
            lines.append(line.split(" #")[0].strip())
    inline = re.findall(r"`(trailmap [^`]+)`", text)
    return lines + [s.replace("\\|", "|") for s in inline]


def _check(line: str, commands: dict[str, set[str]]) -> str | None:
    words = shlex.split(re.sub(r"[\[\]()|]", " ", line.replace(">", " ")))
    path = "trailmap"
    rest = words[1:]
    while rest and f"{path} {rest[0]}" in commands:
        path, rest = f"{path} {rest[0]}", rest[1:]
    options = commands[path]
    if path == "trailmap" and rest and rest[0].isupper():  # `trailmap COMMAND --help`
        options = set().union(*commands.values())
    elif path == "trailmap" and rest and not rest[0].startswith("-"):
        return f"{line}: no command {rest[0]!r}"
    for w in rest:
        if w.startswith("-") and not re.fullmatch(r"-?\d[\d.]*", w):
            if w.split("=")[0] not in options:
                return f"{line}: {path} has no option {w}"
    return None


def test_every_command_line_of_the_readme_exists():
    text = README.read_text()
    commands = _commands()
    lines = _command_lines(text)
    assert len(lines) >= 15  # the first run, the own-bag steps, the command table
    bad = [msg for line in lines if (msg := _check(line, commands))]
    assert bad == []
    named = {c for c in commands for line in lines if f"{line} ".startswith(f"{c} ")}
    assert set(commands) - {"trailmap"} <= named  # the README names every (visible) command


def test_every_option_the_readme_names_exists():
    names = set(re.findall(r"`(--[a-z][a-z0-9-]*)", README.read_text()))
    known = set().union(*_commands().values())
    assert names and names - known == set()


def test_the_checks_catch_a_wrong_command_or_option():
    commands = _commands()
    assert _check("trailmap build-map run.mcap --weight 0.5", commands) is None
    assert _check("trailmap plan --goal -35.0 -37.6 2.0", commands) is None
    assert "no option --wieght" in _check("trailmap build-map run.mcap --wieght 0.5", commands)
    assert "no command 'buildmap'" in _check("trailmap buildmap run.mcap", commands)
    assert "no option --section" in _check("trailmap config --section planner", commands)


def test_the_readme_is_a_front_door():
    lines = README.read_text().splitlines()
    assert len(lines) <= 200
    assert "make demo" in README.read_text() and "make test" in README.read_text()


def test_the_cli_reference_is_current():
    page = (REPO / "docs" / "cli.md").read_text()
    assert page == cli_markdown(), "docs/cli.md is stale: run `make docs`"


def test_make_bench_rewrites_the_tables_of_the_performance_page(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_run", REPO / "bench" / "run.py")
    run = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run)
    page = tmp_path / "performance.md"
    page.write_text((REPO / "docs" / "performance.md").read_text())
    result = {"figures": [{"metric": "cold build", "value": 50.0, "unit": "s", "target": "≥ 1",
                           "ok": True}]}
    assert run.update_docs(page, {"pipeline": result, "nothing": result}, "2-core X") == [
        "pipeline"]
    text = page.read_text()
    block = text.split("<!-- bench:pipeline -->\n")[1].split("<!-- /bench:pipeline -->")[0]
    assert block == ("Measured on a 2-core X by `make bench`:\n\n| figure | value | target | met |"
                     "\n| --- | --- | --- | --- |\n| cold build | 50.0 s | ≥ 1 | yes |\n")
    assert "<!-- bench:planner -->" in text  # the other tables stay
    names = set(re.findall(r"<!-- bench:(\w+) -->", text))
    assert names == {p.stem.removeprefix("bench_") for p in (REPO / "bench").glob("bench_*.py")}
