"""`trailmap sweep-weights`: a reduced study on the small sample recording, judged on its
ground truth; the files, the table's shape, consistent figures, jobs-independence, no
upstream stage work, and bad input."""

from __future__ import annotations

import csv
import json

import pytest
from typer.testing import CliRunner

from trailmap.cli import app
from trailmap.planning.params import FollowerParams

from .conftest import SAMPLES

runner = CliRunner()
SMALL = SAMPLES / "small" / "trail_small.mcap"
START = ["-43.88", "-39.98", "1.35"]  # the recording's first pose
GOAL = ["-34.93", "-36.41", "1.93"]  # a traversable map point 9.6 m ahead


def _sweep(tmp_path, out, *extra):
    args = ["sweep-weights", str(SMALL), "--segmenter", "labels", "--cache-dir",
            str(tmp_path / "cache"), "--weights", "0,0.5,1", "--runs", "2", "--start", *START,
            "--goal", *GOAL, "--iterations", "800", "--out", str(out), *extra]
    return runner.invoke(app, args)


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep")
    first = _sweep(tmp, tmp / "s1")
    assert first.exit_code == 0, first.output
    second = _sweep(tmp, tmp / "s2", "--jobs", "2")
    assert second.exit_code == 0, second.output
    return tmp, first.output


def _rows(folder):
    with open(folder / "sweep.csv") as f:
        return list(csv.DictReader(f))


def test_sweep_writes_its_files_and_consistent_figures(swept):
    tmp, output = swept
    out = tmp / "s1"
    for name in ("sweep.csv", "table.md", "sweep.json", "metrics.png", "paths.png"):
        assert (out / name).is_file(), name
    rows = _rows(out)
    assert len(rows) == 6 and {r["weight"] for r in rows} == {"0.0", "0.5", "1.0"}
    vmax = FollowerParams().max_speed_mps
    ok = [r for r in rows if not r["error"]]
    assert len(ok) >= 5
    for r in ok:
        assert r["truth"] == "ground truth"
        dist, straight, t = float(r["distance_m"]), float(r["straight_line_m"]), float(r["time_s"])
        assert dist >= straight - 1e-6
        assert 0.0 <= float(r["on_trail_pct"]) <= 100.0
        assert t >= dist / vmax - 1e-6
    table = (out / "table.md").read_text().splitlines()
    header = next(ln for ln in table if ln.startswith("| w |"))
    assert header.count("|") == 6  # w + time, distance, on trail, failed for one route
    assert len([ln for ln in table if ln.startswith("| 0") or ln.startswith("| 1")]) == 3
    assert "on trail %" in output and "wrote" in output
    assert "(judged on ground truth)" in table[0]


def test_runs_that_fail_still_say_what_they_are_judged_on(tmp_path):
    out = tmp_path / "off"
    args = ["sweep-weights", str(SMALL), "--segmenter", "labels", "--cache-dir",
            str(tmp_path / "cache"), "--weights", "0,1", "--runs", "1", "--start", *START,
            "--goal", "-20.0", "-36.41", "1.93", "--iterations", "100", "--out", str(out)]
    result = runner.invoke(app, args)  # a goal 15 m off the map: every run fails
    assert result.exit_code == 0, result.output
    rows = _rows(out)
    assert len(rows) == 2 and all("off the map" in r["error"] for r in rows)
    assert {r["truth"] for r in rows} == {"ground truth"}
    assert "(judged on ground truth)" in (out / "table.md").read_text().splitlines()[0]
    assert "weight sweep (ground truth)" in result.output


def test_the_sweep_does_no_upstream_work_and_jobs_do_not_change_results(swept):
    tmp, _ = swept
    data = json.loads((tmp / "s2" / "sweep.json").read_text())
    for stage in ("perception", "terrain", "fusion", "registration", "map"):
        assert data["counters"][stage]["computed"] == 0, stage  # the map came from the cache
    a, b = _rows(tmp / "s1"), _rows(tmp / "s2")
    for ra, rb in zip(a, b, strict=True):
        ra.pop("plan_time_s"), rb.pop("plan_time_s")
        assert ra == rb


def test_bad_sweep_inputs_are_one_line_errors(tmp_path):
    result = _sweep(tmp_path, tmp_path / "a", "--weights", "0,1.5")
    assert result.exit_code == 2 and "every weight must lie in [0, 1]" in result.output
    args = ["sweep-weights", str(SMALL), "--segmenter", "labels", "--route", "nowhere",
            "--cache-dir", str(tmp_path / "cache"), "--out", str(tmp_path / "b")]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    text = " ".join(result.output.split())
    assert "unknown route 'nowhere'" in text and "path1" in text and "path2" in text
    assert "Traceback" not in result.output


def test_runs_whose_planner_fails_are_counted_and_the_sweep_goes_on(tmp_path):
    result = runner.invoke(app, ["sweep-weights", str(SMALL), "--segmenter", "labels",
                                 "--cache-dir", str(tmp_path / "cache"), "--weights", "0.5",
                                 "--runs", "2", "--start", *START, "--goal", "200", "0", "0",
                                 "--iterations", "200", "--out", str(tmp_path / "s")])
    assert result.exit_code == 0, result.output
    rows = _rows(tmp_path / "s")
    assert len(rows) == 2 and all("goal" in r["error"] for r in rows)
    assert "| 0.5 |" in (tmp_path / "s" / "table.md").read_text()
    assert "2/2" in (tmp_path / "s" / "table.md").read_text()


def test_a_route_runs_between_its_first_and_last_mapped_points(tmp_path):
    """--route path1 on a recording whose map does not reach under the robot's first pose
    (the camera sees from 0.5 m ahead): start and goal are the route's first and last points
    on the map, so the runs plan and drive instead of failing 'off the map'."""
    import numpy as np

    from trailmap.io.mapfile import load_map

    cache = tmp_path / "cache"
    args = ["sweep-weights", str(SMALL), "--segmenter", "labels", "--route", "path1",
            "--cache-dir", str(cache), "--weights", "1", "--runs", "1", "--iterations", "600",
            "--out", str(tmp_path / "s")]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    data = json.loads((tmp_path / "s" / "sweep.json").read_text())
    runs = data["runs"]
    assert runs and all(r["reached"] and not r["error"] for r in runs), runs
    spec = data["spec"]
    built = runner.invoke(app, ["build-map", str(SMALL), "--segmenter", "labels", "--cache-dir",
                                str(cache), "--out", str(tmp_path / "map")])
    assert built.exit_code == 0, built.output
    pts = load_map(tmp_path / "map").points
    for end in (spec["start"], spec["goal"]):
        assert np.min(np.linalg.norm(pts[:, :2] - np.asarray(end[:2]), axis=1)) <= 0.5
    assert np.linalg.norm(np.subtract(spec["goal"][:2], spec["start"][:2])) > 3.0
