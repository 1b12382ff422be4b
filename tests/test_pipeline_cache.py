"""The pipeline's stage cache: re-weighting is free, a changed setting recomputes only what
depends on it, a killed build resumes to the same map, damaged entries are detected (the
layering of the packages is tests/test_layering.py)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from trailmap.cli import app
from trailmap.config import PipelineConfig
from trailmap.errors import DamagedLogError
from trailmap.pipeline import Pipeline, StageCache
from trailmap.pipeline.cache import CacheEntry
from trailmap.pipeline.commands.build_map import BUILD_STAGES

from .conftest import SAMPLES

runner = CliRunner()
SMALL = SAMPLES / "small" / "trail_small.mcap"
LABELS = {"segmenter": {"backend": "labels"}}


def _arrays(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "map.npz") as z:
        return {k: z[k] for k in z.files}


def _computed(pipe: Pipeline) -> dict[str, int]:
    return {s: pipe.counters[s].computed for s in BUILD_STAGES}


def _build(cache: Path, out: Path, **cfg) -> Pipeline:
    config = PipelineConfig.model_validate({**LABELS, **cfg})
    pipe = Pipeline(config, cache=cache)
    pipe.build_map(SMALL, out)
    return pipe


def test_reweighting_is_free_and_a_terrain_change_recomputes_downstream_only(tmp_path):
    cache = tmp_path / "cache"
    cold = _build(cache, tmp_path / "a")
    assert all(n > 0 for n in _computed(cold).values()), _computed(cold)

    # only w changed: no perception, terrain, fusion, registration or map work
    warm = _build(cache, tmp_path / "b", fusion={"weight": 0.3})
    assert _computed(warm) == dict.fromkeys(BUILD_STAGES, 0)
    assert warm.counters["perception"].cached == cold.counters["perception"].computed
    a, b = _arrays(tmp_path / "a"), _arrays(tmp_path / "b")
    for k in ("points", "semantic_cost", "geometric_cost", "labels", "observations"):
        np.testing.assert_array_equal(a[k], b[k])
    assert float(a["weight"]) == 0.75 and float(b["weight"]) == 0.3

    # a new semantic cost table: only the map stage
    table = _build(cache, tmp_path / "c", mapping={"semantic_cost": {"grass": 0.2}})
    assert _computed(table) == {**dict.fromkeys(BUILD_STAGES, 0), "map": 1}
    assert not np.array_equal(_arrays(tmp_path / "c")["semantic_cost"], a["semantic_cost"])

    # a terrain setting: terrain and everything downstream, never perception
    terrain = _build(cache, tmp_path / "d", terrain={"cost": {"threshold": 0.2}})
    work = _computed(terrain)
    assert work["perception"] == 0
    assert work["terrain"] > 0 and work["fusion"] > 0 and work["map"] == 1
    assert work["registration"] > 0


def test_a_rebuild_takes_the_trajectory_from_the_cache(tmp_path, monkeypatch):
    """The odometry that the ground-truth report needs is read from the log once: a rebuild
    from the cache takes it from the memo (the same report), and a damaged memo is read
    again from the log."""
    from trailmap.pipeline import opened_log

    cache = tmp_path / "cache"
    cold = Pipeline(PipelineConfig.model_validate(LABELS), cache=cache).build_map(SMALL, None)
    memos = list((cache / "logs").glob("*.trajectory.*.npz"))  # <key>.trajectory.<sha>.npz
    assert len(memos) == 1

    def no_log_read(*a, **kw):
        raise AssertionError("the trajectory was read from the log again")

    with monkeypatch.context() as m:
        m.setattr(opened_log, "load_trajectory", no_log_read)
        warm = Pipeline(PipelineConfig.model_validate({**LABELS, "fusion": {"weight": 0.3}}),
                        cache=cache).build_map(SMALL, None)
    assert warm.report["truth"]["odometry"] == cold.report["truth"]["odometry"]

    good = memos[0].read_bytes()
    flipped = bytearray(good)
    flipped[len(flipped) // 2] ^= 0x01  # one flipped byte (a BadZipFile or wrong numbers)
    for n, damaged in enumerate((b"not an npz", bytes(flipped), good[: len(good) // 2])):
        memos[0].write_bytes(damaged)
        cfg = PipelineConfig.model_validate({**LABELS, "fusion": {"weight": 0.4 + n / 10}})
        again = Pipeline(cfg, cache=cache).build_map(SMALL, None)
        assert again.report["truth"]["odometry"] == cold.report["truth"]["odometry"]
        assert memos[0].read_bytes() == good  # verified, found damaged, rewritten


def _chunks(cache: Path, stage: str) -> list[Path]:
    return sorted((cache / stage).glob("*/chunk-*.npz"))


def test_a_killed_build_resumes_to_the_same_map(tmp_path):
    """SIGKILL mid-run (after perception and terrain chunks are cached), rerun: the map's
    arrays equal an uninterrupted build's (no cache, the default chunk size)."""
    cache, out = tmp_path / "cache", tmp_path / "map"
    cmd = [sys.executable, "-m", "trailmap.cli", "build-map", str(SMALL), "--segmenter",
           "trailnet", "--out", str(out), "--cache-dir", str(cache)]
    env = {**os.environ, "TRAILMAP_CHUNK_ITEMS": "3"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if len(_chunks(cache, "perception")) >= 2 and _chunks(cache, "terrain"):
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the build ended before it could be interrupted"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_p, done_t = len(_chunks(cache, "perception")), len(_chunks(cache, "terrain"))
    assert done_p >= 2 and done_t >= 1 and not out.exists()
    # terrain is stateful: it resumes after its newest state snapshot, so a chunk written just
    # before the kill but without its snapshot is recomputed (at most one chunk)
    states = [int(p.name.split("-")[1].split(".")[0])
              for p in (cache / "terrain").glob("*/state-*.npz")]
    resumable_t = min(done_t, max(states) + 1) if states else 0
    assert resumable_t >= done_t - 1
    assert not list((cache / "perception").glob("*/manifest.json"))  # not complete

    pipe = Pipeline(PipelineConfig(), cache=cache)
    used = pipe.build_map(SMALL, out).report["frames_used"]  # the keyframes
    assert pipe.counters["perception"].cached >= 3 * done_p
    assert pipe.counters["terrain"].cached >= 3 * resumable_t
    assert pipe.counters["perception"].computed == used - pipe.counters["perception"].cached
    # the interrupted-and-resumed map equals a map built in one go (trailnet both times)
    fresh = tmp_path / "fresh"
    with Pipeline(PipelineConfig(), cache=None) as one_go:
        one_go.build_map(SMALL, fresh)
    a, b = _arrays(out), _arrays(fresh)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_damaged_entries_are_detected_reported_and_recomputed(tmp_path):
    cache, out = tmp_path / "cache", tmp_path / "map"
    pipe = Pipeline(PipelineConfig.model_validate(LABELS), cache=cache, chunk_items=8)
    pipe.build_map(SMALL, out)
    perception = _chunks(cache, "perception")[1]
    data = bytearray(perception.read_bytes())
    data[len(data) // 2] ^= 0x01  # flip one bit
    perception.write_bytes(bytes(data))
    terrain = _chunks(cache, "terrain")[2]
    terrain.write_bytes(terrain.read_bytes()[:100])  # truncate

    # a changed association radius makes fusion read both entries again
    args = ["build-map", str(SMALL), "--segmenter", "labels", "--out", str(tmp_path / "m2"),
            "--cache-dir", str(cache), "--config", str(_config(tmp_path, radius=0.25))]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert text.count("cache: perception entry damaged") == 1
    assert text.count("cache: terrain entry damaged") == 1
    assert "checksum mismatch" in text
    report = json.loads((tmp_path / "m2" / "build.json").read_text())
    assert report["counters"]["perception"]["damaged"] == 1
    assert 0 < report["counters"]["perception"]["computed"] < 20  # from the damaged chunk on
    assert report["counters"]["terrain"]["computed"] == 50  # stateful: from the start
    # and the result equals a build without any damaged cache
    with Pipeline(PipelineConfig.model_validate(
            {**LABELS, "mapping": {"association": {"radius_m": 0.25}}}), cache=None) as clean:
        clean.build_map(SMALL, tmp_path / "clean")
    a, b = _arrays(tmp_path / "m2"), _arrays(tmp_path / "clean")
    for k in ("points", "semantic_cost", "geometric_cost", "labels"):
        np.testing.assert_array_equal(a[k], b[k])


def test_a_throwaway_cache_is_removed_even_without_close(tmp_path):
    """``cache=None`` (``--no-cache``): the temporary folder goes at close, and also when the
    object is collected unclosed or the process exits, instead of piling up in /tmp."""
    import gc

    closed = StageCache(None)
    (closed.root / "x").write_text("x")
    closed.close()
    dropped = StageCache(None)
    root = dropped.root
    (root / "terrain").mkdir()
    del dropped
    gc.collect()
    assert not closed.root.exists() and not root.exists()
    (tmp_path / "terrain").mkdir()
    kept = StageCache(tmp_path)  # a named cache is never removed by it
    kept.close()
    del kept
    gc.collect()
    assert (tmp_path / "terrain").is_dir()


def test_an_interrupted_registration_resumes_from_its_snapshot(tmp_path):
    """A registration entry cut after its third chunk, with the state snapshot a run writes
    there, continues from it: 12 registrations reused, the rest of the scans computed, the
    same map."""
    from trailmap.mapping.registration import RegistrationStage
    from trailmap.pipeline.codecs import decode_terrain

    cache = tmp_path / "cache"
    cfg = PipelineConfig.model_validate(LABELS)
    Pipeline(cfg, cache=cache, chunk_items=4).build_map(SMALL, tmp_path / "ref")
    entries = {e.stage: e for e in StageCache(cache).entries()}
    assert entries["registration"].latest_state() is None  # complete: no snapshot kept
    entries["registration"].truncate(3)
    stage = RegistrationStage(cfg.mapping.registration)  # every scan is registered
    results = [r for arrays in entries["terrain"].iter_chunks()
               for r in decode_terrain(arrays, cfg.terrain.cost)]
    assert len(results) == entries["terrain"].manifest["items"] > 12
    for r in results[:12]:
        stage.process(r)
    entries["registration"].write_state(2, stage.state())
    entries["map"].clear()
    again = Pipeline(cfg, cache=cache, chunk_items=4)
    again.build_map(SMALL, tmp_path / "resumed")
    assert again.counters["registration"].cached == 12
    assert again.counters["registration"].computed == len(results) - 12
    a, b = _arrays(tmp_path / "ref"), _arrays(tmp_path / "resumed")
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def _config(tmp_path: Path, radius: float) -> Path:
    p = tmp_path / "cfg.yaml"
    p.write_text(f"mapping:\n  association:\n    radius_m: {radius}\n")
    return p


def test_cache_entries_verify_their_manifest(tmp_path):
    entry = CacheEntry(tmp_path / "e", "terrain", "k")
    entry.start({"log": "x"})
    name = entry.write_chunk(0, {"a": np.arange(5)})
    entry.finish([name], 5, {"n": 5})
    assert entry.complete and entry.summary == {"n": 5}
    manifest = tmp_path / "e" / "manifest.json"
    manifest.write_text(manifest.read_text().replace('"items": 5', '"items": 6'))
    fresh = CacheEntry(tmp_path / "e", "terrain", "k")
    assert not fresh.complete and fresh.manifest_damaged


def test_a_damaged_log_discards_what_its_run_created_and_nothing_else(tmp_path):
    """A run that fails on a damaged log removes the entries and memos it created (they are
    keyed by that log's digests and can never be completed); older entries stay."""
    cache = StageCache(tmp_path / "cache")
    old = cache.entry("terrain", "old")
    old.start({"log": "a"})
    old.write_chunk(0, {"x": np.arange(3)})
    with pytest.raises(DamagedLogError), Pipeline(PipelineConfig(), cache=cache.root) as pipe:
        new = pipe.cache.entry("terrain", "new")
        new.start({"log": "b"})
        new.write_chunk(0, {"x": np.arange(3)})
        pipe.cache.entry("fusion", "new").start({"log": "b"})  # a new stage folder
        memo = pipe.cache.memo_path("b.trajectory.npz")
        memo.parent.mkdir()
        memo.write_bytes(b"memo")
        pipe.cache.entry("terrain", "old").write_chunk(1, {"x": np.arange(2)})  # resumed
        raise DamagedLogError("b.mcap is damaged")
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == [".lock", "terrain"]
    assert [p.name for p in (tmp_path / "cache" / "terrain").iterdir()] == ["old"]
    assert len(old.chunk_files()) == 2  # the resumed entry keeps what was added to it
    with Pipeline(PipelineConfig(), cache=cache.root) as pipe:  # any other error: all kept
        pipe.cache.entry("fusion", "kept").start({"log": "c"})
    assert (tmp_path / "cache" / "fusion" / "kept").is_dir()


def test_cli_shows_cache_hits_and_the_cache_command_lists_and_prunes(tmp_path):
    cache = tmp_path / "cache"
    base = ["build-map", str(SMALL), "--segmenter", "labels", "--cache-dir", str(cache)]
    first = runner.invoke(app, [*base, "--out", str(tmp_path / "a")])
    assert first.exit_code == 0, first.output
    second = runner.invoke(app, [*base, "--out", str(tmp_path / "b"), "--weight", "0.5"])
    assert second.exit_code == 0, second.output
    used = json.loads((tmp_path / "a" / "build.json").read_text())["frames_used"]
    assert f"perception: {used} RGB-D frames from cache" in second.output
    assert "terrain: 50 scans from cache" in second.output
    forced = runner.invoke(app, [*base, "--out", str(tmp_path / "c"), "--force", "registration"])
    assert forced.exit_code == 0, forced.output
    report = json.loads((tmp_path / "c" / "build.json").read_text())
    assert report["counters"]["registration"]["computed"] == 50  # every scan
    assert report["counters"]["terrain"]["computed"] == 0
    bad = runner.invoke(app, [*base, "--out", str(tmp_path / "d"), "--force", "icp"])
    assert bad.exit_code == 2 and "not a stage" in bad.output

    listing = runner.invoke(app, ["cache", "--cache-dir", str(cache)])
    assert listing.exit_code == 0, listing.output
    for stage in BUILD_STAGES:
        assert stage in listing.output
    assert "trail_small.mcap" in listing.output
    pruned = runner.invoke(app, ["cache", "--cache-dir", str(cache), "--prune", "--stage",
                                 "perception"])
    assert pruned.exit_code == 0 and "removed 1 entries" in pruned.output
    assert "perception" not in {e.stage for e in StageCache(cache).entries()}


def test_no_cache_keeps_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["build-map", str(SMALL), "--segmenter", "labels", "--out",
                                 str(tmp_path / "map"), "--no-cache"])
    assert result.exit_code == 0, result.output
    assert not (tmp_path / ".trailmap-cache").exists()
    assert (tmp_path / "map" / "map.npz").is_file()


def test_python_api_builds_the_sample_map_with_defaults(tmp_path):
    code = ("from trailmap.pipeline import Pipeline; import sys; "
            "r = Pipeline(cache=sys.argv[2]).build_map(sys.argv[1], sys.argv[3]); "
            "print(r.report['map_points'], r.report['segmenter'])")
    out = subprocess.run([sys.executable, "-c", code, str(SMALL), str(tmp_path / "cache"),
                          str(tmp_path / "map")], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    points, segmenter = out.stdout.split()
    assert int(points) > 3000 and segmenter.startswith("trailnet:")


def test_version_prints_without_a_command():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.startswith("trailmap ")
