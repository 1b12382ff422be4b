"""The bad-input table: every user mistake, on every command where it applies, ends as one
``error:`` line on stderr with exit code 2 — no traceback, no progress drawn first, no file left
behind and none deleted (the working folder is compared before and after each run)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from trailmap.cli import app
from trailmap.io.writer import LogWriter

REPO = Path(__file__).resolve().parents[1]
SHORT = REPO / "data" / "samples" / "formats" / "trail_p1_short.mcap"
SMALL = REPO / "data" / "samples" / "small" / "trail_small.mcap"
MODEL = REPO / "data" / "samples" / "models" / "trailnet.pt"

runner = CliRunner()


# -- the inputs -------------------------------------------------------------------------------
def _cut(src: Path, dst: Path, fraction: float) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


def _flip(src: Path, dst: Path) -> Path:
    data = bytearray(src.read_bytes())
    data[len(data) // 2] ^= 0xFF
    dst.write_bytes(bytes(data))
    return dst


def _rewrite(src: Path, dst: Path, keep=lambda topic: True, odom=None) -> Path:
    """Copy a ROS2 MCAP message by message (real deserialise / serialise), keeping the topics
    ``keep`` accepts and passing each nav_msgs/Odometry dict through ``odom(i, msg)``."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)

    def as_dict(msg):
        if hasattr(msg, "__dataclass_fields__"):
            return {k: as_dict(getattr(msg, k)) for k in msg.__dataclass_fields__}
        return msg

    with AnyReader([src], default_typestore=store) as reader, LogWriter(dst) as writer:
        i = 0
        for conn, t, raw in reader.messages():
            if not keep(conn.topic):
                continue
            msg = as_dict(reader.deserialize(raw, conn.msgtype))
            if odom is not None and conn.msgtype == "nav_msgs/msg/Odometry":
                msg = odom(i, msg)
                i += 1
            writer.write(conn.topic, conn.msgtype, t, msg)
    return dst


def _nan_pose(i, msg):
    if i % 3 == 1:
        msg["pose"]["pose"]["position"]["x"] = float("nan")
    return msg


