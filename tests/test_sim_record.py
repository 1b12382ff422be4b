"""Recordings: formats, message contents and rates, determinism, ground truth vs rendered data."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from trailmap.classes import NUM_CLASSES, TrailClass
from trailmap.cli import app
from trailmap.sim.config import SimConfig
from trailmap.sim.dataset_export import DatasetExporter
from trailmap.sim.record import Output, simulate
from trailmap.sim.schedule import START_NS

from .conftest import TINY_WORLD, standard_sample

EXPECTED_TYPES = {
    "/velodyne_points": "sensor_msgs/msg/PointCloud2",
    "/zed2i/zed_node/rgb/image_rect_color": "sensor_msgs/msg/Image",
    "/zed2i/zed_node/rgb/camera_info": "sensor_msgs/msg/CameraInfo",
    "/zed2i/zed_node/depth/depth_registered": "sensor_msgs/msg/Image",
    "/zed2i/zed_node/depth/camera_info": "sensor_msgs/msg/CameraInfo",
    "/zed2i/zed_node/semantic/labels": "sensor_msgs/msg/Image",
    "/lio_sam/mapping/odometry": "nav_msgs/msg/Odometry",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/tf_static": "tf2_msgs/msg/TFMessage",
}
STORE2 = get_typestore(Stores.ROS2_HUMBLE)


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def read_all(path: Path) -> dict[str, list]:
    """Every message of a log, decoded with rosbags' AnyReader, by topic."""
    out = defaultdict(list)
    with AnyReader([path], default_typestore=STORE2) as reader:
        for conn, _, raw in reader.messages():
            out[conn.topic].append(reader.deserialize(raw, conn.msgtype))
    return out


def cloud_array(msg) -> np.ndarray:
    names = [f.name for f in msg.fields]
    fmt = {7: "<f4", 4: "<u2"}
    dtype = np.dtype(
        {
            "names": names,
            "formats": [fmt[f.datatype] for f in msg.fields],
            "offsets": [f.offset for f in msg.fields],
            "itemsize": msg.point_step,
        }
    )
    return np.frombuffer(msg.data, dtype=dtype, count=msg.width * msg.height)


