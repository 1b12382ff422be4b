"""``trailmap info`` backend: topic table, roles, pose coverage and downstream warnings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from tests.test_io_fixtures import (
    ODOM,
    T0,
    Item,
    Msgs,
    build,
    pose_at,
    rgb_pixels,
    store,
    write_mcap,
    write_ros1_bag,
)
from trailmap.io import describe, info_renderables, inspect_log, open_log, print_info


def test_info_on_a_complete_log(tmp_path: Path) -> None:
    path = build("mcap_ros2", tmp_path)
    console = Console(record=True, width=220)
    info = print_info(path, console)
    text = console.export_text()
    rows = {r.name: r for r in info.topics}
    lidar = rows["/velodyne_points"]
    assert lidar.roles == ["lidar"] and lidar.count == 10
    assert lidar.rate_hz == pytest.approx(10.0, rel=1e-6)  # from the topic's own span
    assert "fields x y z intensity ring time" in lidar.details
    assert rows["/zed/zed_node/rgb/image_rect_color"].details == "bgra8 32x18"
    assert rows["/zed/zed_node/depth/depth_registered"].details == "32FC1 32x18"
    assert rows[ODOM].details == "odom -> odom_mapping"
    assert info.pose is not None and info.pose.poses == 24 and info.pose.coverage == 1.0
    assert info.warnings == ["1 odometry messages out of stamp order (sorted)"]
    for word in (
        "/velodyne_points",
        "lidar",
        "sensor_msgs/PointCloud2",
        "pose coverage: 24 poses",
        "bgra8 32x18",
    ):
        assert word in text
    # overrides reach the role column
    info2 = inspect_log(path, {"odometry": "/odometry/imu"})
    assert {r.name: r.roles for r in info2.topics}["/odometry/imu"] == ["odometry"]


def test_info_warns_about_what_matters_downstream(tmp_path: Path) -> None:
    ts = store(False)
    m = Msgs(ts, False)
    items = []
    xyz = np.arange(30, dtype="<f4").tobytes()
    fields = [m.field("x", 0, 7), m.field("y", 4, 7), m.field("z", 8, 7)]
    small_depth = np.full((9, 16), 1500, np.uint16)
    bgra = np.dstack([rgb_pixels(0), np.full((18, 32), 255, np.uint8)])
    for k in range(4):
        s = T0 + k * 100_000_000
        items.append(
            Item(
                "/points",
                "sensor_msgs/msg/PointCloud2",
                s,
                m.cloud(s, "lidar_link", xyz, fields, width=10, point_step=12),
            )
        )
        items.append(
            Item("/cam/rgb/image", "sensor_msgs/msg/Image", s, m.image(s, "cam", bgra, "bgra8"))
        )
        items.append(
            Item(
                "/cam/depth/image",
                "sensor_msgs/msg/Image",
                s,
                m.image(s, "cam", small_depth, "16UC1"),
            )
        )
        pos, quat = pose_at(s)
        items.append(
            Item(ODOM, "nav_msgs/msg/Odometry", s, m.odometry(s, "odom", "odom_mapping", pos, quat))
        )
    items.append(Item("/zed/zed_node/obj_det/objects", "zed_msgs/msg/ObjectsStamped", T0, None))
    path = write_mcap(
        tmp_path / "w.mcap",
        ts,
        items,
        raw={"/zed/zed_node/obj_det/objects": b"\x00\x01\x00\x00\x00"},
        schema_override={
            "/zed/zed_node/obj_det/objects": ("zed_msgs/msg/ObjectsStamped", "ros2msg", b"")
        },
    )
    with open_log(path) as r:
        info = describe(r)
    warnings = "\n".join(info.warnings)
    assert "no ring/time field on /points: no deskew" in warnings
    assert "depth 16x9 and RGB 32x18 differ in size" in warnings
    assert "camera_info missing for /cam/rgb/image" in warnings
    assert "undecodable topics skipped: /zed/zed_node/obj_det/objects" in warnings
    rows = {r.name: r for r in info.topics}
    assert rows["/zed/zed_node/obj_det/objects"].details.startswith("undecodable")
    console = Console(record=True, width=220)
    for item in info_renderables(info):
        console.print(item)
    assert "undecodable (unknown type, no message definition)" in console.export_text()


def test_info_without_tf_or_odometry_and_on_empty_bag(tmp_path: Path) -> None:
    ts = store(True)
    m = Msgs(ts, True)
    fields = [m.field("x", 0, 7), m.field("y", 4, 7), m.field("z", 8, 7)]
    items = [
        Item(
            "/velodyne_points",
            "sensor_msgs/msg/PointCloud2",
            T0 + k,
            m.cloud(
                T0 + k, "velodyne", np.zeros(30, "<f4").tobytes(), fields, width=10, point_step=12
            ),
        )
        for k in range(3)
    ]
    path = write_ros1_bag(tmp_path / "bare.bag", ts, items)
    info = inspect_log(path, fallback_extrinsics={"velodyne": np.eye(4)})
    warnings = "\n".join(info.warnings)
    assert "no pose source in bare.bag (no Odometry, PoseStamped or PoseWithCov" in warnings
    assert "no TF topic)" in warnings
    assert (
        "no TF base_link -> velodyne in the log: robot profile extrinsics will be used" in warnings
    )
    assert info.pose is None
    from rosbags.rosbag1 import Writer

    empty = tmp_path / "empty.bag"
    with Writer(empty) as w:
        w.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=ts)
    info = inspect_log(empty)
    assert info.message_count == 0 and "empty.bag holds no messages" in info.warnings
    assert info.topics[0].count == 0


def _lines_of(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def test_info_piped_keeps_every_name_whole(tiny_recording) -> None:
    """Not a terminal (a pipe, a file): the table is as wide as its content, names stay whole."""
    import io

    from trailmap.io import render_info

    root, summary = tiny_recording
    for path in (root / "tiny.mcap", root / "tiny.bag", root / "tiny"):
        info = inspect_log(path)
        buf = io.StringIO()
        console = Console(file=buf)  # not a TTY: 80 columns by default
        assert not console.is_terminal and console.width == 80
        render_info(info, console)
        text = buf.getvalue()
        assert "…" not in text
        lines = _lines_of(text)
        for topic in summary.counts:
            row = next(line for line in lines if f" {topic} " in line)
            assert (
                info.topics[[r.name for r in info.topics].index(topic)].msgtype.replace(
                    "/msg/", "/"
                )
                in row
            )
        assert max(len(line) for line in lines) > 80
        assert console.width == 80  # left as it was


def test_info_on_a_narrow_terminal_folds_names(tmp_path: Path) -> None:
    import io

    path = build("ros1_bag", tmp_path)
    buf = io.StringIO()
    console = Console(file=buf, force_terminal=True, width=70, color_system=None)
    print_info(path, console)
    text = buf.getvalue()
    assert "…" not in text
    assert max(len(line) for line in text.splitlines()) <= 70
    # /zed2i/zed_node/depth/depth_registered folded onto two lines: both halves are there
    flat = "".join(line.split("│")[1].strip() for line in text.splitlines() if line.count("│") > 5)
    assert "/zed2i/zed_node/depth/depth_registered" in flat


def test_info_json_validates_against_its_schema(tmp_path: Path, tiny_recording) -> None:
    import json

    import jsonschema

    from tests.test_io_fixtures import pose_scenario
    from trailmap.io import info_json, info_schema

    schema = info_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    root, summary = tiny_recording
    doc = info_json(root / "tiny.mcap")
    validator.validate(json.loads(json.dumps(doc)))  # plain JSON types only
    assert {t["name"]: t["count"] for t in doc["topics"]} == dict(summary.counts)
    assert doc["roles"]["lidar"] == "/velodyne_points"
    rgb = next(t for t in doc["topics"] if t["name"] == doc["roles"]["rgb"])
    assert rgb["encoding"] == "bgra8" and rgb["size"] == [640, 360]
    assert doc["pose"]["source"]["kind"] == "odometry"
    assert [s["kind"] for s in doc["pose_sources"]] == ["odometry", "tf"]
    assert {(e["parent"], e["child"], e["static"]) for e in doc["tf"]} >= {
        ("odom", "base_link", False),
        ("base_link", "velodyne", True),
    }
    # a TF-only log, an empty one, and a broken document are told apart by the schema
    ts, items = pose_scenario(True, odometry=False, poses=False)
    doc = info_json(write_ros1_bag(tmp_path / "tf.bag", ts, items))
    validator.validate(doc)
    assert doc["pose"]["source"]["spec"] == "tf:odom:base_link"
    assert doc["pose"]["poses"] == 21
    doc["topics"][0]["type"] = None
    assert not validator.is_valid(doc)
    del doc["topics"][0]
    doc["pose"]["poses"] = 1
    assert not validator.is_valid(doc)


def test_info_takes_the_pose_source_given(tmp_path: Path) -> None:
    from tests.test_io_fixtures import pose_scenario
    from trailmap.io import info_json

    ts, items = pose_scenario(False)
    path = write_mcap(tmp_path / "p.mcap", ts, items)
    assert info_json(path)["pose"]["source"]["kind"] == "odometry"
    doc = info_json(path, pose_source="tf:map:base_link")
    assert doc["pose"]["source"]["spec"] == "tf:map:base_link"
    assert [s["spec"] for s in doc["pose_sources"]] == [
        "/odom",
        "tf:odom:base_link",
        "/slam_pose",
        "/amcl_pose",
    ]