def _backwards(i, msg):
    stamp = msg["header"]["stamp"]
    stamp["sec"] -= 2 * i  # header stamps running backwards
    return msg


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Damaged and unusual inputs, made once (from the short sample recording)."""
    d = tmp_path_factory.mktemp("inputs")
    (d / "not_a_log").mkdir()
    (d / "not_a_log" / "notes.txt").write_text("hello")
    (d / "empty.mcap").write_bytes(b"")
    (d / "text.mcap").write_text("this is not a log\n" * 20)
    (d / "text.bag").write_text("this is not a bag\n" * 20)
    (d / "tiny.mcap").write_bytes(SHORT.read_bytes()[:30])
    for frac in (0.3, 0.7, 0.97):
        _cut(SHORT, d / f"cut{int(frac * 100)}.mcap", frac)
    _flip(SHORT, d / "flipped.mcap")
    _rewrite(SHORT, d / "no_lidar.mcap", keep=lambda topic: "velodyne" not in topic)
    _rewrite(SHORT, d / "nan_poses.mcap", odom=_nan_pose)
    _rewrite(SHORT, d / "backwards.mcap", odom=_backwards)
    cfg = d / "configs"
    cfg.mkdir()
    (cfg / "unknown_key.yaml").write_text("fusion:\n  wieght: 0.5\n")
    (cfg / "wrong_type.yaml").write_text("fusion:\n  weight: lots\n")
    (cfg / "invalid_value.yaml").write_text("fusion:\n  weight: 7\n")
    (cfg / "broken.yaml").write_text("fusion: [weight: 0.5\n  : :\n")
    models = d / "models"
    models.mkdir()
    (models / "corrupt.pt").write_bytes(np.random.default_rng(1).bytes(5000))
    (models / "truncated.pt").write_bytes(MODEL.read_bytes()[:20000])
    import builtins
    import pickle

    class Payload:
        def __reduce__(self):
            return (builtins.open, (str(models / "RAN"), "w"))

    (models / "hostile.pt").write_bytes(pickle.dumps({"state_dict": Payload()}, protocol=2))
    return d


@pytest.fixture(scope="module")
def map_dir(tmp_path_factory):
    """A map folder of the small sample (labels segmenter: fast)."""
    out = tmp_path_factory.mktemp("map") / "map"
    r = runner.invoke(app, ["build-map", str(SMALL), "--segmenter", "labels", "--out", str(out),
                            "--no-cache"])
    assert r.exit_code == 0, r.output
    return out


# -- running and checking ---------------------------------------------------------------------
def _snapshot(root: Path) -> dict[str, str]:
    snap = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames:
            snap[os.path.relpath(Path(dirpath) / name, root) + "/"] = "dir"
        for name in filenames:
            p = Path(dirpath) / name
            snap[os.path.relpath(p, root)] = hashlib.blake2b(p.read_bytes(),
                                                             digest_size=8).hexdigest()
    return snap


def _fails_cleanly(args: list[str], cwd: Path, *, expect: str | None = None) -> str:
    """Run the CLI in ``cwd``; assert exit 2, one ``error:`` line, nothing else on stderr, no
    traceback, the folder unchanged. Returns the error line."""
    before = _snapshot(cwd)
    old = os.getcwd()
    os.chdir(cwd)
    try:
        r = runner.invoke(app, args)
    finally:
        os.chdir(old)
    text = f"{args}\nstdout: {r.stdout}\nstderr: {r.stderr}\nexc: {r.exception!r}"
    assert r.exit_code == 2, text
    assert "Traceback" not in r.stdout + r.stderr, text
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), text
    assert _snapshot(cwd) == before, f"files changed: {text}"
    if expect is not None:
        assert expect in lines[0], text
    return lines[0]


@pytest.fixture
def work(tmp_path):
    """The user's working folder, with a file of theirs that must survive everything."""
    (tmp_path / "thesis.tex").write_text("\\chapter{Trails}\n")
    (tmp_path / "occupied").mkdir()
    (tmp_path / "occupied" / "data.csv").write_text("1,2,3\n")
    (tmp_path / "afile").write_text("a file, not a folder\n")
    return tmp_path


LOG_COMMANDS = {
    "info": lambda log: ["info", str(log)],
    "terrain": lambda log: ["terrain", str(log), "--out", "t.mcap"],
    "build-map": lambda log: ["build-map", str(log), "--segmenter", "labels", "--out", "map"],
    "eval-seg": lambda log: ["eval-seg", str(log)],
    "sweep-weights": lambda log: ["sweep-weights", str(log), "--segmenter", "labels",
                                  "--start", "0", "0", "0", "--goal", "1", "1", "0", "--out", "s"],
}
BAD_LOGS = {
    "missing file": ("nope.mcap", "not found"),
    "folder not a log": ("not_a_log", None),
    "empty file": ("empty.mcap", None),
    "text named .mcap": ("text.mcap", None),
    "text named .bag": ("text.bag", None),
    "30-byte file": ("tiny.mcap", None),
    "cut at 30 %": ("cut30.mcap", "--recover"),
    "cut at 70 %": ("cut70.mcap", "--recover"),
    "cut at 97 %": ("cut97.mcap", "--recover"),
    "flipped byte": ("flipped.mcap", None),
}


@pytest.mark.parametrize("case", list(BAD_LOGS))
@pytest.mark.parametrize("command", list(LOG_COMMANDS))
def test_bad_logs(inputs, work, command, case):
    name, expect = BAD_LOGS[case]
    path = inputs / name
    said = _fails_cleanly(LOG_COMMANDS[command](path), work, expect=expect)
    assert str(path) in said or path.name in said, said  # names the file
    assert "()" not in said and "recover=True" not in said, said  # no empty reason, no API words