def test_tiny_recording_opens_in_every_reader(tiny_recording):
    root, summary = tiny_recording
    for path in (root / "tiny.mcap", root / "tiny.bag", root / "tiny"):
        msgs = read_all(path)
        assert {k: len(v) for k, v in msgs.items()} == dict(summary.counts), path
    # the mcap library alone decodes every message from the embedded schemas
    with open(root / "tiny.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        n = sum(1 for _ in reader.iter_decoded_messages())
        assert n == sum(summary.counts.values())
        chunks = reader.get_summary().chunk_indexes
        assert chunks and all(c.compression == "zstd" for c in chunks)


def test_ros1_and_ros2_outputs_hold_the_same_messages(tiny_recording):
    root, _ = tiny_recording
    a, b = read_all(root / "tiny.bag"), read_all(root / "tiny")
    for topic in EXPECTED_TYPES:
        assert len(a[topic]) == len(b[topic])
        for m1, m2 in zip(a[topic], b[topic], strict=True):
            if hasattr(m1, "header"):
                assert stamp_ns(m1) == stamp_ns(m2)
                assert m1.header.frame_id == m2.header.frame_id
            if hasattr(m1, "data"):
                np.testing.assert_array_equal(m1.data, m2.data)
            if topic.endswith("camera_info"):
                np.testing.assert_array_equal(m1.K, m2.k)
                np.testing.assert_array_equal(m1.P, m2.p)
            if topic == "/lio_sam/mapping/odometry":
                assert m1.pose.pose.position.x == m2.pose.pose.position.x


def test_same_seed_same_messages_other_seed_differs(tmp_path, tiny_world, robot):
    def raw(seed: int, name: str) -> dict[str, list[bytes]]:
        path = tmp_path / f"{name}.mcap"
        simulate(tiny_world, SimConfig(), robot, "tiny", seed, 0.5, [Output(path, "mcap")])
        out = defaultdict(list)
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages():
                out[channel.topic].append((message.log_time, message.data))
        return out

    first, again, other = raw(9, "a"), raw(9, "b"), raw(10, "c")
    assert first == again
    assert first["/velodyne_points"] != other["/velodyne_points"]


def test_standard_sample_types_fields_encodings_rates():
    path = standard_sample("trail_p1.mcap")
    stamps = defaultdict(list)
    with AnyReader([path], default_typestore=STORE2) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == EXPECTED_TYPES
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            topic = conn.topic
            if hasattr(msg, "header"):
                stamps[topic].append(stamp_ns(msg))
            if topic == "/velodyne_points":
                assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity", "ring", "time"]
                assert msg.header.frame_id == "velodyne" and msg.point_step == 22
                pts = cloud_array(msg)
                assert 45_000 < len(pts) <= 72_000
                assert pts["ring"].min() == 0 and pts["ring"].max() == 31
                assert 0.0 <= pts["time"].min() and pts["time"].max() < 0.1
                assert np.all(np.diff(pts["time"]) >= 0)
                r = np.sqrt(pts["x"] ** 2 + pts["y"] ** 2 + pts["z"] ** 2)
                assert r.min() >= 0.9 and r.max() <= 100.1
            elif topic.endswith("image_rect_color"):
                assert (msg.encoding, msg.width, msg.height, msg.step) == ("bgra8", 640, 360, 2560)
            elif topic.endswith("depth_registered"):
                assert (msg.encoding, msg.width, msg.height) == ("32FC1", 640, 360)
                depth = np.frombuffer(msg.data, "<f4")
                finite = depth[np.isfinite(depth)]
                assert finite.min() > 0.29 and finite.max() <= 20.5 and np.isnan(depth).any()
            elif topic.endswith("labels"):
                assert msg.encoding == "mono8"
                assert set(np.unique(msg.data)) <= set(range(NUM_CLASSES)) | {255}
            elif topic.endswith("camera_info"):
                assert msg.k[0] > 100 and msg.p[10] == 1.0 and msg.distortion_model
            elif topic == "/lio_sam/mapping/odometry":
                assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "odom_mapping")
            elif topic == "/tf_static":
                children = {t.child_frame_id for t in msg.transforms}
                assert children == {"velodyne", "zed2i_left_camera_optical_frame"}
    for topic, rate in (
        ("/velodyne_points", 10.0),
        ("/lio_sam/mapping/odometry", 10.0),
        ("/zed2i/zed_node/rgb/image_rect_color", 15.0),
        ("/zed2i/zed_node/depth/depth_registered", 15.0),
    ):
        s = np.array(stamps[topic])
        assert np.all(np.diff(s) > 0)
        measured = (len(s) - 1) / ((s[-1] - s[0]) * 1e-9)
        assert abs(measured - rate) / rate < 0.01, topic
    duration = (max(stamps["/velodyne_points"]) - START_NS) * 1e-9
    assert duration >= 20.0


def _load_gt(root: Path, stem: str):
    gt = root / f"{stem}.groundtruth"
    raster = np.load(gt / "raster.npz")
    traj = np.load(gt / "trajectory.npz")
    meta = json.loads((gt / "recording.json").read_text())
    return gt, raster, traj, meta


def _true_pose(traj, stamp: int) -> np.ndarray:
    from trailmap.types import Trajectory

    t = Trajectory(traj["stamps_ns"], traj["positions"], traj["quaternions"], "world")
    return t.transforms_at([stamp])[0]


