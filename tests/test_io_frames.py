"""Trajectory loading and repair, RGB-D pairing, LiDAR scans and TF extrinsics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.test_io_fixtures import (
    LABELS,
    LIDAR,
    ODOM,
    T0,
    Item,
    Msgs,
    build,
    depth_m,
    label_pixels,
    pose_at,
    rgb_pixels,
    scenario,
    store,
    write_mcap,
    write_ros1_bag,
)
from trailmap.errors import InputError
from trailmap.io import (
    EncodedRGBDFrame,
    EncodedScan,
    RGBDReport,
    ScanReport,
    iter_lidar_scans,
    iter_rgbd_frames,
    iter_sensor_frames,
    load_tf,
    load_trajectory,
    open_log,
    resolve_extrinsic,
    roles_for,
)
from trailmap.io.tf import TfBuffer, sensor_frame
from trailmap.types import CameraIntrinsics


@pytest.fixture(scope="module", params=["ros1_bag", "mcap_ros2", "ros2_mcap"])
def log(request, tmp_path_factory) -> Path:
    return build(request.param, tmp_path_factory.mktemp(request.param))


def test_trajectory_from_odometry_sorted_and_interpolated(log) -> None:
    with open_log(log) as r:
        traj, rep = load_trajectory(r)
    assert rep.topic == ODOM and rep.messages == 24 and rep.kept == 24
    assert rep.out_of_order == 1  # one pair logged out of stamp order, sorted back
    assert np.all(np.diff(traj.stamps_ns) > 0)
    assert (traj.frame_id, traj.child_frame_id) == ("odom", "odom_mapping")
    stamp = T0 + 123_000_000
    pos, quat = traj.interpolate([stamp])
    want_pos, want_q = pose_at(stamp)
    np.testing.assert_allclose(pos[0], want_pos, atol=1e-9)
    np.testing.assert_allclose(abs(np.dot(quat[0], want_q)), 1.0, atol=1e-9)


def _odom_log(tmp_path: Path, stamps: list[int], bad: set[int] = frozenset()) -> Path:
    ts = store(True)
    m = Msgs(ts, True)
    items = []
    for i, s in enumerate(stamps):
        pos, quat = pose_at(s)
        if i in bad:
            pos = np.array([np.nan, 0, 0])
        items.append(
            Item(
                ODOM,
                "nav_msgs/msg/Odometry",
                T0 + i * 1000,
                m.odometry(s, "odom", "base_link", pos, quat),
            )
        )
    return write_ros1_bag(tmp_path / "odom.bag", ts, items)


def test_nan_duplicate_and_out_of_order_poses_are_repaired(tmp_path: Path) -> None:
    ms = 1_000_000
    stamps = [
        T0,
        T0 + 50 * ms,
        T0 + 150 * ms,
        T0 + 100 * ms,
        T0 + 150 * ms,
        T0 + 200 * ms,
        T0 + 250 * ms,
    ]
    with open_log(_odom_log(tmp_path, stamps, bad={5})) as r:
        traj, rep = load_trajectory(r)
    assert rep.nan_dropped == 1 and rep.duplicates_dropped == 1 and rep.out_of_order == 1
    assert len(traj) == rep.kept == 5
    assert list(traj.stamps_ns - T0) == [0, 50 * ms, 100 * ms, 150 * ms, 250 * ms]
    lines = rep.lines()
    assert any("NaN" in x for x in lines) and any("duplicate" in x for x in lines)


def test_clock_reset_and_too_few_poses_are_rejected(tmp_path: Path) -> None:
    s = 1_000_000_000
    (tmp_path / "a").mkdir()
    with open_log(_odom_log(tmp_path / "a", [T0, T0 + s, T0 + 2 * s, T0 - 5 * s])) as r:
        with pytest.raises(InputError, match=r"jumps back 7\.0 s at message 4"):
            load_trajectory(r)
    (tmp_path / "b").mkdir()
    with open_log(_odom_log(tmp_path / "b", [T0, T0 + s], bad={1})) as r:
        with pytest.raises(InputError, match="1 valid pose"):
            load_trajectory(r)


def test_rgbd_frames_paired_with_labels_and_intrinsics(log) -> None:
    with open_log(log) as r:
        roles = roles_for(r)
        traj, _ = load_trajectory(r, roles)
        rep = RGBDReport()
        frames = list(iter_rgbd_frames(r, roles, trajectory=traj, report=rep))
    assert rep.frames == len(frames) == 5 and rep.labels_matched == 5
    assert rep.dropped == 0 and rep.unpaired_depth == 0
    for k, f in enumerate(frames):
        assert f.stamp_ns == T0 + k * 200_000_000 + 10_000_000  # RGB header stamp
        np.testing.assert_array_equal(f.rgb, rgb_pixels(k))
        d = depth_m(k)
        ok = np.isfinite(d)
        np.testing.assert_array_equal(f.depth[ok], d[ok])
        assert np.isnan(f.depth[~ok]).all()
        np.testing.assert_array_equal(f.labels, label_pixels(k))
        assert f.intrinsics.fx == 20.0 and f.rgb_intrinsics.width == 32


def test_rgbd_tolerance_pose_coverage_and_fallback_intrinsics(tmp_path: Path) -> None:
    ts, items = scenario(False)
    # drop camera_info topics, shift the depth of frame 3 by 50 ms (beyond the tolerance)
    keep = []
    for it in items:
        if it.msgtype == "sensor_msgs/msg/CameraInfo":
            continue
        if it.topic.endswith("depth_registered") and it.msg.header.stamp.nanosec // 10**8 == 6:
            it.msg.header.stamp.nanosec += 50_000_000
        keep.append(it)
    path = write_mcap(tmp_path / "x.mcap", ts, keep)
    k = CameraIntrinsics(32, 18, np.array([[20.0, 0, 16], [0, 20.0, 9], [0, 0, 1]]))
    with open_log(path) as r:
        roles = roles_for(r)
        with pytest.raises(InputError, match="no camera_info topic"):
            iter_rgbd_frames(r, roles)
        traj, _ = load_trajectory(r, roles)
        short = type(traj)(traj.stamps_ns[:10], traj.positions[:10], traj.quaternions[:10])
        rep = RGBDReport()
        frames = list(iter_rgbd_frames(r, roles, trajectory=short, intrinsics=k, report=rep))
    # frame 3 unpaired; frames 2 and 4 (past 0.35 s) outside the shortened pose coverage
    assert rep.unpaired_rgb == 1 and rep.unpaired_depth == 1
    assert rep.outside_pose == 2 and len(frames) == rep.frames == 2
    assert frames[0].intrinsics is k
    assert any("outside pose coverage" in line for line in rep.lines())


def test_lidar_scans_in_stamp_order_with_coverage(tmp_path: Path) -> None:
    ts, items = scenario(False)
    # swap the log times of scans 2 and 3: stamps arrive out of order
    lidar = [i for i, it in enumerate(items) if it.topic == LIDAR]
    a, b = lidar[2], lidar[3]
    items[a], items[b] = (
        Item(items[b].topic, items[b].msgtype, items[a].log_time, items[b].msg),
        Item(items[a].topic, items[a].msgtype, items[b].log_time, items[a].msg),
    )
    path = write_mcap(tmp_path / "s.mcap", ts, items)
    with open_log(path) as r:
        roles = roles_for(r)
        traj, _ = load_trajectory(r, roles)
        rep = ScanReport()
        scans = list(iter_lidar_scans(r, roles, trajectory=traj, report=rep))
    stamps = [s.stamp_ns for s in scans]
    assert stamps == sorted(stamps) and len(scans) == rep.scans == 10 == rep.messages
    assert scans[0].frame_id == "velodyne" and scans[0].ring is not None
    assert rep.without_time == 0 and rep.outside_pose == 0


def test_scan_without_header_stamp_gets_point_times_relative_to_log_time(tmp_path: Path) -> None:
    """Header stamp 0, absolute per-point times (float64 s): the log time is the scan stamp and
    the point times come out relative to it, not absolute."""
    ts = store(False)
    m = Msgs(ts, False)
    n = 64
    offsets = np.linspace(-0.1, 0.0, n)  # a 0.1 s turn ending at the log time
    items = []
    for k in range(3):
        log_time = T0 + k * 100_000_000
        a = np.zeros(n, {"names": list("xyzt"), "formats": ["<f4"] * 3 + ["<f8"]})
        a["x"] = 1.0 + k
        a["t"] = log_time * 1e-9 + offsets
        fields = [m.field("x", 0, 7), m.field("y", 4, 7), m.field("z", 8, 7), m.field("t", 12, 8)]
        cloud = m.cloud(0, "velodyne", a.tobytes(), fields, width=n, point_step=20)
        items.append(Item(LIDAR, "sensor_msgs/msg/PointCloud2", log_time, cloud))
    path = write_mcap(tmp_path / "nostamp.mcap", ts, items)
    with open_log(path) as r:
        rep = ScanReport()
        scans = list(iter_lidar_scans(r, roles_for(r), report=rep))
    assert rep.stamps_from_log_time == len(scans) == 3
    for k, scan in enumerate(scans):
        assert scan.stamp_ns == T0 + k * 100_000_000
        assert scan.time is not None and np.abs(scan.time).max() < 0.2
        np.testing.assert_allclose(scan.time, offsets, atol=1e-5)


def test_labels_topic_without_match_is_counted(tmp_path: Path) -> None:
    ts, items = scenario(False)
    items = [
        it for it in items if not (it.topic == LABELS and it.msg.header.stamp.nanosec // 10**8 == 4)
    ]
    path = write_mcap(tmp_path / "l.mcap", ts, items)
    with open_log(path) as r:
        rep = RGBDReport()
        frames = list(iter_rgbd_frames(r, roles_for(r), report=rep))
    assert len(frames) == 5 and rep.labels_missing == 1 and frames[2].labels is None


def test_tf_static_chain_and_profile_fallback(log) -> None:
    with open_log(log) as r:
        roles = roles_for(r)
        tf = load_tf(r, roles)
    lidar = resolve_extrinsic(tf, "base_link", "velodyne")
    assert lidar.source == "tf"
    np.testing.assert_allclose(lidar.transform[:3, 3], [0.1, 0.0, 0.5])
    cam_frame = (
        "zed2i_left_camera_optical_frame" if "bag" in log.name else "zed_left_camera_optical_frame"
    )
    cam = resolve_extrinsic(tf, "base_link", cam_frame)
    np.testing.assert_allclose(cam.transform[:3, 3], [0.3, 0.06, 0.3], atol=1e-12)
    # optical z (forward) is base x
    np.testing.assert_allclose(cam.transform[:3, 2], [1, 0, 0], atol=1e-12)
    inverse = tf.lookup(cam_frame, "base_link")
    np.testing.assert_allclose(inverse @ cam.transform, np.eye(4), atol=1e-12)
    # odom -> base_link moves on /tf: not used as a fixed edge
    assert tf.lookup("odom", "base_link") is None
    fallback = {"ouster": {"xyz": [0, 0, 1.0], "rpy": [0, 0, np.pi / 2]}}
    prof = resolve_extrinsic(tf, "base_link", "ouster", fallback)
    assert prof.source == "profile"
    np.testing.assert_allclose(prof.transform[:3, 0], [0, 1, 0], atol=1e-12)
    by_role = resolve_extrinsic(None, "base_link", "x", {"lidar": np.eye(4)}, role="lidar")
    assert by_role.source == "profile"
    with pytest.raises(InputError, match="no transform base_link -> radar"):
        resolve_extrinsic(tf, "base_link", "radar", fallback)


def test_tf_buffer_constant_dynamic_edges_count_as_fixed() -> None:
    buf = TfBuffer()
    t = np.eye(4)
    t[0, 3] = 1.0
    buf.add("base_link", "velodyne", t, static=False)
    buf.add("base_link", "velodyne", t, static=False)
    assert buf.lookup("base_link", "velodyne") is not None
    moved = t.copy()
    moved[0, 3] = 2.0
    buf.add("base_link", "velodyne", moved, static=False)
    assert buf.lookup("base_link", "velodyne") is None
    buf.add("base_link", "velodyne", moved, static=True)
    np.testing.assert_allclose(buf.lookup("velodyne", "base_link")[0, 3], -2.0)


def test_sensor_frames_in_one_pass_match_separate_passes(log, monkeypatch) -> None:
    with open_log(log) as r:
        roles = roles_for(r)
        rgbd, scans = RGBDReport(), ScanReport()
        passes = []
        messages = r.messages

        def counted(topics=None):
            passes.append(topics)
            return messages(topics)

        monkeypatch.setattr(r, "messages", counted)
        items = list(iter_sensor_frames(r, roles, rgbd_report=rgbd, scan_report=scans))
        assert len(passes) == 1  # one pass over the log for both kinds
        monkeypatch.undo()
        separate = list(iter_lidar_scans(r, roles)) + list(iter_rgbd_frames(r, roles))
    kinds = [type(i).__name__ for i in items]
    assert kinds.count("LidarScan") == scans.scans == 10
    assert kinds.count("RGBDFrame") == rgbd.frames == 5
    for kind in ("LidarScan", "RGBDFrame"):
        stamps = [i.stamp_ns for i in items if type(i).__name__ == kind]
        assert stamps == sorted(stamps)
    got = sorted((type(i).__name__, i.stamp_ns) for i in items)
    assert got == sorted((type(i).__name__, i.stamp_ns) for i in separate)


def test_encoded_frames_decode_where_used_to_the_same_frames_and_counts(tmp_path: Path) -> None:
    """``decode=False``: the reading pairs and orders without decoding (nothing counted as
    decoded yet); decoding the items afterwards, corrupt ones included, gives the frames and
    the report of the decoding read."""
    ts, items = scenario(False)
    rgb_topic = next(it.topic for it in items if it.topic.endswith("image_rect_color"))
    rgb = [it for it in items if it.topic == rgb_topic]
    rgb[2].msg.data = rgb[2].msg.data[:10]  # a truncated image: corrupt when decoded
    lidar = [it for it in items if it.topic == LIDAR]
    lidar[4].msg.data = lidar[4].msg.data[:100]  # a truncated cloud
    path = write_mcap(tmp_path / "c.mcap", ts, items)
    with open_log(path) as r:
        roles = roles_for(r)
        traj, _ = load_trajectory(r, roles)
        reports = {True: (RGBDReport(), ScanReport()), False: (RGBDReport(), ScanReport())}
        out = {}
        for decode in (True, False):
            rgbd, scans = reports[decode]
            out[decode] = list(iter_sensor_frames(r, roles, trajectory=traj, rgbd_report=rgbd,
                                                  scan_report=scans, decode=decode))
    encoded = out[False]
    assert {type(i) for i in encoded} == {EncodedRGBDFrame, EncodedScan}
    rgbd, scans = reports[False]
    assert rgbd.frames == scans.scans == rgbd.corrupt == scans.corrupt == 0  # none decoded yet
    decoded = [f for f in (i.decode() for i in encoded) if f is not None]
    assert len(decoded) == len(out[True]) == len(encoded) - 2
    assert reports[False] == reports[True]
    assert rgbd.corrupt == 1 and scans.corrupt == 1 and rgbd.frames == 4 and scans.scans == 9
    for a, b in zip(decoded, out[True], strict=True):
        assert type(a) is type(b) and a.stamp_ns == b.stamp_ns
        for name in ("rgb", "depth", "labels", "points", "ring", "time"):
            if hasattr(a, name):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_sensor_frame_of_first_message_or_default(tmp_path: Path) -> None:
    ts = store(True)
    m = Msgs(ts, True)
    fields = [m.field("x", 0, 7), m.field("y", 4, 7), m.field("z", 8, 7)]

    def cloud(frame: str) -> object:
        return m.cloud(T0, frame, np.zeros(12, np.uint8).tobytes(), fields, width=1, point_step=12)

    pc = "sensor_msgs/msg/PointCloud2"
    items = [
        Item(LIDAR, pc, T0, cloud("/velodyne")),
        Item("/blank", pc, T0 + 1, cloud("")),
        Item(LIDAR, pc, T0 + 2, cloud("/later")),
    ]
    path = write_ros1_bag(tmp_path / "frames.bag", ts, items)
    from rosbags.rosbag1 import Writer

    empty = tmp_path / "empty.bag"
    with Writer(empty) as w:
        w.add_connection("/none", pc, typestore=ts)
    with open_log(path) as r:
        assert sensor_frame(r, LIDAR, "x") == "velodyne"  # first message, slash stripped
        assert sensor_frame(r, "/blank", "fallback") == "fallback"
    with open_log(empty) as r:
        assert sensor_frame(r, "/none", "velodyne") == "velodyne"


@pytest.mark.parametrize("kind", ["ros1_jpeg_compressed_depth", "ros2_rgb8_16uc1"])
def test_compressed_and_openni_streams_end_to_end(tmp_path: Path, kind: str) -> None:
    import cv2

    from tests.test_io_fixtures import compressed_depth_payload, write_ros2_bag

    ros1 = kind.startswith("ros1")
    ts = store(ros1)
    m = Msgs(ts, ros1)
    ns = "/zed2i/zed_node" if ros1 else "/zed/zed_node"
    items = []
    for k in range(4):
        s = T0 + k * 66_666_667
        frame = "cam"
        d = depth_m(k)
        if ros1:
            png = cv2.imencode(".png", rgb_pixels(k)[:, :, ::-1])[1].tobytes()
            items.append(
                Item(
                    f"{ns}/rgb/image_rect_color/compressed",
                    "sensor_msgs/msg/CompressedImage",
                    s,
                    m.compressed(s, frame, png, "bgra8; png compressed bgr8"),
                )
            )
            items.append(
                Item(
                    f"{ns}/depth/depth_registered/compressedDepth",
                    "sensor_msgs/msg/CompressedImage",
                    s,
                    m.compressed(
                        s, frame, compressed_depth_payload(d, "32FC1"), "32FC1; compressedDepth"
                    ),
                )
            )
        else:
            items.append(
                Item(
                    f"{ns}/rgb/image_rect_color",
                    "sensor_msgs/msg/Image",
                    s,
                    m.image(s, frame, rgb_pixels(k), "rgb8", pad=4),
                )
            )
            mm = np.where(np.isfinite(d), np.nan_to_num(d, posinf=0) * 1000, 0)
            items.append(
                Item(
                    f"{ns}/depth/depth_registered",
                    "sensor_msgs/msg/Image",
                    s,
                    m.image(s, frame, mm.astype(np.uint16), "16UC1"),
                )
            )
        items.append(
            Item(
                f"{ns}/rgb/camera_info",
                "sensor_msgs/msg/CameraInfo",
                s,
                m.camera_info(s, frame, 32, 18, 20.0),
            )
        )
    if ros1:
        path = write_ros1_bag(tmp_path / "c.bag", ts, items)
    else:
        path = write_ros2_bag(tmp_path / "c", ts, items)
    with open_log(path) as r:
        roles = roles_for(r)
        assert roles.get("depth_info") == f"{ns}/rgb/camera_info"
        frames = list(iter_rgbd_frames(r, roles))
    assert len(frames) == 4
    for k, f in enumerate(frames):
        np.testing.assert_array_equal(f.rgb, rgb_pixels(k))
        d = depth_m(k)
        ok = np.isfinite(d)
        np.testing.assert_allclose(f.depth[ok], d[ok], atol=0.03)
        assert np.isnan(f.depth[~ok]).all() and f.depth.dtype == np.float32
