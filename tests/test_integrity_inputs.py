"""Integrity of what trailmap writes and of how it takes its inputs.

- The bad-input table: each case ends as one ``error:`` line with exit code 2 before any work,
  and no file in the working folder (inputs included) changed: names, sizes, mtimes and bytes
  are compared before and after.
- ``trailmap cache --prune`` removes only what the cache made: a user's folders given as the
  cache folder stay, a symbolic link is never followed out of it, a running build is waited for.
- Outputs land only where nothing else appeared: something created at ``--out`` while a command
  runs is kept, and the new output is put beside it.
- Memos carry digests: a damaged topic-digest memo is recomputed, never trusted.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from trailmap.cli import app
from trailmap.errors import InputError
from trailmap.pipeline.cache import StageCache

REPO = Path(__file__).resolve().parents[1]
SMALL = REPO / "data" / "samples" / "small" / "trail_small.mcap"

runner = CliRunner()


def _state(root: Path) -> dict[str, tuple]:
    """Every path under ``root`` (links not followed): kind, size, mtime and content digest."""
    snap: dict[str, tuple] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = os.lstat(p)
            rel = os.path.relpath(p, root)
            if p.is_symlink():
                snap[rel] = ("link", os.readlink(p))
            elif p.is_dir():
                snap[rel] = ("dir",)
            elif p.is_file():
                snap[rel] = ("file", st.st_size, st.st_mtime_ns,
                             hashlib.blake2b(p.read_bytes(), digest_size=8).hexdigest())
            else:
                snap[rel] = ("special", st.st_mode)
    return snap


def _invoke(args: list[str], cwd: Path):
    old = os.getcwd()
    os.chdir(cwd)
    try:
        return runner.invoke(app, args)
    finally:
        os.chdir(old)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """The inputs of the table, made once: a log, a map folder, configs good and bad."""
    d = tmp_path_factory.mktemp("inputs")
    shutil.copy(SMALL, d / "v.mcap")
    r = runner.invoke(app, ["build-map", str(SMALL), "--segmenter", "labels", "--out",
                            str(d / "m"), "--no-cache"])
    assert r.exit_code == 0, r.output
    c = d / "configs"
    c.mkdir()
    (c / "nan.yaml").write_text("terrain:\n  max_rel_z: .nan\n")
    (c / "inf.yaml").write_text("planner:\n  step_m: .inf\n")
    (c / "neg_inf_list.yaml").write_text("train:\n  class_weights: [1.0, -.inf]\n")
    (c / "dup.yaml").write_text("terrain:\n  max_rel_z: 0.2\n  max_rel_z: 0.3\n")
    (c / "dup_section.yaml").write_text("fusion:\n  weight: 0.2\nfusion:\n  weight: 0.3\n")
    (c / "deep.yaml").write_text("a: " + "[" * 100_000 + "]" * 100_000 + "\n")
    (c / "binary.yaml").write_bytes(np.random.default_rng(3).bytes(4096))
    (c / "nul.yaml").write_bytes(b"fusion:\n  weight: 0.5\n\x00\x00")
    (c / "huge.yaml").write_text("# padding\n" * 500_000)
    (c / "folder.yaml").mkdir()
    os.mkfifo(c / "fifo.yaml")
    yolo = d / "user_yolo"  # a user's own 2-class YOLO dataset
    (yolo / "train" / "images").mkdir(parents=True)
    (yolo / "data.yaml").write_text("train: ../train/images\nval: ../train/images\nnc: 2\n"
                                    "names: [cat, dog]\n")
    (d / "file_not_folder").write_text("mine\n")
    return d


LONG = "a" * 240

# (id, argv, text the error line must hold); paths are relative to the inputs folder
CASES = [
    ("terrain-out-is-input", ["terrain", "v.mcap", "--out", "v.mcap", "--overwrite"],
     "is the input v.mcap"),
    ("terrain-out-is-input-other-spelling",
     ["terrain", "v.mcap", "--out", "./configs/../v.mcap", "--overwrite", "--no-cache"],
     "is the input"),
    ("build-map-out-holds-input", ["build-map", "v.mcap", "--out", ".", "--overwrite"],
     "holds the input"),
    ("build-map-out-inside-input-map", ["plan", "--map", "m", "--goal", "0", "0", "0",
                                        "--out", "m/plan"], "inside the input folder"),
    ("cache-inside-out", ["build-map", "v.mcap", "--out", "out/m", "--cache-dir", "out/m/c"],
     "inside the output"),
    ("out-name-too-long", ["build-map", "v.mcap", "--out", LONG], "name is too long"),
    ("terrain-out-name-too-long", ["terrain", "v.mcap", "--out", LONG + ".mcap"],
     "name is too long"),
    ("out-is-a-file", ["build-map", "v.mcap", "--out", "file_not_folder"],
     "is a file, not a map folder ("),
    ("plan-goal-huge", ["plan", "--map", "m", "--goal", "1e308", "0", "0"],
     "--goal 1e+308 0 0: give a finite point"),
    ("plan-goal-nan", ["plan", "--map", "m", "--goal", "nan", "0", "0"], "give a finite point"),
    ("plan-start-inf", ["plan", "--map", "m", "--goal", "0", "0", "0", "--start", "inf", "0",
                        "0"], "--start inf 0 0"),
    ("sweep-goal-huge", ["sweep-weights", "m", "--start", "0", "0", "0", "--goal", "-1e300",
                         "0", "0"], "give a finite point"),
    ("prune-older-than-nan", ["cache", "--prune", "--older-than", "nan", "--cache-dir", "."],
     "--older-than nan"),
    ("prune-older-than-inf", ["cache", "--prune", "--older-than", "inf", "--cache-dir", "."],
     "--older-than inf"),
    ("prune-older-than-negative", ["cache", "--prune", "--older-than", "-1", "--cache-dir",
                                   "."], "give a number of days"),
    ("config-nan", ["build-map", "v.mcap", "--config", "configs/nan.yaml", "--out", "o"],
     "terrain.max_rel_z: Input should be a finite number"),
    ("config-inf", ["plan", "--map", "m", "--goal", "0", "0", "0", "--config",
                    "configs/inf.yaml"], "planner.step_m: Input should be a finite number"),
    ("config-inf-in-list", ["train-seg", "user_yolo", "--config", "configs/neg_inf_list.yaml",
                            "--out", "t.pt"], "finite number"),
    ("config-duplicate-key", ["build-map", "v.mcap", "--config", "configs/dup.yaml", "--out",
                              "o"], "key 'max_rel_z' given twice"),
    ("config-duplicate-section", ["terrain", "v.mcap", "--config", "configs/dup_section.yaml",
                                  "--out", "o.mcap"], "key 'fusion' given twice"),
    ("config-deep", ["build-map", "v.mcap", "--config", "configs/deep.yaml", "--out", "o"],
     "nested more than 64 levels deep"),
    ("config-binary", ["build-map", "v.mcap", "--config", "configs/binary.yaml", "--out", "o"],
     "not a text file"),
    ("config-nul", ["build-map", "v.mcap", "--config", "configs/nul.yaml", "--out", "o"],
     "NUL bytes"),
    ("config-huge", ["build-map", "v.mcap", "--config", "configs/huge.yaml", "--out", "o"],
     "too large for a config file"),
    ("config-fifo", ["build-map", "v.mcap", "--config", "configs/fifo.yaml", "--out", "o"],
     "not a regular file"),
    ("config-folder", ["terrain", "v.mcap", "--config", "configs/folder.yaml", "--out",
                       "o.mcap"], "is a folder, not a config file"),
    ("simulate-user-dataset", ["simulate", "--duration", "1", "--dataset", "user_yolo"],
     "is not a trailmap YOLO segmentation dataset"),
    ("simulate-out-is-world", ["simulate", "--duration", "1", "--out", "w.mcap", "--world",
                               "w.mcap"], "is the input w.mcap"),
]


@pytest.mark.parametrize(("argv", "expect"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_error_line_before_any_work(inputs, argv, expect):
    if "w.mcap" in argv:
        shutil.copy(inputs / "v.mcap", inputs / "w.mcap")
    before = _state(inputs)
    r = _invoke(argv, inputs)
    text = f"{argv}\nstdout: {r.stdout}\nstderr: {r.stderr}\nexc: {r.exception!r}"
    assert r.exit_code == 2, text
    assert "Traceback" not in r.stdout + r.stderr, text
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), text
    assert expect in lines[0], text
    assert "folder folder" not in lines[0]
    assert _state(inputs) == before, f"files changed: {text}"


def test_jobs_are_capped_at_the_cpus_available(capsys):
    """``--jobs 1000`` starts as many worker processes as there are CPUs to run them, and says
    so; a number within that is kept."""
    from trailmap.cli.common import check_jobs

    cpus = len(os.sched_getaffinity(0))
    assert check_jobs(1000) == cpus
    assert f"--jobs 1000: {cpus} CPUs available here" in capsys.readouterr().err
    assert check_jobs(1) == 1 and "note" not in capsys.readouterr().err


# -- the cache: prune ---------------------------------------------------------------------------
def _entry(cache: StageCache, stage: str, key: str, complete: bool = True):
    e = cache.entry(stage, key)
    e.start({"log": "x.mcap"})
    e.write_chunk(0, {"x": np.arange(4)})
    if complete:
        e.finish([e.chunk_files()[0][1].name], 4, {})
    return e


def test_prune_removes_only_the_caches_entries(tmp_path):
    """Given a folder of the user's files as the cache folder, prune removes only the entries
    the cache made there: not ``photos/2023``, not a key-named folder of the user's, not the
    user's file put inside an entry, and nothing behind a symbolic link."""
    root = tmp_path / "mixed"
    (root / "photos" / "2023").mkdir(parents=True)
    (root / "photos" / "2023" / "a.jpg").write_bytes(b"\xff\xd8 a photo")
    backup = tmp_path / "backup"
    (backup / ("b" * 32)).mkdir(parents=True)
    (backup / ("b" * 32) / "info.json").write_text('{"stage": "terrain", "key": "' + "b" * 32
                                                   + '"}')
    (backup / "thesis.tex").write_text("mine")
    os.symlink(backup, root / "fusion")  # a stage folder that is a link out of the cache
    mine = root / "terrain" / ("c" * 32)  # key-shaped, but the user's
    mine.mkdir(parents=True)
    (mine / "notes.txt").write_text("mine")
    cache = StageCache(root)
    kept_user_file = _entry(cache, "terrain", "d" * 32).path / "todo.txt"
    gone = [_entry(cache, "terrain", "e" * 32).path, _entry(cache, "map", "f" * 32, False).path]
    kept_user_file.write_text("mine")
    os.symlink(backup / "thesis.tex", gone[0] / "chunk-00001.0123456789abcdef.npz")
    cache.close()
    outside = _state(backup)

    r = runner.invoke(app, ["cache", "--prune", "--older-than", "0", "--cache-dir", str(root)])
    assert r.exit_code == 0, r.output
    assert "removed 3 entries" in r.output
    assert (root / "photos" / "2023" / "a.jpg").read_bytes() == b"\xff\xd8 a photo"
    assert (mine / "notes.txt").read_text() == "mine"
    assert kept_user_file.read_text() == "mine"
    assert not any(p.exists() for p in gone)
    assert (root / "fusion").is_symlink() and _state(backup) == outside
    listed = runner.invoke(app, ["cache", "--cache-dir", str(root)])
    assert listed.exit_code == 0 and "c" * 12 not in listed.output  # not listed as an entry


