"""Raw HDL-32E packets end to end: the simulator records the same scene as PointCloud2 and as
velodyne_msgs/VelodyneScan; decoded (velodyne-decoder) they give the same scans to within the
packet format's resolution (2 mm range, 0.01 deg azimuth), in ROS1 bags, ROS2 MCAP and
rosbag2; roles and info find the packets with no flags."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from tests.test_io_fixtures import write_mcap
from trailmap.errors import InputError
from trailmap.io import inspect_log, iter_lidar_scans, open_log, roles_for
from trailmap.io.velodyne import (
    HDL32E_ELEVATIONS_DEG,
    HDL32E_LASER_OF_RING,
    HDL32E_RING_OF_LASER,
    VELODYNE_SCAN,
    decode_velodyne_scan,
    encode_hdl32e,
    lidar_model_name,
)
from trailmap.sim.config import LidarConfig, SimConfig
from trailmap.sim.record import Output, simulate

FORMATS = {"mcap": "pk.mcap", "ros1": "pk.bag", "ros2": "pk"}


def _sim(lidar: dict) -> SimConfig:
    base = SimConfig().model_dump()
    base["lidar"].update(lidar)
    base["camera"].update(rate_hz=2.0, width=64, height=36)
    return SimConfig.model_validate(base)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory, tiny_world, robot):
    root = tmp_path_factory.mktemp("packets")
    simulate(
        tiny_world,
        _sim({"laser_model": "hdl32e"}),
        robot,
        "tiny",
        4,
        0.3,
        [Output(root / "pts.mcap", "mcap")],
    )
    simulate(
        tiny_world,
        _sim({"packets": True}),
        robot,
        "tiny",
        4,
        0.3,
        [Output(root / name, fmt) for fmt, name in FORMATS.items()],
    )
    return root


def _scans(path, **kw):
    with open_log(path) as reader:
        roles = roles_for(reader, **kw)
        return roles, list(iter_lidar_scans(reader, roles))


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_points_and_packets_give_the_same_scans(recordings, fmt: str) -> None:
    _, points = _scans(recordings / "pts.mcap")
    roles, packets = _scans(recordings / FORMATS[fmt])
    assert roles.get("lidar") == "/velodyne_packets"  # detected, no flag
    assert len(points) == len(packets) == 3
    for a, b in zip(points, packets, strict=True):
        assert a.stamp_ns == b.stamp_ns and b.frame_id == "velodyne"
        assert len(a.points) == len(b.points) > 40_000
        dist, j = cKDTree(b.points).query(a.points)
        assert len(np.unique(j)) == len(j)  # one to one
        # 2 mm range steps: 1 mm; the azimuth is exact at 0.01 deg, float32 rounding aside
        assert dist.max() < 1.2e-3
        r = np.linalg.norm(a.points, axis=1)
        assert np.abs(np.linalg.norm(b.points[j], axis=1) - r).max() <= 1.0e-3 + 1e-5
        np.testing.assert_array_equal(a.ring, b.ring[j])
        assert np.abs(a.intensity - b.intensity[j]).max() <= 0.5 + 1e-4  # uint8 in the packet
        # the decoder times firings 46.08 us apart, the simulated columns are 44.4 us apart
        assert np.abs(a.time - b.time[j]).max() < 3e-5
        assert b.time.min() >= 0 and b.time.max() < 0.1


def test_info_and_overrides_on_a_packet_recording(recordings) -> None:
    info = inspect_log(recordings / "pk.bag")
    row = next(r for r in info.topics if r.name == "/velodyne_packets")
    assert row.roles == ["lidar"] and row.encoding == "HDL-32E"
    assert row.details == "HDL-32E packets, 188 per scan"
    assert row.fields == ["x", "y", "z", "intensity", "ring", "time"]
    assert not any("lidar" in w or "deskew" in w for w in info.warnings)
    # the model given by hand decodes the same; a wrong model name is refused in one line
    _, given = _scans(recordings / "pk.mcap", lidar_model="hdl-32e")
    _, auto = _scans(recordings / "pk.mcap")
    np.testing.assert_array_equal(given[0].points, auto[0].points)
    with pytest.raises(InputError, match="--lidar-model 'HDL-33'"):
        lidar_model_name("HDL-33")


def test_packets_decode_without_a_message_definition(recordings, tmp_path) -> None:
    """A log that names velodyne_msgs/VelodyneScan but carries no definition still decodes
    (the type is registered)."""
    from tests.test_io_fixtures import Item, store

    with open_log(recordings / "pk.mcap") as reader:
        m = reader.first_message("/velodyne_packets")
    ts = store(False)
    path = write_mcap(
        tmp_path / "bare.mcap",
        ts,
        [Item("/velodyne_packets", VELODYNE_SCAN, m.log_time_ns, m.msg)],
        schema_override={"/velodyne_packets": (VELODYNE_SCAN, "ros2msg", b"")},
    )
    with open_log(path) as reader:
        assert reader.topics["/velodyne_packets"].decodable
        scan = decode_velodyne_scan(reader.first_message("/velodyne_packets").msg)
    assert len(scan.points) > 40_000


def test_encoder_layout() -> None:
    """The packet bytes follow the HDL-32E manual: 12 blocks of 0xFFEE, azimuth (0.01 deg),
    32 x (distance 2 mm, intensity); then the microsecond timestamp, 0x37, 0x21."""
    assert HDL32E_ELEVATIONS_DEG[:4] == (-30.67, -9.33, -29.33, -8.0)
    assert HDL32E_RING_OF_LASER[HDL32E_LASER_OF_RING].tolist() == list(range(32))
    cols = np.array([0, 0, 13])
    lasers = np.array([0, 31, 5])
    az = np.arange(14) * 0.16 + 359.84
    times = 3_600_000_000_000 + np.arange(14) * 44_444
    stamps, packets = encode_hdl32e(
        cols, lasers, np.array([1.0, 2.5, 131.07]), np.array([9.4, 255.0, 0.2]), az, times
    )
    assert packets.shape == (2, 1206) and stamps.tolist() == [times[0], times[12]]
    p = packets[0]
    assert p[:2].tolist() == [0xFF, 0xEE] and p[100:102].tolist() == [0xFF, 0xEE]
    assert int.from_bytes(p[2:4].tobytes(), "little") == 35984  # 359.84 deg
    assert int.from_bytes(p[102:104].tobytes(), "little") == 0  # wrapped to 0.00 deg
    assert int.from_bytes(p[4:6].tobytes(), "little") == 500 and p[6] == 9  # 1 m, 2 mm units
    assert int.from_bytes(p[4 + 31 * 3 : 6 + 31 * 3].tobytes(), "little") == 1250
    assert p[1200:1206].tolist() == [0, 0, 0, 0, 0x37, 0x21]  # 0 us past the hour
    q = packets[1]
    assert int.from_bytes(q[4 + 100 + 15 : 6 + 100 + 15].tobytes(), "little") == 65535
    assert q[200:202].tolist() == [0xFF, 0xEE]  # padding blocks, no returns
    assert not q[204:300].any()


def test_packet_config_is_checked() -> None:
    with pytest.raises(ValueError, match="hdl32e laser model has 32 rings"):
        LidarConfig(packets=True, rings=16)
    with pytest.raises(ValueError, match="use laser_model hdl32e"):
        LidarConfig(packets=True, laser_model="even")
    with pytest.raises(ValueError, match=r"0\.01 deg dividing 360"):
        LidarConfig(packets=True, azimuth_step_deg=0.165)
    assert LidarConfig().model() == "even" and LidarConfig(packets=True).model() == "hdl32e"


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_points_and_packets_give_the_same_terrain_clouds(recordings, fmt: str) -> None:
    """Through the terrain stage: point counts within 1 %, positions to within the packet
    resolution (median nearest-neighbour 2 mm; the 5 cm leaf means move where a point crosses
    a leaf border, so p99 3 cm) and heights above ground within 1 cm for 99 % of the points."""
    from trailmap.config import PipelineConfig
    from trailmap.pipeline import Pipeline

    def clouds(path):
        out = []
        with Pipeline(PipelineConfig()) as pipe:
            pipe.terrain(path, None, truth=False, on_result=out.append)
        return out

    points, packets = clouds(recordings / "pts.mcap"), clouds(recordings / FORMATS[fmt])
    assert len(points) == len(packets) >= 2
    for a, b in zip(points, packets, strict=True):
        assert abs(len(a.cloud) - len(b.cloud)) <= 0.01 * len(a.cloud)
        d, i = cKDTree(a.cloud.points).query(b.cloud.points)
        assert np.median(d) < 0.002 and np.percentile(d, 99) < 0.03
        assert np.mean(np.abs(b.cloud.height - a.cloud.height[i]) < 0.01) > 0.99


def test_a_wrong_lidar_model_fails_the_build_in_one_line(recordings, tmp_path) -> None:
    """The scans are decoded ahead of the terrain stage, in a thread of their own: a model that
    contradicts the packets still ends the build with the one-line error, and no map."""
    from typer.testing import CliRunner

    from trailmap.cli import app

    out = tmp_path / "map"
    result = CliRunner().invoke(app, ["build-map", str(recordings / "pk.mcap"), "--segmenter",
                                      "labels", "--lidar-model", "VLP-16", "--out", str(out),
                                      "--no-cache"])
    assert result.exit_code == 2, result.output
    errors = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in result.output, result.output
    assert "--lidar-model VLP-16 contradicts the packets" in " ".join(result.output.split())
    assert not out.exists()