@pytest.mark.parametrize("command", ["info", "terrain"])
@pytest.mark.parametrize("cut", ["cut30.mcap", "cut70.mcap", "cut97.mcap"])
def test_truncated_logs_with_recover_report_the_loss(inputs, work, command, cut, monkeypatch):
    args = [*LOG_COMMANDS[command](inputs / cut), "--recover"]
    monkeypatch.chdir(work)
    r = runner.invoke(app, args)
    text = r.stdout + r.stderr
    assert "Traceback" not in text, text
    if r.exit_code == 0:
        assert "lost" in text or "recovered" in text, text  # the loss is reported
        assert (work / "t.mcap").exists() or command == "info"
    else:  # too little left: still one clean line
        assert r.exit_code == 2 and r.stderr.count("error:") == 1, text


@pytest.mark.parametrize("command,log,extra,expect", [
    *[(c, "no_lidar.mcap", [], "lidar") for c in ("terrain", "build-map", "sweep-weights")],
    *[(c, "SHORT", ["--lidar-topic", "/nope"], "/nope") for c in ("terrain", "build-map")],
])  # missing lidar channel; wrong topic name (sweep-weights takes no topic options)
def test_missing_data(inputs, work, command, log, extra, expect):
    path = SHORT if log == "SHORT" else inputs / log
    _fails_cleanly([*LOG_COMMANDS[command](path), *extra], work, expect=expect)


@pytest.mark.parametrize("log", ["nan_poses.mcap", "backwards.mcap"])
def test_bad_poses_are_refused_or_reported(inputs, work, log, monkeypatch):
    """NaN poses and stamps running backwards: refused in one line, or dropped with a note —
    never a traceback, never NaN in the map."""
    monkeypatch.chdir(work)
    r = runner.invoke(app, ["terrain", str(inputs / log), "--out", "t.mcap", "--no-cache"])
    text = r.stdout + r.stderr
    assert "Traceback" not in text, text
    if r.exit_code == 0:
        assert "note:" in text, text
    else:
        assert r.exit_code == 2 and r.stderr.count("error:") == 1, text


CONFIG_CASES = {
    "unknown key": ("unknown_key.yaml", "wieght"),
    "wrong type": ("wrong_type.yaml", "weight"),
    "invalid value": ("invalid_value.yaml", "weight"),
    "broken YAML": ("broken.yaml", "YAML"),
    "missing": ("none.yaml", "not found"),
}


@pytest.mark.parametrize("case", list(CONFIG_CASES))
@pytest.mark.parametrize("command", ["terrain", "build-map", "plan"])
def test_bad_config(inputs, work, map_dir, command, case):
    name, expect = CONFIG_CASES[case]
    cfg = str(inputs / "configs" / name)
    if command == "plan":
        args = ["plan", "--map", str(map_dir), "--goal", "0", "0", "0", "--out", "p"]
    else:
        args = LOG_COMMANDS[command](SHORT)
    _fails_cleanly([*args, "--config", cfg], work, expect=expect)


@pytest.mark.parametrize("model", ["corrupt.pt", "truncated.pt", "hostile.pt", "none.pt"])
@pytest.mark.parametrize("command", ["build-map", "eval-seg"])
def test_bad_models(inputs, work, command, model):
    path = inputs / "models" / model
    if command == "build-map":
        args = ["build-map", str(SHORT), "--model", str(path), "--out", "map"]
    else:
        args = ["eval-seg", str(SHORT), "--model", str(path)]
    said = _fails_cleanly(args, work)
    assert str(path) in said, said
    assert not (inputs / "models" / "RAN").exists()  # the hostile file ran nothing
    assert "unsafe" not in said.lower() and "Python objects" not in said, said


