"""Topic role detection from types and names, overrides, and the errors' ready-to-paste flags."""

from __future__ import annotations

import pytest

from trailmap.errors import InputError
from trailmap.io.reader import TopicInfo
from trailmap.io.roles import (
    CAMERA_INFO,
    COMPRESSED_IMAGE,
    IMAGE,
    ODOMETRY,
    POINTCLOUD2,
    ROLE_FLAGS,
    detect_roles,
)

TF = "tf2_msgs/msg/TFMessage"


def topics(**by_type: list[str]) -> dict[str, TopicInfo]:
    types = {
        "pc2": POINTCLOUD2,
        "img": IMAGE,
        "cimg": COMPRESSED_IMAGE,
        "info": CAMERA_INFO,
        "odom": ODOMETRY,
        "tf": TF,
    }
    out = {}
    for key, names in by_type.items():
        for n in names:
            out[n] = TopicInfo(n, types[key], 10)
    return out


ZED_ROS1 = topics(
    pc2=[
        "/velodyne_points",
        "/zed2i/zed_node/point_cloud/cloud_registered",
        "/lio_sam/mapping/cloud_registered",
        "/lio_sam/deskew/cloud_deskewed",
    ],
    img=[
        "/zed2i/zed_node/rgb/image_rect_color",
        "/zed2i/zed_node/rgb_raw/image_raw_color",
        "/zed2i/zed_node/left/image_rect_color",
        "/zed2i/zed_node/right/image_rect_color",
        "/zed2i/zed_node/depth/depth_registered",
        "/zed2i/zed_node/confidence/confidence_map",
        "/zed2i/zed_node/stereo/image_rect_color",
    ],
    cimg=[
        "/zed2i/zed_node/rgb/image_rect_color/compressed",
        "/zed2i/zed_node/depth/depth_registered/compressedDepth",
        "/zed2i/zed_node/depth/depth_registered/compressed",
    ],
    info=[
        "/zed2i/zed_node/rgb/camera_info",
        "/zed2i/zed_node/depth/camera_info",
        "/zed2i/zed_node/left/camera_info",
        "/zed2i/zed_node/right/camera_info",
    ],
    odom=[
        "/lio_sam/mapping/odometry",
        "/lio_sam/mapping/odometry_incremental",
        "/odometry/imu",
        "/odometry/imu_incremental",
        "/zed2i/zed_node/odom",
    ],
    tf=["/tf", "/tf_static"],
)


def test_zed_ros1_velodyne_lio_sam() -> None:
    r = detect_roles(ZED_ROS1, log_name="run.bag")
    assert r.topics == {
        "lidar": "/velodyne_points",
        "rgb": "/zed2i/zed_node/rgb/image_rect_color",
        "depth": "/zed2i/zed_node/depth/depth_registered",
        "camera_info": "/zed2i/zed_node/rgb/camera_info",
        "depth_info": "/zed2i/zed_node/depth/camera_info",
        "odometry": "/lio_sam/mapping/odometry",
        "tf": "/tf",
        "tf_static": "/tf_static",
    }
    assert r.get("labels") is None and r.ambiguous() == []
    assert r.roles_of("/tf") == ["tf"]


def test_zed_ros2_v51_naming_and_labels() -> None:
    t = topics(
        img=[
            "/zed/zed_node/rgb/color/rect/image",
            "/zed/zed_node/left/color/rect/image",
            "/zed/zed_node/rgb/color/raw/image",
            "/zed/zed_node/depth/depth_registered",
            "/sim/semantic/ground_truth",
        ],
        info=[
            "/zed/zed_node/rgb/color/rect/camera_info",
            "/zed/zed_node/depth/camera_info",
            "/zed/zed_node/left/color/rect/camera_info",
        ],
        pc2=["/hdl32/points"],
        odom=["/lio_sam/mapping/odometry"],
    )
    r = detect_roles(t)
    assert r.get("rgb") == "/zed/zed_node/rgb/color/rect/image"
    assert r.get("camera_info") == "/zed/zed_node/rgb/color/rect/camera_info"
    assert r.get("depth_info") == "/zed/zed_node/depth/camera_info"
    assert r.get("labels") == "/sim/semantic/ground_truth"
    assert r.get("lidar") == "/hdl32/points"


def test_compressed_only_streams() -> None:
    t = topics(
        cimg=[
            "/zed2i/zed_node/rgb/image_rect_color/compressed",
            "/zed2i/zed_node/depth/depth_registered/compressedDepth",
            "/zed2i/zed_node/depth/depth_registered/compressed",
        ],
        info=["/zed2i/zed_node/rgb/camera_info"],
    )
    r = detect_roles(t)
    assert r.get("rgb") == "/zed2i/zed_node/rgb/image_rect_color/compressed"
    assert r.get("depth") == "/zed2i/zed_node/depth/depth_registered/compressedDepth"
    assert r.get("camera_info") == "/zed2i/zed_node/rgb/camera_info"
    assert r.get("depth_info") == "/zed2i/zed_node/rgb/camera_info"  # registered depth


