"""trailmap command line: a thin typer layer over :mod:`trailmap.pipeline`.

Each command parses its options, loads the config, calls one pipeline method and prints a
summary (:mod:`~trailmap.cli.common` holds the app, the error path and the shared options;
one module per group of commands).
"""

from trailmap.cli.loading import hold_loading_handlers as _hold
from trailmap.cli.loading import release_loading_handlers as _release

_loading = _hold()  # until the commands are imported
try:
    from trailmap.runtime import defer_signals_in_native_imports

    defer_signals_in_native_imports()  # the commands import Open3D, torch ... when they run
    from trailmap.cli import (  # noqa: F401  (the commands)
        batches,
        configs,
        logs,
        maps,
        plans,
        reference,
        segmentation,
    )
    from trailmap.cli.common import app
finally:
    _release(_loading)

__all__ = ["app", "main"]


def main() -> None:  # pragma: no cover - console entry point
    app()
