"""Opening logs of every format, streaming their messages, and bad input."""

from __future__ import annotations

import itertools
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from tests.test_io_fixtures import (
    KINDS,
    LIDAR,
    ODOM,
    build,
    rgb_pixels,
    scenario,
    store,
    velodyne_points,
    write_mcap,
    write_ros1_bag,
    write_ros2_bag,
)
from trailmap.errors import InputError
from trailmap.io import decode_pointcloud2, decode_rgb, detect_format, open_log, roles_for
from trailmap.io.reader import MergedLogReader


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("logs")
    return {kind: build(kind, folder) for kind in KINDS}


@pytest.fixture(scope="module")
def ros2_items():
    return scenario(False, "ros2")


@pytest.mark.parametrize("kind", KINDS)
def test_every_format_opens_with_same_content(logs, kind) -> None:
    ros1 = kind in ("ros1_bag", "mcap_ros1")
    _, items = scenario(
        ros1,
        "ros1" if ros1 else ("ros2_v51" if kind == "ros2_mcap" else "ros2"),
        old_tf=kind == "mcap_ros1",
    )
    with open_log(logs[kind]) as r:
        assert r.format == {"ros1_bag": "ros1", "mcap_ros2": "mcap", "mcap_ros1": "mcap"}.get(
            kind, "ros2"
        )
        written = {}
        for it in items:
            written[it.topic] = written.get(it.topic, 0) + 1
        assert {t: i.count for t, i in r.topics.items()} == written
        assert r.topics[LIDAR].msgtype == "sensor_msgs/msg/PointCloud2"
        assert r.topics["/tf"].msgtype == (
            "tf/msg/tfMessage" if kind == "mcap_ros1" else "tf2_msgs/msg/TFMessage"
        )
        assert r.start_ns == items[0].log_time and r.end_ns == items[-1].log_time
        msgs = list(r.messages([LIDAR]))
        assert [m.topic for m in msgs] == [LIDAR] * 10
        times = [m.log_time_ns for m in msgs]
        assert times == sorted(times)
        scan = decode_pointcloud2(msgs[3].msg)
        pts = velodyne_points(3)
        np.testing.assert_array_equal(scan.points[:, 0], pts["x"][np.isfinite(pts["x"])])
        roles = roles_for(r)
        rgb_msgs = list(r.messages([roles.require("rgb")]))
        np.testing.assert_array_equal(decode_rgb(rgb_msgs[2].msg), rgb_pixels(2))
        assert r.report.ok


def test_all_messages_in_log_time_order(logs) -> None:
    with open_log(logs["mcap_ros2"]) as r:
        msgs = list(r.messages())
        times = [m.log_time_ns for m in msgs]
        assert len(times) == r.message_count
        assert times == sorted(times)
        first_static = next(m for m in msgs if m.topic == "/tf_static")
        assert r.first_message("/tf_static").log_time_ns == first_static.log_time_ns


def test_detect_format_and_bad_paths(tmp_path: Path, logs) -> None:
    assert detect_format(logs["ros2_sqlite3"]) == ("ros2", [logs["ros2_sqlite3"]])
    assert detect_format(logs["ros2_mcap"] / "metadata.yaml")[0] == "ros2"
    assert detect_format(logs["mcap_ros1"])[0] == "mcap"
    with pytest.raises(InputError, match="log not found"):
        open_log(tmp_path / "nope.mcap")
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(InputError, match="not a robot log"):
        open_log(text)
    fake = tmp_path / "fake.mcap"
    fake.write_text("definitely not mcap")
    with pytest.raises(InputError, match="not an MCAP file"):
        open_log(fake)
    fake_bag = tmp_path / "fake.bag"
    fake_bag.write_bytes(b"\0" * 64)
    with pytest.raises(InputError, match="not a ROS1 bag"):
        open_log(fake_bag)
    db3 = next(logs["ros2_sqlite3"].glob("*.db3"))
    with pytest.raises(InputError, match="pass its folder"):
        open_log(db3)
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(InputError, match=r"without metadata\.yaml"):
        open_log(tmp_path / "empty_dir")
    with pytest.raises(InputError, match="no log given"):
        open_log([])


