"""Run the trailmap CLI and interrupt it at a chosen point of writing its output.

    python tests/interrupt_driver.py POINT SIGNAL TARGET -- trailmap-args...

POINT: ``mid-write`` (after the first file lands in the staging folder, or the 5th message of
a log file), ``before-move`` (just before the rename / folder exchange that puts TARGET in
place) or ``after-move`` (just after it). SIGNAL: INT (Ctrl-C), TERM or KILL. The hooks wrap
``os.replace``, ``os.rename``, trailmap's exchange and no-replace rename and
``LogWriter.write`` of this process only; the command itself is the real CLI.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path


def main() -> None:
    point, sig_name, target = sys.argv[1], sys.argv[2], Path(sys.argv[3]).resolve()
    args = sys.argv[sys.argv.index("--") + 1:]
    sig = getattr(signal, f"SIG{sig_name}")
    # Ctrl-C as in a terminal: a process started in the background of a non-interactive shell
    # (as a CI runner may start the tests) inherits SIGINT ignored, and Python keeps it so
    signal.signal(signal.SIGINT, signal.default_int_handler)
    fired = [False]

    def fire() -> None:
        if not fired[0]:
            fired[0] = True
            os.kill(os.getpid(), sig)

    def is_target(dst) -> bool:
        return Path(dst).resolve() == target

    def in_staging(dst) -> bool:
        p = str(Path(dst).resolve())
        return ".partial" in p and str(target.parent) in p

    def wrap(fn):
        def hooked(src, dst, *a, **kw):
            if point == "before-move" and is_target(dst):
                fire()
            out = fn(src, dst, *a, **kw)
            if (point == "after-move" and is_target(dst)) or (
                    point == "mid-write" and in_staging(dst)):
                fire()
            return out
        return hooked

    os.replace = wrap(os.replace)
    os.rename = wrap(os.rename)
    import trailmap.fileio as fileio

    fileio._exchange = wrap(fileio._exchange)
    fileio._rename_noreplace = wrap(fileio._rename_noreplace)
    from trailmap.io.writer import LogWriter

    write, count = LogWriter.write, [0]

    def counted(self, *a, **kw):
        out = write(self, *a, **kw)
        count[0] += 1
        if point == "mid-write" and count[0] == 5:
            fire()
        return out

    LogWriter.write = counted
    from trailmap.cli import app

    sys.argv = ["trailmap", *args]
    app()


if __name__ == "__main__":
    main()
