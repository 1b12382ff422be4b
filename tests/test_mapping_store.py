"""The map folder: save / load round trip, PLY for Open3D, MCAP for Foxglove, atomic writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from trailmap.classes import color_lut_rgb
from trailmap.errors import InputError
from trailmap.io.mapfile import (
    MAP_TOPIC,
    load_map,
    load_map_meta,
    save_map,
)
from trailmap.types import TraversabilityMap

STAMP = 1_700_000_123_000_000_000


def small_map(n: int = 500, seed: int = 3, start: bool = True) -> TraversabilityMap:
    rng = np.random.default_rng(seed)
    pose = None
    if start:
        pose = np.eye(4)
        pose[:3, 3] = (1.5, -2.0, 0.25)
    return TraversabilityMap(
        points=rng.uniform(-20, 20, (n, 3)),
        semantic_cost=rng.random(n).astype(np.float32),
        geometric_cost=rng.random(n),
        labels=rng.choice(np.array([0, 1, 2, 5, 7, 255], dtype=np.uint8), n),
        observations=rng.integers(1, 50, n).astype(np.int32),
        weight=0.6,
        frame_id="map",
        start=pose,
    )


def leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


def test_round_trip_keeps_every_array(tmp_path):
    m = small_map()
    folder = save_map(m, tmp_path / "map", stamp_ns=STAMP, meta={"log": "x.mcap"})
    assert sorted(p.name for p in folder.iterdir()) == [
        "map.mcap", "map.npz", "map.ply", "meta.json",
    ]  # fmt: skip
    for source in (folder, folder / "map.npz"):
        back = load_map(source)
        for name in ("points", "semantic_cost", "geometric_cost", "labels", "observations"):
            a, b = getattr(m, name), getattr(back, name)
            assert b.dtype == a.dtype, name
            np.testing.assert_array_equal(b, a, err_msg=name)
        assert back.weight == m.weight and back.frame_id == "map"
        np.testing.assert_array_equal(back.start, m.start)
    meta = load_map_meta(folder)
    assert meta["stamp_ns"] == STAMP and meta["points"] == len(m) and meta["log"] == "x.mcap"
    assert meta["format"] == "trailmap-map" and meta["weight"] == 0.6
    assert sum(meta["class_counts"].values()) == len(m)
    assert leftovers(tmp_path) == []


def test_map_without_start_round_trips_as_none(tmp_path):
    back = load_map(save_map(small_map(start=False), tmp_path / "m"))
    assert back.start is None


def test_ply_loads_in_open3d_with_every_field(tmp_path):
    m = small_map(n=777)
    folder = save_map(m, tmp_path / "map")
    legacy = o3d.io.read_point_cloud(str(folder / "map.ply"))
    assert len(legacy.points) == 777
    np.testing.assert_allclose(np.asarray(legacy.points), m.points)
    pc = o3d.t.io.read_point_cloud(str(folder / "map.ply"))
    attrs = pc.point
    assert len(attrs["positions"]) == 777
    np.testing.assert_array_equal(attrs["label"].numpy().ravel(), m.labels)
    np.testing.assert_array_equal(attrs["observations"].numpy().ravel(), m.observations)
    np.testing.assert_allclose(attrs["semantic_cost"].numpy().ravel(), m.semantic_cost, atol=1e-6)
    np.testing.assert_allclose(attrs["geometric_cost"].numpy().ravel(), m.geometric_cost, atol=1e-6)
    np.testing.assert_allclose(
        attrs["traversability"].numpy().ravel(), m.traversability(), atol=1e-6
    )
    np.testing.assert_array_equal(attrs["colors"].numpy(), color_lut_rgb()[m.labels])


def _cloud_fields(msg) -> dict[str, np.ndarray]:
    kinds = {2: "u1", 6: "<u4", 7: "<f4"}
    dt = np.dtype(
        {
            "names": [f.name for f in msg.fields],
            "formats": [kinds[f.datatype] for f in msg.fields],
            "offsets": [f.offset for f in msg.fields],
            "itemsize": msg.point_step,
        }
    )
    arr = np.frombuffer(bytes(msg.data), dtype=dt, count=msg.width)
    return {name: arr[name] for name in dt.names}


def test_map_mcap_decodes_with_both_readers(tmp_path):
    m = small_map(n=300)
    folder = save_map(m, tmp_path / "map", stamp_ns=STAMP)
    store = get_typestore(Stores.ROS2_HUMBLE)
    with AnyReader([folder / "map.mcap"], default_typestore=store) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types == {
            MAP_TOPIC: "sensor_msgs/msg/PointCloud2",
            "/tf_static": "tf2_msgs/msg/TFMessage",
        }
        msgs = {c.topic: reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()}
    cloud = msgs[MAP_TOPIC]
    assert cloud.header.frame_id == "map" and cloud.width == 300
    assert cloud.header.stamp.sec * 10**9 + cloud.header.stamp.nanosec == STAMP
    f = _cloud_fields(cloud)
    assert set(f) == {
        "x", "y", "z", "semantic_cost", "geometric_cost", "traversability", "rgb",
        "observations", "label",
    }  # fmt: skip
    np.testing.assert_allclose(np.c_[f["x"], f["y"], f["z"]], m.points, atol=1e-5)
    np.testing.assert_allclose(f["traversability"], m.traversability(), atol=1e-6)
    np.testing.assert_array_equal(f["label"], m.labels)
    np.testing.assert_array_equal(f["observations"], m.observations)
    rgb = f["rgb"].view("<u4")
    lut = color_lut_rgb()[m.labels].astype(np.uint32)
    np.testing.assert_array_equal(rgb, (lut[:, 0] << 16) | (lut[:, 1] << 8) | lut[:, 2])
    tf = msgs["/tf_static"].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("map", "odom")
    assert tf.transform.rotation.w == 1.0
    with open(folder / "map.mcap", "rb") as fh:
        decoded = {
            ch.topic: dec
            for _, ch, _, dec in make_reader(
                fh, decoder_factories=[DecoderFactory()]
            ).iter_decoded_messages()
        }
    assert decoded[MAP_TOPIC].width == 300
    assert [x.name for x in decoded[MAP_TOPIC].fields][:3] == ["x", "y", "z"]


def test_empty_map_saves_and_loads(tmp_path):
    e = TraversabilityMap(
        np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0, np.uint8), np.zeros(0, np.int32)
    )
    back = load_map(save_map(e, tmp_path / "empty"))
    assert len(back) == 0
    pc = o3d.t.io.read_point_cloud(str(tmp_path / "empty" / "map.ply"))
    assert len(pc.point["positions"]) == 0


def test_failed_save_leaves_nothing_and_keeps_the_old_map(tmp_path):
    old = small_map(n=50, seed=1)
    save_map(old, tmp_path / "map")
    with pytest.raises(TypeError):  # meta.json is written last, after every other file
        save_map(small_map(n=80, seed=2), tmp_path / "map", meta={"bad": object()})
    assert leftovers(tmp_path) == []
    np.testing.assert_array_equal(load_map(tmp_path / "map").points, old.points)
    with pytest.raises(TypeError):
        save_map(small_map(), tmp_path / "fresh", meta={"bad": {1, 2}})
    assert not (tmp_path / "fresh").exists() and leftovers(tmp_path) == []


def test_save_replaces_an_old_map_and_refuses_other_folders(tmp_path):
    save_map(small_map(n=50), tmp_path / "map")
    save_map(small_map(n=60), tmp_path / "map")
    assert len(load_map(tmp_path / "map")) == 60 and leftovers(tmp_path) == []
    other = tmp_path / "photos"
    other.mkdir()
    (other / "keep.jpg").write_bytes(b"x")
    with pytest.raises(InputError, match="not a trailmap map folder"):
        save_map(small_map(), other)
    assert (other / "keep.jpg").exists()


def test_save_rejects_arrays_that_do_not_make_a_map(tmp_path):
    m = small_map(n=20)
    bad_cost = m.semantic_cost.copy()
    bad_cost[3] = np.nan
    bad = TraversabilityMap(m.points, bad_cost, m.geometric_cost, m.labels, m.observations)
    with pytest.raises(ValueError, match="NaN"):
        save_map(bad, tmp_path / "m")
    assert not (tmp_path / "m").exists() and leftovers(tmp_path) == []


def _write_npz(path: Path, **arrays) -> Path:
    base = {
        "format": np.array("trailmap-map"),
        "points": np.zeros((4, 3)),
        "semantic_cost": np.zeros(4),
        "geometric_cost": np.zeros(4),
        "labels": np.zeros(4, np.uint8),
        "observations": np.ones(4, np.int32),
    }
    base.update(arrays)
    base = {k: v for k, v in base.items() if v is not None}
    path.mkdir()
    np.savez(path / "map.npz", **base)
    return path


@pytest.mark.parametrize(
    ("arrays", "message"),
    [
        ({"semantic_cost": np.zeros(3)}, "semantic_cost has shape"),
        ({"geometric_cost": np.array([0.0, np.nan, 0.0, 0.0])}, "geometric_cost holds 1 NaN"),
        ({"semantic_cost": np.array([0.0, 1.5, 0.0, 0.0])}, r"must lie in \[0, 1\]"),
        ({"points": np.zeros((4, 2))}, r"points must be an \(N, 3\) array"),
        ({"points": np.full((4, 3), np.inf)}, "non-finite"),
        ({"labels": np.full(4, 0.5)}, "integer class ids"),
        ({"observations": None}, "lacks the array"),
        ({"format": None}, "no 'trailmap-map' format tag"),
        ({"start": np.eye(3)}, "4x4"),
    ],
)
def test_load_rejects_bad_maps_in_one_line(tmp_path, arrays, message):
    folder = _write_npz(tmp_path / "m", **arrays)
    with pytest.raises(InputError, match=message) as info:
        load_map(folder)
    assert "\n" not in str(info.value) and "map.npz" in str(info.value)


def test_load_rejects_missing_and_foreign_paths(tmp_path):
    with pytest.raises(InputError, match="map not found"):
        load_map(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="not a trailmap map folder"):
        load_map(tmp_path / "empty")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file at all")
    with pytest.raises(InputError, match="not a readable trailmap map"):
        load_map(junk)
    (tmp_path / "meta_only").mkdir()
    (tmp_path / "meta_only" / "meta.json").write_text(json.dumps({"points": 3}))
    with pytest.raises(InputError, match=r"no map\.npz"):
        load_map(tmp_path / "meta_only")
