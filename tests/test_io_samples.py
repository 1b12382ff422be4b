"""The standard sample recordings through the reading layer, and `trailmap info`."""

from __future__ import annotations

import numpy as np
from typer.testing import CliRunner

from trailmap.cli import app
from trailmap.io import iter_sensor_frames, load_trajectory, open_log, roles_for
from trailmap.types import LidarScan, RGBDFrame

from .conftest import SAMPLES, standard_sample


def _decode(path):
    with open_log(path) as reader:
        roles = roles_for(reader)
        trajectory, _ = load_trajectory(reader, roles)
        frames = list(iter_sensor_frames(reader, roles, trajectory=trajectory))
    return roles, trajectory, frames


def test_three_formats_give_identical_frames():
    base = standard_sample("formats/trail_p1_short.mcap")
    decoded = [_decode(p) for p in (base, base.with_suffix(".bag"), base.with_suffix(""))]
    roles0, traj0, frames0 = decoded[0]
    rgbd = [f for f in frames0 if isinstance(f, RGBDFrame)]
    scans = [f for f in frames0 if isinstance(f, LidarScan)]
    assert len(rgbd) >= 55 and len(scans) >= 35
    assert rgbd[0].labels is not None and rgbd[0].rgb.shape == (360, 640, 3)
    for roles, traj, frames in decoded[1:]:
        assert roles.topics == roles0.topics
        np.testing.assert_array_equal(traj.stamps_ns, traj0.stamps_ns)
        np.testing.assert_array_equal(traj.positions, traj0.positions)
        assert len(frames) == len(frames0)
        for a, b in zip(frames, frames0, strict=True):
            assert type(a) is type(b) and a.stamp_ns == b.stamp_ns
            if isinstance(a, RGBDFrame):
                np.testing.assert_array_equal(a.rgb, b.rgb)
                np.testing.assert_array_equal(a.depth, b.depth)
                np.testing.assert_array_equal(a.labels, b.labels)
                np.testing.assert_array_equal(a.intrinsics.k, b.intrinsics.k)
            else:
                np.testing.assert_array_equal(a.points, b.points)
                np.testing.assert_array_equal(a.time, b.time)
                np.testing.assert_array_equal(a.ring, b.ring)


def test_small_sample_decodes_with_openni_depth():
    _, traj, frames = _decode(SAMPLES / "small" / "trail_small.mcap")
    rgbd = [f for f in frames if isinstance(f, RGBDFrame)]
    assert len(rgbd) >= 18 and rgbd[0].depth.dtype == np.float32
    finite = rgbd[0].depth[np.isfinite(rgbd[0].depth)]
    assert 0.29 < finite.min() and finite.max() < 20.5  # millimetres became metres
    assert traj.end_ns - traj.start_ns >= 4.9e9


runner = CliRunner()


def test_info_command():
    result = runner.invoke(app, ["info", str(SAMPLES / "small" / "trail_small.mcap")])
    assert result.exit_code == 0, result.output
    for needle in ("lidar", "rgb", "depth", "odometry", "16UC1", "bgra8", "pose coverage"):
        assert needle in result.output


def test_info_bad_input(tmp_path):
    junk = tmp_path / "notes.mcap"
    junk.write_text("not a log")
    for path in (junk, tmp_path / "missing.bag"):
        result = runner.invoke(app, ["info", str(path)])
        assert result.exit_code != 0
        assert "error:" in result.output and "Traceback" not in result.output
    result = runner.invoke(
        app, ["info", str(SAMPLES / "small" / "trail_small.mcap"), "--lidar-topic", "/nope"]
    )
    assert result.exit_code != 0 and "/nope" in result.output
