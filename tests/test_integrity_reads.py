"""Verified reads: damaged logs are refused or, with --recover, read without their damaged
chunks; cache keys follow the bytes stored; bad inputs on the read side are one error line.

``BAD_INPUTS`` lists "bad input -> one ``error:`` line, exit 2" cases as rows (a name, a
function building the input under a folder and giving the CLI arguments, a pattern the
message matches) for a table of such cases to take; :func:`test_bad_input_rows` runs them.
"""

from __future__ import annotations

import os
import shutil
import struct
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from tests.test_io_fixtures import ODOM, scenario, write_mcap
from trailmap.errors import DamagedLogError
from trailmap.io import inspect_log, open_log
from trailmap.pipeline.keys import topic_digests

SMALL = Path(__file__).resolve().parents[1] / "data" / "samples" / "small" / "trail_small.mcap"


def _chunks(path: Path) -> list:
    with path.open("rb") as f:
        return sorted(make_reader(f).get_summary().chunk_indexes,
                      key=lambda c: c.chunk_start_offset)


def _chunk_topics(path: Path, ci) -> Counter[str]:
    """Messages per topic in chunk ``ci`` (from the intact file's message indexes)."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        f.seek(ci.chunk_start_offset)
        out: Counter[str] = Counter()
        for cid in ci.message_index_offsets:
            f.seek(ci.message_index_offsets[cid])
            head = f.read(15)
            (n_bytes,) = struct.unpack_from("<I", head, 11)
            out[summary.channels[cid].topic] += n_bytes // 16
    return out


def flip_byte_in_chunk(src: Path, dst: Path, index: int, where: float = 0.5) -> object:
    """Copy ``src`` to ``dst`` with one byte flipped inside the records of chunk ``index``
    (at the fraction ``where`` of its compressed data); returns that chunk's index entry."""
    ci = _chunks(src)[index]
    data = bytearray(src.read_bytes())
    (n,) = struct.unpack_from("<I", data, ci.chunk_start_offset + 37)
    records = ci.chunk_start_offset + 41 + n + 8
    pos = records + int(ci.compressed_size * where)
    data[pos] ^= 0x40
    dst.write_bytes(bytes(data))
    return ci


@pytest.fixture(scope="module")
def intact(tmp_path_factory) -> Path:
    ts, items = scenario(False, seconds=2.0)
    folder = tmp_path_factory.mktemp("crc")
    return write_mcap(folder / "intact.mcap", ts, items, chunk_size=32 * 1024,
                      compression="none")


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_a_flipped_byte_in_a_chunk_is_a_damaged_log(tmp_path: Path, compression: str) -> None:
    ts, items = scenario(False, seconds=2.0)
    good = write_mcap(tmp_path / "good.mcap", ts, items, chunk_size=32 * 1024,
                      compression=compression)
    assert len(_chunks(good)) >= 4
    bad = tmp_path / "bad.mcap"
    flip_byte_in_chunk(good, bad, 2)
    with open_log(bad) as r, pytest.raises(DamagedLogError, match=r"CRC.*--recover"):
        list(r.messages())
    with open_log(bad) as r, pytest.raises(DamagedLogError, match="--recover"):
        list(r.raw_messages(list(r.topics)))


def test_recover_drops_the_damaged_chunk_whole_and_counts_it(tmp_path: Path, intact) -> None:
    bad = tmp_path / "bad.mcap"
    ci = flip_byte_in_chunk(intact, bad, 2)
    in_chunk = _chunk_topics(intact, ci)
    assert in_chunk[ODOM] > 0
    with open_log(intact) as r:
        want = list(r.raw_messages(list(r.topics)))
    with open_log(bad, recover=True) as r:
        got = list(r.raw_messages(list(r.topics)))
        rep = r.report
        assert rep.damaged_chunks == 1
        assert rep.damaged_bytes >= ci.chunk_length
        assert rep.dropped == in_chunk
        assert not rep.lost  # the dropped messages are not counted twice
        assert sum(r.topics[t].count for t in r.topics) == len(want) - in_chunk.total()
        line = next(x for x in rep.lines() if "damaged chunk" in x)
        assert f"{in_chunk.total()} message(s)" in line and f"{ODOM} {in_chunk[ODOM]}" in line
    # every kept message is byte for byte the intact one: nothing of the damaged chunk left
    assert set(got) <= set(want)
    assert Counter(t for t, _, _ in got) == Counter(t for t, _, _ in want) - in_chunk