def test_split_bags_folder_and_several_files(tmp_path: Path) -> None:
    ts, items = scenario(True, "ros1")
    half = len(items) // 2
    split = tmp_path / "split"
    split.mkdir()
    # rosbag split: every part carries the connections of what it holds
    write_ros1_bag(split / "run_0.bag", ts, items[:half])
    write_ros1_bag(split / "run_1.bag", ts, items[half:])
    for source in (split, [split / "run_0.bag", split / "run_1.bag"]):
        with open_log(source) as r:
            assert len(r.paths) == 2 and r.format == "ros1"
            assert r.message_count == len(items)
            times = [m.log_time_ns for m in r.messages([ODOM, LIDAR])]
            assert times == sorted(times) and len(times) == r.topics[ODOM].count + 10
    ts2, items2 = scenario(False)
    a = write_mcap(tmp_path / "a.mcap", ts2, items2[: len(items2) // 2])
    b = write_mcap(tmp_path / "b.mcap", ts2, items2[len(items2) // 2 :])
    with open_log([b, a]) as r:
        assert isinstance(r, MergedLogReader)
        assert r.message_count == len(items2)
        times = [m.log_time_ns for m in r.messages([LIDAR])]
        assert len(times) == 10 and times == sorted(times)
        assert r.name == "b.mcap (+1 more)"


def test_truncated_mcap_needs_recover_and_reports_loss(tmp_path: Path, ros2_items) -> None:
    ts, items = ros2_items
    full = write_mcap(tmp_path / "full.mcap", ts, items, chunk_size=16 * 1024)
    cut = tmp_path / "cut.mcap"
    data = full.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])
    with pytest.raises(InputError, match=r"cut\.mcap is truncated.*recover"):
        open_log(cut)
    with open_log(cut, recover=True) as r:
        assert r.report.truncated and r.report.bytes_lost > 0
        assert any("truncated" in line for line in r.report.lines())
        n_odom = r.topics[ODOM].count
        odom = list(r.messages([ODOM]))
        assert 0 < len(odom) == n_odom < sum(it.topic == ODOM for it in items)
        assert all(np.isfinite(m.msg.pose.pose.position.x) for m in odom)


def test_damaged_chunk_is_skipped_with_recover(tmp_path: Path, ros2_items) -> None:
    ts, items = ros2_items
    path = write_mcap(tmp_path / "bad.mcap", ts, items, chunk_size=16 * 1024)
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(64)
    path.write_bytes(bytes(data))
    with open_log(path, recover=True) as r:
        got = list(r.messages())
        assert r.report.damaged_chunks + sum(r.report.corrupt.values()) >= 1
        assert 0 < len(got) < len(items)


def test_corrupt_messages_are_skipped_and_counted(tmp_path: Path, ros2_items) -> None:
    ts, items = ros2_items
    path = write_mcap(tmp_path / "c.mcap", ts, items, raw={LIDAR: b"\x00\x01\x00\x00garbage"})
    with open_log(path) as r:
        scans = list(r.messages([LIDAR]))
        assert len(scans) == 9
        assert r.report.corrupt[LIDAR] == 1
        assert "1 corrupt message(s) skipped on /velodyne_points" in r.report.lines()[0]
    # the same in a ROS1 bag: a payload cut short
    ts1, items1 = scenario(True, "ros1")
    from rosbags.rosbag1 import Writer

    bag = tmp_path / "c.bag"
    with Writer(bag) as w:
        conns = {}
        for i, it in enumerate(items1):
            if it.topic not in conns:
                conns[it.topic] = w.add_connection(it.topic, it.msgtype, typestore=ts1)
            raw = bytes(ts1.serialize_ros1(it.msg, it.msgtype))
            if it.topic == ODOM and i % 3 == 0:
                raw = raw[:40]
            w.write(conns[it.topic], it.log_time, raw)
    bad = sum(1 for i, it in enumerate(items1) if it.topic == ODOM and i % 3 == 0)
    with open_log(bag) as r:
        assert len(list(r.messages([ODOM]))) == r.topics[ODOM].count - bad
        assert r.report.corrupt[ODOM] == bad > 0


def test_empty_logs(tmp_path: Path) -> None:
    ts = store(False)
    ts1 = store(True)
    from rosbags.rosbag1 import Writer as Writer1

    bag = tmp_path / "empty.bag"
    with Writer1(bag) as w:
        w.add_connection(LIDAR, "sensor_msgs/msg/PointCloud2", typestore=ts1)
    empties = [
        bag,
        write_ros2_bag(tmp_path / "empty2", ts, []),
        write_mcap(tmp_path / "e.mcap", ts, []),
    ]
    for path in empties:
        with open_log(path) as r:
            assert r.message_count == 0 and r.start_ns is None and r.duration_s == 0
            assert list(r.messages()) == []
            with pytest.raises(InputError, match="has no messages"):
                roles_for(r).require("lidar")


def test_unknown_vendor_type_is_listed_undecodable(tmp_path: Path, ros2_items) -> None:
    ts, items = ros2_items
    from tests.test_io_fixtures import Item

    vendor = [
        Item("/zed/zed_node/obj_det/objects", "zed_msgs/msg/ObjectsStamped", it.log_time, None)
        for it in items[:3]
    ]

    path = tmp_path / "v.mcap"
    from mcap.writer import Writer

    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        sid = w.register_schema("zed_msgs/msg/ObjectsStamped", "ros2msg", b"")
        cid = w.register_channel(vendor[0].topic, "cdr", sid)
        pc = w.register_schema(
            "sensor_msgs/msg/PointCloud2",
            "ros2msg",
            ts.generate_msgdef("sensor_msgs/msg/PointCloud2", ros_version=2)[0].encode(),
        )
        lid = w.register_channel(LIDAR, "cdr", pc)
        for it in vendor:
            w.add_message(cid, it.log_time, b"\x00\x01\x00\x00\x01\x02\x03\x04", it.log_time)
        lidar = [it for it in items if it.topic == LIDAR]
        for it in lidar:
            w.add_message(
                lid, it.log_time, bytes(ts.serialize_cdr(it.msg, it.msgtype)), it.log_time
            )
        w.finish()
    with open_log(path) as r:
        info = r.topics[vendor[0].topic]
        assert not info.decodable and "no message definition" in info.reason
        assert info.count == 3
        assert [m.topic for m in r.messages()] == [LIDAR] * len(lidar)
        with pytest.raises(InputError, match="cannot be decoded"):
            list(r.messages([vendor[0].topic]))
        with pytest.raises(InputError, match=r"not in v\.mcap"):
            list(r.messages(["/nope"]))


def test_topic_on_several_channels_is_decodable_only_if_all_are(tmp_path: Path, ros2_items) -> None:
    """An MCAP topic recorded on a decodable and an undecodable channel is undecodable."""
    from mcap.writer import Writer

    ts, items = ros2_items
    lidar = [it for it in items if it.topic == LIDAR]
    path = tmp_path / "two.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        text = ts.generate_msgdef("sensor_msgs/msg/PointCloud2", ros_version=2)[0].encode()
        good = w.register_channel(
            LIDAR, "cdr", w.register_schema("sensor_msgs/msg/PointCloud2", "ros2msg", text)
        )
        bad = w.register_channel(LIDAR, "cdr", w.register_schema("zed_msgs/msg/Cloud", "x", b""))
        for it in lidar:
            w.add_message(good, it.log_time, bytes(ts.serialize_cdr(it.msg, it.msgtype)), 0)
        w.add_message(bad, lidar[-1].log_time + 1, b"\x00\x01\x00\x00", 0)
        w.finish()
    with open_log(path) as r:
        info = r.topics[LIDAR]
        assert info.count == len(lidar) + 1 and info.msgtype == "sensor_msgs/msg/PointCloud2"
        assert not info.decodable and info.reason
        with pytest.raises(InputError, match="cannot be decoded"):
            list(r.messages([LIDAR]))
    good = write_mcap(tmp_path / "good.mcap", ts, lidar)
    with open_log([good, path]) as merged:  # the same rule across logs
        assert isinstance(merged, MergedLogReader)
        assert merged.topics[LIDAR].count == 2 * len(lidar) + 1
        assert not merged.topics[LIDAR].decodable


def test_schema_differing_from_store_is_used_as_written(tmp_path: Path) -> None:
    """A file's own definition wins over rosbags' store when they differ (vendor forks)."""
    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    text = "float64 temperature\nfloat64 variance\nstring sensor\n"
    name = "sensor_msgs/msg/Temperature"
    ts = get_typestore(Stores.EMPTY)
    ts.register(get_types_from_msg(text, name))
    msg = ts.types[name](temperature=21.5, variance=0.1, sensor="zed")
    path = tmp_path / "t.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        cid = w.register_channel("/temp", "cdr", w.register_schema(name, "ros2msg", text.encode()))
        w.add_message(cid, 5, bytes(ts.serialize_cdr(msg, name)), 5)
        w.finish()
    with open_log(path) as r:
        (m,) = list(r.messages(["/temp"]))
        assert m.msg.temperature == 21.5 and m.msg.sensor == "zed"


def test_mcap_without_summary_is_read_linearly(tmp_path: Path, ros2_items) -> None:
    from mcap.writer import IndexType, Writer

    ts, items = ros2_items
    path = tmp_path / "nosummary.mcap"
    with path.open("wb") as f:
        w = Writer(
            f,
            index_types=IndexType.NONE,
            repeat_channels=False,
            repeat_schemas=False,
            use_statistics=False,
            use_summary_offsets=False,
        )
        w.start(profile="ros2")
        chans = {}
        for it in items:
            if it.topic not in chans:
                text = ts.generate_msgdef(it.msgtype, ros_version=2)[0].encode()
                chans[it.topic] = w.register_channel(
                    it.topic, "cdr", w.register_schema(it.msgtype, "ros2msg", text)
                )
            w.add_message(
                chans[it.topic],
                it.log_time,
                bytes(ts.serialize_cdr(it.msg, it.msgtype)),
                it.log_time,
            )
        w.finish()
    with open_log(path) as r:
        assert r.message_count == len(items)
        lidar = list(r.messages([LIDAR]))
        assert len(lidar) == 10
        assert r.topic_span(LIDAR) == (lidar[0].log_time_ns, lidar[-1].log_time_ns)
        assert r.report.ok


def test_rosbag2_folder_copy_without_metadata_reads_as_mcap(tmp_path: Path, logs) -> None:
    """A ROS2 recording killed before writing metadata.yaml still opens from its .mcap."""
    folder = tmp_path / "killed"
    shutil.copytree(logs["ros2_mcap"], folder)
    (folder / "metadata.yaml").unlink()
    with open_log(folder) as r:
        assert r.format == "mcap"
        assert r.topics[LIDAR].count == 10


def test_ros2idl_schema_is_registered(tmp_path: Path) -> None:
    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_types_from_idl, get_typestore

    idl = (
        "module trail_msgs {\n  module msg {\n    struct Marker {\n      int32 id;\n"
        "      double height;\n    };\n  };\n};\n"
    )
    ts = get_typestore(Stores.EMPTY)
    ts.register(get_types_from_idl(idl))
    name = "trail_msgs/msg/Marker"
    msg = ts.types[name](id=7, height=1.25)
    path = tmp_path / "idl.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        sid = w.register_schema(name, "ros2idl", ("=" * 80 + f"\nIDL: {name}\n" + idl).encode())
        cid = w.register_channel("/marker", "cdr", sid)
        w.add_message(cid, 1, bytes(ts.serialize_cdr(msg, name)), 1)
        w.finish()
    with open_log(path) as r:
        (m,) = list(r.messages(["/marker"]))
        assert (m.msg.id, m.msg.height) == (7, 1.25)


def test_truncated_ros1_bag_says_reindex(tmp_path: Path, logs) -> None:
    data = logs["ros1_bag"].read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"cut\.bag is not indexed.*rosbag reindex"):
        open_log(cut)


def test_recover_keeps_whole_messages_of_a_cut_chunk(tmp_path: Path) -> None:
    """One zstd chunk holds the whole log; cut at 60 %, --recover keeps its readable prefix."""
    from tests.test_io_fixtures import scenario

    ts, items = scenario(False, seconds=3.0)
    full = write_mcap(tmp_path / "full.mcap", ts, items, chunk_size=64 * 1024 * 1024)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with open_log(cut, recover=True) as r:
        odom = list(r.messages([ODOM]))
        n_all = sum(it.topic == ODOM for it in items)
        assert 0.4 * n_all < len(odom) == r.topics[ODOM].count < n_all
        want = [it.log_time for it in items if it.topic == ODOM][: len(odom)]
        assert sorted(m.log_time_ns for m in odom) == sorted(want)
        assert r.report.recovered[ODOM] == len(odom)
        assert r.report.recovered.total() == r.message_count
        lines = r.report.lines()
        assert any(line.startswith("log is truncated: the last ") for line in lines)
        assert any(f"{ODOM} {len(odom)}" in line for line in lines)


def test_recover_drops_a_damaged_chunk_whole_and_counts_the_loss(tmp_path: Path) -> None:
    """A record header broken inside the only chunk: its CRC no longer matches, so the whole
    chunk is dropped (none of its records kept unverified), and the message indexes after it
    say per topic what was lost."""
    import struct

    from tests.test_io_fixtures import scenario

    ts, items = scenario(False, seconds=3.0)
    path = write_mcap(tmp_path / "d.mcap", ts, items, chunk_size=2**26, compression="none")
    data = bytearray(path.read_bytes())
    with path.open("rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    records = chunk.chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4 + 4 + 0 + 8
    pos = records
    while pos < chunk.chunk_start_offset + chunk.chunk_length * 2 // 3:
        _opcode, length = struct.unpack_from("<BQ", data, pos)
        pos += 9 + length
    data[pos] = 0  # no such opcode
    path.write_bytes(bytes(data))
    with open_log(path, recover=True) as r:
        assert list(r.messages()) == [] and r.message_count == 0
        assert r.report.damaged_chunks == 1 and not r.report.recovered
        assert r.report.dropped.total() == len(items) and not r.report.lost
        assert r.report.dropped[ODOM] == sum(it.topic == ODOM for it in items)


def test_ros1_bag_with_its_index_cut_off_reads_its_chunks(tmp_path: Path) -> None:
    from tests.test_io_fixtures import scenario

    ts, items = scenario(True, "ros1", seconds=3.0)
    full = write_ros1_bag(tmp_path / "full.bag", ts, items)
    data = full.read_bytes()
    with open_log(full) as r:
        n_full = r.topics[ODOM].count
    for frac, lo, cut_chunk in ((0.6, 0.4, True), (0.999, 0.99, False)):
        cut = tmp_path / "cut.bag"
        cut.write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(InputError, match=r"not indexed.*--recover"):
            open_log(cut)
        with open_log(cut, recover=True) as r:
            assert r.format == "ros1"
            odom = list(r.messages([ODOM]))
            assert lo * n_full < len(odom) == r.topics[ODOM].count <= n_full
            assert all(np.isfinite(m.msg.pose.pose.position.x) for m in odom)
            assert r.report.truncated
            assert r.report.recovered[ODOM] == (len(odom) if cut_chunk else 0)
            assert any("index missing or cut" in line for line in r.report.lines())
            span = r.topic_span(ODOM)
            assert span is not None and span[0] == min(m.log_time_ns for m in odom)


def test_index_digests_follow_the_stored_bytes(tmp_path: Path, ros2_items,
                                               monkeypatch) -> None:
    """An indexed MCAP is digested from the chunks it stores, through its index: a copy gives
    the same digests, a changed message changes its topic's digest, the stage cache decodes
    no message for it, and a file without chunk CRCs is digested the same way."""
    from trailmap.io.reader import McapLogReader
    from trailmap.pipeline.keys import topic_digests

    ts, items = ros2_items
    first = next(it for it in items if it.topic == LIDAR)
    changed = bytearray(ts.serialize_cdr(first.msg, first.msgtype))
    changed[-5] ^= 0xFF  # one byte of the point data
    paths = {
        "zstd": write_mcap(tmp_path / "a.mcap", ts, items),
        "copy": write_mcap(tmp_path / "b.mcap", ts, items),
        "changed": write_mcap(tmp_path / "c.mcap", ts, items, raw={LIDAR: bytes(changed)}),
        "no crc": write_mcap(tmp_path / "d.mcap", ts, items, enable_crcs=False),
    }
    digests = {}
    for name, path in paths.items():
        with open_log(path) as r:
            topics = sorted(r.topics)
            digests[name] = r.index_digests(topics)
    assert digests["zstd"] is not None and set(digests["zstd"]) == set(topics)
    assert digests["copy"] == digests["zstd"]
    assert digests["changed"][LIDAR] != digests["zstd"][LIDAR]
    assert digests["no crc"] is not None and digests["no crc"] != digests["zstd"]

    def no_read(*_args, **_kwargs):
        raise AssertionError("the messages were read")

    monkeypatch.setattr(McapLogReader, "raw_messages", no_read)
    with open_log(paths["zstd"]) as r:
        assert topic_digests(r, topics, None) == digests["zstd"]


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_indexed_read_gives_the_mcap_librarys_messages_in_its_order(tmp_path: Path, ros2_items,
                                                                    compression) -> None:
    """The index-guided read (each chunk decompressed and checked against its CRC, read ahead
    in threads) yields exactly what mcap's ``iter_messages`` yields, in its order: for
    one sparse topic, several, all of them, with chunks that overlap in time (messages
    written out of log-time order) and several messages at one log time."""
    ts, items = ros2_items
    rng = np.random.default_rng(3)
    shuffled = list(items)
    for i in range(0, len(shuffled), 25):  # out of order within windows: chunks overlap
        window = shuffled[i:i + 25]
        shuffled[i:i + 25] = [window[k] for k in rng.permutation(len(window))]
    tied = [replace(it, log_time=items[0].log_time) for it in items[:5]]  # equal log times
    path = write_mcap(tmp_path / "a.mcap", ts, tied + shuffled, chunk_size=16 * 1024,
                      compression=compression)
    with open_log(path) as r, path.open("rb") as f:
        lib = make_reader(f)
        overlaps = sorted((c.message_start_time, c.message_end_time)
                          for c in lib.get_summary().chunk_indexes)
        assert any(b[0] < a[1] for a, b in itertools.pairwise(overlaps))
        topics = sorted(r.topics)
        for wanted in ([ODOM], [ODOM, LIDAR], topics):
            ours = [(t, lt, bytes(d)) for t, lt, d in r.raw_messages(wanted)]
            theirs = [(ch.topic, m.log_time, bytes(m.data))
                      for _s, ch, m in lib.iter_messages(topics=wanted)]
            assert ours == theirs and ours


def test_a_wrong_message_index_is_a_damaged_log(tmp_path: Path, ros2_items) -> None:
    """A message index entry that points at no message is reported as damage (one line,
    --recover named), not read as garbage."""
    import struct

    from trailmap.errors import DamagedLogError

    ts, items = ros2_items
    path = write_mcap(tmp_path / "a.mcap", ts, items)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    ci = summary.chunk_indexes[0]
    cid = next(iter(ci.message_index_offsets))
    data = bytearray(path.read_bytes())
    at = ci.message_index_offsets[cid] + 15 + 8  # the first entry's offset in the chunk
    struct.pack_into("<Q", data, at, struct.unpack_from("<Q", data, at)[0] + 3)
    path.write_bytes(bytes(data))
    with open_log(path) as r, pytest.raises(DamagedLogError, match="--recover"):
        list(r.raw_messages(sorted(r.topics)))


_ABANDONED_READ = """
import gc, sys, threading
from trailmap.io import open_log

reader = open_log(sys.argv[1])
read = reader.messages(["/velodyne_points"])
next(read)  # a read-ahead thread is running
cycle = [read]
cycle.append(cycle)  # only the cyclic collector frees it
del read, cycle
gc.disable()
maintain, fired = threading._maintain_shutdown_locks, []

def collect_under_the_lock():  # runs with threading._shutdown_locks_lock held
    if not fired:
        fired.append(1)
        gc.collect()  # finalizes the abandoned read here
    maintain()

threading._maintain_shutdown_locks = collect_under_the_lock
t = threading.Thread(target=lambda: None)
t.start()
t.join()
reader.close()
print("ok", fired)
"""


def test_an_abandoned_read_freed_by_the_garbage_collector_does_not_deadlock():
    """A read left suspended (say by an exception) may be finalized by the cyclic collector
    anywhere, also inside threading's bookkeeping with its lock held (Python 3.11); its
    read-ahead threads must then not be joined there, which deadlocked a failed build-map."""
    import subprocess
    import sys

    log = Path(__file__).resolve().parents[1] / "data/samples/small/trail_small.mcap"
    out = subprocess.run([sys.executable, "-c", _ABANDONED_READ, str(log)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["ok", "[1]"]