OUTPUT_COMMANDS = {
    "simulate": lambda out: ["simulate", "--duration", "1", "--out", out],
    "terrain": lambda out: ["terrain", str(SHORT), "--out", out],
    "build-map": lambda out: ["build-map", str(SHORT), "--segmenter", "labels", "--out", out],
    "plan": lambda out: ["plan", "--map", "MAP", "--goal", "0", "0", "0", "--out", out],
    "sweep-weights": lambda out: ["sweep-weights", "MAP", "--start", "0", "0", "0", "--goal",
                                  "1", "1", "0", "--out", out],
    "eval-seg --json": lambda out: ["eval-seg", str(SHORT), "--json", out],
    "train-seg": lambda out: ["train-seg", "DATASET", "--out", out],
}
FILE_OUTPUTS = {"simulate": ".mcap", "terrain": ".mcap", "eval-seg --json": ".json",
                "train-seg": ".pt"}
OUTPUT_CASES = {
    "parent is a file": ("afile/{name}", "is a file"),
    "the user's file": ("thesis.tex", None),
    "occupied folder": ("occupied", None),
    "the working folder": (".", None),
    "unwritable": ("/proc/trailmap-out/{name}", None),
}


@pytest.mark.parametrize("case", list(OUTPUT_CASES))
@pytest.mark.parametrize("command", list(OUTPUT_COMMANDS))
def test_bad_output_paths(inputs, work, map_dir, tmp_path_factory, command, case):
    pattern, expect = OUTPUT_CASES[case]
    suffix = FILE_OUTPUTS.get(command, "")
    out = pattern.format(name=f"out{suffix}")
    if case == "the user's file" and suffix:
        shutil.copy(work / "thesis.tex", work / f"thesis{suffix}")
        out = f"thesis{suffix}"
    dataset = tmp_path_factory.mktemp("ds")
    (dataset / "data.yaml").write_text("train: train/images\nval: valid/images\nnc: 8\n"
                                       "names: [grass, rock, trail, root, structure, tree_trunk,"
                                       " vegetation, rough_trail]\n")
    args = [str(map_dir) if a == "MAP" else str(dataset) if a == "DATASET" else a
            for a in OUTPUT_COMMANDS[command](out)]
    _fails_cleanly(args, work, expect=expect)


@pytest.mark.parametrize("case", ["missing", "text file", "junk map.npz", "folder without map"])
def test_bad_maps(inputs, work, case):
    bad = work.parent / f"maps-{case.replace(' ', '_')}"
    bad.mkdir(exist_ok=True)
    if case == "text file":
        (bad / "x.npz").write_text("not a map")
        bad = bad / "x.npz"
    elif case == "junk map.npz":
        (bad / "map.npz").write_bytes(b"PK\x03\x04 not really a zip")
    elif case == "missing":
        bad = bad / "nope"
    said = _fails_cleanly(["plan", "--map", str(bad), "--goal", "0", "0", "0", "--out", "p"],
                          work)
    assert "unsafely" not in said and "pickle" not in said, said


@pytest.mark.parametrize("case", ["off the map", "on an obstacle"])
def test_bad_goals(work, map_dir, case):
    z = np.load(map_dir / "map.npz")
    if case == "off the map":
        goal = z["points"][:, :3].max(axis=0) + 500.0
        expect = "off the map"
    else:
        t = z["weight"] * z["semantic_cost"] + (1 - z["weight"]) * z["geometric_cost"]
        goal = z["points"][int(np.argmax(t))]  # the highest cost: an obstacle
        expect = "obstacle"
    args = ["plan", "--map", str(map_dir), "--goal", *map(str, goal[:3]), "--out", "p"]
    _fails_cleanly(args, work, expect=expect)


USAGE = [
    (["build-map", str(SHORT), "--weight", "2"], "--weight"),
    (["plan", "--goal", "1", "2"], "--goal"),
    (["plan", "--nope"], "--nope"),
    (["bogus"], "bogus"),
    (["eval-seg", str(SHORT), "--backend", "bogus"], "backend"),
    (["sweep-weights", "x", "--weights", "0,2"], None),
]


@pytest.mark.parametrize("args,expect", USAGE)
def test_usage_errors_are_one_line(work, args, expect):
    said = _fails_cleanly(args, work, expect=expect)
    assert "╭" not in said and "│" not in said  # no boxed panel