def test_ground_truth_files(tiny_recording):
    root, summary = tiny_recording
    gt, raster, traj, meta = _load_gt(root, "tiny")
    assert yaml.safe_load((gt / "world.yaml").read_text())["name"] == "tiny"
    trails = json.loads((gt / "trails.json").read_text())
    assert "main" in trails["trails"] and len(trails["trails"]["main"]["polygon"]) > 10
    objects = json.loads((gt / "objects.json").read_text())
    assert any(o["kind"] == "hazard_rock" for o in objects)
    assert float(raster["resolution"]) <= 0.1
    assert raster["top_class"].shape == raster["height_mm"].shape
    assert meta["route"] == "tiny" and meta["message_counts"] == dict(summary.counts)
    assert summary.ground_truth == [gt]
    # odometry drifts slowly away from the truth
    err = np.linalg.norm(traj["odom_positions"] - traj["positions"][::20], axis=1)
    assert err[0] < 1e-9 and err.max() < 0.2


def test_lidar_returns_lie_on_trunk_surfaces(tiny_recording, robot):
    root, _ = tiny_recording
    _, _, traj, _ = _load_gt(root, "tiny")
    objects = json.loads((root / "tiny.groundtruth" / "objects.json").read_text())
    trees = [o for o in objects if o["kind"] == "tree"]
    t_bl = robot.extrinsic("velodyne")
    residuals = []
    for msg in read_all(root / "tiny.mcap")["/velodyne_points"][:3]:
        pts = cloud_array(msg)
        xyz = np.stack([pts["x"], pts["y"], pts["z"]], 1).astype(float)
        world = xyz @ (_true_pose(traj, stamp_ns(msg)) @ t_bl)[:3, :3].T
        world += (_true_pose(traj, stamp_ns(msg)) @ t_bl)[:3, 3]
        for tree in trees:
            base = np.array([tree["x"], tree["y"], tree["z"]])
            axis = np.array(tree["axis"])
            rel = world - base
            along = rel @ axis
            radial = np.linalg.norm(rel - along[:, None] * axis, axis=1)
            near = (radial < tree["radius"] + 0.3) & (along > 0.3) & (along < tree["height"])
            residuals.extend(radial[near] - tree["radius"])
    residuals = np.abs(np.array(residuals))
    assert len(residuals) > 100
    # 12-sided cylinders: facets lie up to r(1 - cos 15 deg) inside the circle, plus 2 cm noise
    assert np.mean(residuals < 0.08) > 0.95


def test_label_pixels_agree_with_the_raster(tiny_recording, robot):
    root, _ = tiny_recording
    _, raster, traj, _ = _load_gt(root, "tiny")
    msgs = read_all(root / "tiny.mcap")
    info = msgs["/zed2i/zed_node/depth/camera_info"][0]
    k = np.array(info.k).reshape(3, 3)
    t_bc = robot.extrinsic("zed2i_left_camera_optical_frame")
    agree, total = 0, 0
    for depth_msg, label_msg in list(
        zip(
            msgs["/zed2i/zed_node/depth/depth_registered"],
            msgs["/zed2i/zed_node/semantic/labels"],
            strict=True,
        )
    )[::4]:
        assert stamp_ns(depth_msg) == stamp_ns(label_msg)
        depth = np.frombuffer(depth_msg.data, "<f4").reshape(depth_msg.height, depth_msg.width)
        labels = np.asarray(label_msg.data).reshape(depth.shape)
        v, u = np.nonzero(np.isfinite(depth) & (depth < 8.0))
        z = depth[v, u].astype(float)
        cam = np.stack([(u - k[0, 2]) * z / k[0, 0], (v - k[1, 2]) * z / k[1, 1], z], 1)
        t_wc = _true_pose(traj, stamp_ns(depth_msg)) @ t_bc
        world = cam @ t_wc[:3, :3].T + t_wc[:3, 3]
        res = float(raster["resolution"])
        j = np.floor((world[:, 0] - float(raster["x0"])) / res).astype(int)
        i = np.floor((world[:, 1] - float(raster["y0"])) / res).astype(int)
        ground = np.isin(labels[v, u], [TrailClass.GRASS, TrailClass.TRAIL, TrailClass.ROUGH_TRAIL])
        agree += int(np.sum(raster["ground_class"][i, j][ground] == labels[v, u][ground]))
        total += int(ground.sum())
    assert total > 10_000
    assert agree / total > 0.95


