"""The pipeline's outputs on the standard sample, pinned bit for bit: the map arrays of
`build-map`, the terrain clouds of `terrain`, a plan and a small weight sweep on that map, and
the cache key of every stage of that build.

The digests were taken on the pipeline before its core was restructured into a declared stage
graph, by running this module with ``TRAILMAP_PRINT_DIGESTS=1`` (it prints the digests it
computes) on an x86-64 Linux machine with the shared venv, and pasted below; a change of the
code that moves any of them is a change of results (or of a cache key: then a stage's version
was bumped on purpose and the pin is updated with it; the plan and sweep pins likewise follow
a change of the planner's sampling, which draws other plans of the same quality). Perception
uses the recording's ground-truth labels (``--segmenter labels``), so no torch kernel's CPU
rounding enters.

Array digests are SHA-256 over each array's dtype, shape and C-order bytes; the MCAP digest
over every message's topic, log time and payload; the sweep's over its CSV rows without the
measured planning time (``plan_time_s``, wall clock) and over ``table.md``.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from trailmap.cli import app

from .conftest import standard_sample

runner = CliRunner()
GOAL = ("-17.84", "-29.57", "0.69")  # a traversable map point far from the start (map frame, m)

MAP_DIGESTS = {
    "format": "7a9d73785b1af86bd20becad9de8c9bb4e7db77ec576c48e97a722126be2ed21",
    "format_version": "0fee6c0ff2a1b8b11680404fc1af8c65d75db67679e7ac0414757e5f0ebd3cee",
    "frame_id": "6dc049231e2fcee3dd3e0461e3ea21cbf6a6f01d05a612de12ad8a463a3fafbd",
    "geometric_cost": "852e28b666bf6cf18dc20c33a3e53b2f59079884855cd2c433c4ddef7a2b6262",
    "labels": "c8726eae96393240d1d2edbda9fabdc385d36dbabc8e5b650f5655674336186d",
    "observations": "4fee3f221ffb7da77eac3806e35eb0552ddc5fcb50855c408210dcac787388d6",
    "points": "655d3529ed69c3d41046be6fc409a659531320616057310568bee815b2334265",
    "semantic_cost": "b64419a2fa28a51b1814e8b28f10e9edc6a20f4807e7d77a9d2d3927c7f34945",
    "start": "e5cdd9f0b337df6bf308c8b0559d8ed973a1951a1e11ce5a64d2a39692cb0833",
    "weight": "b11fa44f37321bde4ec3781b657e6997436f3cdbeb05e5c577f290e7789e5f09",
}
TERRAIN_DIGEST = "396159c7ec44b1c7f316a28c3b7465856131054485c2c55f51c99b7821829300"
PLAN_DIGEST = "081f0e37d89f8a4504e8eec5509723aed97d4adbde4444f51a522825467dc3cd"
SWEEP_CSV_DIGEST = "328491569a3232990abbe416e4bfa955a7187bdb93dff794907f0a16f2b5ea1b"
SWEEP_TABLE_DIGEST = "af46d845173be6e885c1585673aab7c7f42f75b9156b20867465dc671c937aa6"
CACHE_KEYS = {
    "perception": "e54079fa2ff59b91113f640c37f02a16",
    "terrain": "68fdf1181934a010e5a10c549bf675b3",
    "fusion": "8e266a49087406c9855942bdbded0659",
    "registration": "d57a652c10801aef74f81ab969a6bbac",
    "map": "00f39ccfd4b9c807ffcae4e9e4e4d356",
}
PLANNING_KEYS = [
    "208c073a0b9249502ce31e98c8cc9aaae199076e03d8eff0d98c64a8cf2900c5",
    "7511b10676ca0de958c140f2c3ca2d89961cfdb85940e4e5f2e1ceddc2fcf951",
    "ea19fc0b62015a63ba6f069d8345da91903b09b200b39b7c5448e838ed6db833",
]


def _array_digest(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}|{a.shape}|".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def _mcap_digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            h.update(f"{channel.topic}|{message.log_time}|{len(message.data)}|".encode())
            h.update(message.data)
    return h.hexdigest()


def _text_digest(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _invoke(*args: str) -> str:
    result = runner.invoke(app, list(args))
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture(scope="module")
def sample_runs(tmp_path_factory):
    """build-map, terrain, plan and sweep-weights on trail_p1, once, in one stage cache."""
    log = standard_sample("trail_p1.mcap")
    root = tmp_path_factory.mktemp("identity")
    cache = str(root / "cache")
    _invoke("build-map", str(log), "--segmenter", "labels", "--out", str(root / "map"),
            "--cache-dir", cache)
    _invoke("terrain", str(log), "--out", str(root / "terrain.mcap"), "--cache-dir", cache)
    _invoke("plan", "--map", str(root / "map"), "--goal", *GOAL, "--seed", "3",
            "--iterations", "1500", "--out", str(root / "plan"), "--cache-dir", cache)
    _invoke("sweep-weights", str(log), "--route", "path1", "--weights", "0,1", "--runs", "1",
            "--iterations", "300", "--segmenter", "labels", "--out", str(root / "sweep"),
            "--cache-dir", cache)
    return root


def _digests(root: Path) -> dict:
    with np.load(root / "map" / "map.npz", allow_pickle=False) as z:
        map_digests = {k: _array_digest(z[k]) for k in sorted(z.files)}
    plan = json.loads((root / "plan" / "plan.json").read_text())
    plan_arrays = {k: np.asarray(plan[k], np.float64)
                   for k in ("waypoints", "send_times_s", "start", "goal")}
    plan_digest = _text_digest(json.dumps(
        {k: _array_digest(v) for k, v in plan_arrays.items()}, sort_keys=True))
    with (root / "sweep" / "sweep.csv").open(newline="") as f:
        rows = [{k: v for k, v in r.items() if k != "plan_time_s"} for r in csv.DictReader(f)]
    assert plan["reached"] and all(r["reached"] == "True" and r["truth"] == "ground truth"
                                   for r in rows)  # the pins are of real runs
    build = json.loads((root / "map" / "build.json").read_text())
    planning = sorted(p.name for p in (root / "cache" / "planning").iterdir())
    return {
        "map": map_digests,
        "terrain": _mcap_digest(root / "terrain.mcap"),
        "plan": plan_digest,
        "sweep_csv": _text_digest(json.dumps(rows, sort_keys=True)),
        "sweep_table": _text_digest((root / "sweep" / "table.md").read_text()),
        "keys": build["cache"]["keys"],
        "planning": planning,
    }


@pytest.fixture(scope="module")
def digests(sample_runs):
    d = _digests(sample_runs)
    if os.environ.get("TRAILMAP_PRINT_DIGESTS"):
        print(json.dumps(d, indent=1))
    return d


def test_map_arrays_are_bit_identical(digests):
    assert digests["map"] == MAP_DIGESTS


def test_terrain_clouds_are_bit_identical(digests):
    assert digests["terrain"] == TERRAIN_DIGEST


def test_plan_is_bit_identical(digests):
    assert digests["plan"] == PLAN_DIGEST


def test_sweep_tables_are_bit_identical(digests):
    assert digests["sweep_csv"] == SWEEP_CSV_DIGEST
    assert digests["sweep_table"] == SWEEP_TABLE_DIGEST


def test_cache_keys_are_unchanged(digests):
    """Keys change only where a stage's code version is bumped (then this pin with it)."""
    assert digests["keys"] == CACHE_KEYS
    assert digests["planning"] == PLANNING_KEYS
