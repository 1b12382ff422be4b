"""`trailmap terrain` on recordings, and the terrain figures against the simulator's truth."""

from __future__ import annotations

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from typer.testing import CliRunner

from trailmap.cli import app
from trailmap.config import PipelineConfig
from trailmap.evaluation.terrain_truth import TerrainTruthCheck
from trailmap.pipeline import Pipeline
from trailmap.sim.truth import load_ground_truth
from trailmap.terrain.params import TerrainParams

from .conftest import SAMPLES, standard_sample

runner = CliRunner()
SMALL = SAMPLES / "small" / "trail_small.mcap"


def test_terrain_command_writes_terrain_clouds(tmp_path):
    out = tmp_path / "terrain.mcap"
    result = runner.invoke(app, ["terrain", str(SMALL), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "ground truth: true ground" in result.output
    with AnyReader([out], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert conns["/terrain_map"].msgtype == "sensor_msgs/msg/PointCloud2"
        assert conns["/terrain_map"].msgcount == 50
        conn = conns["/terrain_map"]
        _, _, raw = next(iter(reader.messages([conn])))
        msg = reader.deserialize(raw, conn.msgtype)
    assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity"]
    assert msg.header.frame_id == "map"
    cloud = np.frombuffer(msg.data, "<f4").reshape(-1, 4)
    assert len(cloud) > 1000 and cloud[:, 3].min() >= 0 and cloud[:, 3].max() < 1.5


def _figures(log, params=None):
    truth = load_ground_truth(log)
    params = params or TerrainParams()
    check = TerrainTruthCheck(truth, threshold=params.cost.threshold)
    with Pipeline(PipelineConfig(terrain=params)) as pipe:
        run = pipe.terrain(log, None, on_result=check.add)
    assert run.truth_lines == check.report().lines()  # the pipeline's own check agrees
    return check.report()


def test_terrain_matches_ground_truth_on_the_sample_recording():
    report = _figures(standard_sample("trail_p1.mcap"))
    print(*report.lines(), sep="\n")
    assert report.ground_points > 100_000 and report.obstacle_points > 1_000
    assert report.ground_fraction >= 0.95
    assert report.obstacle_fraction >= 0.95


def test_the_truth_check_can_fail():
    """With a 5 mm threshold, rough ground no longer counts as traversable: the check fails."""
    params = TerrainParams(cost={"mode": "linear", "threshold": 0.005})
    report = _figures(SMALL, params)
    assert report.ground_fraction < 0.95


def test_terrain_bad_inputs(tmp_path):
    result = runner.invoke(app, ["terrain", str(tmp_path / "missing.mcap")])
    assert result.exit_code != 0 and "error:" in result.output
    result = runner.invoke(app, ["terrain", str(SMALL), "--lidar-topic", "/nope",
                                 "--out", str(tmp_path / "t.mcap")])
    assert result.exit_code != 0 and "/nope" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "t.mcap").exists()