def test_dataset_export_round_trips(tiny_recording):
    root, summary = tiny_recording
    ds = root / "dataset"
    data = yaml.safe_load((ds / "data.yaml").read_text())
    assert data["nc"] == NUM_CLASSES and data["names"][2] == "trail"
    images = sorted(ds.glob("*/images/*.jpg"))
    assert len(images) == summary.dataset_frames > 0
    labels_msgs = read_all(root / "tiny.mcap")["/zed2i/zed_node/semantic/labels"]
    first = sorted(images, key=lambda p: p.stem)[0]
    lines = (first.parent.parent / "labels" / f"{first.stem}.txt").read_text().split("\n")
    truth = np.asarray(labels_msgs[0].data).reshape(labels_msgs[0].height, -1)
    h, w = truth.shape
    painted = np.full(truth.shape, 255, np.uint8)
    for line in filter(None, lines):
        values = line.split()
        xy = np.array(values[1:], float).reshape(-1, 2)
        assert xy.min() >= 0.0 and xy.max() <= 1.0
        cv2.fillPoly(painted, [np.round(xy * [w, h] - 0.5).astype(np.int32)], int(values[0]))
    labelled = truth != 255
    assert np.mean(painted[labelled] == truth[labelled]) > 0.9
    splits = {DatasetExporter.split_of(i) for i in range(100)}
    assert splits == {"train", "valid", "test"}


runner = CliRunner()


def test_cli_bad_inputs_give_one_line_errors(tmp_path):
    cases = [
        (["--route", "nope"], "unknown route"),
        (["--world", str(tmp_path / "missing.yaml")], "not found"),
        (["--format", "tar"], "--format"),
        (["--route", "tiny", "--out-and-back"], "--out-and-back needs --duration"),
    ]
    for extra, needle in cases:
        result = runner.invoke(
            app, ["simulate", "--world", str(TINY_WORLD), "--out", str(tmp_path / "x.mcap"), *extra]
        )
        assert result.exit_code != 0
        assert needle in result.output and "Traceback" not in result.output
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    result = runner.invoke(
        app,
        [
            "simulate",
            "--world",
            str(TINY_WORLD),
            "--route",
            "tiny",
            "--duration",
            "0.2",
            "--out",
            str(locked / "x.mcap"),
        ],
    )
    locked.chmod(0o700)
    if result.exit_code == 0:  # root ignores directory permissions; use a path under a file
        result = runner.invoke(
            app,
            [
                "simulate",
                "--world",
                str(TINY_WORLD),
                "--route",
                "tiny",
                "--duration",
                "0.2",
                "--out",
                str(TINY_WORLD / "x.mcap"),
            ],
        )
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert not list(tmp_path.glob("**/*.partial")) and not (tmp_path / "x.mcap").exists()


def test_interrupted_simulation_leaves_nothing(tmp_path, tiny_world, robot):
    calls = []

    def stop_midway(done: float, total: float) -> None:
        calls.append(done)
        if done > 0.3:
            raise KeyboardInterrupt

    outputs = [
        Output(tmp_path / "a.mcap", "mcap"),
        Output(tmp_path / "a.bag", "ros1"),
        Output(tmp_path / "a", "ros2"),
    ]
    with pytest.raises(KeyboardInterrupt):
        simulate(
            tiny_world,
            SimConfig(),
            robot,
            "tiny",
            1,
            1.0,
            outputs,
            dataset_dir=tmp_path / "ds",
            progress=stop_midway,
        )
    assert calls and list(tmp_path.iterdir()) == []


