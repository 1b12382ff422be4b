"""trailmap command line: a thin typer layer over :mod:`trailmap.pipeline`.

Each command parses its options, loads the config, calls one pipeline method and prints a
summary (:mod:`~trailmap.cli.common` holds the app, the error path and the shared options;
one module per group of commands).
"""

import os as _os
import signal as _signal
import sys as _sys
import threading as _threading


def _interrupted_while_loading(signum, frame) -> None:
    """Ctrl-C or SIGTERM before the command runs (the CLI's imports take a second or two):
    nothing was written yet; exit 130 (143) without a traceback."""
    terminated = signum == _signal.SIGTERM
    _os.write(2, b"terminated\n" if terminated else b"interrupted\n")
    _os._exit(143 if terminated else 130)


def _is_worker() -> bool:
    """A process that multiprocessing started (it imports the CLI with the main script; its
    parent handles the signals and ends it)."""
    mp = _sys.modules.get("multiprocessing")
    return mp is not None and mp.parent_process() is not None


_DEFAULTS = {_signal.SIGINT: _signal.default_int_handler, _signal.SIGTERM: _signal.SIG_DFL}
_loading = [] if _is_worker() else [
    sig for sig, handler in _DEFAULTS.items()
    if _threading.current_thread() is _threading.main_thread()
    and _signal.getsignal(sig) is handler]
for _sig in _loading:
    _signal.signal(_sig, _interrupted_while_loading)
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
    for _sig in _loading:
        _signal.signal(_sig, _DEFAULTS[_sig])

__all__ = ["app", "main"]


def main() -> None:  # pragma: no cover - console entry point
    app()
