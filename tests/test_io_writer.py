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