def test_prune_waits_for_no_running_build(tmp_path):
    """While a cache is in use (an entry being written), prune refuses in one line; after the
    build ends it prunes."""
    cache = StageCache(tmp_path / "c")
    entry = _entry(cache, "terrain", "a" * 32, complete=False)
    r = runner.invoke(app, ["cache", "--prune", "--cache-dir", str(cache.root)])
    assert r.exit_code == 2 and "is using this cache" in r.stderr, r.output
    assert entry.chunk_files()
    cache.close()
    r = runner.invoke(app, ["cache", "--prune", "--cache-dir", str(cache.root)])
    assert r.exit_code == 0 and "removed 1 entries" in r.output, r.output
    assert not entry.path.exists()


def test_info_json_carries_a_checksum(tmp_path):
    """An entry's info.json verifies its own content: a changed value makes it unreadable (the
    entry is still the cache's by its manifest); one without a checksum (written before it
    had one) is read as it is."""
    cache = StageCache(tmp_path / "c")
    e = _entry(cache, "terrain", "a" * 32)
    assert e.info_json()["log"] == "x.mcap"
    info = e.path / "info.json"
    body = json.loads(info.read_text())
    info.write_text(json.dumps({**body, "log": "y.mcap"}))
    assert e.info_json() == {} and e.is_own()
    body.pop("checksum")
    info.write_text(json.dumps(body))
    assert e.info_json()["log"] == "x.mcap"
    cache.close()


