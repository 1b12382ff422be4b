"""Ctrl-C and SIGTERM before a command's own handling starts (the CLI's imports, typer building
and parsing the command): nothing was written yet, so the process exits 130 (143) at once,
without a traceback."""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Any

DEFAULT_HANDLERS: dict[int, Any] = {signal.SIGINT: signal.default_int_handler,
                                    signal.SIGTERM: signal.SIG_DFL}
_HELD: dict[int, Any] = {}  # the signals whose loading handler is installed now


def interrupted_while_loading(signum: int, frame: Any) -> None:
    """The loading handler: "interrupted" ("terminated") on stderr, exit 130 (143)."""
    terminated = signum == signal.SIGTERM
    os.write(2, b"terminated\n" if terminated else b"interrupted\n")
    os._exit(143 if terminated else 130)


def is_worker() -> bool:
    """A process that multiprocessing started (it imports the CLI with the main script; its
    parent handles the signals and ends it)."""
    mp = sys.modules.get("multiprocessing")
    return mp is not None and mp.parent_process() is not None


def hold_loading_handlers() -> dict[int, Any]:
    """Install the loading handler for each signal that still has Python's default (in the
    main thread of the CLI's own process only); returns what was installed."""
    if threading.current_thread() is not threading.main_thread() or is_worker():
        return {}
    held = {sig: default for sig, default in DEFAULT_HANDLERS.items()
            if signal.getsignal(sig) is default}
    for sig in held:
        signal.signal(sig, interrupted_while_loading)
    _HELD.update(held)
    return held


def release_loading_handlers(held: dict[int, Any] | None = None) -> None:
    """Python's default handlers again for ``held`` (default: every signal held now)."""
    for sig, default in dict(_HELD if held is None else held).items():
        signal.signal(sig, default)
        _HELD.pop(sig, None)
