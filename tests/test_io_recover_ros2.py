"""--recover on rosbag2 folders: the sqlite3 (and MCAP) storage read directly when the
metadata is missing or the storage file is cut."""

from __future__ import annotations

import shutil

import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from trailmap.errors import InputError
from trailmap.io import load_trajectory, open_log, roles_for

N = 400


def _odometry_bag(folder):
    store = get_typestore(Stores.LATEST)
    odom = store.types["nav_msgs/msg/Odometry"]
    header = store.types["std_msgs/msg/Header"]
    time = store.types["builtin_interfaces/msg/Time"]
    pose_cov = store.types["geometry_msgs/msg/PoseWithCovariance"]
    twist_cov = store.types["geometry_msgs/msg/TwistWithCovariance"]
    pose = store.types["geometry_msgs/msg/Pose"]
    point = store.types["geometry_msgs/msg/Point"]
    quat = store.types["geometry_msgs/msg/Quaternion"]
    twist = store.types["geometry_msgs/msg/Twist"]
    vec = store.types["geometry_msgs/msg/Vector3"]
    import numpy as np

    with Writer(folder, version=8, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = w.add_connection("/odom", odom.__msgtype__, typestore=store)
        for i in range(N):
            t = 1_700_000_000_000_000_000 + i * 100_000_000
            msg = odom(
                header=header(stamp=time(sec=t // 10**9, nanosec=t % 10**9), frame_id="odom"),
                child_frame_id="base_link",
                pose=pose_cov(pose=pose(position=point(x=0.1 * i, y=0.0, z=0.0),
                                        orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0)),
                              covariance=np.zeros(36)),
                twist=twist_cov(twist=twist(linear=vec(x=1.0, y=0.0, z=0.0),
                                            angular=vec(x=0.0, y=0.0, z=0.0)),
                                covariance=np.zeros(36)),
            )
            w.write(conn, t, store.serialize_cdr(msg, odom.__msgtype__))
    return folder


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    return _odometry_bag(tmp_path_factory.mktemp("ros2") / "odom_bag")


def test_an_intact_sqlite_bag_reads_the_same_with_and_without_recover(bag):
    with open_log(bag) as r:
        plain = load_trajectory(r, roles_for(r))[0]
    with open_log(bag, recover=True) as r:
        rec = load_trajectory(r, roles_for(r))[0]
        assert r.topics["/odom"].count == N and r.report.ok
    assert len(plain) == len(rec) == N


def test_a_cut_sqlite_bag_without_metadata_recovers_the_rows_before_the_cut(bag, tmp_path):
    cut = tmp_path / "cut"
    shutil.copytree(bag, cut)
    (cut / "metadata.yaml").unlink()
    db = next(cut.glob("*.db3"))
    data = db.read_bytes()
    db.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(InputError):
        open_log(cut).close()
    with open_log(cut, recover=True) as r:
        traj = load_trajectory(r, roles_for(r))[0]
        lines = " ".join(r.report.lines())
    with open_log(bag) as r:
        full = load_trajectory(r, roles_for(r))[0]
    assert 0.3 * N <= len(traj) < N  # measured: 229 of 400 at a 60 % cut
    assert (traj.stamps_ns == full.stamps_ns[: len(traj)]).all()  # the rows before the cut
    assert "sqlite storage cut at" in lines and "truncated" in lines


def test_a_cut_mcap_storage_bag_recovers_its_whole_messages(tiny_recording, tmp_path):
    root, _summary = tiny_recording
    cut = tmp_path / "cut"
    shutil.copytree(root / "tiny", cut)
    storage = next(cut.glob("*.mcap"))
    with open_log(root / "tiny") as r:
        total = r.message_count
    data = storage.read_bytes()
    storage.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(InputError):
        with open_log(cut) as r:
            sum(1 for _ in r.messages())
    with open_log(cut, recover=True) as r:
        got = sum(1 for _ in r.messages())
        assert r.report.truncated
    assert 0 < got < total