def test_a_damaged_topic_digest_memo_is_recomputed(tmp_path):
    """The topic-digest memo carries its SHA-256 in its name; a flipped byte in it is found,
    the digests are computed again from the log (the same ones) and the memo rewritten."""
    from trailmap.io import open_log
    from trailmap.io.writer import LogWriter
    from trailmap.pipeline.keys import topic_digests

    bag = tmp_path / "x.bag"  # a bag has no index digests: its messages are hashed, memoised
    with LogWriter(bag) as w:
        for i in range(10):
            w.write("/a" if i % 2 else "/b", "std_msgs/msg/String", 1000 + i, {"data": str(i)})
    cache = StageCache(tmp_path / "c")
    with open_log(bag) as reader:
        topics = sorted(reader.topics)
        first = topic_digests(reader, topics, cache.memo_path)
        (memo,) = (tmp_path / "c" / "logs").glob("*.json")
        good = memo.read_bytes()
        body = json.loads(good)
        body[topics[0]] = "0" * 32  # a wrong digest that is still valid JSON
        memo.write_bytes(json.dumps(body, indent=1).encode() + b"\n")
        assert topic_digests(reader, topics, cache.memo_path) == first
    assert memo.read_bytes() == good
    cache.close()


# -- outputs land only where nothing else appeared ------------------------------------------------
def test_a_folder_made_at_out_during_build_map_is_kept(tmp_path, monkeypatch):
    """A user's folder created at --out while build-map runs (after the start check) is left as
    it is; the new map is put beside it as ``map.new`` and the command says so (exit 2)."""
    from trailmap.io import mapfile
    from trailmap.pipeline import outputs

    real = mapfile.write_map_files

    def user_creates_out_meanwhile(*args, **kwargs):
        (tmp_path / "map").mkdir()
        (tmp_path / "map" / "notes.txt").write_text("mine")
        return real(*args, **kwargs)

    monkeypatch.setattr(outputs, "write_map_files", user_creates_out_meanwhile)
    r = _invoke(["build-map", str(SMALL), "--segmenter", "labels", "--out", "map",
                 "--no-cache"], tmp_path)
    assert r.exit_code == 2, r.output
    assert "appeared there while this command ran" in r.stderr and "map.new" in r.stderr
    assert sorted(p.name for p in (tmp_path / "map").iterdir()) == ["notes.txt"]
    assert (tmp_path / "map.new" / "map.npz").is_file()
    assert not list(tmp_path.glob(".map.*"))  # no staging folder left


