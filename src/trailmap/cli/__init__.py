"""trailmap command line: a thin typer layer over :mod:`trailmap.pipeline`.

Each command parses its options, loads the config, calls one pipeline method and prints a
summary (:mod:`~trailmap.cli.common` holds the app, the error path and the shared options;
one module per group of commands).
"""

import os as _os
import signal as _signal
import threading as _threading


def _interrupted_while_loading(signum, frame) -> None:
    """Ctrl-C before the command runs (the CLI's imports take a second or two): nothing was
    written yet; exit 130 without a traceback."""
    _os.write(2, b"interrupted\n")
    _os._exit(130)


_loading = _threading.current_thread() is _threading.main_thread() and (
    _signal.getsignal(_signal.SIGINT) is _signal.default_int_handler)
if _loading:
    _signal.signal(_signal.SIGINT, _interrupted_while_loading)
try:
    from trailmap.runtime import defer_signals_in_native_imports

    defer_signals_in_native_imports()  # the commands import Open3D, torch ... when they run
    from trailmap.cli import (  # noqa: F401  (the commands)
        configs,
        logs,
        maps,
        plans,
        reference,
        segmentation,
    )
    from trailmap.cli.common import app
finally:
    if _loading:
        _signal.signal(_signal.SIGINT, _signal.default_int_handler)

__all__ = ["app", "main"]


def main() -> None:  # pragma: no cover - console entry point
    app()
