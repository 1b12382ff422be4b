"""trailmap command line: a thin typer layer over :mod:`trailmap.pipeline`.

Each command parses its options, loads the config, calls one pipeline method and prints a
summary (:mod:`~trailmap.cli.common` holds the app, the error path and the shared options;
one module per group of commands).
"""

from trailmap.cli import configs, logs, maps, plans, reference, segmentation  # noqa: F401  (registers the commands)
from trailmap.cli.common import app

__all__ = ["app", "main"]


def main() -> None:  # pragma: no cover - console entry point
    app()