def _rewrite_with_crcs(src: Path, dst: Path) -> None:
    """``src`` (an MCAP rosbags wrote, chunk CRCs 0) written again with chunk CRCs, as
    ``ros2 bag record``'s MCAP storage writes them."""
    from mcap.writer import CompressionType, Writer

    with src.open("rb") as f, dst.open("wb") as g:
        r = make_reader(f)
        w = Writer(g, chunk_size=32 * 1024, compression=CompressionType.ZSTD, enable_crcs=True)
        w.start(profile=r.get_header().profile, library=r.get_header().library)
        summary = r.get_summary()
        sids = {i: w.register_schema(x.name, x.encoding, x.data)
                for i, x in summary.schemas.items()}
        cids = {i: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id], c.metadata)
                for i, c in summary.channels.items()}
        for _schema, ch, m in r.iter_messages(log_time_order=False):
            w.add_message(cids[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        for md in r.iter_metadata():
            w.add_metadata(md.name, md.metadata)
        w.finish()


def test_a_rosbag2_mcap_storage_chunk_is_checked_too(tmp_path: Path) -> None:
    """rosbag2 with MCAP storage: a chunk that does not match its CRC is a damaged log (read
    through rosbags, which checks the CRCs), and --recover drops that chunk whole."""
    from tests.test_io_fixtures import write_ros2_bag

    ts, items = scenario(False, seconds=2.0)
    bag = write_ros2_bag(tmp_path / "bag", ts, items, "mcap")
    storage = next(bag.glob("*.mcap"))
    _rewrite_with_crcs(storage, tmp_path / "crc.mcap")
    shutil.move(tmp_path / "crc.mcap", storage)
    bad = tmp_path / "bad"
    shutil.copytree(bag, bad)
    ci = flip_byte_in_chunk(storage, next(bad.glob("*.mcap")), 1)
    with open_log(bag) as r:
        assert len(list(r.messages())) == len(items)
    with open_log(bad) as r, pytest.raises(DamagedLogError, match=r"checksum.*--recover"):
        list(r.messages())
    lost = _chunk_topics(storage, ci)
    with open_log(bad, recover=True) as r:
        assert len(list(r.messages())) == len(items) - lost.total()
        assert r.report.damaged_chunks == 1 and r.report.dropped == lost


def test_info_reports_a_damaged_chunk(tmp_path: Path, intact) -> None:
    bad = tmp_path / "bad.mcap"
    ci = flip_byte_in_chunk(intact, bad, 1)
    n = _chunk_topics(intact, ci).total()
    with pytest.raises(DamagedLogError, match=rf"1 damaged chunk.*{n} message.*--recover"):
        inspect_log(bad)
    info = inspect_log(bad, recover=True)
    line = next(w for w in info.warnings if "damaged chunk" in w)
    assert f"{n} message(s)" in line
    assert not any("damaged chunk" in w for w in inspect_log(intact).warnings)


def test_damaged_and_intact_files_never_share_keys(tmp_path: Path, intact) -> None:
    """Keys follow the bytes stored: the damaged copy keys differently for exactly the topics
    with a message in the damaged chunk, and its recovered read differently again."""
    bad = tmp_path / "bad.mcap"
    ci = flip_byte_in_chunk(intact, bad, 2)
    with open_log(intact) as r:
        topics = sorted(r.topics)
        good = topic_digests(r, topics, None)
    with open_log(bad) as r:
        damaged = topic_digests(r, topics, None)
    in_chunk = set(_chunk_topics(intact, ci))
    assert {t for t in topics if damaged[t] != good[t]} == in_chunk
    with open_log(bad, recover=True) as r:
        recovered = topic_digests(r, topics, None, recover=True)
    assert all(recovered[t] not in (good[t], damaged[t]) for t in in_chunk)


def test_a_changed_file_never_reuses_the_memo_of_its_digests(tmp_path: Path) -> None:
    """A ROS1 bag (digested from its messages, memoised by the file's stat) changed in place
    with its size and modification time kept: its ctime changed, so the memo is not reused;
    nor is a memo whose content does not match its check."""
    from tests.test_io_fixtures import store, write_ros1_bag

    ts, items = scenario(True, "ros1", seconds=1.0)
    path = write_ros1_bag(tmp_path / "log.bag", ts, items)
    memo_dir = tmp_path / "memo"

    def memo(name: str) -> Path:
        return memo_dir / name

    with open_log(path) as r:
        topics = sorted(r.topics)
        good = topic_digests(r, topics, memo)
    assert len(list(memo_dir.iterdir())) == 1
    odom = next(it for it in items if it.topic == ODOM)
    payload = store(True).serialize_ros1(odom.msg, odom.msgtype)
    data = bytearray(path.read_bytes())
    at = data.find(payload)
    assert at > 0
    st = path.stat()
    with path.open("r+b") as f:  # one byte of the pose changed in place, the mtime set back
        f.seek(at + len(payload) - 9)
        f.write(bytes([data[at + len(payload) - 9] ^ 0x01]))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert path.stat().st_size == st.st_size and path.stat().st_mtime_ns == st.st_mtime_ns
    with open_log(path) as r:
        changed = topic_digests(r, topics, memo)
    assert {t for t in topics if changed[t] != good[t]} == {ODOM}
    for f in memo_dir.iterdir():  # a memo edited to claim the old digest is not used
        f.write_text(f.read_text().replace(changed[ODOM], good[ODOM]))
    with open_log(path) as r:
        assert topic_digests(r, topics, memo)[ODOM] == changed[ODOM]


def _cut_sqlite_bag(folder: Path, frac: float = 0.75) -> Path:
    from tests.test_io_recover_ros2 import _odometry_bag

    bag = _odometry_bag(folder / "bag")
    cut = folder / "cut"
    shutil.copytree(bag, cut)
    db = next(cut.glob("*.db3"))
    data = db.read_bytes()
    db.write_bytes(data[: int(len(data) * frac)])
    return cut


def test_a_cut_sqlite_bag_gives_back_every_readable_row(tmp_path: Path) -> None:
    """Cut at 75 %: --recover yields every row that sqlite can read (each row asked for on
    its own counts as the truth), the last good one before the cut included."""
    import sqlite3

    cut = _cut_sqlite_bag(tmp_path)
    with open_log(cut, recover=True) as r:
        got = [t for _, t, _ in r.raw_messages(["/odom"])]
        readable = []
        for rid in range(1, 401):
            try:
                row = r._db.execute("SELECT timestamp, data FROM messages WHERE id = ?",
                                    (rid,)).fetchone()
            except sqlite3.DatabaseError:
                continue
            if row is not None:
                readable.append(row[0])
        assert r.topics["/odom"].count == len(got)
    assert 0.6 * 400 < len(got) < 400
    assert got == readable


def test_logs_given_together_must_follow_each_other(tmp_path: Path) -> None:
    from trailmap.errors import InputError

    ts, items = scenario(False, seconds=3.0)
    half = len(items) // 2
    a = write_mcap(tmp_path / "a.mcap", ts, items[:half])
    b = write_mcap(tmp_path / "b.mcap", ts, items[half:])
    with open_log([b, a]) as r:  # parts of one recording, in any order
        assert r.message_count == len(items)
    other = write_mcap(tmp_path / "other.mcap", ts, items)  # a second drive at the same time
    with pytest.raises(InputError, match=r"a\.mcap and other\.mcap overlap in time.*one map"):
        open_log([a, other])
    ts1, items1 = scenario(True, "ros1", seconds=3.0)
    c = write_mcap(tmp_path / "c.mcap", ts1, items1[half:], profile="ros1")
    with open_log([a, c]) as r:  # a type's ROS1 and ROS2 names are one type
        assert r.message_count == half + len(items1) - half


def test_a_zero_by_zero_rgb_image_is_a_counted_corrupt_frame(tmp_path: Path) -> None:
    """An RGB topic whose images are 0x0 (width, height and data empty): each is one corrupt
    frame in the report, never a cv2 error."""
    import numpy as np

    from trailmap.io import (
        CorruptMessage,
        RGBDReport,
        decode_rgb,
        iter_rgbd_frames,
        load_trajectory,
        roles_for,
    )

    ts, items = scenario(False)
    rgb_topic = next(it.topic for it in items if it.topic.endswith("image_rect_color"))
    rgb = [it for it in items if it.topic == rgb_topic]
    for it in rgb[:2]:
        it.msg.width = it.msg.height = it.msg.step = 0
        it.msg.data = np.zeros(0, np.uint8)
    with pytest.raises(CorruptMessage, match="0x0"):
        decode_rgb(rgb[0].msg)
    path = write_mcap(tmp_path / "empty.mcap", ts, items)
    with open_log(path) as r:
        roles = roles_for(r)
        traj, _ = load_trajectory(r, roles)
        rep = RGBDReport()
        frames = list(iter_rgbd_frames(r, roles, trajectory=traj, report=rep))
    assert rep.corrupt == 2 and rep.frames == len(frames) == len(rgb) - 2


def _fifo(folder: Path, name: str = "x.mcap") -> Path:
    path = folder / name
    os.mkfifo(path)
    return path


@pytest.mark.parametrize("command", ["info", "build-map"])
@pytest.mark.parametrize("layout", ["file", "in a folder"])
def test_a_fifo_is_refused_at_once(tmp_path: Path, command: str, layout: str) -> None:
    """A named pipe called x.mcap (alone, or in a folder of logs) is refused before any open():
    in a subprocess with a timeout, so a regression fails instead of hanging."""
    import subprocess
    import sys

    if layout == "file":
        target = _fifo(tmp_path)
    else:
        target = tmp_path / "logs"
        target.mkdir()
        shutil.copyfile(SMALL, target / "a.mcap")
        _fifo(target, "b.mcap")
    args = [command, str(target)] + (["--out", str(tmp_path / "m")] if command != "info" else [])
    res = subprocess.run([sys.executable, "-m", "trailmap.cli", *args], capture_output=True,
                         text=True, timeout=120, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    lines = [x for x in res.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "FIFO" in lines[0] and lines[0].startswith("error:"), res.stderr


def test_the_cache_never_serves_a_damaged_log_for_the_intact_one_or_back(tmp_path: Path) -> None:
    """One cache for the small sample and a copy with one byte flipped in a chunk: the
    recovered build of the copy is not served to the intact log, the intact build is not
    served to the copy (which fails without --recover and leaves nothing in the cache), and
    the intact log's own entries are served to it again."""
    import re

    import numpy as np

    from trailmap.cli import app
    from trailmap.io.mapfile import load_map

    bad = tmp_path / "bad.mcap"
    flip_byte_in_chunk(SMALL, bad, 1)
    cache = tmp_path / "cache"

    def build(log: Path, out: str, *extra: str):
        res = CliRunner().invoke(app, ["build-map", str(log), "--segmenter", "labels", "--out",
                                       str(tmp_path / out), "--cache-dir", str(cache), *extra])
        return res, " ".join(res.output.split())

    def served(text: str) -> bool:
        """Whether the build's summary names anything taken from the cache."""
        return re.search(r"from cache \S+ (?!nothing)", text) is not None or bool(
            re.search(r"\d+ [\w -]+ from cache", text))

    def entries() -> set[str]:
        return {str(p.relative_to(cache)) for p in cache.rglob("*") if p.is_file()
                and "logs" not in p.relative_to(cache).parts}

    res, text = build(bad, "recovered", "--recover")
    assert res.exit_code == 0, res.output
    assert "1 damaged chunk(s) left out" in text and not served(text)
    res, text = build(SMALL, "intact")
    assert res.exit_code == 0, res.output
    assert not served(text) and "damaged" not in text
    before = entries()
    res, text = build(bad, "refused")
    assert res.exit_code == 2 and "is damaged" in text and "--recover" in text, res.output
    assert not served(text) and entries() == before
    res, text = build(SMALL, "again")
    assert res.exit_code == 0 and "map: 1 map from cache" in text, res.output
    a = load_map(tmp_path / "intact")
    b = load_map(tmp_path / "again")
    c = load_map(tmp_path / "recovered")
    np.testing.assert_array_equal(a.points, b.points)
    assert len(c.points) != len(a.points)


# --------------------------------------------------------------------------------------------
# Velodyne packets


def velodyne_packets(product: int, n_packets: int = 80, seed: int = 0):
    """Packets (N, 1206) uint8 of a VLP-16 (0x22, two firings of 16 lasers a block) or VLP-32C
    (0x28, one firing of 32), strongest return, azimuth stepping a turn, random ranges 2-60 m,
    and their host stamps (ns)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    step = 40 if product == 0x22 else 20  # 0.01 deg per block
    unit = 0.002 if product == 0x22 else 0.004
    tail = np.dtype([("usec", "<u4"), ("mode", "u1"), ("product", "u1")])
    ret = np.dtype([("d", "<u2"), ("i", "u1")])
    out = np.zeros((n_packets, 1206), np.uint8)
    stamps = np.zeros(n_packets, np.int64)
    for k in range(n_packets):
        buf = bytearray()
        for b in range(12):
            returns = np.zeros(32, ret)
            returns["d"] = np.round(rng.uniform(2.0, 60.0, 32) / unit)
            returns["i"] = rng.integers(1, 255, 32)
            az = ((k * 12 + b) * step) % 36000
            buf += struct.pack("<HH", 0xEEFF, az) + returns.tobytes()
        usec = k * 1327
        buf += np.array([(usec, 0x37, product)], tail).tobytes()
        assert len(buf) == 1206
        out[k] = np.frombuffer(bytes(buf), np.uint8)
        stamps[k] = 1_700_000_000_000_000_000 + usec * 1000
    return stamps, out


def _scan_msg(stamps, packets):
    from types import SimpleNamespace as NS

    header = NS(stamp=NS(sec=int(stamps[0] // 10**9), nanosec=int(stamps[0] % 10**9)),
                frame_id="velodyne")
    return NS(header=header, packets=[
        NS(stamp=NS(sec=int(t // 10**9), nanosec=int(t % 10**9)), data=row)
        for t, row in zip(stamps, packets, strict=True)])


@pytest.mark.parametrize("product,model,calibration", [(0x22, "VLP16", "VLP-16.yml"),
                                                       (0x28, "VLP32C", "VLP-32C.yml")])
def test_vlp_packets_decode_with_the_ros_driver_calibration(product, model, calibration) -> None:
    """By default (model detected, or given) the points are velodyne-decoder's own decoding
    with its bundled ROS driver calibration file, not its built-in model table (which sits
    millimetres off); a calibration file given as --lidar-model decodes with that file."""
    import numpy as np
    import velodyne_decoder as vd

    from trailmap.io.velodyne import decode_velodyne_scan, lidar_model_name

    stamps, packets = velodyne_packets(product)
    msg = _scan_msg(stamps, packets)

    def reference(calib) -> np.ndarray:
        cfg = vd.Config()
        cfg.min_range, cfg.max_range = 0.1, 250.0
        cfg.model = vd.Model.__members__[model]
        if calib is not None:
            cfg.calibration = calib
        vec = vd.PacketVector()
        for t, row in zip(stamps, packets, strict=True):
            vec.append(vd.VelodynePacket(t * 1e-9, row.tobytes()))
        _times, pts = vd.ScanDecoder(cfg).decode(vec)
        return np.asarray(pts, np.float32).reshape(-1, 8)

    ros = reference(vd.get_bundled_calibration(calibration))
    table = reference(None)
    for given in (None, model):
        scan = decode_velodyne_scan(msg, model=given)
        assert len(scan.points) == len(ros) > 10_000
        np.testing.assert_allclose(scan.points, ros[:, :3], atol=1e-6)
        np.testing.assert_array_equal(scan.ring, ros[:, 6].astype(np.uint16))
    off = np.linalg.norm(table[:, :3] - ros[:, :3], axis=1)
    assert np.median(off) > 1e-3  # the built-in table is not what the ROS driver gives
    # a calibration file of one's own: here the built-in table written out
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        own = Path(tmp) / "mine.yaml"
        vd.Calibration.default_calibs[vd.Model.__members__[model]].write(str(own))
        spec = lidar_model_name(str(own))
        assert spec is not None and spec.startswith("calibration:")
        mine = decode_velodyne_scan(msg, model=spec)
        np.testing.assert_allclose(mine.points, reference(vd.Calibration.read(str(own)))[:, :3],
                                   atol=1e-6)
        assert np.median(np.linalg.norm(mine.points - ros[:, :3], axis=1)) > 1e-3


def test_a_lidar_model_that_contradicts_the_packets_is_refused() -> None:
    from trailmap.errors import InputError
    from trailmap.io.velodyne import decode_velodyne_scan, lidar_model_name

    stamps, packets = velodyne_packets(0x28)
    msg = _scan_msg(stamps, packets)
    with pytest.raises(InputError, match=r"--lidar-model VLP-16 contradicts the packets.*"
                                         r"0x28 is a VLP-32C.*--lidar-model VLP-32C"):
        decode_velodyne_scan(msg, model=lidar_model_name("VLP-16"))
    assert len(decode_velodyne_scan(msg, model=lidar_model_name("VLP-32C")).points)
    for bad in ("nope.yaml", __file__.replace(".py", ".yaml")):
        with pytest.raises(InputError, match="no such calibration file"):
            lidar_model_name(bad)


# --------------------------------------------------------------------------------------------
# Bad input -> one error line, exit 2


Row = tuple[str, Callable[[Path], list[str]], str]


def _damaged_small(folder: Path) -> list[str]:
    bad = folder / "damaged.mcap"
    flip_byte_in_chunk(SMALL, bad, 1)
    return ["build-map", str(bad), "--out", str(folder / "map"), "--cache-dir",
            str(folder / "cache")]


def _cut_rosbag2(folder: Path) -> list[str]:
    return ["info", str(_cut_sqlite_bag(folder))]


def _two_drives(folder: Path) -> list[str]:
    other = folder / "other.mcap"
    shutil.copyfile(SMALL, other)
    return ["build-map", str(SMALL), str(other), "--out", str(folder / "map"), "--cache-dir",
            str(folder / "cache")]


def _fifo_log(folder: Path) -> list[str]:
    return ["info", str(_fifo(folder))]


def _packet_log(path: Path, product: int) -> Path:
    """An MCAP with 3 VelodyneScan messages on /velodyne_packets (ROS 2 CDR)."""
    import numpy as np
    from rosbags.typesys import Stores, get_typestore

    from tests.test_io_fixtures import Item
    from trailmap.io.typestore import VELODYNE_SCAN, add_velodyne_types

    ts = get_typestore(Stores.LATEST)
    add_velodyne_types(ts)
    scan_t, packet_t = ts.types[VELODYNE_SCAN], ts.types["velodyne_msgs/msg/VelodynePacket"]
    header_t, time_t = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    items = []
    for k in range(3):
        stamps, packets = velodyne_packets(product, n_packets=20, seed=k)
        stamps = stamps + k * 100_000_000

        def t(ns: int):
            return time_t(sec=int(ns // 10**9), nanosec=int(ns % 10**9))

        msg = scan_t(header=header_t(stamp=t(stamps[0]), frame_id="velodyne"),
                     packets=[packet_t(stamp=t(x), data=np.asarray(row, np.uint8))
                              for x, row in zip(stamps, packets, strict=True)])
        items.append(Item("/velodyne_packets", VELODYNE_SCAN, int(stamps[-1]), msg))
    return write_mcap(path, ts, items)


def _wrong_lidar_model(folder: Path) -> list[str]:
    log = _packet_log(folder / "vlp32c.mcap", 0x28)
    return ["info", str(log), "--lidar-model", "VLP-16"]


BAD_INPUTS: list[Row] = [
    ("damaged MCAP chunk", _damaged_small, r"damaged.*CRC.*--recover"),
    ("cut rosbag2", _cut_rosbag2, r"not a readable ROS2 bag.*--recover"),
    ("two drives as one log", _two_drives, r"overlap in time.*one map per drive"),
    ("a FIFO named x.mcap", _fifo_log, r"x\.mcap is a FIFO"),
    ("--lidar-model against the packets", _wrong_lidar_model,
     r"--lidar-model VLP-16 contradicts the packets.*VLP-32C"),
]


@pytest.mark.parametrize("name,make,pattern", BAD_INPUTS, ids=[r[0] for r in BAD_INPUTS])
def test_bad_input_rows(tmp_path: Path, name: str, make, pattern: str) -> None:
    """Each row: exit 2, one ``error:`` line matching its pattern, no traceback, and nothing in
    the folder changed (no output, no cache entry)."""
    import re

    from trailmap.cli import app

    args = make(tmp_path)
    before = sorted((str(p), p.lstat().st_size) for p in tmp_path.rglob("*"))
    res = CliRunner().invoke(app, args)
    out = res.output.strip().splitlines()
    assert res.exit_code == 2, res.output
    assert len([x for x in out if x.startswith("error:")]) == 1, res.output
    assert "Traceback" not in res.output
    assert re.search(pattern, " ".join(res.output.split())), res.output
    assert sorted((str(p), p.lstat().st_size) for p in tmp_path.rglob("*")) == before


def test_the_io_modules_import_one_another_without_a_cycle() -> None:
    """Every import between trailmap.io modules, function-level ones included, forms no
    cycle (the reader and the writer share io/typestore), and no io module is over ~600
    lines."""
    import ast
    import graphlib

    folder = Path(__file__).resolve().parents[1] / "src" / "trailmap" / "io"
    graph: dict[str, set[str]] = {}
    for path in folder.glob("*.py"):
        if path.name == "__init__.py":
            continue
        text = path.read_text()
        deps = set()
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("trailmap.io."):
                deps.add(node.module.split(".")[2])
        graph[path.stem] = deps
        assert len(text.splitlines()) < 620, path.name
    graphlib.TopologicalSorter(graph).prepare()  # raises CycleError on a cycle
    assert "reader" not in graph["writer"] and "writer" not in graph["typestore"]