def test_lidar_skew_is_in_the_points(tiny_world, robot):
    """While turning, each point is in the sensor frame at its own firing time: mapping points
    with the per-firing pose puts them on the trunk surfaces, one pose per scan does not."""
    from trailmap.sim.sensors import Hdl32e
    from trailmap.types import Trajectory

    lidar = Hdl32e(SimConfig().lidar)
    stamps = START_NS + np.arange(3) * 100_000_000
    route = tiny_world.route("tiny")
    x, y = route.at(12.0)
    z = float(tiny_world.heightfield.height_at(x, y))
    pos = np.tile([x, y, z], (3, 1))
    turning = Trajectory(
        stamps, pos, Rotation.from_euler("z", [[0.0], [0.2], [0.4]]).as_quat(), "w"
    )
    t_bl = robot.extrinsic("velodyne")
    scan = lidar.scan(tiny_world, turning, t_bl, int(stamps[0]), np.random.default_rng(0))
    per_firing = turning.transforms_at(stamps[0] + np.round(scan.time * 1e9).astype(np.int64))
    per_firing = per_firing @ t_bl
    right = np.einsum("nij,nj->ni", per_firing[:, :3, :3], scan.points) + per_firing[:, :3, 3]
    start = turning.transforms_at(stamps[:1])[0] @ t_bl
    naive = scan.points @ start[:3, :3].T + start[:3, 3]
    trees = [o for o in tiny_world.objects if o.kind == "tree"]

    def trunk_residual(world_pts):
        best = np.full(len(world_pts), np.inf)
        for tree in trees:
            axis = np.array(tree.axis)
            rel = world_pts - [tree.x, tree.y, tree.z]
            along = rel @ axis
            radial = np.linalg.norm(rel - along[:, None] * axis, axis=1)
            best = np.minimum(best, np.abs(radial - tree.radius))
        return best

    on_trunk = (scan.labels == TrailClass.TREE_TRUNK) & (scan.time > 0.05)
    assert on_trunk.sum() > 50
    assert np.median(trunk_residual(right[on_trunk])) < 0.04
    assert np.median(trunk_residual(naive[on_trunk])) > 0.15


def test_dataset_adds_frames_with_a_rare_class_in_view(tmp_path, tiny_world, robot):
    plain = SimConfig(dataset_every=40)
    near = SimConfig(dataset_every=40,
                     dataset_near={"classes": ["structure"], "within_m": 8.0, "every": 2})
    counts, seen = {}, {}
    for name, sim in (("plain", plain), ("near", near)):
        ds = tmp_path / name
        summary = simulate(tiny_world, sim, robot, "tiny", 4, 3.0, [], dataset_dir=ds)
        labels = sorted(ds.glob("*/labels/*.txt"))
        counts[name] = summary.dataset_frames
        assert len(labels) == summary.dataset_frames
        seen[name] = {p.stem: any(line.split()[0] == str(int(TrailClass.STRUCTURE))
                                  for line in p.read_text().splitlines()) for p in labels}
    assert set(seen["plain"]) < set(seen["near"])  # the every-40th frames, and more
    extra = set(seen["near"]) - set(seen["plain"])
    assert counts["near"] >= counts["plain"] + 5
    assert all(seen["near"][k] for k in extra)  # each added frame shows the bench
    with pytest.raises(ValueError, match="unknown class 'bench'"):
        SimConfig(dataset_near={"classes": ["bench"]})


def test_dataset_near_rules_add_up(tmp_path, tiny_world, robot):
    structure = {"classes": ["structure"], "within_m": 8.0, "every": 2}
    rock = {"classes": ["rock"], "within_m": 8.0, "every": 1}
    stems = {}
    for name, rules in (("structure", [structure]), ("rock", [rock]), ("both", [structure, rock])):
        ds = tmp_path / name
        simulate(tiny_world, SimConfig(dataset_every=40, dataset_near=rules), robot, "tiny", 4,
                 3.0, [], dataset_dir=ds)
        stems[name] = {p.stem for p in ds.glob("*/labels/*.txt")}
    assert stems["structure"] != stems["rock"]
    assert stems["both"] == stems["structure"] | stems["rock"]
    assert SimConfig(dataset_near=structure).dataset_near == SimConfig(
        dataset_near=[structure]).dataset_near
    assert SimConfig(dataset_near=None).dataset_near == ()
