"""build-map judged against the simulator's ground truth: APE/RPE of raw odometry and of the
registered trajectory and the map's surface error in the summary and build.json (strict JSON),
and `--registration off|point-to-point|point-to-plane|gicp` on the command line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from trailmap.classes import TrailClass
from trailmap.cli import app
from trailmap.evaluation.build_truth import evaluate_build, find_build_truth
from trailmap.sim.truth import load_ground_truth
from trailmap.types import Trajectory

from .conftest import REPO, SAMPLES

runner = CliRunner()
SMALL = SAMPLES / "small" / "trail_small.mcap"


def _build(tmp_path, *args: str):
    out = tmp_path / "map"
    result = runner.invoke(app, ["build-map", str(SMALL), "--segmenter", "labels", "--out",
                                 str(out), "--no-cache", *args])
    assert result.exit_code == 0, result.output
    text = (out / "build.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    return result.output, json.loads(text)


def _row(output: str, name: str) -> str:
    """The value of summary row ``name`` (the table's separator left out)."""
    for line in output.splitlines():
        words = line.replace("\u2502", " ").split()
        if words[:1] == [name]:
            return " ".join(words[1:])
    raise AssertionError(f"no row {name!r} in:\n{output}")


def test_registration_off_says_disabled_and_reports_the_truth(tmp_path):
    output, report = _build(tmp_path, "--registration", "off")
    assert _row(output, "registration") == "disabled"
    assert "final correction" not in output and "accepted" not in output
    text = " ".join(output.split())
    assert report["icp"]["enabled"] is False and report["icp"]["estimator"] is None
    assert report["icp"]["median_sigma"] is None
    truth = report["truth"]
    assert truth["poses"] == report["scans_fused"] > 5  # the fused keyframes' sweeps
    odo, reg = truth["odometry"], truth["registered"]
    # registration off: the registered trajectory is the odometry
    assert odo["ape_translation_m"] == reg["ape_translation_m"]
    assert 0 < odo["ape_translation_m"]["mean"] < 0.1  # the simulator's small drift
    assert odo["rpe_translation_m"]["n"] > 0 and odo["ape_rotation_deg"]["mean"] >= 0
    surface = truth["map_surface"]
    assert surface["points"] > 1000 and 0 < surface["median_m"] <= surface["p95_m"] < 0.1
    assert "ground truth: odometry: APE" in text and "ground truth: registered: APE" in text
    assert "built map surface" in text


@pytest.mark.parametrize(("option", "estimator"), [("point-to-point", "point_to_point"),
                                                    ("gicp", "gicp")])
def test_registration_is_chosen_on_the_command_line(tmp_path, option, estimator):
    output, report = _build(tmp_path, "--registration", option)
    assert report["icp"]["estimator"] == estimator and report["icp"]["runs"] > 0
    assert _row(output, "registration").startswith(f"{option} ICP of the LiDAR sweeps:")
    assert report["icp"]["source"] == "scan"
    # how well the sweeps constrain ICP: millimetres, from each result's own information
    sigma = report["icp"]["median_sigma"]
    assert all(0 < sigma[k] < 0.05 for k in ("x_m", "y_m", "z_m")) and 0 < sigma["yaw_deg"] < 1
    text = " ".join(output.replace("│", " ").split())  # the table's cells run over lines
    assert f"median σ x/y/z {1000 * sigma['x_m']:.1f}/" in text
    config = (tmp_path / "map" / "config.yaml").read_text()
    assert f"estimator: {estimator}" in config
    assert report["icp"]["registrations"] == 50 and report["icp"]["between_keyframes"] == 0
    assert report["truth"]["registered"]["ape_translation_m"]["n"] == report["scans_fused"]


def test_a_bad_registration_choice_is_one_line(tmp_path):
    result = runner.invoke(app, ["build-map", str(SMALL), "--registration", "icp", "--out",
                                 str(tmp_path / "m"), "--no-cache"])
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1
    assert "'--registration'" in result.output and "'icp'" in result.output
    assert "point-to-plane" in result.output and "Value error" not in result.output
    assert "Traceback" not in result.output


def test_evaluate_build_measures_what_the_corrections_fix():
    """Odometry 0.2 m off (x) and 0.1 m up from the truth; corrections that undo it give a
    registered APE of zero, and a map with no point on open ground gives None, not NaN."""
    truth = load_ground_truth(SMALL)
    t = truth.trajectory
    shifted = Trajectory(t.stamps_ns, t.positions + np.array([0.2, 0.0, 0.1]), t.quaternions)
    stamps = t.stamps_ns[5:-5:7]
    undo = np.tile(np.eye(4), (len(stamps), 1, 1))
    undo[:, :3, 3] = [-0.2, 0.0, -0.1]
    judged = evaluate_build(truth, shifted, stamps, undo, t.positions)
    odo, reg = judged.report["odometry"], judged.report["registered"]
    assert odo["ape_translation_m"]["mean"] == pytest.approx(math.hypot(0.2, 0.1))
    assert odo["ape_vertical_m"]["mean"] == pytest.approx(0.1)
    assert reg["ape_translation_m"]["max"] == pytest.approx(0.0, abs=1e-9)
    assert odo["rpe_translation_m"]["mean"] == pytest.approx(0.0, abs=1e-9)  # a constant offset

    # class accuracy: the raster's own top classes are all right; one class swapped is wrong
    r = truth.raster
    ii, jj = np.meshgrid(np.arange(0, r.top_class.shape[0], 7),
                         np.arange(0, r.top_class.shape[1], 7), indexing="ij")
    centres = np.stack([r.x0 + (jj.ravel() + 0.5) * r.resolution,
                        r.y0 + (ii.ravel() + 0.5) * r.resolution, np.zeros(ii.size)], axis=1)
    top = r.top_class[ii.ravel(), jj.ravel()]
    right = evaluate_build(truth, shifted, stamps, undo, centres, top)
    assert right.report["map_classes"]["accuracy"] == pytest.approx(1.0)
    assert right.report["map_classes"]["points"] == len(centres)
    trail = top == TrailClass.TRAIL
    assert trail.any()
    wrong = evaluate_build(truth, shifted, stamps, undo, centres,
                           np.where(trail, TrailClass.GRASS, top))
    acc = wrong.report["map_classes"]
    assert acc["accuracy"] == pytest.approx(1.0 - trail.mean())
    assert acc["per_class"]["trail"] == 0.0 and acc["per_class"]["grass"] == 1.0
    assert any("map classes:" in line and "trail 0.0 %" in line for line in wrong.lines)

    empty = evaluate_build(truth, shifted, stamps, undo, np.empty((0, 3)), np.empty(0))
    assert empty.report["map_surface"]["median_m"] is None
    assert empty.report["map_classes"]["accuracy"] is None
    assert json.dumps(empty.report, allow_nan=False)
    assert any("no map point" in line for line in empty.lines)


def test_a_real_recording_has_no_truth(tmp_path):
    import shutil

    log = tmp_path / "copy.mcap"
    shutil.copy(SMALL, log)
    assert find_build_truth(log) is None
    assert find_build_truth([SMALL, log]) is not None


def test_registration_keyframes_skip_icp_and_say_so(tmp_path):
    """mapping.registration.keyframe_distance_m: ICP on fewer sweeps, every sweep still
    registered (the rest keep the previous correction), and the summary says how many."""
    cfg = tmp_path / "kf.yaml"
    cfg.write_text("mapping:\n  registration:\n    keyframe_distance_m: 0.5\n"
                   "    keyframe_angle_deg: 10.0\n")
    output, report = _build(tmp_path, "--config", str(cfg))
    icp = report["icp"]
    assert icp["registrations"] == 50 and 0 < icp["between_keyframes"] < 50
    assert icp["runs"] + icp["between_keyframes"] + 1 == 50  # the first sweep starts the map
    joined = " ".join(output.replace("│", " ").split())
    assert (f"ICP of the LiDAR sweeps ({icp['between_keyframes']} of 50 between keyframes, "
            "not run)") in joined


def test_sparse_sweeps_are_told_and_the_sparse_config_keeps_odometry_s_accuracy(tmp_path):
    # the small sample is decimated to ~2.9k points a sweep: ICP's own σ in x / y is above
    # what the default gain (whole step in x, y, yaw) can afford
    output, report = _build(tmp_path)
    sigma = report["icp"]["median_sigma"]
    assert max(sigma["x_m"], sigma["y_m"]) > 0.003
    assert any("sparse sweeps" in n for n in report["notes"])
    assert "--config sparse_lidar " in " ".join(output.split())
    default_ape = report["truth"]["registered"]["ape_translation_m"]["mean"]

    sparse = REPO / "configs" / "sparse_lidar.yaml"
    output, report = _build(tmp_path / "sparse", "--config", str(sparse))
    assert not any("sparse sweeps" in n for n in report["notes"])
    truth = report["truth"]
    odo, reg = truth["odometry"]["ape_translation_m"], truth["registered"]["ape_translation_m"]
    assert reg["mean"] <= 1.2 * odo["mean"] < default_ape