def test_a_file_added_to_the_old_output_during_overwrite_is_kept(tmp_path, monkeypatch):
    """With --overwrite, the old map folder is replaced only as it was at the start: a file a
    user added to it meanwhile keeps the old folder in place, the new one goes beside it."""
    from trailmap.io import mapfile
    from trailmap.pipeline import outputs

    args = ["build-map", str(SMALL), "--segmenter", "labels", "--out", "map", "--no-cache",
            "--overwrite"]
    assert _invoke(args, tmp_path).exit_code == 0
    real = mapfile.write_map_files

    def user_adds_a_file(*a, **kw):
        (tmp_path / "map" / "my_notes.txt").write_text("mine")
        return real(*a, **kw)

    monkeypatch.setattr(outputs, "write_map_files", user_adds_a_file)
    old = _state(tmp_path / "map")
    r = _invoke(args, tmp_path)
    assert r.exit_code == 2 and "map.new" in r.stderr, r.output
    now = _state(tmp_path / "map")
    assert now.pop("my_notes.txt")[0] == "file" and now == old
    assert (tmp_path / "map.new" / "build.json").is_file()


def test_a_file_made_at_a_log_output_while_writing_is_kept(tmp_path):
    """LogWriter: a file that appears at the path while the log is written stays; the log is
    written beside it (``run.new.mcap``), and the error names it."""
    from mcap.reader import make_reader

    from trailmap.io.writer import LogWriter

    path = tmp_path / "run.mcap"
    writer = LogWriter(path)
    writer.write("/n", "std_msgs/msg/String", 1, {"data": "hi"})
    path.write_text("the user's file\n")
    with pytest.raises(InputError, match=r"run\.new\.mcap"):
        writer.close()
    assert path.read_text() == "the user's file\n"
    with open(tmp_path / "run.new.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap", "run.new.mcap"]


