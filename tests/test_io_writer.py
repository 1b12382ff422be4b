"""The log writer: ROS1/ROS2 message building, atomic outputs, the background writer."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from trailmap.errors import InputError
from trailmap.io.writer import (
    BackgroundWriter,
    LogWriter,
    build_message,
    format_from_path,
    header,
    typestore_for,
)

INFO = {
    "header": header(1_500_000_000, "cam"),
    "height": 2,
    "width": 3,
    "distortion_model": "plumb_bob",
    "d": np.zeros(5),
    "k": np.arange(9.0),
    "r": np.eye(3).ravel(),
    "p": np.arange(12.0),
}


def test_ros1_names_and_defaults():
    msg = build_message(typestore_for(1), "sensor_msgs/msg/CameraInfo", INFO)
    np.testing.assert_array_equal(msg.K, np.arange(9.0))
    assert msg.header.seq == 0 and msg.header.stamp.sec == 1 and msg.header.stamp.nanosec == 5e8
    msg2 = build_message(typestore_for(2), "sensor_msgs/msg/CameraInfo", INFO)
    np.testing.assert_array_equal(msg2.p, np.arange(12.0))
    assert msg2.roi.width == 0  # nested default


def test_unknown_type_and_format():
    with pytest.raises(InputError, match="unknown"):
        build_message(typestore_for(2), "vendor_msgs/msg/Thing", {})
    with pytest.raises(InputError, match="unknown output format"):
        format_from_path(__import__("pathlib").Path("x.txt"))


@pytest.mark.parametrize("name", ["a.mcap", "a.bag", "a"])
def test_round_trip_and_replace(tmp_path, name):
    path = tmp_path / name
    for value in (1.0, 2.0):  # the second write replaces the first atomically
        with LogWriter(path) as w:
            w.write("/info", "sensor_msgs/msg/CameraInfo", 7, {**INFO, "k": np.full(9, value)})
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        (conn,) = reader.connections
        msgs = [reader.deserialize(raw, conn.msgtype) for _, _, raw in reader.messages()]
    k = msgs[0].K if hasattr(msgs[0], "K") else msgs[0].k
    assert len(msgs) == 1 and k[0] == 2.0
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]
    if name.endswith(".mcap"):
        with open(path, "rb") as f:
            decoded = [
                m
                for *_, m in make_reader(
                    f, decoder_factories=[DecoderFactory()]
                ).iter_decoded_messages()
            ]
        assert decoded[0].k[0] == 2.0


def test_abort_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError), LogWriter(tmp_path / "x.mcap") as w:
        w.write("/info", "sensor_msgs/msg/CameraInfo", 7, INFO)
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_background_writer_propagates_errors(tmp_path):
    bg = BackgroundWriter([LogWriter(tmp_path / "x.mcap")])
    bg.write("/info", "sensor_msgs/msg/CameraInfo", 7, INFO)
    bg.write("/info", "sensor_msgs/msg/Image", 8, {})  # wrong type on a registered topic
    with pytest.raises(ValueError, match="registered as"):
        bg.close()
    bg.abort()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name", ["t.mcap", "t.bag", "t"])
def test_tf_static_is_latched_and_the_robot_hangs_off_map_odom_base(tmp_path, name):
    """/tf_static is offered transient-local (rosbag2 metadata, MCAP channel metadata) or
    latched (ROS1); robot_tf_msg keeps map -> odom -> base_link one chain (REP-105)."""
    import yaml

    from trailmap.geometry import transform_from_rpy
    from trailmap.io import open_log, roles_for
    from trailmap.io.poses import load_trajectory
    from trailmap.io.writer import robot_tf_msg, static_tf_msg

    t_map_odom = transform_from_rpy((5.0, -2.0, 0.0), 0.0, 0.0, 0.3)
    poses = [transform_from_rpy((0.5 * k, 0.1 * k, 0.0), 0.0, 0.0, 0.05 * k) for k in range(6)]
    path = tmp_path / name
    t0 = 1_700_000_000_000_000_000
    with LogWriter(path) as w:
        w.write("/tf_static", "tf2_msgs/msg/TFMessage", t0, static_tf_msg(t0, transform=t_map_odom))
        for k, t_map_base in enumerate(poses):
            stamp = t0 + k * 100_000_000
            w.write(
                "/tf", "tf2_msgs/msg/TFMessage", stamp, robot_tf_msg(stamp, t_map_base, t_map_odom)
            )
    if name == "t":
        meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        qos = {
            t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
            for t in meta["topics_with_message_count"]
        }
        assert qos["/tf"] in ([], "")
        assert qos["/tf_static"][0]["durability"] in ("transient_local", 1)
        assert qos["/tf_static"][0]["reliability"] in ("reliable", 1)
    elif name == "t.bag":
        from rosbags.rosbag1 import Reader

        with Reader(path) as r:
            latch = {c.topic: c.ext.latching for c in r.connections}
        assert latch == {"/tf_static": 1, "/tf": 0}
    else:
        with open(path, "rb") as f:
            chans = {c.topic: c.metadata for c in make_reader(f).get_summary().channels.values()}
        assert "durability: 1" in chans["/tf_static"]["offered_qos_profiles"]
    with open_log(path) as reader:
        roles = roles_for(reader, pose_source="tf:map:base_link")
        traj, _ = load_trajectory(reader, roles)
        np.testing.assert_allclose(traj.transforms_at(traj.stamps_ns), np.array(poses), atol=1e-9)
        traj, rep = load_trajectory(reader)  # detected: the odom -> base_link edge
        assert rep.source is not None and rep.source.spec == "tf:odom:base_link"
        want = np.linalg.inv(t_map_odom) @ np.array(poses)
        np.testing.assert_allclose(traj.transforms_at(traj.stamps_ns), want, atol=1e-9)
