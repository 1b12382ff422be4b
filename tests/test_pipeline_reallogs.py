"""The pipeline commands on logs as robots record them: raw Velodyne packets and poses in TF
only, with no topic flags; `info --json` and `--pose-source` through the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from trailmap.cli import app
from trailmap.io.mapfile import load_map

runner = CliRunner()


@pytest.fixture(scope="module")
def packet_tf_log(tmp_path_factory, tiny_world, robot):
    """1.2 s of the tiny world, the HDL-32E as VelodyneScan packets, the robot pose in /tf only."""
    from trailmap.sim.config import SimConfig
    from trailmap.sim.record import Output, simulate

    cfg = SimConfig.model_validate({"lidar": {"packets": True}, "odometry": {"message": "tf"}})
    path = tmp_path_factory.mktemp("reallogs") / "packets_tf.mcap"
    simulate(tiny_world, cfg, robot, "tiny", 7, 1.2, [Output(path, "mcap")])
    return path


def test_info_json_names_the_packets_and_the_tf_pose_source(packet_tf_log):
    result = runner.invoke(app, ["info", str(packet_tf_log), "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    topics = {t["name"]: t for t in data["topics"]}
    assert topics["/velodyne_packets"]["type"] == "velodyne_msgs/msg/VelodyneScan"
    assert topics["/velodyne_packets"]["roles"] == ["lidar"]
    assert not any(t["type"] == "nav_msgs/msg/Odometry" for t in data["topics"])
    assert data["pose"]["source"]["kind"] == "tf"
    assert data["pose"]["source"]["spec"] == "tf:odom:base_link"


def test_terrain_and_build_map_run_on_packets_and_tf_poses_without_flags(packet_tf_log, tmp_path):
    out = tmp_path / "terrain.mcap"
    result = runner.invoke(app, ["terrain", str(packet_tf_log), "--out", str(out),
                                 "--cache-dir", str(tmp_path / "cache")])
    assert result.exit_code == 0, result.output
    assert "lidar /velodyne_packets" in " ".join(result.output.split())
    result = runner.invoke(app, ["build-map", str(packet_tf_log), "--segmenter", "labels",
                                 "--out", str(tmp_path / "map"),
                                 "--cache-dir", str(tmp_path / "cache")])
    assert result.exit_code == 0, result.output
    tmap = load_map(tmp_path / "map")
    assert len(tmap) > 200 and np.isfinite(tmap.points).all()
    # the terrain stage built by `terrain` was reused by build-map (same key)
    report = json.loads((tmp_path / "map" / "build.json").read_text())
    assert report["counters"]["terrain"]["computed"] == 0
    assert report["counters"]["terrain"]["cached"] > 0


def test_a_pose_source_that_is_not_there_is_one_error_line(packet_tf_log, tmp_path):
    result = runner.invoke(app, ["build-map", str(packet_tf_log), "--segmenter", "labels",
                                 "--pose-source", "tf:nowhere:base_link",
                                 "--out", str(tmp_path / "map")])
    assert result.exit_code == 2, result.output
    assert len([ln for ln in result.output.splitlines() if ln.startswith("error:")]) == 1
    assert "Traceback" not in result.output and not (tmp_path / "map").exists()


def test_recover_reports_what_was_lost_in_the_build_and_terrain_summaries(tmp_path):
    from .conftest import SAMPLES

    src = SAMPLES / "small" / "trail_small.mcap"
    cut = tmp_path / "cut.mcap"
    data = src.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])
    plain = runner.invoke(app, ["terrain", str(cut), "--out", str(tmp_path / "t0.mcap")])
    assert plain.exit_code == 2 and "--recover" in plain.output
    for args in (["terrain", str(cut), "--out", str(tmp_path / "t.mcap")],
                 ["build-map", str(cut), "--segmenter", "labels", "--out", str(tmp_path / "m")]):
        result = runner.invoke(app, [*args, "--recover", "--cache-dir", str(tmp_path / "c")])
        assert result.exit_code == 0, result.output
        text = " ".join(result.output.split())
        assert "truncated" in text, text
    notes = json.loads((tmp_path / "m" / "build.json").read_text())["notes"]
    assert any("truncated" in n for n in notes)
