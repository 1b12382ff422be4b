"""The terrain stage's cache codec: what it gives back, how far from the origin it holds, what
it costs on disk, and the map it leads to against the float32 copies of the clouds that the
stage cache stored before (the tolerance of docs/cache.md)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from trailmap.config import PipelineConfig
from trailmap.pipeline import Pipeline, StageCache
from trailmap.pipeline.codecs import (
    _pack,
    _unpack,
    decode_terrain,
    encode_terrain,
    terrain_as_stored,
)
from trailmap.pipeline.graph import GRAPH, Codec
from trailmap.records import TerrainResult
from trailmap.terrain.cost import geometric_cost
from trailmap.terrain.params import CostParams
from trailmap.types import TerrainCloud

from .conftest import SAMPLES

SMALL = SAMPLES / "small" / "trail_small.mcap"
LABELS = {"segmenter": {"backend": "labels"}}


def _results(offset, n=5, seed=3) -> list[TerrainResult]:
    """``n`` rolling clouds (each shares most points with the one before, as the analyser's
    do) around a sensor at ``offset`` (map frame, m), with heights above a sloped ground."""
    rng = np.random.default_rng(seed)
    offset = np.asarray(offset, np.float64)
    base = rng.uniform([-6, -6, -0.3], [6, 6, 0.4], (4000, 3))
    out = []
    for i in range(n):
        keep = rng.random(len(base)) < 0.9
        fresh = rng.uniform([-6, -6, -0.3], [6, 6, 0.4], (400, 3))
        pts = np.concatenate([base[keep], fresh]) + offset
        ground = 0.02 * (pts[:, 0] - offset[0])
        h = np.abs(pts[:, 2] - offset[2] - ground) + rng.uniform(0, 1e-4, len(pts))
        pose = np.eye(4)
        pose[:3, 3] = offset + np.array([0.1 * i, 0.0, 0.8])
        scan = rng.uniform(-20, 20, (300, 3)).astype(np.float32) + offset.astype(np.float32)
        out.append(TerrainResult(1000 + i, TerrainCloud(1000 + i, "map", pts, h),
                                 geometric_cost(h), pose, True, i == 0, len(pts) + 7,
                                 None if i == 2 else scan))
        base = np.concatenate([base[keep], fresh])
    return out


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (5000.0, -5000.0, 120.0),
                                    (512_345.6, 5_412_345.2, 310.0)])
def test_round_trip_to_the_millimetre_at_any_distance(offset):
    """Points the nearest whole millimetre of the analyser's (within 0.5 mm, at any distance
    from the map origin), heights the nearest whole millimetre, the rest as it was; a chunk
    decodes each result as it alone does (and as ``terrain_as_stored`` gives it)."""
    results = _results(offset)
    cost = CostParams()
    back = decode_terrain(encode_terrain(results), cost)
    assert len(back) == len(results)
    for a, b in zip(results, back, strict=True):
        err = np.abs(b.cloud.points - a.cloud.points).max()
        assert err <= 0.0005 + 1e-9, err
        assert np.array_equal(np.rint(b.cloud.points * 1000), np.rint(a.cloud.points * 1000))
        assert np.array_equal(np.rint(b.cloud.height * 1000), np.rint(a.cloud.height * 1000))
        assert np.abs(b.cloud.height - a.cloud.height).max() <= 0.0005 + 1e-12
        assert np.array_equal(b.cost, geometric_cost(b.cloud.height, cost))
        assert (b.stamp_ns, b.deskewed, b.reset, b.n_points) == (
            a.stamp_ns, a.deskewed, a.reset, a.n_points)
        assert np.array_equal(b.sensor_pose, a.sensor_pose)
        assert (b.scan is None) == (a.scan is None)
        if a.scan is not None:
            assert np.array_equal(b.scan, a.scan) and b.scan.dtype == np.float32
        for alone in (decode_terrain(encode_terrain([a]), cost)[0], terrain_as_stored(a, cost)):
            assert np.array_equal(alone.cloud.points, b.cloud.points)
            assert np.array_equal(alone.cloud.height, b.cloud.height)
            assert np.array_equal(alone.cost, b.cost)
            assert np.array_equal(alone.sensor_pose, b.sensor_pose)
            assert (alone.scan is None) == (b.scan is None)


def test_empty_clouds_and_an_empty_chunk_round_trip():
    empty = dataclasses.replace(_results((0, 0, 0), n=1)[0],
                                cloud=TerrainCloud(5, "map", np.zeros((0, 3)), np.zeros(0)),
                                cost=np.zeros(0), scan=None)
    full = _results((0, 0, 0), n=1)[0]
    back = decode_terrain(encode_terrain([empty, full, empty]), CostParams())
    assert [len(r.cloud) for r in back] == [0, len(full.cloud), 0]
    assert decode_terrain(encode_terrain([]), CostParams()) == []
    with pytest.raises(ValueError, match="finite"):
        bad = full.cloud.height.copy()
        bad[3] = np.nan
        encode_terrain([dataclasses.replace(full, cloud=TerrainCloud(
            full.stamp_ns, "map", full.cloud.points, bad))])


# the codec the stage used before (float32 copies of every cloud, stacked, uncompressed), as
# the reference of the size and map tests
def _float32_encode(results):
    return _pack([
        {"stamp_ns": np.int64(r.stamp_ns), "sensor_pose": np.asarray(r.sensor_pose),
         "deskewed": np.bool_(r.deskewed), "reset": np.bool_(r.reset),
         "n_points": np.int64(r.n_points),
         "points": np.asarray(r.cloud.points, np.float32).reshape(-1, 3),
         "height": np.asarray(r.cloud.height, np.float32),
         "has_scan": np.bool_(r.scan is not None),
         "scan": np.zeros((0, 3), np.float32) if r.scan is None else r.scan}
        for r in results], ragged=("points", "height", "scan"))  # fmt: skip


def _float32_decode(arrays, cost, frame_id="map"):
    out = []
    for r in _unpack(arrays):
        h = r["height"].astype(np.float64)
        out.append(TerrainResult(
            int(r["stamp_ns"]), TerrainCloud(int(r["stamp_ns"]), frame_id,
                                             r["points"].astype(np.float64), h),
            geometric_cost(h, cost), r["sensor_pose"], bool(r["deskewed"]), bool(r["reset"]),
            int(r["n_points"]), r["scan"] if bool(r["has_scan"]) else None))
    return out


def _build(tmp_path, name, graph=GRAPH, parallel=True):
    cfg = PipelineConfig.model_validate(LABELS)
    cache = tmp_path / f"cache-{name}"
    Pipeline(cfg, cache=cache, graph=graph, parallel=parallel).build_map(SMALL, tmp_path / name)
    with np.load(tmp_path / name / "map.npz") as z:
        arrays = {k: z[k] for k in z.files}
    entries = {e.stage: e for e in StageCache(cache).entries()}
    return arrays, entries


def test_the_map_is_within_the_stated_tolerance_of_the_float32_clouds_map(tmp_path):
    """The sample's map with the compact terrain cache against one with float32 copies of
    every cloud (the codec before): the tolerance docs/cache.md states. The voxels that only
    one map has are at most 0.1 % of them; in the others labels, observations and Cs are equal
    in at least 99.9 %, unknown Cg (NaN) in the same voxels; |delta Cg| at most 0.005 on
    average and 0.05 at the 99th percentile (the nearest terrain point of a fused point may
    change with a point moved by up to 0.5 mm). And the terrain entry a small part of the
    float32 one's size (which stores each cloud point of every scan in 16 bytes)."""
    float32 = GRAPH.with_stage(dataclasses.replace(
        GRAPH["terrain"], codec=Codec(_float32_encode, _float32_decode)))
    a, compact = _build(tmp_path, "compact")
    # in one process: the terrain stage's own float64 clouds to the float32 codec
    b, reference = _build(tmp_path, "float32", float32, parallel=False)
    assert a.keys() == b.keys()
    for k in ("format", "format_version", "frame_id", "start", "weight"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    where_a = {tuple(p): i for i, p in enumerate(a["points"].tolist())}
    pairs = np.array([(where_a[p], j) for j, p in enumerate(map(tuple, b["points"].tolist()))
                      if p in where_a])
    ia, ib = pairs.T
    only = len(a["points"]) + len(b["points"]) - 2 * len(pairs)
    assert only <= 0.001 * len(b["points"]) and len(pairs) > 1000
    for k in ("labels", "observations", "semantic_cost"):
        assert np.count_nonzero(a[k][ia] != b[k][ib]) <= 0.001 * len(pairs), k
    ga, gb = a["geometric_cost"][ia], b["geometric_cost"][ib]
    np.testing.assert_array_equal(np.isfinite(ga), np.isfinite(gb))
    d = np.abs(ga - gb)[np.isfinite(ga)]
    assert d.mean() <= 0.005 and np.quantile(d, 0.99) <= 0.05
    assert d.max() > 0  # the rounding does show

    cost = PipelineConfig().terrain.cost
    points = sum(len(r.cloud) for arrays in reference["terrain"].iter_chunks()
                 for r in _float32_decode(arrays, cost))
    size_compact = compact["terrain"].info().size_bytes
    size_float32 = reference["terrain"].info().size_bytes
    assert size_float32 > 16 * points  # what the float32 codec costs
    assert size_compact < 2.0 * points  # bytes per cloud point (of every scan)
    assert size_compact * 8 < size_float32


def test_a_chunk_wider_than_the_packed_keys_decodes_the_same(monkeypatch):
    """A chunk spanning more than the packed pool keys hold (rows compared as rows)."""
    from trailmap.pipeline import codecs

    results = _results((5000.0, -5000.0, 120.0))
    packed = decode_terrain(encode_terrain(results), CostParams())
    monkeypatch.setattr(codecs, "_KEY_BITS", 4)
    wide = decode_terrain(encode_terrain(results), CostParams())
    for a, b in zip(packed, wide, strict=True):
        assert np.array_equal(a.cloud.points, b.cloud.points)
        assert np.array_equal(a.cloud.height, b.cloud.height)
