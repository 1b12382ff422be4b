"""Pose sources: Odometry, TF chains, PoseStamped and PoseWithCovarianceStamped; detection order,
--pose-source overrides, and the same cleaning for each."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.test_io_fixtures import (
    FOOTPRINT_Z,
    T0,
    Item,
    Msgs,
    pose_at,
    pose_scenario,
    store,
    write_mcap,
    write_ros1_bag,
)
from trailmap.errors import InputError
from trailmap.io import (
    PoseSource,
    inspect_log,
    load_trajectory,
    open_log,
    parse_pose_source,
    pose_sources,
    resolve_pose_source,
    roles_for,
)


def _write(kind: str, tmp_path: Path, **kw) -> Path:
    ros1 = kind == "ros1_bag"
    ts, items = pose_scenario(ros1, **kw)
    if ros1:
        return write_ros1_bag(tmp_path / "poses.bag", ts, items)
    return write_mcap(tmp_path / "poses.mcap", ts, items)


def _expected(stamps: np.ndarray, z: float = 0.0) -> np.ndarray:
    return np.array([pose_at(int(s))[0] + [0.0, 0.0, z] for s in stamps])


@pytest.mark.parametrize("kind", ["ros1_bag", "mcap_ros2"])
def test_sources_listed_in_order_of_preference_and_each_loads(tmp_path: Path, kind: str) -> None:
    path = _write(kind, tmp_path)
    with open_log(path) as reader:
        roles = roles_for(reader)
        found = pose_sources(reader, roles)
        assert [s.kind for s in found] == ["odometry", "tf", "pose", "pose_covariance"]
        assert found[0] == PoseSource("odometry", "/odom", "odom", "base_footprint")
        # the moving edge ends at base_footprint; /tf_static links it to base_link
        assert found[1] == PoseSource("tf", "/tf", "odom", "base_link")
        assert found[1].spec == "tf:odom:base_link"
        assert [s.topic for s in found[2:]] == ["/slam_pose", "/amcl_pose"]
        assert resolve_pose_source(reader, roles)[0] == found[0]
        for source in found:
            traj, rep = load_trajectory(reader, roles, source=source)
            assert rep.source == source and rep.kept == len(traj) == 21
            z = FOOTPRINT_Z if source.kind == "tf" else 0.0
            np.testing.assert_allclose(traj.positions, _expected(traj.stamps_ns, z), atol=1e-9)
            _, quat = pose_at(int(traj.stamps_ns[7]))
            assert abs(abs(np.dot(traj.quaternions[7], quat)) - 1) < 1e-9
            assert traj.frame_id == "odom"
            assert traj.child_frame_id == (source.child or "base_link")


@pytest.mark.parametrize("kind", ["ros1_bag", "mcap_ros2"])
def test_tf_only_log_gives_a_trajectory(tmp_path: Path, kind: str) -> None:
    path = _write(kind, tmp_path, odometry=False, poses=False)
    with open_log(path) as reader:
        roles = roles_for(reader)
        assert roles.get("odometry") is None
        traj, rep = load_trajectory(reader, roles)
        assert rep.source == PoseSource("tf", "/tf", "odom", "base_link")
        assert (traj.frame_id, traj.child_frame_id) == ("odom", "base_link")
        np.testing.assert_allclose(
            traj.positions, _expected(traj.stamps_ns, FOOTPRINT_Z), atol=1e-9
        )
    info = inspect_log(path)
    assert info.pose is not None and info.pose.poses == 21
    assert info.pose.source == PoseSource("tf", "/tf", "odom", "base_link")
    assert not any("pose source" in w for w in info.warnings)


def test_pose_source_overrides(tmp_path: Path) -> None:
    path = _write("mcap_ros2", tmp_path)
    with open_log(path) as reader:
        # a topic: its kind comes from its type, whatever Odometry the log has
        roles = roles_for(reader, pose_source="/amcl_pose")
        assert roles.get("odometry") == "/amcl_pose"
        traj, rep = load_trajectory(reader, roles)
        assert rep.source is not None and rep.source.kind == "pose_covariance"
        # a chain through a moving map -> odom edge: the correction is in the poses
        roles = roles_for(reader, pose_source="tf:map:base_link")
        traj, rep = load_trajectory(reader, roles)
        assert (traj.frame_id, traj.child_frame_id) == ("map", "base_link")
        offset = np.where(traj.stamps_ns < T0 + 10 * 50_000_000, 2.0, 2.5)
        want = _expected(traj.stamps_ns, FOOTPRINT_Z) + np.c_[offset, 0 * offset, 0 * offset]
        # map -> odom is interpolated between its samples at the step
        close = np.abs(traj.stamps_ns - (T0 + 10 * 50_000_000)) > 60_000_000
        np.testing.assert_allclose(traj.positions[close], want[close], atol=1e-9)
        # TF alone, chain detected
        traj, rep = load_trajectory(reader, roles_for(reader, pose_source="tf"))
        assert rep.source == PoseSource("tf", "/tf", "odom", "base_link")
        with pytest.raises(InputError, match=r"no TF chain odom -> nowhere in /tf .*edges: "):
            load_trajectory(reader, roles_for(reader, pose_source="tf:odom:nowhere"))
        with pytest.raises(InputError, match="never changes: it is not a trajectory"):
            load_trajectory(reader, roles_for(reader, pose_source="tf:base_link:velodyne"))
        with pytest.raises(InputError, match="--pose-source /velodyne_points: it is a sensor"):
            roles_for(reader, pose_source="/velodyne_points")
        with pytest.raises(InputError, match=r"no such topic .* pose topics there: /amcl_pose"):
            roles_for(reader, pose_source="/nope")
        with pytest.raises(InputError, match="disagree"):
            roles_for(reader, {"odometry": "/odom"}, pose_source="/slam_pose")


def test_parse_pose_source() -> None:
    assert parse_pose_source(None).kind == "auto"
    assert parse_pose_source("auto").kind == "auto"
    assert parse_pose_source("/odom").topic == "/odom"
    spec = parse_pose_source("tf:odom:/base_link")
    assert (spec.kind, spec.parent, spec.child) == ("tf", "odom", "base_link")
    assert parse_pose_source("tf").parent == ""
    for bad in ("odom", "tf:odom", "tf::base_link", "tf:odom:odom", "tf:a:b:c"):
        with pytest.raises(InputError, match="--pose-source"):
            parse_pose_source(bad)


def test_poses_only_and_ambiguous_poses(tmp_path: Path) -> None:
    path = _write("ros1_bag", tmp_path, odometry=False, tf=False)
    with open_log(path) as reader:
        traj, rep = load_trajectory(reader)  # PoseStamped preferred to the covariance kind
        assert rep.source == PoseSource("pose", "/slam_pose", "odom", "")
        assert (traj.frame_id, traj.child_frame_id) == ("odom", "base_link")
    ts, items = pose_scenario(False, odometry=False, tf=False)
    items += [
        Item("/other_pose", it.msgtype, it.log_time, it.msg)
        for it in items
        if it.topic == "/slam_pose"
    ]
    items.sort(key=lambda it: it.log_time)
    path = write_mcap(tmp_path / "two.mcap", ts, items)
    with open_log(path) as reader, pytest.raises(InputError) as err:
        load_trajectory(reader)
    assert str(err.value) == (
        "no unique pose source in two.mcap: pass one of --pose-source /other_pose "
        "--pose-source /slam_pose"
    )


def test_pose_stamped_preferred_over_covariance_and_cleaned_alike(tmp_path: Path) -> None:
    ts = store(False)
    m = Msgs(ts, False)
    items = []
    for k in range(12):
        stamp = T0 + k * 50_000_000
        pos, quat = pose_at(stamp)
        if k == 4:
            pos = np.array([np.nan, 0.0, 0.0])
        log = stamp + (90_000_000 if k == 6 else 0)  # k=6 logged after k=7
        items.append(
            Item("/pose", "geometry_msgs/msg/PoseStamped", log, m.pose(stamp, "map", pos, quat))
        )
        cov = m.pose(stamp, "map", pos, quat, covariance=True)
        items.append(Item("/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped", log, cov))
    items.append(
        Item(
            "/pose",
            "geometry_msgs/msg/PoseStamped",
            T0 + 10**9,
            m.pose(T0 - 3 * 10**9, "map", pos, quat),
        )
    )
    items.sort(key=lambda it: it.log_time)
    path = write_mcap(tmp_path / "p.mcap", ts, items)
    with open_log(path) as reader:
        source, _ = resolve_pose_source(reader)
        assert (source.kind, source.topic, source.parent) == ("pose", "/pose", "map")
        with pytest.raises(InputError, match=r"PoseStamped /pose in p.mcap jumps back 3\.\d s"):
            load_trajectory(reader)
        traj, rep = load_trajectory(reader, source=PoseSource("pose_covariance", "/amcl_pose"))
        assert (rep.nan_dropped, rep.out_of_order, rep.kept) == (1, 1, 11)
        assert rep.lines()[0] == "1 poses with NaN/inf or zero quaternion dropped"
        assert (traj.frame_id, traj.child_frame_id) == ("odom", "base_link")
