"""Every command's output is atomic: interrupted (Ctrl-C or SIGKILL) while writing — after the
first staged file, just before the move into place, just after it — an existing output is
either intact or replaced by a complete new one, and nothing else at the output's parent
changes. After Ctrl-C no staging folder is left behind either. The command runs as a real
process (tests/interrupt_driver.py puts the signal at the point)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from trailmap.io.mapfile import load_map

REPO = Path(__file__).resolve().parents[1]
DRIVER = REPO / "tests" / "interrupt_driver.py"
SHORT = REPO / "data" / "samples" / "formats" / "trail_p1_short.mcap"
SMALL = REPO / "data" / "samples" / "small" / "trail_small.mcap"

POINTS = [("mid-write", "INT"), ("before-move", "INT"), ("after-move", "INT"),
          ("mid-write", "TERM"), ("before-move", "KILL"), ("after-move", "KILL")]
EXIT = {"INT": 130, "TERM": 143, "KILL": -signal.SIGKILL}


def _digest(path: Path) -> dict[str, str]:
    if path.is_file():
        return {"": hashlib.blake2b(path.read_bytes(), digest_size=8).hexdigest()}
    return {str(p.relative_to(path)): hashlib.blake2b(p.read_bytes(), digest_size=8).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def _complete(command: str, path: Path) -> bool:
    """Whether ``path`` is a whole output of ``command``."""
    try:
        if command in ("simulate", "terrain"):
            from mcap.reader import make_reader

            with open(path, "rb") as f:
                summary = make_reader(f).get_summary()
            ok = summary is not None and summary.statistics.message_count > 0
            if command == "simulate":
                from trailmap.sim.truth import ground_truth_dir

                ok = ok and (ground_truth_dir(path) / "recording.json").is_file()
            return ok
        if command == "build-map":
            load_map(path)
            return all((path / n).is_file() for n in (
                "map.npz", "map.ply", "map.mcap", "meta.json", "map.png",
                "map_traversability.png", "build.json", "config.yaml"))
        if command == "plan":
            json.loads((path / "plan.json").read_text())
            return (path / "plan.mcap").is_file() and (path / "plan.png").is_file()
        if command == "sweep-weights":
            json.loads((path / "sweep.json").read_text())
            return all((path / n).is_file() for n in ("sweep.csv", "table.md", "metrics.png",
                                                       "paths.png"))
        if command == "eval-seg":
            return "miou" in json.loads(path.read_text())
        if command == "train-seg":
            import torch

            return "state_dict" in torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        return False
    raise AssertionError(command)


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "src"),
                                                        os.environ.get("PYTHONPATH", "")])}


def _run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """Run ``argv`` in its own session; output through files, not pipes (a killed process's
    children must not keep the test waiting), and the session cleaned up after."""
    import tempfile

    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(argv, cwd=cwd, env=_env(), stdout=out, stderr=err,
                                start_new_session=True)
        try:
            code = proc.wait(timeout=600)
        finally:
            try:
                os.killpg(proc.pid, signal.SIGKILL)  # anything it left running
            except (ProcessLookupError, PermissionError):
                pass
        out.seek(0)
        err.seek(0)
        return subprocess.CompletedProcess(argv, code, out.read(), err.read())


def _trailmap(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return _run([sys.executable, "-m", "trailmap.cli", *args], cwd)


@pytest.fixture(scope="module")
def map_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("imap") / "map"
    r = _trailmap(["build-map", str(SMALL), "--segmenter", "labels", "--out", str(out),
                   "--no-cache"], out.parent)
    assert r.returncode == 0, r.stderr
    return out


def _commands(map_dir: Path, dataset: Path) -> dict[str, tuple[str, list[str]]]:
    """command -> (output name, args writing it)."""
    return {
        "simulate": ("run.mcap", ["simulate", "--route", "path1", "--seed", "5",
                                  "--duration", "1", "--out", "run.mcap"]),
        "terrain": ("t.mcap", ["terrain", str(SHORT), "--out", "t.mcap", "--no-cache"]),
        "build-map": ("map", ["build-map", str(SHORT), "--segmenter", "labels", "--out",
                              "map", "--no-cache"]),
        "plan": ("plan", ["plan", "--map", str(map_dir), "--goal", "-35.0", "-37.6", "2.0",
                          "--iterations", "400", "--out", "plan"]),
        "sweep-weights": ("sweep", ["sweep-weights", str(map_dir), "--weights", "0,1", "--runs",
                                    "1", "--iterations", "300", "--start", "-44", "-39.5",
                                    "2.0", "--goal", "-35.0", "-37.6", "2.0", "--out", "sweep"]),
        "eval-seg": ("m.json", ["eval-seg", str(SMALL), "--every", "20", "--json", "m.json"]),
        "train-seg": ("m.pt", ["train-seg", str(dataset), "--out", "m.pt", "--epochs", "1",
                               "--batch-size", "4"]),
    }


@pytest.fixture(scope="module")
def dataset(tiny_recording):
    """A small YOLO segmentation export (the tiny world's frames)."""
    return tiny_recording[0] / "dataset"


@pytest.fixture(scope="module")
def earlier_outputs(tmp_path_factory, map_dir, dataset):
    """command -> a folder holding that command's output of an earlier run (made once)."""
    made: dict[str, Path] = {}

    def get(command: str) -> Path:
        if command not in made:
            folder = tmp_path_factory.mktemp(f"earlier-{command}")
            name, args = _commands(map_dir, dataset)[command]
            first = _trailmap(args, folder)
            assert first.returncode == 0, first.stderr[-2000:]
            assert _complete(command, folder / name)
            made[command] = folder
        return made[command]

    return get


@pytest.mark.parametrize("point,sig", POINTS)
@pytest.mark.parametrize("command", ["simulate", "terrain", "build-map", "plan",
                                     "sweep-weights", "eval-seg", "train-seg"])
def test_an_interrupted_command_leaves_the_old_output_or_a_complete_new_one(
        tmp_path, map_dir, dataset, earlier_outputs, command, point, sig):
    import shutil

    name, args = _commands(map_dir, dataset)[command]
    if command in ("eval-seg", "train-seg") and point == "mid-write":  # one file, not staged
        point = "before-move"
    shutil.copytree(earlier_outputs(command), tmp_path, dirs_exist_ok=True, symlinks=True)
    (tmp_path / "thesis.tex").write_text("\\chapter{Trails}\n")
    target = tmp_path / name
    assert _complete(command, target)
    old = _digest(target)
    proc = _run([sys.executable, str(DRIVER), point, sig, str(target), "--", *args,
                 "--overwrite"], tmp_path)
    assert proc.returncode == EXIT[sig], proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert _complete(command, target), f"{target} is not a whole {command} output"
    now = _digest(target)
    if point == "before-move":
        assert now == old  # still the old one
    assert (tmp_path / "thesis.tex").read_text() == "\\chapter{Trails}\n"
    left = sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("."))
    left = [n for n in left if not n.startswith(".trailmap-cache")]
    if sig in ("INT", "TERM"):
        assert left == [], left  # Ctrl-C and SIGTERM clean the staging up
    else:
        assert all(".partial" in n or n.endswith(".old") for n in left), left