def test_a_file_made_at_a_checkpoint_output_while_training_is_kept(tmp_path):
    """save_checkpoint after the command's start check: a file that appeared at the path
    meanwhile stays, the checkpoint is written beside it (``model.new.pt``)."""
    import torch

    from trailmap.fileio import check_output, forget_checks
    from trailmap.perception.trailnet import save_checkpoint

    path = tmp_path / "model.pt"
    forget_checks()
    check_output(path, "model checkpoint", folder=False, same_kind=lambda p: False)
    path.write_text("the user's notes\n")
    with pytest.raises(InputError, match=r"model\.new\.pt"):
        save_checkpoint({"state_dict": {"w": torch.zeros(2)}}, path)
    assert path.read_text() == "the user's notes\n"
    ckpt = torch.load(tmp_path / "model.new.pt", map_location="cpu", weights_only=True)
    assert torch.equal(ckpt["state_dict"]["w"], torch.zeros(2))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.new.pt", "model.pt"]


def test_simulate_adds_only_to_its_own_exports(tmp_path):
    """An export's data.yaml is marked; an earlier export (before the mark: the same classes
    and splits) is recognised too; a user's dataset is not."""
    from trailmap.sim.record import DatasetExporter

    exporter = DatasetExporter(tmp_path / "new", "run")
    exporter.close()
    assert DatasetExporter.is_export(tmp_path / "new")
    old = tmp_path / "old"
    old.mkdir()
    data = {k: v for k, v in __import__("yaml").safe_load(
        (tmp_path / "new" / "data.yaml").read_text()).items() if k != DatasetExporter.MARK}
    (old / "data.yaml").write_text(json.dumps(data))
    assert DatasetExporter.is_export(old)
    (old / "data.yaml").write_text(json.dumps({**data, "names": data["names"][:2], "nc": 2}))
    assert not DatasetExporter.is_export(old)


# -- Ctrl-C -------------------------------------------------------------------------------------
INTERRUPTS = [("SIGINT", d) for d in (0.3, 1.0, 1.5, 2.0, 3.0, 4.0)] + [
    ("SIGTERM", d) for d in (1.0, 2.0, 3.0)]


@pytest.mark.parametrize("sig,delay_s", INTERRUPTS)
def test_ctrl_c_soon_after_simulate_starts_prints_no_traceback(tmp_path, sig, delay_s):
    """Ctrl-C or SIGTERM (to the process group, as a terminal or a service manager sends it)
    while simulate imports, builds the world or starts its camera workers: exit 130 (143), no
    traceback from it or from the workers, no crash in the interpreter's shutdown, no output
    left."""
    import time

    signum = getattr(signal, sig)
    code, line = (130, "interrupted") if sig == "SIGINT" else (143, "terminated")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "src"),
                                                        os.environ.get("PYTHONPATH", "")])}
    p = subprocess.Popen([sys.executable, "-m", "trailmap.cli", "simulate", "--duration", "5",
                          "--out", "run.mcap"], cwd=tmp_path, env=env, start_new_session=True,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    time.sleep(delay_s)
    os.killpg(p.pid, signum)
    _, err = p.communicate(timeout=300)
    err = err.decode()
    assert "Traceback" not in err and "Error" not in err, err
    # the exit code whenever the interpreter was running (an interrupt inside a native
    # library's initialisation once left Open3D half set up, and its exit-time leak check
    # exit 1)
    if p.returncode == -signum:  # before the interpreter's own handler: nothing ran
        assert delay_s < 1.0 and not err.strip(), err
    else:
        assert p.returncode == code and line in err, (p.returncode, err)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_ctrl_c_while_typer_builds_the_command_prints_no_traceback(tmp_path, sig):
    """A signal after the imports and before the command's own handling starts (while typer
    builds the command and parses its options; on a loaded machine this takes a second):
    exit 130 (143), no traceback."""
    code, line = (130, "interrupted") if sig == "SIGINT" else (143, "terminated")
    script = (
        "import os, signal, sys, typer.main\n"
        "import trailmap.cli\n"
        "build = typer.main.get_command\n"
        "def get_command(app):\n"
        f"    os.kill(os.getpid(), signal.{sig})\n"
        "    return build(app)\n"
        "typer.main.get_command = get_command\n"
        "sys.argv = ['trailmap', 'simulate', '--duration', '5', '--out', 'run.mcap']\n"
        "sys.exit(trailmap.cli.app())\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "src"),
                                                        os.environ.get("PYTHONPATH", "")])}
    p = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=300)
    assert "Traceback" not in p.stderr, p.stderr
    assert p.returncode == code and line in p.stderr, (p.returncode, p.stderr)
    assert not list(tmp_path.iterdir())
