"""`trailmap batch` and the shared stage cache on local processes: one map per log, the same
maps with any number of processes, a failed log reported while the batch goes on, a rerun from
the cache, two processes building one log into one cache, sweeps over several recordings, and
the executor options' errors (Ray itself: tests/test_ray.py)."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from trailmap.cli import app
from trailmap.io.mapfile import load_map
from trailmap.pipeline.cache import StageCache
from trailmap.pipeline.outputs import folder_names
from trailmap.pipeline.pools import EXECUTORS

from .conftest import SAMPLES, standard_sample

runner = CliRunner()
SMALL = SAMPLES / "small" / "trail_small.mcap"
TRAILMAP = [sys.executable, "-m", "trailmap.cli"]


def _logs() -> list[Path]:
    return [SMALL, standard_sample("formats/trail_p1_short.mcap"),
            standard_sample("formats/trail_p1_short.bag")]


def _damaged(tmp: Path) -> Path:
    """The small sample cut in half: its format is recognised, its records are not whole."""
    data = SMALL.read_bytes()
    path = tmp / "cut.mcap"
    path.write_bytes(data[: len(data) // 2])
    return path


def _rows(folder: Path) -> dict[str, dict]:
    with open(folder / "batch.csv") as f:
        return {r["name"]: r for r in csv.DictReader(f)}


def _batch(*args: str):
    return subprocess.run([*TRAILMAP, "batch", *args], capture_output=True, text=True,
                          timeout=600)


@pytest.fixture(scope="module")
def batches(tmp_path_factory):
    """The three logs (and a damaged one) in this process; then in 2 processes into a cache
    of their own; then that batch again."""
    tmp = tmp_path_factory.mktemp("batch")
    logs = [str(p) for p in _logs()]
    one = _batch(*logs, str(_damaged(tmp)), "--out", str(tmp / "one"), "--cache-dir",
                 str(tmp / "cache1"))
    args = [*logs, "--out", str(tmp / "two"), "--jobs", "2", "--cache-dir", str(tmp / "cache2")]
    two = _batch(*args)
    two_rows = _rows(tmp / "two") if two.returncode == 0 else {}
    again = _batch(*args)
    return tmp, one, (two, two_rows), again


def test_a_batch_builds_one_map_per_log_and_reports_a_failed_one(batches):
    tmp, one, _two, _again = batches
    assert one.returncode == 1, one.stderr  # one log failed: exit 1, the others written
    err = [ln for ln in one.stderr.splitlines() if ln.startswith("error:")]
    assert err == [err[0]] and "1 of 4 logs failed" in err[0]
    rows = _rows(tmp / "one")
    assert list(rows) == ["trail_small", "trail_p1_short-mcap", "trail_p1_short-bag", "cut"]
    assert rows["cut"]["status"] == "failed" and "cut.mcap" in rows["cut"]["reason"]
    assert not (tmp / "one" / "cut").exists()
    for name in ("trail_small", "trail_p1_short-mcap", "trail_p1_short-bag"):
        r = rows[name]
        assert r["status"] == "built", r
        tmap = load_map(tmp / "one" / name)
        assert len(tmap) == int(r["map_points"]) > 1000
        assert tmap.digest() == r["map_digest"]
        assert 0 < float(r["ape_m"]) < 0.5 and 0.5 < float(r["map_class_accuracy"]) <= 1
        assert 3.5 < float(r["duration_s"]) < 6
    md = (tmp / "one" / "batch.md").read_text()
    assert md.count("\n| trail_") == 3 and "| cut | failed |" in md
    data = json.loads((tmp / "one" / "batch.json").read_text())
    assert data["finished"] is True and data["executor"] == "this process"
    assert "failed" in one.stdout and "wrote" in one.stdout


def test_two_processes_give_the_maps_of_one_and_a_rerun_is_taken_from_the_cache(batches):
    tmp, _one, (two, second), again = batches
    assert two.returncode == 0, two.stderr
    assert again.returncode == 0, again.stderr
    first, rerun = _rows(tmp / "one"), _rows(tmp / "two")
    assert set(second) == set(rerun) == set(first) - {"cut"}
    for name, r in second.items():
        assert r["status"] == "built", name
        assert r["map_digest"] == first[name]["map_digest"], name
        assert rerun[name]["status"] == "cached", name  # every stage from the cache
        assert rerun[name]["map_digest"] == r["map_digest"]
    assert json.loads((tmp / "two" / "batch.json").read_text())["executor"] == \
        "2 local processes"
    for e in StageCache(tmp / "cache2").entries():
        assert e.complete and e.good_prefix()[0] == len(e.manifest["chunks"]), e.path


def test_a_batch_checks_its_logs_and_folder_before_any_work(tmp_path):
    r = _batch(str(SMALL), str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "b"))
    assert r.returncode == 2 and r.stderr.startswith("error: log not found")
    assert not (tmp_path / "b").exists()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    r = _batch(str(SMALL), "--out", str(tmp_path / "other"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "other" in r.stderr
    assert sorted(p.name for p in (tmp_path / "other").iterdir()) == ["notes.txt"]


def test_two_builds_of_one_log_into_one_cache_wait_for_each_other(tmp_path):
    """The second build waits for the first's writer locks, then reads what it wrote: the
    same map, every stage computed once, an uncorrupted cache. (The first is paused while it
    holds its locks until the second says it waits, so that they overlap on any machine.)"""
    cache = tmp_path / "cache"
    args = ["build-map", str(SMALL), "--cache-dir", str(cache)]
    first = subprocess.Popen([*TRAILMAP, *args, "--out", str(tmp_path / "a")],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not list(cache.glob("perception/*/info.json")):  # the first holds its locks
        assert first.poll() is None and time.monotonic() < deadline, first.communicate()
        time.sleep(0.01)
    os.kill(first.pid, signal.SIGSTOP)
    second = subprocess.Popen([*TRAILMAP, *args, "--out", str(tmp_path / "b")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = []
        for line in second.stderr:  # the note comes before any stage of the second runs
            seen.append(line)
            if "another process is writing" in line:
                break
        assert seen and "another process is writing" in seen[-1], "".join(seen)
    finally:
        os.kill(first.pid, signal.SIGCONT)
    _out_a, err_a = first.communicate(timeout=600)
    _out_b, err_b = second.communicate(timeout=600)
    assert first.returncode == 0, err_a
    assert second.returncode == 0, err_b
    a, b = load_map(tmp_path / "a"), load_map(tmp_path / "b")
    assert a.digest() == b.digest()
    ra = json.loads((tmp_path / "a" / "build.json").read_text())
    rb = json.loads((tmp_path / "b" / "build.json").read_text())
    for stage in ("perception", "terrain", "fusion", "registration", "map"):
        assert ra["counters"][stage]["computed"] > 0, stage
        assert rb["counters"][stage]["computed"] == 0, stage
    entries = StageCache(cache).entries()
    assert len(entries) == 5
    for e in entries:
        assert e.complete and e.good_prefix()[0] == len(e.manifest["chunks"]), e.path


def test_a_sweep_over_several_recordings_writes_a_table_each_and_a_combined_one(tmp_path):
    common = ["--segmenter", "labels", "--cache-dir", str(tmp_path / "cache"), "--weights",
              "0,1", "--runs", "2", "--start", "-43.88", "-39.98", "1.35", "--goal", "-34.93",
              "-36.41", "1.93", "--iterations", "400"]
    copy = tmp_path / "copy" / SMALL.name  # another recording (here: the same bytes)
    copy.parent.mkdir()
    shutil.copy(SMALL, copy)
    shutil.copytree(SMALL.with_suffix(".groundtruth"), copy.with_suffix(".groundtruth"))
    built = runner.invoke(app, ["build-map", str(SMALL), "--segmenter", "labels",
                                "--cache-dir", str(tmp_path / "cache"), "--out",
                                str(tmp_path / "map")])
    assert built.exit_code == 0, built.output
    one = runner.invoke(app, ["sweep-weights", str(SMALL), *common, "--out",
                              str(tmp_path / "one")])
    assert one.exit_code == 0, one.output
    many = runner.invoke(app, ["sweep-weights", str(SMALL), str(copy), str(tmp_path / "map"),
                               *common, "--jobs", "2", "--out", str(tmp_path / "many")])
    assert many.exit_code == 0, many.output
    names = ["small-trail_small-mcap", "copy-trail_small-mcap", "map"]
    single = (tmp_path / "one" / "table.md").read_text()
    for name in names[:2]:  # each recording's table: as a sweep of it alone
        assert (tmp_path / "many" / name / "table.md").read_text() == single, name
        assert (tmp_path / "many" / name / "paths.png").is_file()
    assert "judged on map labels" in (tmp_path / "many" / "map" / "table.md").read_text()
    combined = (tmp_path / "many" / "table.md").read_text()
    for name in names:
        assert f"{name} time s" in combined
    assert "all recordings pooled" in combined and "all time s" in combined
    with open(tmp_path / "many" / "sweep.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 12 and {r["recording"] for r in rows} == set(names)
    by_run = {}
    for r in rows:
        r.pop("plan_time_s")
        if r["recording"] != "map":
            by_run.setdefault((r["weight"], r["run"]), []).append(
                {k: v for k, v in r.items() if k != "recording"})
    for pair in by_run.values():  # the same recording: the same runs
        assert len(pair) == 2 and pair[0] == pair[1]


def test_executor_options_are_checked_before_any_work(tmp_path):
    r = runner.invoke(app, ["batch", str(SMALL), "--out", str(tmp_path / "b"),
                            "--ray-address", "127.0.0.1:6379"])
    assert r.exit_code == 2 and "--ray-address: only with --executor ray" in r.output
    r = runner.invoke(app, ["batch", str(SMALL), "--out", str(tmp_path / "b"), "--executor",
                            "ray", "--jobs", "2"])
    assert r.exit_code == 2 and "--jobs: only with --executor local" in r.output
    r = runner.invoke(app, ["batch", str(SMALL), "--executor", "dask"])
    assert r.exit_code == 2
    assert not (tmp_path / "b").exists()
    help_text = runner.invoke(app, ["batch", "--help"]).output
    assert all(name in help_text for name in EXECUTORS)


def test_ray_not_installed_is_one_line_and_no_ray_import_without_it(tmp_path):
    code = ("import sys; sys.modules['ray'] = None\n"
            "from trailmap.cli import app\n"
            "try:\n    app(sys.argv[1:])\nexcept SystemExit as e:\n    code = e.code\n"
            "print('RAY' if 'ray' in sys.modules and sys.modules['ray'] else 'NO-RAY')\n"
            "sys.exit(code)\n")
    r = subprocess.run([sys.executable, "-c", code, "batch", str(SMALL), "--executor", "ray",
                        "--out", str(tmp_path / "b")], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1] == (
        "error: --executor ray: Ray is not installed here (pip install 'trailmap[ray]')")
    assert not (tmp_path / "b").exists()
    plain = ("import sys\nfrom trailmap.cli import app\n"
             "try:\n    app(sys.argv[1:])\nexcept SystemExit as e:\n    code = e.code\n"
             "print('RAY' if 'ray' in sys.modules else 'NO-RAY')\nsys.exit(code)\n")
    r = subprocess.run([sys.executable, "-c", plain, "batch", str(SMALL), "--jobs", "2",
                        "--out", str(tmp_path / "c"), "--no-cache"], capture_output=True,
                       text=True, timeout=300, env={**os.environ, "RAY_ADDRESS": ""})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "NO-RAY"


def test_output_folder_names_are_unique_and_say_which_log():
    names = folder_names([Path("a/run.mcap"), Path("a/run.bag"), Path("b/x.mcap"),
                          Path("c/x.mcap"), Path("d/ros2_run"), Path("batch.json.mcap")],
                         reserved=("batch.json",))
    assert names == ["run-mcap", "run-bag", "b-x-mcap", "c-x-mcap", "ros2_run",
                     "batch.json-2"]


def test_the_python_api_batch_shares_the_pipelines_cache(tmp_path):
    from trailmap.config import load_config
    from trailmap.pipeline import Pipeline
    from trailmap.pipeline.pools import LocalPool

    cfg = load_config(None).with_options(segmenter__backend="labels")
    seen = []
    with Pipeline(cfg, cache=tmp_path / "cache") as pipe:
        result = pipe.batch([SMALL], tmp_path / "out", pool=LocalPool(1),
                            on_row=lambda row, done, total: seen.append((row.name, done, total)))
        built = pipe.build_map(SMALL, None)
    assert [r.status for r in result.rows] == ["built"] and not result.failed
    assert seen == [("trail_small", 1, 1)]
    assert result.rows[0].map_digest == built.map.digest()
    assert all(c.computed == 0 for c in built.counters.values())  # the batch's cache entries


def test_ctrl_c_ends_a_batch_and_its_workers_and_a_rerun_continues(tmp_path):
    """Ctrl-C while two processes build: the command ends at once (130) with its workers;
    the rerun continues each log from the chunks already in the cache."""
    logs = [str(standard_sample("trail_p1.mcap")), str(standard_sample("trail_p2.mcap"))]
    args = [*TRAILMAP, "batch", *logs, "--jobs", "2", "--out", str(tmp_path / "out"),
            "--cache-dir", str(tmp_path / "cache")]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 300
    while len({p.parent for p in (tmp_path / "cache").glob("terrain/*/state-*.npz")}) < 2:
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert time.monotonic() - t0 < 20 and "Traceback" not in err
    time.sleep(0.5)
    with pytest.raises(ProcessLookupError):  # no process of the batch is left
        os.killpg(proc.pid, 0)
    rows = json.loads((tmp_path / "out" / "batch.json").read_text())["rows"]
    assert [r["status"] for r in rows] == ["pending", "pending"]
    again = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    for name in ("trail_p1", "trail_p2"):
        counters = json.loads((tmp_path / "out" / name / "build.json").read_text())["counters"]
        assert counters["terrain"]["cached"] > 0 and counters["terrain"]["computed"] > 0, name


def test_a_batch_task_on_a_damaged_log_leaves_nothing_in_the_shared_cache(tmp_path,
                                                                           monkeypatch):
    """What a task's run wrote before its log turned out damaged is discarded, as build-map
    does (the entry is keyed by the damaged bytes and could never be completed)."""
    from trailmap.config import PipelineConfig
    from trailmap.errors import DamagedLogError
    from trailmap.pipeline.commands import batch as batch_mod

    def damaged_midway(ctx, log, out_dir, **_kw):
        entry = ctx.cache.entry("terrain", "0" * 32)
        entry.start({"log": str(log)})
        entry.write_chunk(0, {"x": np.arange(3)})
        raise DamagedLogError(f"{log} is damaged (a chunk does not match its CRC)")

    monkeypatch.setattr(batch_mod, "build_map", damaged_midway)
    cache = tmp_path / "cache"
    task = batch_mod.BatchTask("trail_small", str(SMALL), str(tmp_path / "out"),
                               PipelineConfig(), str(cache), parallel=False)
    row = batch_mod.build_one(task)
    assert row.status == "failed" and "does not match its CRC" in row.reason
    assert StageCache(cache).entries() == []
    assert not (cache / "terrain").exists()
