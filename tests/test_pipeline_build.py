"""`trailmap build-map` end to end on the small sample recording, checked against its ground
truth, planned on with `trailmap plan`, and its one-line errors for unusable inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from typer.testing import CliRunner

from trailmap.classes import TrailClass
from trailmap.cli import app
from trailmap.config import PipelineConfig
from trailmap.errors import InputError
from trailmap.io import (
    RGBDReport,
    ScanReport,
    iter_rgbd_frames,
    iter_sensor_frames,
    load_trajectory,
    open_log,
    roles_for,
)
from trailmap.io.mapfile import load_map
from trailmap.mapping.fusion import pair_keyframes
from trailmap.mapping.params import MappingParams, RegistrationParams
from trailmap.perception.params import SegmenterParams
from trailmap.pipeline import Pipeline
from trailmap.pipeline.outputs import BUILD_JSON, CLASS_PNG, CONFIG_YAML, TRAVERSABILITY_PNG
from trailmap.sim.truth import OBSTACLE_CLASSES, load_ground_truth
from trailmap.terrain.stage import TerrainResult
from trailmap.types import SemanticCloud, TerrainCloud

runner = CliRunner()
SMALL = Path(__file__).resolve().parents[1] / "data" / "samples" / "small" / "trail_small.mcap"
RGB_TOPIC = "/zed2i/zed_node/rgb/image_rect_color"
LIDAR_TOPIC = "/velodyne_points"
LABELS_TOPIC = "/zed2i/zed_node/semantic/labels"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The small sample's map, built once through the CLI with the ground-truth labels."""
    out = tmp_path_factory.mktemp("build") / "map"
    result = runner.invoke(app, ["build-map", str(SMALL), "--segmenter", "labels",
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out, result.output


@pytest.fixture(scope="module")
def trajectory():
    with open_log(SMALL) as reader:
        return load_trajectory(reader, roles_for(reader))[0]


def test_build_map_writes_a_map_folder(built, trajectory):
    out, output = built
    tmap = load_map(out)
    assert len(tmap) > 3000 and tmap.frame_id == "map" and tmap.weight == 0.75
    np.testing.assert_allclose(tmap.start, trajectory.transforms_at([trajectory.start_ns])[0])
    for name in ("map.npz", "map.ply", "map.mcap", "meta.json", CLASS_PNG, TRAVERSABILITY_PNG,
                 BUILD_JSON, CONFIG_YAML):
        assert (out / name).is_file(), name
    report = json.loads((out / BUILD_JSON).read_text())
    # keyframe selection by motion is on by default (0.3 m / 10 deg): fewer frames are fused
    sel = report["keyframe_selection"]
    assert report["frames_read"] == 20 and report["frames_used"] == sel["used"] < 20
    assert {k: sel[k] for k in ("distance_m", "angle_deg", "enabled")} == {
        "distance_m": 0.3, "angle_deg": 10.0, "enabled": True}
    assert sel["used"] + sel["skipped"] == 20 and sel["used"] >= 5
    assert report["frames_dropped"]["not a keyframe (motion)"] == sel["skipped"]
    assert report["map_points"] == len(tmap)
    assert len(report["keyframes"]) == sel["used"]
    icp = report["icp"]  # every sweep is registered, whichever frames are fused
    assert icp["registrations"] == 50 and icp["between_keyframes"] == 0
    assert icp["runs"] == icp["accepted"] >= 40 and icp["mean_fitness"] > 0.8
    # the correction stays small: the simulator's odometry drifts by millimetres per metre
    assert icp["final_correction_m"] < 0.2
    # build.json is written by the write stage itself: its time is in the summary only
    assert set(report["stage_seconds"]) >= {"read", "perception", "terrain", "registration",
                                             "fusion", "map"}
    # Cs and Cg kept apart: T at another w is not a rescaling of T at the built w
    assert not np.allclose(tmap.semantic_cost, tmap.geometric_cost)
    for word in ("map points", "ICP", "traversable", "map.png"):
        assert word in output


def test_map_agrees_with_the_ground_truth(built):
    tmap = load_map(built[0])
    r = load_ground_truth(SMALL).raster
    i, j, inside = r.lookup(tmap.points[:, :2])
    top, ground = r.top_class[i, j], r.ground_class[i, j]
    rise = tmap.points[:, 2] - r.ground_height[i, j]
    cost = 1.0 - tmap.traversability()
    bare = inside & (top == ground) & (rise < 0.1)
    trail = bare & np.isin(ground, [TrailClass.TRAIL, TrailClass.ROUGH_TRAIL])
    grass = bare & (ground == TrailClass.GRASS)
    assert trail.sum() > 300 and grass.sum() > 300
    assert np.mean(cost[trail] < np.median(cost[grass])) > 0.9
    obstacle = inside & np.isin(top, OBSTACLE_CLASSES) & (rise > 0.15)
    assert obstacle.sum() > 50
    assert np.mean(tmap.traversability()[obstacle] < 0.25) > 0.8
    assert np.mean(tmap.labels[inside] == top[inside]) > 0.85


def test_plan_works_on_the_built_map(built, trajectory, tmp_path):
    out, _ = built
    tmap = load_map(out)
    ahead = trajectory.positions[-1] - trajectory.positions[0]
    ahead /= np.linalg.norm(ahead)
    ok = np.flatnonzero(tmap.traversability() >= 0.5)
    goal = tmap.points[ok[np.argmax((tmap.points[ok] - trajectory.positions[0]) @ ahead)]]
    result = runner.invoke(app, ["plan", "--map", str(out), "--goal", *map(str, goal),
                                 "--iterations", "3000", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert plan["reached"] and plan["length_m"] > 5.0 and plan["on_trail_fraction"] > 0.5


def test_weight_and_odometry_only(tmp_path):
    cfg = PipelineConfig(
        segmenter=SegmenterParams(backend="labels"),
        fusion={"weight": 0.5},
        mapping=MappingParams(registration=RegistrationParams(enabled=False)),
    )
    with Pipeline(cfg) as pipe:
        report = pipe.build_map(SMALL, tmp_path / "map").report
    tmap = load_map(tmp_path / "map")
    assert tmap.weight == 0.5 and report["weight"] == 0.5
    # The stored weight is the default blend, and the blend does depend on it.
    np.testing.assert_array_equal(tmap.traversability(), tmap.traversability(0.5))
    assert not np.allclose(tmap.traversability(0.0), tmap.traversability(1.0))
    keyframes = json.loads((tmp_path / "map" / BUILD_JSON).read_text())["keyframes"]
    assert {k["reason"] for k in keyframes} == {"disabled"}
    assert all(np.array_equal(k["correction"], np.eye(4)) for k in keyframes)
    assert report["icp"]["runs"] == 0 and report["icp"]["final_correction_m"] == 0.0
    assert report["icp"]["enabled"] is False and report["icp"]["mean_fitness"] is None


def _copy_without(src: Path, dst: Path, drop: set[str], edit=None) -> Path:
    """A copy of an MCAP recording without the topics in ``drop``; ``edit(topic, log_time,
    data)``: each message's bytes as written (None: left out)."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        writer = Writer(g)
        writer.start(reader.get_header().profile, "test")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, msg in reader.iter_messages():
            if channel.topic in drop:
                continue
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding,
                                                            schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
            data = msg.data if edit is None else edit(channel.topic, msg.log_time, msg.data)
            if data is not None:
                writer.add_message(channels[channel.id], msg.log_time, data, msg.publish_time)
        writer.finish()
    return dst


@pytest.mark.parametrize(
    ("drop", "args", "words"),
    [
        ({RGB_TOPIC}, ["--segmenter", "labels"], ["no rgb topic", "--rgb-topic"]),
        ({LIDAR_TOPIC}, ["--segmenter", "labels"], ["no lidar topic", "--lidar-topic"]),
        ({LABELS_TOPIC}, ["--segmenter", "labels"], ["labels", "--labels-topic"]),
        (set(), ["--model", "no/trailnet.pt"], ["no/trailnet.pt", "model file not found"]),
    ],
)
def test_unusable_inputs_give_one_line_errors(tmp_path, drop, args, words):
    log = _copy_without(SMALL, tmp_path / "log.mcap", drop) if drop else SMALL
    result = runner.invoke(app, ["build-map", str(log), "--out", str(tmp_path / "map"), *args])
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, result.output
    text = " ".join(result.output.split())
    for word in words:
        assert word in text
    assert not (tmp_path / "map").exists()


def _semantic(stamp: int) -> SemanticCloud:
    return SemanticCloud(stamp, "map", np.zeros((0, 3)), np.zeros(0, np.uint8))


def _terrain(stamp: int) -> TerrainResult:
    cloud = TerrainCloud(stamp, "map", np.zeros((0, 3)), np.zeros(0))
    return TerrainResult(stamp, cloud, np.zeros(0), np.eye(4), False, False, 0)


def test_pairing_takes_the_terrain_cloud_nearest_in_time():
    ms = 1_000_000
    frames = [_semantic(s * ms) for s in (0, 100, 140, 450, 520)]
    clouds = [_terrain(s * ms) for s in (10, 90, 200, 600, 700)]
    dropped: dict[str, int] = {}
    pairs = list(pair_keyframes(iter(frames), iter(clouds), 0.1, dropped))
    assert [(f.stamp_ns // ms, t.stamp_ns // ms) for f, t in pairs] == [
        (0, 10), (100, 90), (140, 90), (520, 600)
    ]
    assert dropped == {"no terrain cloud in time": 1}  # 450: 150 ms from the nearest (600)


def test_parallel_branches_build_the_same_map_as_a_serial_run():
    """The camera and the LiDAR branch in two threads give the serial run's map bit for bit
    (trailnet segmentation, ICP on: every stage with state)."""
    maps = {}
    for parallel in (False, True):
        with Pipeline(parallel=parallel) as pipe:
            result = pipe.build_map(SMALL, None)
        assert result.counters["perception"].computed > 0
        assert result.counters["terrain"].computed > 0
        # a cold parallel build fuses and registers beside the branches, a serial one after
        assert result.report["fusion_beside_branches"] is parallel
        assert result.counters["registration"].computed > 0
        cpu = pipe.stage_cpu_seconds()  # the analyser's share, from its process or this one
        assert 0 < cpu["terrain analyser"] <= cpu["terrain"]
        if parallel:  # the stage's own process: the analyser and the work around it
            assert cpu["terrain analyser"] <= cpu["terrain process"] < cpu["terrain"]
        maps[parallel] = result.map
    a, b = maps[False], maps[True]
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.semantic_cost, b.semantic_cost)
    np.testing.assert_array_equal(a.geometric_cost, b.geometric_cost)


def test_a_cold_build_starts_its_stage_processes_before_it_reads_the_trajectory(monkeypatch):
    """The terrain and registration processes import their modules while the model loads and
    the trajectory is read (the LiDAR branch, the build's critical path, then starts at once),
    and both are the ones the build uses."""
    from trailmap.pipeline import opened_log
    from trailmap.runtime import StageProcess

    events: list[str] = []
    start, read = StageProcess.__init__, opened_log.load_trajectory

    def started(self, name="trailmap-worker", *a, **kw):
        events.append(name)
        start(self, name, *a, **kw)

    def reading(*a, **kw):
        events.append("trajectory")
        return read(*a, **kw)

    monkeypatch.setattr(StageProcess, "__init__", started)
    monkeypatch.setattr(opened_log, "load_trajectory", reading)
    cfg = PipelineConfig(segmenter=SegmenterParams(backend="labels"))
    with Pipeline(cfg, parallel=True) as pipe:
        result = pipe.build_map(SMALL, None)
    assert sorted(events[:2]) == ["trailmap-registration", "trailmap-terrain"], events
    assert events[2:] == ["trajectory"], events
    assert result.counters["terrain"].computed > 0
    assert pipe.worker_peak_rss_kb["terrain"] > 0 and pipe.worker_peak_rss_kb["registration"] > 0


def test_the_stages_freed_memory_is_given_back_before_the_map_stage(monkeypatch):
    """The per-scan and per-frame stages are done and their processes closed when the heap's
    free pages are given back; then the map stage and the outputs allocate theirs."""
    from trailmap.pipeline import executor

    events: list[str] = []
    trim, close, build = (executor.release_free_memory, executor.LocalExecutor._close_workers,
                          executor.global_map)

    def released():
        events.append("release")
        return trim()

    def closed(self):
        events.append("close")
        return close(self)

    def mapped(*a, **kw):
        events.append("map")
        return build(*a, **kw)

    monkeypatch.setattr(executor, "release_free_memory", released)
    monkeypatch.setattr(executor.LocalExecutor, "_close_workers", closed)
    monkeypatch.setattr(executor, "global_map", mapped)
    cfg = PipelineConfig(segmenter=SegmenterParams(backend="labels"))
    with Pipeline(cfg, parallel=True) as pipe:
        result = pipe.build_map(SMALL, None)
    assert result.counters["map"].computed == 1
    at = events.index("release")
    assert events[at - 1:at + 2] == ["close", "release", "map"], events


@pytest.mark.parametrize("parallel", [True, False])
def test_a_rebuild_from_the_cache_loads_no_segmenter(tmp_path, monkeypatch, parallel):
    """The segmenter is loaded (torch's import, the model) only by a build that segments: a
    rebuild whose perception entry is complete loads none, the same log with other
    perception settings loads it in the run."""
    from trailmap.perception import segmenter

    loads: list[str] = []
    make = segmenter.make_segmenter

    def counted(params):
        loads.append(params.backend)
        return make(params)

    monkeypatch.setattr(segmenter, "make_segmenter", counted)
    cfg = PipelineConfig(segmenter=SegmenterParams(backend="labels"))
    for weight, keyframe_m, loaded, segments in ((0.75, 0.3, 1, True), (0.5, 0.3, 1, False),
                                                  (0.5, 0.6, 2, True)):
        build = cfg.with_options(fusion__weight=weight,
                                 semantic_cloud__keyframe_distance_m=keyframe_m)
        with Pipeline(build, cache=tmp_path / "cache", parallel=parallel) as pipe:
            result = pipe.build_map(SMALL, None)
        assert len(loads) == loaded, (weight, keyframe_m, loads)
        assert (result.counters["perception"].computed > 0) == segments
        assert result.map.weight == weight


@pytest.mark.parametrize("parallel", [True, False])
def test_each_branch_decodes_the_frames_it_uses(monkeypatch, parallel):
    """The reading thread only reads, pairs and orders: RGB and depth images are decoded in
    the camera branch's thread and LiDAR scans in the LiDAR branch's decoding thread, ahead of
    the stage (a serial build decodes in its one thread), every scan once and of the RGB-D
    frames only the keyframes, once."""
    import threading
    from collections import Counter

    from trailmap.io import frames

    calls: dict[str, Counter] = {}

    def traced(name: str):
        original = getattr(frames, name)

        def decode(*a, **kw):
            calls.setdefault(name, Counter())[threading.current_thread().name] += 1
            return original(*a, **kw)
        return decode

    for name in ("decode_rgb", "decode_depth", "decode_pointcloud2"):
        monkeypatch.setattr(frames, name, traced(name))
    cfg = PipelineConfig(segmenter=SegmenterParams(backend="labels"))
    with Pipeline(cfg, parallel=parallel) as pipe:
        result = pipe.build_map(SMALL, None)
    assert result.counters["perception"].computed > 0
    monkeypatch.undo()
    with open_log(SMALL) as reader:  # how many frames and scans the build gets to decode
        roles = roles_for(reader)
        traj = load_trajectory(reader, roles)[0]
        rgbd, scans = RGBDReport(), ScanReport()
        for _ in iter_sensor_frames(reader, roles, trajectory=traj, rgbd_report=rgbd,
                                    scan_report=scans):
            pass
    main = threading.main_thread().name
    camera, lidar = (("trailmap-perception", "trailmap-terrain-decode") if parallel
                     else (main, main))
    keyframes = result.report["keyframe_selection"]
    assert 0 < keyframes["used"] < rgbd.frames == keyframes["used"] + keyframes["skipped"]
    assert calls["decode_rgb"] == calls["decode_depth"] == Counter({camera: keyframes["used"]})
    assert calls["decode_pointcloud2"] == Counter({lidar: scans.scans})


def test_a_keyframe_that_does_not_decode_is_as_if_it_were_not_in_the_log(tmp_path):
    """Only keyframes are decoded; one whose RGB image does not decode is counted corrupt and
    taken back from the keyframe selection: the map is that of the log without the frames
    (two keyframes and the frame after each made 0x0, against a copy without those four)."""
    from rosbags.typesys import Stores, get_typestore

    cfg = PipelineConfig(segmenter=SegmenterParams(backend="labels"))
    def keyframes(out: Path) -> list[int]:
        return [k["stamp_ns"] for k in json.loads((out / BUILD_JSON).read_text())["keyframes"]]

    with Pipeline(cfg, parallel=False) as pipe:
        pipe.build_map(SMALL, tmp_path / "intact")
    fused = set(keyframes(tmp_path / "intact"))
    with open_log(SMALL) as reader:  # the RGB frames' header stamps, by log time
        stamps = {m.log_time_ns: m.msg.header.stamp.sec * 10**9 + m.msg.header.stamp.nanosec
                  for m in reader.messages([RGB_TOPIC])}
    rgb = sorted(stamps)
    kf = [t for t in rgb if stamps[t] in fused][1:4:2]  # the 2nd and 4th keyframes fused
    gone = {*kf, *(rgb[rgb.index(t) + 1] for t in kf)}
    ts = get_typestore(Stores.ROS2_HUMBLE)

    def empty(topic, log_time, data):
        if topic != RGB_TOPIC or log_time not in gone:
            return data
        img = ts.deserialize_cdr(data, "sensor_msgs/msg/Image")
        img.width = img.height = img.step = 0
        img.data = np.zeros(0, np.uint8)
        return ts.serialize_cdr(img, "sensor_msgs/msg/Image")

    def without(topic, log_time, data):  # the frames' RGB, depth and labels images
        image_topics = (RGB_TOPIC, LABELS_TOPIC, "/zed2i/zed_node/depth/depth_registered")
        near = min(abs(log_time - t) for t in gone)
        return None if topic in image_topics and near < 20_000_000 else data

    builds = {}
    for name, edit in (("corrupt", empty), ("without", without)):
        log = _copy_without(SMALL, tmp_path / f"{name}.mcap", set(), edit)
        with Pipeline(cfg, parallel=False) as pipe:
            builds[name] = pipe.build_map(log, tmp_path / name)
    a, b = builds["corrupt"], builds["without"]
    sel_a, sel_b = a.report["keyframe_selection"], b.report["keyframe_selection"]
    corrupt = a.report["frames_dropped"].get("corrupt", 0)
    assert "corrupt" not in b.report["frames_dropped"] and b.report["frames_read"] == 16
    assert corrupt >= 1 and sel_a["used"] == sel_b["used"]  # the 2nd kept its place at least
    assert sel_a["skipped"] + corrupt == sel_b["skipped"] + 4  # not decoded: not a keyframe
    assert keyframes(tmp_path / "corrupt") == keyframes(tmp_path / "without")
    assert len(a.map) > 1000
    np.testing.assert_array_equal(a.map.points, b.map.points)
    np.testing.assert_array_equal(a.map.labels, b.map.labels)
    np.testing.assert_array_equal(a.map.geometric_cost, b.map.geometric_cost)


@pytest.mark.parametrize("where", ["thread", "process"])
def test_an_error_in_a_branch_stops_the_run(monkeypatch, where):
    """A stage that fails inside its thread, or in the LiDAR branch's process, fails the build
    (raised in the caller, the process's exception as it was)."""
    import dataclasses
    import threading

    from trailmap.io.frames import EncodedScan

    decode = EncodedScan.decode

    def bad(self):
        if where == "thread":
            raise RuntimeError("terrain branch failed")
        scan = decode(self)  # one point time too few: TerrainStage.process refuses it
        return dataclasses.replace(scan, time=scan.time[:-1])

    monkeypatch.setattr(EncodedScan, "decode", bad)
    cfg = PipelineConfig(segmenter=SegmenterParams(backend="labels"))
    error = RuntimeError if where == "thread" else InputError
    match = "terrain branch failed" if where == "thread" else "point times for"
    with Pipeline(cfg) as pipe, pytest.raises(error, match=match):
        pipe.build_map(SMALL, None)
    # the interrupted read was ended with the build, its read-ahead threads joined (not left
    # to the garbage collector, see test_io_reader)
    assert not [t.name for t in threading.enumerate() if t.name.startswith("trailmap-chunks")]


@pytest.mark.parametrize("where", ["fusion", "registration", "registration process"])
def test_an_error_beside_the_branches_stops_the_run(monkeypatch, where):
    """Fusion and registration run in threads (registration's stage in a process) of their
    own in a cold build: a failure there fails the build (raised in the caller) instead of
    hanging the branches."""
    import dataclasses

    from trailmap.pipeline import stage_runs

    def boom(*a, **kw):
        raise RuntimeError(f"{where} failed")

    if where == "fusion":
        monkeypatch.setattr(stage_runs, "fuse_keyframe", boom)
        match = "fusion failed"
    elif where == "registration":
        monkeypatch.setattr(stage_runs, "without_cloud", boom)
        match = "registration failed"
    else:  # the stage in its process refuses a result without its scan sample
        monkeypatch.setattr(stage_runs, "without_cloud",
                            lambda r: dataclasses.replace(r, scan=None))
        match = "needs TerrainResult.scan"
    cfg = PipelineConfig(segmenter=SegmenterParams(backend="labels"))
    with Pipeline(cfg) as pipe, pytest.raises((RuntimeError, ValueError), match=match):
        pipe.build_map(SMALL, None)


def test_keyframe_selection_by_motion_segments_fewer_frames():
    """With keyframe_distance_m set (and no angle), only frames 0.3 m apart are segmented and
    fused; with both thresholds 0 every frame is, as before keyframe selection existed."""
    from trailmap.perception.stage import KeyframeSelector

    every = PipelineConfig(segmenter=SegmenterParams(backend="labels"),
                           semantic_cloud={"keyframe_distance_m": 0.0, "keyframe_angle_deg": 0.0})
    with Pipeline(every) as pipe:
        off = pipe.build_map(SMALL, None)
    assert off.report["frames_used"] == off.report["frames_read"] == 20
    assert off.report["keyframe_selection"]["enabled"] is False
    assert "not a keyframe (motion)" not in off.report["frames_dropped"]
    assert off.counters["perception"].computed == 20

    cfg = PipelineConfig(segmenter=SegmenterParams(backend="labels"),
                         semantic_cloud={"keyframe_distance_m": 0.3, "keyframe_angle_deg": 0.0})
    with Pipeline(cfg) as pipe:
        result = pipe.build_map(SMALL, None)
    sel = result.report["keyframe_selection"]
    assert sel["enabled"] and sel["distance_m"] == 0.3
    assert sel["used"] + sel["skipped"] == result.report["frames_read"] == 20
    assert 2 <= sel["used"] < 20
    assert result.counters["perception"].computed == sel["used"] == result.report["frames_used"]
    assert result.report["frames_dropped"]["not a keyframe (motion)"] == sel["skipped"]
    # the same decisions as the selector on the frames' poses
    with open_log(SMALL) as reader:
        traj = load_trajectory(reader, roles_for(reader))[0]
        rgb = [int(f.stamp_ns) for f in iter_rgbd_frames(reader, roles_for(reader),
                                                          trajectory=traj)]
    select = KeyframeSelector(0.3)
    expected = sum(select.accept(traj.transforms_at([s])[0]) for s in rgb
                   if traj.covers([s])[0])
    assert sel["used"] == expected
    assert len(result.map) > 500