def test_version_and_help_examples():
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and r.stdout.startswith("trailmap ")
    for command in ("simulate", "info", "terrain", "build-map", "plan", "sweep-weights",
                    "train-seg", "eval-seg", "cache"):
        r = runner.invoke(app, [command, "--help"])
        assert r.exit_code == 0, r.output
        assert "Example: trailmap" in r.stdout, command
    r = runner.invoke(app, ["build-map", "--help"])
    for panel in ("Inputs", "Topics", "Stage settings", "Outputs", "Cache"):
        assert panel in r.stdout, panel


def _strict(text: str):
    def refuse(name):
        raise ValueError(f"non-strict JSON constant {name}")

    return __import__("json").loads(text, parse_constant=refuse)


def test_every_json_output_is_strict(work, map_dir, monkeypatch):
    """build.json, meta.json, plan.json, sweep.json, eval-seg --json and info --json parse with
    a strict parser (no NaN / Infinity), including a build with ICP off (NaN figures before)."""
    monkeypatch.chdir(work)
    r = runner.invoke(app, ["build-map", str(SHORT), "--segmenter", "labels", "--out", "m",
                            "--no-cache", "--config", str(_icp_off(work))])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["plan", "--map", str(map_dir), "--goal", "-35.0", "-37.6", "2.0",
                            "--iterations", "300", "--out", "p"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["sweep-weights", str(map_dir), "--weights", "0,1", "--runs", "1",
                            "--iterations", "300", "--start", "-44", "-39.5", "2.0", "--goal",
                            "-35.0", "-37.6", "2.0", "--out", "s"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["eval-seg", str(SMALL), "--every", "20", "--json", "e.json"])
    assert r.exit_code == 0, r.output
    files = [work / "m" / "build.json", work / "m" / "meta.json", map_dir / "build.json",
             work / "p" / "plan.json", work / "s" / "sweep.json", work / "e.json"]
    for f in files:
        _strict(f.read_text())
    r = runner.invoke(app, ["info", str(SHORT), "--json"])
    assert r.exit_code == 0
    _strict(r.stdout)
    build = _strict((work / "m" / "build.json").read_text())
    assert build["icp"]["enabled"] is False and build["icp"]["mean_fitness"] is None


def _icp_off(folder: Path) -> Path:
    cfg = folder / "icp_off.yaml"
    cfg.write_text("mapping:\n  registration:\n    enabled: false\n")
    return cfg


def test_a_full_disk_is_one_error_line_and_a_rerun_continues(tmp_path, monkeypatch):
    """The disk fills while build-map writes its cache (the OS's ENOSPC, injected at the 4th
    terrain chunk): one line naming the file and what to do, exit 2, no partial file and no
    map left; with room again, the rerun continues from the chunks that landed."""
    import errno

    cache, out = tmp_path / "cache", tmp_path / "map"
    args = ["build-map", str(SMALL), "--segmenter", "labels", "--out", str(out),
            "--cache-dir", str(cache)]
    monkeypatch.setenv("TRAILMAP_CHUNK_ITEMS", "3")
    real = Path.write_bytes
    chunks: list[Path] = []

    def write_bytes(self: Path, data: bytes) -> int:
        if cache in self.parents and self.parent.parent.name == "terrain" and "chunk-" in self.name:
            chunks.append(self)
            if len(chunks) == 4:
                raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", write_bytes)
    r = runner.invoke(app, args)
    assert r.exit_code == 2, r.output
    lines = [line for line in r.output.splitlines() if "error:" in line]
    text = " ".join(r.output.split())
    assert len(lines) == 1 and "Traceback" not in r.output
    assert "No space left on device" in text and "trailmap cache --prune" in text
    assert "chunk-00003" in text  # the file it could not write
    assert not out.exists()
    assert not [p for p in cache.rglob("*") if p.name.endswith(".partial")]
    monkeypatch.undo()
    monkeypatch.setenv("TRAILMAP_CHUNK_ITEMS", "3")
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    report = json.loads((out / "build.json").read_text())
    assert report["counters"]["terrain"]["cached"] >= 3 * 3  # the three chunks that landed