def test_ambiguous_role_lists_flags_and_override_resolves() -> None:
    t = topics(
        img=["/front/image", "/rear/image", "/front/depth", "/rear/depth"],
        info=["/front/camera_info", "/rear/camera_info"],
    )
    r = detect_roles(t, log_name="run.bag")
    assert r.get("rgb") is None and "rgb" in r.ambiguous()
    with pytest.raises(InputError) as err:
        r.require("rgb")
    assert str(err.value) == (
        "no unique rgb topic in run.bag: pass one of --rgb-topic /front/image "
        "--rgb-topic /rear/image"
    )
    r2 = detect_roles(
        t, {"rgb": "/rear/image", "depth": "/rear/depth", "lidar": None}, log_name="run.bag"
    )
    assert r2.get("rgb") == "/rear/image" and r2.get("camera_info") == "/rear/camera_info"
    assert r2.get("depth_info") == "/rear/camera_info"
    assert r2.overridden == {"rgb", "depth"}


def test_odometry_preference_and_ambiguity() -> None:
    husky = topics(odom=["/odometry/filtered", "/husky_velocity_controller/odom"])
    assert detect_roles(husky).get("odometry") == "/odometry/filtered"  # EKF over wheels
    two = topics(odom=["/robot_a/odom", "/robot_b/odom"])
    r = detect_roles(two, log_name="husky.bag")
    with pytest.raises(
        InputError,
        match="--odometry-topic /robot_a/odom --odometry-topic /robot_b/odom",
    ):
        r.require("odometry")
    lio = topics(odom=["/odometry/filtered", "/lio_sam/mapping/odometry_incremental"])
    assert detect_roles(lio).get("odometry") == "/lio_sam/mapping/odometry_incremental"


def test_missing_role_and_bad_overrides() -> None:
    t = topics(img=["/cam/image"], info=["/cam/camera_info"])
    r = detect_roles(t, log_name="run.mcap")
    with pytest.raises(InputError) as err:
        r.require("lidar")
    assert str(err.value) == (
        "no lidar topic: run.mcap has no PointCloud2 or VelodyneScan topic for --lidar-topic "
        "(it has "
        "CameraInfo /cam/camera_info, Image /cam/image)"
    )
    with pytest.raises(
        InputError, match=r"no such topic in run\.mcap; rgb candidates there: /cam/image"
    ):
        detect_roles(t, {"rgb": "/cam/imag"}, log_name="run.mcap")
    with pytest.raises(InputError, match="it is a sensor_msgs/msg/CameraInfo"):
        detect_roles(t, {"rgb": "/cam/camera_info"}, log_name="run.mcap")
    with pytest.raises(InputError, match="unknown topic role 'camera'"):
        detect_roles(t, {"camera": "/cam/image"})
    assert ROLE_FLAGS["camera_info"] == "--camera-info-topic"


def test_topics_without_messages_or_undecodable_are_not_candidates() -> None:
    t = {
        "/velodyne_points": TopicInfo("/velodyne_points", POINTCLOUD2, 0),
        "/ouster/points": TopicInfo("/ouster/points", POINTCLOUD2, 5, decodable=False),
        "/lidar/points": TopicInfo("/lidar/points", POINTCLOUD2, 5),
    }
    assert detect_roles(t).get("lidar") == "/lidar/points"


def test_missing_role_says_what_the_log_has() -> None:
    t = {
        "/scan": TopicInfo("/scan", "sensor_msgs/msg/LaserScan", 40),
        "/cam/image": TopicInfo("/cam/image", IMAGE, 5),
    }
    with pytest.raises(InputError) as err:
        detect_roles(t, log_name="husky.bag").require("lidar")
    assert str(err.value) == (
        "no lidar topic: husky.bag has LaserScan /scan (2-D, not usable) and no usable "
        "PointCloud2 or VelodyneScan topic for --lidar-topic"
    )
    t["/velodyne_packets"] = TopicInfo(
        "/velodyne_packets",
        "velodyne_msgs/msg/VelodyneScan",
        9,
        decodable=False,
        reason="no schema",
    )
    with pytest.raises(InputError, match=r"VelodyneScan /velodyne_packets \(undecodable: no sch"):
        detect_roles(t, log_name="husky.bag").require("lidar")


def test_labels_topic_is_not_offered_as_rgb() -> None:
    """--labels-topic on a compressed image: the hint for rgb must not be a label topic."""
    t = {
        "/cam/image/compressed": TopicInfo("/cam/image/compressed", COMPRESSED_IMAGE, 5),
        "/cam/labels": TopicInfo("/cam/labels", IMAGE, 5),
        "/cam/depth": TopicInfo("/cam/depth", IMAGE, 5),
    }
    r = detect_roles(t, {"labels": "/cam/image/compressed"}, log_name="x.mcap")
    assert r.get("labels") == "/cam/image/compressed" and r.get("rgb") is None
    with pytest.raises(InputError) as err:
        r.require("rgb")
    assert str(err.value) == (
        "no rgb topic in x.mcap: its CompressedImage or Image topics are used by other roles or "
        "look like other data (/cam/depth /cam/image/compressed /cam/labels): pass --rgb-topic "
        "TOPIC if one of them is rgb"
    )
    assert "--rgb-topic /cam/labels" not in str(err.value)
