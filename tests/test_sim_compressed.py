"""Compressed camera recordings: the simulator writes the ZED images as image_transport's
compressed transports (JPEG RGB, compressedDepth, PNG labels) under the transports' topic names;
every writer's log opens in rosbags and the mcap library, the roles are found without flags, and
the frames decode to the raw recording's within each transport's precision."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from trailmap.io import iter_rgbd_frames, open_log, roles_for
from trailmap.sim.config import SimConfig
from trailmap.sim.record import Output, simulate

FORMATS = {"mcap": "c.mcap", "ros1": "c.bag", "ros2": "c"}
NS = "/zed2i/zed_node"


def _sim(**camera) -> SimConfig:
    base = SimConfig().model_dump()
    base["camera"].update(rate_hz=5.0, width=160, height=90, **camera)
    return SimConfig.model_validate(base)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory, tiny_world, robot):
    root = tmp_path_factory.mktemp("compressed")
    for enc in ("32FC1", "16UC1"):
        simulate(tiny_world, _sim(depth_encoding=enc), robot, "tiny", 4, 0.6,
                 [Output(root / f"raw_{enc}.mcap", "mcap")])
        simulate(tiny_world, _sim(depth_encoding=enc, compressed=True), robot, "tiny", 4, 0.6,
                 [Output(root / enc / name, fmt) for fmt, name in FORMATS.items()])
    return root


def _frames(path) -> list:
    reader = open_log(path)
    try:
        return list(iter_rgbd_frames(reader, roles_for(reader)))
    finally:
        reader.close()


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_topics_types_and_roles(recordings, fmt: str) -> None:
    path = recordings / "32FC1" / FORMATS[fmt]
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        n = sum(1 for conn, _, raw in reader.messages()
                if reader.deserialize(raw, conn.msgtype) is not None)
    assert n > 0
    for topic in (f"{NS}/rgb/image_rect_color/compressed",
                  f"{NS}/depth/depth_registered/compressedDepth",
                  f"{NS}/semantic/labels/compressed"):
        assert types[topic] == "sensor_msgs/msg/CompressedImage", types
    assert f"{NS}/rgb/image_rect_color" not in types
    log = open_log(path)
    try:
        roles = roles_for(log)
    finally:
        log.close()
    assert roles.topics["rgb"] == f"{NS}/rgb/image_rect_color/compressed"
    assert roles.topics["depth"] == f"{NS}/depth/depth_registered/compressedDepth"
    assert roles.topics["labels"] == f"{NS}/semantic/labels/compressed"


@pytest.mark.parametrize("enc", ["32FC1", "16UC1"])
def test_frames_decode_to_the_raw_recording(recordings, enc: str) -> None:
    """The same seed renders the same frames: labels exactly, RGB within JPEG's loss, depth
    within the transport's quantisation (16UC1: whole millimetres, as the raw 16UC1 image;
    32FC1: quantised inverse depth, d^2 / quantA, invalid beyond 10 m)."""
    raw, comp = _frames(recordings / f"raw_{enc}.mcap"), _frames(recordings / enc / "c.mcap")
    assert len(raw) == len(comp) > 0
    quant_a = 100.0 * (100.0 + 10.0)
    for a, b in zip(raw, comp, strict=True):
        assert a.stamp_ns == b.stamp_ns
        np.testing.assert_array_equal(a.labels, b.labels)
        diff = np.abs(a.rgb.astype(int) - b.rgb.astype(int))
        assert diff.mean() < 3.0 and np.percentile(diff, 99) < 25, diff.mean()
        if enc == "16UC1":
            np.testing.assert_array_equal(a.depth, b.depth)  # NaN where invalid in both
            continue
        near = np.isfinite(a.depth) & (a.depth < 9.9)
        np.testing.assert_array_equal(np.isfinite(b.depth), np.isfinite(a.depth) & (a.depth < 10))
        err = np.abs(b.depth[near] - a.depth[near])
        assert (err <= a.depth[near] ** 2 / quant_a + 1e-4).all(), err.max()
        assert near.sum() > 0.3 * near.size


def test_compressed_images_flag_and_sizes(tmp_path) -> None:
    """``trailmap simulate --compressed-images`` writes the compressed topics, at a fraction of
    the raw images' bytes."""
    from typer.testing import CliRunner

    from trailmap.cli import app

    runner = CliRunner()
    sizes = {}
    for flags, name in (([], "raw.mcap"), (["--compressed-images"], "c.mcap")):
        res = runner.invoke(app, ["simulate", "--sim-config", "small", "--duration", "0.5",
                                  *flags, "--out", str(tmp_path / name)])
        assert res.exit_code == 0, res.output
        sizes[name] = (tmp_path / name).stat().st_size
    log = open_log(tmp_path / "c.mcap")
    try:
        assert roles_for(log).topics["rgb"].endswith("/compressed")
    finally:
        log.close()
    assert sizes["c.mcap"] < 0.6 * sizes["raw.mcap"], sizes