def test_a_signal_during_a_native_import_waits_for_the_import_to_finish():
    """Ctrl-C while an extension module initialises is acted on once the step is done: the
    interrupted call completes, then the handler in place raises (an interrupt inside a
    library's init leaves it half set up)."""
    from importlib.machinery import ExtensionFileLoader

    import trailmap.cli  # noqa: F401  (installs the deferral for every extension import)
    from trailmap.runtime import _deferring

    assert getattr(ExtensionFileLoader, "_trailmap_deferring", False)
    done = []

    def init() -> str:
        os.kill(os.getpid(), signal.SIGINT)
        done.append(signal.getsignal(signal.SIGINT))
        return "ready"

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            _deferring(init)()
        assert len(done) == 1  # the call ran to its end first
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        assert _deferring(lambda: "ok")() == "ok"  # nothing left pending
    finally:
        signal.signal(signal.SIGINT, previous)


@pytest.mark.parametrize("exc", ["interrupt", "terminate"])
def test_an_interrupt_lost_in_a_callback_is_sent_again(exc):
    """A Ctrl-C or SIGTERM whose exception is raised inside a weakref callback (which Python
    can only report as unraisable) is sent to the process again, so the command still stops;
    other unraisable exceptions go to the hook before it."""
    import gc
    import weakref

    from trailmap.cli.common import Terminated, _resend_lost_interrupt

    sig = signal.SIGINT if exc == "interrupt" else signal.SIGTERM
    raised = Terminated if exc == "terminate" else KeyboardInterrupt
    seen, passed_on = [], []
    previous = signal.signal(sig, lambda s, _f: seen.append(s))
    hook = sys.unraisablehook
    sys.unraisablehook = _resend_lost_interrupt(passed_on.append)
    try:
        class Thing:
            pass

        def callback(_ref, error=raised) -> None:
            raise error()

        thing = Thing()
        ref = weakref.ref(thing, callback)
        del thing
        gc.collect()
        assert ref() is None
        assert seen == [sig] and passed_on == []
        keep = weakref.ref(other := Thing(), lambda _r: 1 / 0)
        del other
        gc.collect()
        assert keep() is None and len(passed_on) == 1
        assert isinstance(passed_on[0].exc_value, ZeroDivisionError)
    finally:
        sys.unraisablehook = hook
        signal.signal(sig, previous)
