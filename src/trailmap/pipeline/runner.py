"""The pipeline: runs the stages of a command through the stage cache and writes its outputs.

:class:`Pipeline` holds a :class:`~trailmap.config.PipelineConfig` and a
:class:`~trailmap.pipeline.cache.StageCache`; one method per command's job:

- :meth:`Pipeline.build_map` — log -> global traversability map folder (``trailmap build-map``);
- :meth:`Pipeline.terrain` — log -> terrain clouds MCAP (``trailmap terrain``);
- :meth:`Pipeline.plan` — map folder + goal -> plan folder (``trailmap plan``).

Each stage's output is stored under a key of what it depends on (:mod:`~trailmap.pipeline.keys`)
and reused when the key matches; :attr:`Pipeline.counters` says, per stage, how many items were
computed and how many came from the cache. The sensor stages (perception, terrain) run in one
pass over the log and write their output in chunks as they go; an interrupted run (Ctrl-C,
SIGKILL) resumes after the last complete chunk — the stateful stages (terrain, registration)
from a snapshot of their state — and produces the same arrays as an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trailmap.config import PipelineConfig
from trailmap.errors import DamagedLogError, InputError
from trailmap.evaluation.build_truth import evaluate_build, find_build_truth
from trailmap.io import (
    EncodedRGBDFrame,
    EncodedScan,
    LogReader,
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
    sensor_frame,
)
from trailmap.io.mapfile import load_map, load_map_meta, map_folder
from trailmap.io.writer import check_output_log
from trailmap.mapping.fusion import FusedCloud, fuse_keyframe, pair_keyframes, semantic_cost
from trailmap.mapping.global_map import GlobalMap
from trailmap.mapping.params import RegistrationParams
from trailmap.mapping.registration import (
    Registration,
    RegistrationStage,
    registration_scan_sample,
    sparse_sweep_warnings,
    systematic_correction_warnings,
)
from trailmap.pipeline import outputs
from trailmap.pipeline.cache import (
    CacheCorruption,
    CacheEntry,
    StageCache,
    load_npz_memo,
    save_npz_memo,
)
from trailmap.pipeline.keys import stage_key, topic_digests
from trailmap.pipeline.progress import StageProgress
from trailmap.pipeline.stages import (
    CHUNK_ITEMS,
    DOWNSTREAM,
    ITEM_UNITS,
    STAGE_VERSIONS,
    STAGES,
    FusedKeyframe,
    decode_fusion,
    decode_map,
    decode_perception,
    decode_registrations,
    decode_terrain,
    encode_fusion,
    encode_map,
    encode_perception,
    encode_registrations,
    encode_terrain,
)
from trailmap.robot import RobotProfile, load_profile
from trailmap.runtime import StageProcess
from trailmap.terrain.stage import ScanSample, StageReport, TerrainResult, TerrainStage
from trailmap.types import (
    LidarScan,
    RGBDFrame,
    SemanticCloud,
    TerrainCloud,
    Trajectory,
    TraversabilityMap,
)

__all__ = ["BuildResult", "IcpStats", "Pipeline", "StageCounter", "TerrainRun"]

TRAVERSABLE_T = 0.5  # the summary's "traversable" share counts points with T >= this
PERCEPTION_TOPICS = ("rgb", "depth", "camera_info", "depth_info", "labels", "odometry", "tf",
                     "tf_static")  # fmt: skip
TERRAIN_TOPICS = ("lidar", "odometry", "tf", "tf_static")
# every topic a trajectory may come from (--pose-source): they all enter both sensor keys
POSE_TYPES = frozenset({"nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped",
                        "geometry_msgs/msg/PoseWithCovarianceStamped", "tf2_msgs/msg/TFMessage"})
CHUNK_ENV = "TRAILMAP_CHUNK_ITEMS"


@dataclass
class StageCounter:
    """Work of one stage in one run: items computed, items taken from the cache, damaged cache
    chunks found (and recomputed)."""

    computed: int = 0
    cached: int = 0
    damaged: int = 0


@dataclass(frozen=True)
class IcpStats:
    """ICP over the distinct registered clouds: the estimator and its source cloud (``scan`` or
    ``terrain``; both None when disabled), runs,
    accepted, rejections by reason, mean fitness and RMSE (m) of the accepted runs (None when
    none), largest accepted step (m, deg) and the final correction's size against pure
    odometry (m, deg); ``between_keyframes``: sweeps that kept the previous correction
    without an ICP run (``RegistrationParams.keyframe_distance_m``)."""

    enabled: bool
    estimator: str | None
    registrations: int
    runs: int
    accepted: int
    rejected: dict[str, int]
    mean_fitness: float | None
    mean_rmse: float | None
    max_step_m: float
    max_step_deg: float
    final_correction_m: float
    final_correction_deg: float
    source: str | None = None
    median_sigma: dict[str, float | None] | None = None
    between_keyframes: int = 0


@dataclass(frozen=True)
class BuildResult:
    """What a build-map run read, used, dropped (by reason), computed and wrote.

    ``report`` is what build.json holds (without the per-keyframe list); ``map`` the global
    map at the run's w; ``counters`` the stage counters; ``outputs`` the files written.
    """

    report: dict[str, Any]
    map: TraversabilityMap
    counters: dict[str, StageCounter]
    outputs: list[Path]
    notes: list[str]

    @property
    def out_dir(self) -> Path:
        return Path(self.report["out_dir"])


@dataclass
class TerrainRun:
    """What a terrain run read and wrote."""

    log: str
    out: Path | None
    lidar_topic: str
    extrinsic_source: str
    scans: dict[str, Any]
    stage: dict[str, Any]
    points: int = 0
    above_threshold: int = 0
    threshold: float = 0.1
    notes: list[str] = field(default_factory=list)
    truth_lines: list[str] = field(default_factory=list)

    @property
    def fraction_above(self) -> float:
        return self.above_threshold / self.points if self.points else 0.0


class _Clock:
    """Exclusive wall time per stage."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)  # thread CPU s of the sensor stages

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t0


@dataclass
class _Log:
    """A log opened for one run: reader, roles, what the keys need, and (loaded on first use)
    the trajectory and the extrinsics."""

    reader: LogReader
    roles: Any
    profile: RobotProfile
    digests: dict[str, str]
    recover: bool
    source: dict[str, Any]
    memo: Callable[[str], Path] | None = None  # StageCache.memo_path (None: no memo)
    hold_memo: bool = False  # keep a new trajectory memo unwritten until save_memo()
    _trajectory: tuple[Trajectory, list[str]] | None = None
    _unsaved: Path | None = None
    _tf: Any = None

    def topics_of(self, roles: Iterable[str]) -> dict[str, str]:
        """Digests of the topics of ``roles`` and of every possible pose source."""
        out = {r: self.digests[t] for r in roles if (t := self.roles.get(r))}
        out.update({f"pose:{t}": d for t, d in self.digests.items()
                    if self.reader.topics[t].msgtype in POSE_TYPES})
        return out

    @property
    def trajectory(self) -> Trajectory:
        """The robot trajectory from the pose source; memoised in the cache
        (``logs/<key>.trajectory.npz``, keyed by the digests of the topics this run read, the
        roles and the base frame), so a rebuild from the cache need not read the log again."""
        if self._trajectory is None:
            memo = None
            if self.memo is not None:
                key = stage_key("trajectory", 1, digests=self.digests,
                                roles=dict(sorted(self.roles.topics.items())),
                                pose_source=repr(self.roles.pose_source),
                                base_frame=self.profile.base_frame)
                memo = self.memo(f"{key}.trajectory.npz")
                self._trajectory = _load_trajectory_memo(memo)
            if self._trajectory is None:
                traj, report = load_trajectory(self.reader, self.roles,
                                               base_frame=self.profile.base_frame)
                self._trajectory = (traj, report.lines())
                self._unsaved = memo
                if not self.hold_memo:
                    self.save_memo()
        return self._trajectory[0]

    def save_memo(self) -> None:
        """Write the trajectory memo held back by ``hold_memo`` (if any)."""
        self.hold_memo = False
        if self._unsaved is not None and self._trajectory is not None:
            _save_trajectory_memo(self._unsaved, *self._trajectory)
            self._unsaved = None

    @property
    def pose_lines(self) -> list[str]:
        _ = self.trajectory
        assert self._trajectory is not None
        return list(self._trajectory[1])

    def extrinsic(self, role: str, default_frame: str):
        if self._tf is None:
            self._tf = load_tf(self.reader, self.roles, dynamic=False)
        topic = self.roles[role if role != "camera" else "depth"]
        frame = sensor_frame(self.reader, topic, default_frame)
        return resolve_extrinsic(self._tf, self.profile.base_frame, frame,
                                 self.profile.extrinsics(), role=role)


def _load_trajectory_memo(path: Path) -> tuple[Trajectory, list[str]] | None:
    """A memoised trajectory and its pose report lines (None when absent, damaged or
    unreadable: see :func:`~trailmap.pipeline.cache.load_npz_memo`)."""
    z = load_npz_memo(path)
    if z is None:
        return None
    try:
        traj = Trajectory(z["stamps_ns"], z["positions"], z["quaternions"],
                          str(z["frame_id"]), str(z["child_frame_id"]))
        return traj, [str(line) for line in z["lines"]]
    except (ValueError, KeyError):
        return None


def _save_trajectory_memo(path: Path, traj: Trajectory, lines: list[str]) -> None:
    save_npz_memo(path, {"stamps_ns": traj.stamps_ns, "positions": traj.positions,
                         "quaternions": traj.quaternions, "frame_id": np.array(traj.frame_id),
                         "child_frame_id": np.array(traj.child_frame_id),
                         "lines": np.array(lines, dtype=str)})


class Pipeline:
    """Runs trailmap's stages with a stage cache.

    ``config``: the pipeline config (default: ``configs/default.yaml``); ``cache``: a
    :class:`StageCache`, a folder, or None for a throwaway cache (nothing kept);
    ``force``: stages to recompute (with everything downstream) even when cached;
    ``progress``: a :class:`StageProgress` sink; ``chunk_items``: items per cache chunk for
    the chunked stages (default: per stage, see ``CHUNK_ITEMS``; ``$TRAILMAP_CHUNK_ITEMS``);
    a resumed entry keeps the chunk size it was started with. ``overwrite``: replace an
    existing output of the same kind (without it, an existing non-empty output is refused
    before any work; something that is not a trailmap output is always refused).
    ``parallel``: run the camera and the LiDAR branch of build-map in two threads and, in a
    cold build, fusion and registration beside them (:class:`_Join`); results identical to
    the serial order, ``parallel=False``.

    Example (the Python API)::

        from trailmap.pipeline import Pipeline
        result = Pipeline(cache=".trailmap-cache").build_map("run.mcap", "out/map")
        print(result.report["map_points"], result.counters["perception"])
    """

    def __init__(
        self,
        config: PipelineConfig | None = None,
        *,
        cache: StageCache | str | Path | None = None,
        force: Iterable[str] = (),
        progress: StageProgress | None = None,
        chunk_items: int | None = None,
        overwrite: bool = False,
        parallel: bool = True,
    ) -> None:
        from trailmap.config import load_config

        self.config = config if config is not None else load_config()
        self.cache = cache if isinstance(cache, StageCache) else StageCache(cache)
        unknown = sorted(set(force) - set(STAGES))
        if unknown:
            raise InputError(f"--force {unknown[0]}: not a stage; use one of {', '.join(STAGES)}")
        self.force = {s for f in force for s in DOWNSTREAM[f]}
        self.progress = progress or StageProgress()
        self.counters: dict[str, StageCounter] = {s: StageCounter() for s in (*STAGES,
                                                                               "planning")}
        self.notes: list[str] = []
        self.overwrite = overwrite
        self.parallel = parallel
        self._segmenter = None
        self._clock = _Clock()
        self._workers: dict[str, StageProcess] = {}  # started early, built when used
        self.worker_peak_rss_kb: dict[str, int] = {}  # of the stages' own processes, per stage
        env = os.environ.get(CHUNK_ENV)
        self.chunk_items = chunk_items or (int(env) if env and env.isdigit() else None)

    def close(self) -> None:
        """Remove a throwaway cache."""
        self.cache.close()

    def __enter__(self) -> Pipeline:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if isinstance(exc, DamagedLogError):  # nothing computed from a damaged log is kept
            self.cache.discard_created()
        self.close()

    # -------------------------------------------------------------------------- the log
    def _open(self, log, overrides: Mapping[str, str] | None, recover: bool,
              required: Iterable[str], topic_roles: Iterable[str],
              pose_source: str | None = None, lidar_model: str | None = None) -> _Log:
        cfg = self.config
        reader = open_log(log, recover=recover)
        try:
            roles = roles_for(reader, {**cfg.topics.overrides(), **(overrides or {})},
                              pose_source=pose_source, lidar_model=lidar_model)
            for role in required:
                roles.require(role)
            if "rgb" in required and cfg.segmenter.backend == "labels":
                roles.require(
                    "labels", "or use --segmenter trailnet ('labels' reads ground-truth images)"
                )
            profile = load_profile(cfg.robot)
            topics = [t for r in topic_roles if (t := roles.get(r))]
            topics += [t for t, info in reader.topics.items() if info.msgtype in POSE_TYPES]
            memo = None if self.cache.ephemeral else self.cache.memo_path
            digests = topic_digests(reader, topics, memo, recover=recover)
        except BaseException:
            reader.close()
            raise
        return _Log(reader, roles, profile, digests, recover,
                    {"pose_source": pose_source, "lidar_model": lidar_model}, memo)

    # ------------------------------------------------------------------------ the keys
    def _perception_key(self, lg: _Log) -> str:
        from trailmap.perception.segmenter import file_digest

        seg = self.config.segmenter
        model = _checked_model(seg.model)
        model_digest = file_digest(model) if model is not None else None
        return stage_key(
            "perception", STAGE_VERSIONS["perception"],
            topics=lg.topics_of(PERCEPTION_TOPICS), roles=dict(lg.roles.topics),
            segmenter=seg.model_dump(mode="json", exclude={"model"}), model=model_digest,
            semantic_cloud=self._semantic_cloud_params(lg.profile), profile=lg.profile,
            recover=lg.recover, source=lg.source,
        )

    def _terrain_key(self, lg: _Log, deskew: bool | None) -> str:
        return stage_key(
            "terrain", STAGE_VERSIONS["terrain"], topics=lg.topics_of(TERRAIN_TOPICS),
            roles=dict(lg.roles.topics), terrain=self.config.terrain, deskew=deskew,
            scan_sample=dataclasses.asdict(self._scan_sample()), profile=lg.profile,
            recover=lg.recover, source=lg.source,
        )

    def _scan_sample(self) -> ScanSample:
        """What the terrain stage keeps of each scan for registration (always kept, so that
        switching registration or its estimator never recomputes terrain)."""
        return registration_scan_sample(self.config.mapping.registration)

    def _fusion_key(self, keys: dict[str, str]) -> str:
        return stage_key("fusion", STAGE_VERSIONS["fusion"], perception=keys["perception"],
                         terrain=keys["terrain"], association=self.config.mapping.association)

    def _registration_key(self, keys: dict[str, str]) -> str:
        # every scan is registered, whichever RGB-D frames are fused: perception is no input
        return stage_key("registration", STAGE_VERSIONS["registration"], terrain=keys["terrain"],
                         registration=self.config.mapping.registration)

    def _map_key(self, keys: dict[str, str]) -> str:
        mp = self.config.mapping
        return stage_key(
            "map", STAGE_VERSIONS["map"], fusion=keys["fusion"],
            registration=keys["registration"], semantic_cost=mp.semantic_cost,
            voxel_size_m=mp.voxel_size_m, min_observations=mp.min_observations,
            unmatched=mp.association.unmatched,
            unmatched_geometric_cost=mp.association.unmatched_geometric_cost,
        )

    def _semantic_cloud_params(self, profile: RobotProfile):
        sc = self.config.semantic_cloud
        if "robot_height" not in sc.model_fields_set:
            sc = sc.model_copy(update={"robot_height": profile.height})
        return sc

    # -------------------------------------------------------------------- entry helpers
    def _entry(self, stage: str, key: str, log_name: str) -> tuple[CacheEntry, int, list[str]]:
        """The entry of ``stage``/``key``: reset when forced; else its verified chunk prefix.
        Returns (entry, chunks to keep, their file names)."""
        entry = self.cache.entry(stage, key)
        if stage in self.force:
            entry.clear()
        if entry.manifest_damaged:
            self._damaged(stage, entry.path / "manifest.json", "checksum mismatch")
            entry.truncate(0)
        count, good, problem = entry.good_prefix()
        if problem is not None:
            self._damaged(stage, problem.path, problem.why)
            entry.truncate(count)
        size = self.chunk_items or CHUNK_ITEMS[stage]
        entry.start({"log": log_name, "chunk_items": size})
        return entry, count, [p.name for p, _d in good]

    def _done(self, stage: str, key: str) -> CacheEntry | None:
        entry = self.cache.entry(stage, key)
        return entry if stage not in self.force and entry.complete else None

    def _verify(self, stage: str, key: str) -> None:
        """Check every chunk of a complete entry that this run will read; a damaged one is
        reported and the entry cut back to its good chunks (so the stage recomputes)."""
        entry = self._done(stage, key)
        if entry is None:
            return
        chunks = len(entry.manifest["chunks"])
        count, _good, problem = entry.good_prefix()
        if problem is not None or count != chunks:
            path, why = (problem.path, problem.why) if problem else (entry.path, "chunk missing")
            self._damaged(stage, path, why)
            entry.truncate(count)

    def _verify_reads(self, keys: dict[str, str]) -> None:
        """Verify the upstream entries that the downstream stages of this build will read."""
        fusion = self._done("fusion", keys["fusion"])
        if fusion is None:
            self._verify("perception", keys["perception"])
            self._verify("terrain", keys["terrain"])
            return
        if self._done("registration", keys["registration"]) is None:
            self._verify("terrain", keys["terrain"])

    def _damaged(self, stage: str, path: Path, why: str) -> None:
        self.counters[stage].damaged += 1
        line = f"cache: {stage} entry damaged ({path.name}: {why}); recomputing it"
        self.notes.append(line)
        self.progress.note(line)

    def _read_entry(self, entry: CacheEntry, decode: Callable[[dict], list]) -> Iterator[Any]:
        for arrays in entry.iter_chunks():
            yield from decode(arrays)

    # ------------------------------------------------------------------- sensor stages
    def _run_sensor_stages(self, lg: _Log, keys: dict[str, str], want: Iterable[str],
                           deskew: bool | None, join: _Join | None = None
                           ) -> dict[str, dict[str, Any]]:
        """Run perception and/or terrain (those in ``want`` whose entries are incomplete) in
        one pass over the log; returns each stage's summary (its report). ``join``: fusion and
        registration to run beside the branches when both start from nothing (then
        ``join.attached``)."""
        summaries: dict[str, dict[str, Any]] = {}
        pending = []
        for stage in want:
            entry = self.cache.entry(stage, keys[stage])
            if stage not in self.force and entry.complete:
                summaries[stage] = entry.summary
                n = int(entry.manifest["items"])
                self.counters[stage].cached += n
                self.progress.cached(stage, n, ITEM_UNITS[stage])
            else:
                pending.append(stage)
        if not pending:
            return summaries
        if "perception" in pending and isinstance(self._segmenter, Future):
            # the trajectory is read while the model loads; a bad model is raised before
            # anything is written to the cache
            lg.hold_memo = True
            _ = lg.trajectory
            self._segmenter = self._segmenter.result()
            lg.save_memo()
        todo = {stage: self._entry(stage, keys[stage], lg.reader.name) for stage in pending}
        trajectory = lg.trajectory
        runs: dict[str, _ChunkedRun] = {}
        if "perception" in todo:
            runs["perception"] = self._perception_run(lg, *todo["perception"])
        # side by side, the terrain stage runs in a process of its own (off the GIL; build_map
        # started it and ends it)
        worker = self._workers.get("terrain") if len(todo) == 2 else None
        if "terrain" in todo:
            runs["terrain"] = self._terrain_run(lg, *todo["terrain"], deskew=deskew,
                                                worker=worker)
        rgbd_report, scan_report = RGBDReport(), ScanReport()
        # the reading thread reads, pairs and orders; each branch decodes what it uses
        if len(runs) == 2:
            stream: Iterator = iter_sensor_frames(
                lg.reader, lg.roles, trajectory=trajectory, rgbd_report=rgbd_report,
                scan_report=scan_report, decode=False,
            )
        elif "perception" in runs:
            stream = iter_rgbd_frames(lg.reader, lg.roles, trajectory=trajectory,
                                      report=rgbd_report, decode=False)
        else:
            stream = iter_lidar_scans(lg.reader, lg.roles, trajectory=trajectory,
                                      report=scan_report, decode=False)
        for stage, run in runs.items():
            topic = lg.roles["rgb" if stage == "perception" else "lidar"]
            info = lg.reader.topics.get(topic)
            self.progress.start(stage, info.count if info else None, ITEM_UNITS[stage])
            if run.skip:
                self.counters[stage].cached += run.skip
                self.progress.cached(stage, run.skip, ITEM_UNITS[stage] + " resumed")
        t_read = time.perf_counter()
        try:
            busy = self._read_into(runs, stream, join)
        finally:
            # an interrupted read is ended here, not left to the garbage collector (whose
            # finalizers must not join threads)
            stream.close()
        self._clock.seconds["read"] += time.perf_counter() - t_read - busy
        extra = {"pose_lines": lg.pose_lines, "read_lines": lg.reader.report.lines(),
                 "start_pose": trajectory.transforms_at([trajectory.start_ns])[0].tolist(),
                 "start_ns": trajectory.start_ns}
        if "perception" in runs:
            extra_p = {**extra, "rgbd": dataclasses.asdict(rgbd_report)}
            summaries["perception"] = runs["perception"].finish(extra_p)
        if "terrain" in runs:
            extra_t = {**extra, "scans": dataclasses.asdict(scan_report)}
            summaries["terrain"] = runs["terrain"].finish(extra_t)
        for stage in runs:
            self.progress.done(stage)
        if join is not None and join.attached:
            join.finish()
        return summaries

    def _read_into(self, runs: dict[str, _ChunkedRun], stream: Iterator,
                   join: _Join | None) -> float:
        """Feed the sensor frames of ``stream`` to the runs: side by side in a branch thread
        each (parallel, both stages), else here in log order. Returns the seconds spent
        waiting for the stages (not reading)."""
        busy = 0.0
        if self.parallel and len(runs) == 2:  # the camera and the LiDAR branch side by side
            if join is not None and not any(run.skip for run in runs.values()):
                join.attach(runs)
            branches = {stage: _Branch(stage, run, self.progress, decodes=True)
                        for stage, run in runs.items()}
            try:
                for item in stream:
                    t0 = time.perf_counter()
                    branches["terrain" if isinstance(item, EncodedScan) else "perception"].put(item)
                    busy += time.perf_counter() - t0  # waiting for a branch to take it
            finally:
                for b in branches.values():
                    b.close()
                if join is not None:
                    join.close()
            for stage, b in branches.items():
                b.raise_error()
                self._clock.seconds[stage] += b.seconds
                self._clock.cpu[stage] += b.cpu_seconds
            if join is not None and join.attached:
                join.raise_error()
        else:
            for item in stream:
                stage = "terrain" if isinstance(item, EncodedScan) else "perception"
                t0, c0 = time.perf_counter(), time.thread_time()
                decoded = _feed_decoded(runs[stage], item)
                dt = time.perf_counter() - t0
                busy += dt
                self._clock.seconds[stage] += dt
                self._clock.cpu[stage] += time.thread_time() - c0
                if decoded:
                    self.progress.advance(stage)
        return busy

    def _perception_run(self, lg: _Log, entry: CacheEntry, chunks: int, names: list[str]
                        ) -> _ChunkedRun:
        from trailmap.perception.segmenter import make_segmenter
        from trailmap.perception.stage import KeyframeSelector, perceive_frame

        cfg = self.config
        trajectory = lg.trajectory
        cam = lg.extrinsic("camera", "zed2i_left_camera_optical_frame")
        sc = self._semantic_cloud_params(lg.profile)
        # a model loading beside the reading was waited for in _run_sensor_stages
        segmenter = self._segmenter or make_segmenter(cfg.segmenter)
        counter = self.counters["perception"]
        select = KeyframeSelector.from_params(sc)  # every frame unless configured

        def covered(frame: RGBDFrame) -> bool:  # and a keyframe (advances the selection)
            if not bool(trajectory.covers([frame.stamp_ns])[0]):
                return False
            return select.accept(trajectory.transforms_at([frame.stamp_ns])[0])

        def compute(frame: RGBDFrame) -> SemanticCloud | None:
            if not covered(frame):
                return None
            t_mb = trajectory.transforms_at([frame.stamp_ns])[0]
            counter.computed += 1
            return perceive_frame(frame, t_mb, segmenter, cam.transform, sc).cloud

        keyframes = {"distance_m": sc.keyframe_distance_m, "angle_deg": sc.keyframe_angle_deg,
                     "enabled": sc.keyframe_selection}
        return _ChunkedRun(entry, "perception", chunks, names, compute, covered,
                           encode_perception,
                           summary={"extrinsic": cam.source, "segmenter": segmenter.fingerprint(),
                                    "keyframe_selection": lambda: {
                                        **keyframes, "used": select.accepted,
                                        "skipped": select.skipped}})

    def _terrain_run(self, lg: _Log, entry: CacheEntry, chunks: int, names: list[str], *,
                     deskew: bool | None, worker: StageProcess | None = None) -> _ChunkedRun:
        """The terrain stage over the log's scans, resumed from the entry's last state
        snapshot; ``worker``: the TerrainStage built in that process of its own (the parallel
        build's LiDAR branch, which then holds the GIL only to decode and store)."""
        trajectory = lg.trajectory
        ext = lg.extrinsic("lidar", "velodyne")
        args = (trajectory, ext.transform, self.config.terrain, deskew, self._scan_sample())
        # from the worker, the clouds come as the cache stores them (float32): a third of the
        # bytes through the pipe, the same chunks and the same roundtripped results
        stage: Any = (worker.build(TerrainStage, *args, True) if worker
                      else TerrainStage(*args))
        counter = self.counters["terrain"]

        def report() -> StageReport:
            return worker.attribute("report") if worker else stage.report

        chunks, names, arrays = _resume_point(entry, chunks, names)
        if arrays is not None:
            stage.restore({k: v for k, v in arrays.items() if k != "_report"})
            restored = StageReport(**json.loads(str(arrays["_report"])))
            if worker:
                worker.set_attribute("report", restored)
            else:
                stage.report = restored

        def compute(scan: LidarScan) -> TerrainResult | None:
            result = stage.process(scan)
            counter.computed += result is not None
            return result

        def covered(scan: LidarScan) -> bool:
            return bool(trajectory.covers([int(scan.stamp_ns)])[0])

        def snapshot_state() -> dict[str, np.ndarray]:
            return {**stage.state(),
                    "_report": np.array(json.dumps(dataclasses.asdict(report())))}

        return _ChunkedRun(entry, "terrain", chunks, names, compute, covered, encode_terrain,
                           state=snapshot_state,
                           summary={"extrinsic": ext.source, "lidar_topic": lg.roles["lidar"],
                                    "report": lambda: dataclasses.asdict(report())})

    # -------------------------------------------------------------------- build the map
    def build_map(
        self,
        log: str | Path | list[Path],
        out_dir: str | Path | None = None,
        *,
        overrides: Mapping[str, str] | None = None,
        recover: bool = False,
        pose_source: str | None = None,
        lidar_model: str | None = None,
    ) -> BuildResult:
        """Build the global traversability map of ``log`` into the map folder ``out_dir``
        (None: compute and return it without writing). Needs the camera (rgb, depth), the
        LiDAR and a pose source (``pose_source``: see ``trailmap.io.POSE_SOURCE_HELP``; default
        auto); a log without one raises a one-line InputError naming what is missing.
        ``lidar_model`` names the LiDAR of a packet-only log (default: from the packets)."""
        t_start = time.perf_counter()
        cfg = self.config
        mp = cfg.mapping
        if out_dir is not None:
            outputs.check_output_folder(out_dir, "map", self.overwrite)
        from trailmap.io.reader import detect_format
        from trailmap.perception.segmenter import make_segmenter

        for path in log if isinstance(log, list | tuple) else [log]:
            detect_format(path)  # a missing log is said before the model is loaded
        # a bad model fails before any reading; beside the LiDAR branch's thread, torch and
        # OpenCV get one intra-op thread unless segmenter.num_threads says otherwise
        seg = cfg.segmenter
        if self.parallel and seg.num_threads is None:
            seg = seg.model_copy(update={"num_threads": 1})
        _checked_model(seg.model)
        # the model loads (torch's import, the checkpoint) while the log's index and
        # trajectory are read; a bad model is raised before the first frame is
        if self.parallel:
            pool = ThreadPoolExecutor(1, thread_name_prefix="trailmap-load")
            self._segmenter = pool.submit(make_segmenter, seg)
            pool.shutdown(wait=False)  # the thread ends when the model is loaded
        else:
            self._segmenter = make_segmenter(seg)
        truth = find_build_truth(log)  # None unless a simulator recording
        lg = self._open(log, overrides, recover, ("rgb", "depth", "lidar"),
                        PERCEPTION_TOPICS + TERRAIN_TOPICS, pose_source, lidar_model)
        with lg.reader:
            keys = {"perception": self._perception_key(lg), "terrain": self._terrain_key(lg, None)}
            keys["fusion"] = self._fusion_key(keys)
            keys["registration"] = self._registration_key(keys)
            self._verify_reads(keys)
            if self.parallel and not any(self._done(s, keys[s]) for s in ("perception",
                                                                           "terrain")):
                # the LiDAR branch's process imports its modules while the trajectory is read
                self._workers["terrain"] = StageProcess("trailmap-terrain",
                                                        preload=("trailmap.terrain.stage",))
            # a cold build fuses and registers beside the sensor branches (see _Join)
            join = self._join(keys, lg) if self.parallel else None
            try:
                sensor = self._run_sensor_stages(lg, keys, ("perception", "terrain"), None,
                                                 join=join)
            finally:
                if join is not None:
                    join.release()
                for stage, worker in self._workers.items():
                    self._close_worker(stage, worker)
                self._workers.clear()
            odometry = lg.trajectory if truth is not None else None
        p_entry = self.cache.entry("perception", keys["perception"])
        t_entry = self.cache.entry("terrain", keys["terrain"])
        if join is not None and join.attached:
            fusion, regs = join.fusion_summary, join.registrations()
        else:
            # fusion: pair each RGB-D frame with the terrain cloud nearest in time, associate
            fusion = self._fusion(keys["fusion"], p_entry, t_entry, lg.reader.name)
            # registration of every scan's sweep
            regs = self._registration(keys["registration"], t_entry, lg.reader.name)
        kf_terrain = fusion["terrain_stamps"]

        # the global map (Cs from the labels and the cost table)
        keys["map"] = self._map_key(keys)
        tmap, stats = self._map(keys["map"], keys["fusion"], regs, sensor, lg.reader.name)

        # the report and the outputs at the run's w
        report, keyframes = self._build_report(lg, sensor, fusion, regs, tmap, stats)
        # fusion and registration ran beside the sensor branches (a cold build) or after them
        report["fusion_beside_branches"] = join is not None and join.attached
        report["truth"] = None
        if truth is not None:  # against the simulator's ground truth
            with self._clock.stage("truth"):
                judged = evaluate_build(
                    truth, odometry, kf_terrain,
                    np.stack([regs[s].correction for s in kf_terrain]), tmap.points,
                    tmap.labels)
            report["truth"] = {**judged.report, "lines": judged.lines}
        report["cache"] = {"root": None if self.cache.ephemeral else str(self.cache.root),
                           "keys": keys}
        written: list[Path] = []
        if out_dir is not None:
            report["out_dir"] = str(out_dir)
            with self._clock.stage("write"):
                self.progress.start("write", None, "files")
                meta = {"log": lg.reader.name, "segmenter": report["segmenter"],
                        "mapping": mp.model_dump(mode="json"),
                        "frames_used": report["frames_used"]}
                full = {**report, "stage_seconds": self._stage_seconds(),
                        "wall_s": time.perf_counter() - t_start, "keyframes": keyframes}
                written = outputs.write_map_folder(
                    out_dir, tmap, stamp_ns=int(stats["last_stamp_ns"]), meta=meta,
                    report=outputs.strict_json(full), config=cfg.model_dump(mode="json"),
                    overwrite=self.overwrite,
                )
                self.progress.done("write")
        report["outputs"] = [str(p) for p in written]
        report["stage_seconds"] = self._stage_seconds()
        report["wall_s"] = time.perf_counter() - t_start
        return BuildResult(report, tmap, dict(self.counters), written, list(report["notes"]))

    def _close_worker(self, stage: str, worker: StageProcess) -> None:
        """End a stage's process; its CPU time and peak memory go to the run's figures, and
        a stage that had to run in the build's own process is said in the notes."""
        worker.close()
        self._clock.cpu[stage] += worker.cpu_seconds
        self.worker_peak_rss_kb[stage] = worker.peak_rss_kb
        if worker.fallback_reason:
            line = (f"the {stage} stage ran in the build's own process "
                    f"({worker.fallback_reason})")
            self.notes.append(line)
            self.progress.note(line)

    def _stage_seconds(self) -> dict[str, float]:
        return {k: round(v, 3) for k, v in self._clock.seconds.items()}

    def stage_cpu_seconds(self) -> dict[str, float]:
        """CPU seconds of the thread that ran perception / terrain, per stage (the time of
        torch's or OpenCV's own pool threads, if more than one, is not in it), with those of
        the terrain and registration stages' own processes (a parallel cold build's)."""
        return {k: round(v, 3) for k, v in self._clock.cpu.items()}

    def _fusion(self, key: str, p_entry: CacheEntry, t_entry: CacheEntry, log_name: str
                ) -> dict[str, Any]:
        entry = self.cache.entry("fusion", key)
        if "fusion" not in self.force and entry.complete:
            n = int(entry.manifest["items"])
            self.counters["fusion"].cached += n
            self.progress.cached("fusion", n, ITEM_UNITS["fusion"])
            return entry.summary
        entry, chunks, names = self._entry("fusion", key, log_name)
        cost = self.config.terrain.cost
        dropped: dict[str, int] = {}
        perception = self._read_entry(p_entry, decode_perception)
        terrain = self._read_entry(t_entry, lambda a: decode_terrain(a, cost))
        pairs = pair_keyframes(perception, terrain, self.config.mapping.association.max_pair_dt_s,
                               dropped)
        self.progress.start("fusion", int(p_entry.manifest["items"]), ITEM_UNITS["fusion"])
        feed, finish = self._fusion_run(entry, chunks, names)
        for pair in pairs:
            feed(pair)
        return finish(dropped)

    def _fusion_run(self, entry: CacheEntry, chunks: int, names: list[str]
                    ) -> tuple[Callable[[tuple], None], Callable[[dict[str, int]], dict]]:
        """(feed, finish) of the fusion stage: ``feed`` fuses one (semantic cloud, terrain
        result) pair (pairs in stamp order; the first chunks already in the entry are passed
        over), ``finish(dropped)`` stores the rest and returns the stage's summary."""
        mp = self.config.mapping
        counter = self.counters["fusion"]
        records: list[dict[str, Any]] = []

        def compute(pair) -> FusedKeyframe:
            semantic, terrain_result = pair
            counter.computed += 1
            with self._clock.stage("fusion"):
                fused = fuse_keyframe(semantic, terrain_result.cloud, terrain_result.cost,
                                      mp.association)
            return FusedKeyframe(fused.stamp_ns, fused.terrain_stamp_ns, fused.points,
                                 fused.labels, fused.geometric_cost, fused.match_distance)

        run = _ChunkedRun(entry, "fusion", chunks, names, compute, lambda _p: True, encode_fusion)
        if run.skip:
            counter.cached += run.skip
            self.progress.cached("fusion", run.skip, "keyframes resumed")

        def feed(pair) -> None:
            semantic, terrain_result = pair
            records.append({"stamp_ns": int(semantic.stamp_ns),
                            "terrain_stamp_ns": int(terrain_result.stamp_ns),
                            "semantic_points": len(semantic)})
            self.progress.advance("fusion")
            run.feed(pair)

        def finish(dropped: dict[str, int]) -> dict[str, Any]:
            stamps = sorted({r["terrain_stamp_ns"] for r in records})
            summary = run.finish({"keyframes": records, "dropped": dropped,
                                  "terrain_stamps": stamps})
            self.progress.done("fusion")
            return summary

        return feed, finish

    def _registration(self, key: str, t_entry: CacheEntry, log_name: str
                      ) -> dict[int, Registration]:
        entry = self.cache.entry("registration", key)
        if "registration" not in self.force and entry.complete:
            regs = list(self._read_entry(entry, decode_registrations))
            self.counters["registration"].cached += len(regs)
            self.progress.cached("registration", len(regs), ITEM_UNITS["registration"])
            return {r.stamp_ns: r for r in regs}
        entry, chunks, names = self._entry("registration", key, log_name)
        cost = self.config.terrain.cost
        clouds = self._read_entry(t_entry, lambda a: decode_terrain(a, cost))
        self.progress.start("registration", int(t_entry.manifest["items"]),
                            ITEM_UNITS["registration"])
        run = self._registration_run(entry, chunks, names)
        for result in clouds:
            run.feed(result)
            self.progress.advance("registration")
        return self._registration_finish(run, entry)

    def _registration_run(self, entry: CacheEntry, chunks: int, names: list[str],
                          worker: StageProcess | None = None) -> _ChunkedRun:
        """The registration stage over every terrain result in stamp order, resumed from the
        entry's last state snapshot. Every scan, not only those of the fused RGB-D frames: the
        sweeps registered before a scan are its target, and registering at the LiDAR's rate
        keeps that map dense and the steps small whatever keyframe selection fuses (with
        registration only at keyframes 0.3 m apart the registered map of trail_p1 sank by
        3.6 cm, against 0.9 cm for odometry). ``worker``: a RegistrationStage in a process of
        its own (a cold build's, see :class:`_Join`)."""
        chunks, names, arrays = _resume_point(entry, chunks, names)
        params = self.config.mapping.registration
        stage = worker or RegistrationStage(params)
        if arrays is not None:
            stage.restore(arrays)
        counter = self.counters["registration"]
        # with the scan as source the stage reads stamp, sensor pose and scan sample only:
        # the terrain cloud stays here instead of being sent to the worker
        slim = worker is not None and params.source == "scan"

        def compute(result: TerrainResult) -> Registration:
            counter.computed += 1
            with self._clock.stage("registration"):
                return stage.process(_without_cloud(result) if slim else result)

        run = _ChunkedRun(entry, "registration", chunks, names, compute, lambda _r: True,
                          encode_registrations, state=stage.state)
        if run.skip:
            counter.cached += run.skip
            self.progress.cached("registration", run.skip, "scans resumed")
        return run

    def _registration_finish(self, run: _ChunkedRun, entry: CacheEntry
                             ) -> dict[int, Registration]:
        run.finish({})
        self.progress.done("registration")
        return {r.stamp_ns: r for r in self._read_entry(entry, decode_registrations)}

    def _join(self, keys: dict[str, str], lg: _Log) -> _Join | None:
        """The fusion and registration of a cold build, to run beside the sensor branches; None
        when either has anything in the cache (then they run after, from the cache)."""
        for stage in ("fusion", "registration"):
            entry = self.cache.entry(stage, keys[stage])
            if stage not in self.force and (entry.complete or entry.chunk_files()):
                return None
        return _Join(self, keys, lg)

    def _map(self, key: str, fusion_key: str, regs: dict[int, Registration],
             sensor: dict[str, dict[str, Any]], log_name: str
             ) -> tuple[TraversabilityMap, dict[str, Any]]:
        mp = self.config.mapping
        w = self.config.fusion.weight
        entry = self.cache.entry("map", key)
        if "map" not in self.force and entry.complete:
            try:
                arrays = next(entry.iter_chunks())
                self.counters["map"].cached += 1
                self.progress.cached("map", 1, ITEM_UNITS["map"])
                return decode_map(arrays, w)
            except CacheCorruption as exc:
                self._damaged("map", exc.path, exc.why)
        entry, _chunks, _names = self._entry("map", key, log_name)
        entry.truncate(0)
        f_entry = self.cache.entry("fusion", fusion_key)
        self.progress.start("map", int(f_entry.manifest["items"]), ITEM_UNITS["fusion"])
        gmap = GlobalMap(mp.voxel_size_m)
        fused_points = unmatched = 0
        last = int(sensor["perception"]["start_ns"])
        with self._clock.stage("map"):
            for kf in self._read_entry(f_entry, decode_fusion):
                cloud = FusedCloud(kf.stamp_ns, kf.terrain_stamp_ns, "map", kf.points,
                                   kf.labels, semantic_cost(kf.labels, mp.semantic_cost),
                                   kf.geometric_cost, kf.match_distance)
                gmap.integrate(cloud.transformed(regs[kf.terrain_stamp_ns].correction))
                fused_points += len(kf)
                unmatched += int(np.count_nonzero(~np.isfinite(kf.geometric_cost)))
                last = max(last, kf.stamp_ns)
                self.progress.advance("map")
            start = np.asarray(sensor["perception"]["start_pose"], dtype=np.float64)
            tmap = gmap.export(mp, weight=w, start=start)
        self.counters["map"].computed += 1
        stats = {"voxels": len(gmap), "voxels_without_geometry": gmap.voxels_without_geometry,
                 "fused_points": fused_points, "unmatched_points": unmatched,
                 "last_stamp_ns": last}
        name = entry.write_chunk(0, encode_map(tmap, stats))
        entry.finish([name], 1, {})
        self.progress.done("map")
        return tmap, stats

    def _build_report(self, lg: _Log, sensor, fusion, regs: dict[int, Registration],
                      tmap: TraversabilityMap, stats) -> tuple[dict[str, Any], list[dict]]:
        cfg = self.config
        mp = cfg.mapping
        p_sum, t_sum = sensor["perception"], sensor["terrain"]
        rgbd, scans, treport = p_sum["rgbd"], t_sum["scans"], t_sum["report"]
        records = fusion["keyframes"]
        if not records:
            raise InputError(
                f"{lg.reader.name}: no RGB-D frame could be fused: {rgbd['frames']} frames, "
                f"{treport['processed']} terrain clouds, none within "
                f"{mp.association.max_pair_dt_s} s of each other"
            )
        if len(tmap) == 0:
            raise InputError(
                f"{lg.reader.name}: the map is empty: {stats['fused_points']} fused points, "
                f"{stats['unmatched_points']} without a terrain point within "
                f"{mp.association.radius_m} m"
            )
        ordered = [regs[s] for s in sorted(regs)]  # every registered sweep, in time order
        icp = _icp_stats(ordered, mp.registration)
        frames_dropped = {
            "RGB without depth": rgbd["unpaired_rgb"], "outside pose coverage":
            rgbd["outside_pose"], "before camera_info": rgbd["no_camera_info"],
            "late": rgbd["late"], "corrupt": rgbd["corrupt"], **fusion["dropped"],
            "not a keyframe (motion)": (p_sum.get("keyframe_selection") or {}).get("skipped", 0),
        }  # fmt: skip
        scans_dropped = {
            "outside pose coverage": scans["outside_pose"] + treport["no_pose"],
            "corrupt": scans["corrupt"], "late": scans["late"],
        }  # fmt: skip
        read = dict.fromkeys([*p_sum.get("read_lines", []), *t_sum.get("read_lines", [])])
        notes = [*read, *p_sum["pose_lines"], *_report_lines(RGBDReport, rgbd),
                 *_report_lines(ScanReport, scans), *treport["notices"], *self.notes]
        if icp.rejected:
            notes.append("ICP rejected (odometry kept): " + ", ".join(
                f"{n} {k}" for k, n in icp.rejected.items()))
        if icp.enabled:
            notes += systematic_correction_warnings(ordered)
            notes += sparse_sweep_warnings(icp.median_sigma, mp.registration)
        keyframes = []
        for r in records:
            reg = regs[r["terrain_stamp_ns"]]
            keyframes.append({**r, "fitness": reg.fitness, "rmse": reg.rmse,
                              "accepted": reg.accepted, "reason": reg.reason,
                              "correction": np.asarray(reg.correction).tolist()})
        t = tmap.traversability()
        report = {
            "log": lg.reader.name,
            "topics": dict(lg.roles.topics),
            "extrinsics": {"lidar": t_sum["extrinsic"], "camera": p_sum["extrinsic"]},
            "segmenter": p_sum["segmenter"],
            "keyframe_selection": p_sum.get("keyframe_selection"),
            "weight": float(cfg.fusion.weight),
            "frames_read": rgbd["rgb"],
            "frames_used": len(records),
            "frames_dropped": {k: int(v) for k, v in frames_dropped.items() if v},
            "scans_read": scans["messages"],
            "scans_analysed": treport["processed"],
            "scans_fused": len(fusion["terrain_stamps"]),
            "scans_dropped": {k: int(v) for k, v in scans_dropped.items() if v},
            "fused_points": stats["fused_points"],
            "unmatched_points": stats["unmatched_points"],
            "voxels": stats["voxels"],
            "map_points": len(tmap),
            "voxels_without_geometry": stats["voxels_without_geometry"],
            "traversable_fraction": float(np.mean(t >= TRAVERSABLE_T)),
            "traversable_threshold": TRAVERSABLE_T,
            "icp": dataclasses.asdict(icp),
            "counters": {k: dataclasses.asdict(v) for k, v in self.counters.items()},
            "notes": notes,
        }
        return report, keyframes

    # -------------------------------------------------------------------------- terrain
    def terrain(
        self,
        log: str | Path | list[Path],
        out: str | Path | None = None,
        *,
        overrides: Mapping[str, str] | None = None,
        deskew: bool | None = None,
        recover: bool = False,
        truth: bool = True,
        on_result: Callable[[TerrainResult], None] | None = None,
        pose_source: str | None = None,
        lidar_model: str | None = None,
    ) -> TerrainRun:
        """The terrain stage alone; the terrain clouds written to ``out`` (MCAP) when given.
        With ``truth`` and a simulator recording, the figures against its ground truth."""
        cfg = self.config
        if out is not None:
            check_output_log(out, "mcap", overwrite=self.overwrite)
        lg = self._open(log, overrides, recover, ("lidar",), TERRAIN_TOPICS, pose_source,
                        lidar_model)
        with lg.reader:
            key = self._terrain_key(lg, deskew)
            self._verify("terrain", key)
            summary = self._run_sensor_stages(lg, {"terrain": key}, ("terrain",), deskew)["terrain"]
            trajectory = lg.trajectory
        entry = self.cache.entry("terrain", key)
        check = None
        if truth:
            from trailmap.evaluation.terrain_truth import TerrainTruthCheck
            from trailmap.sim.truth import load_ground_truth

            first = log[0] if isinstance(log, list) else log
            try:
                check = TerrainTruthCheck(load_ground_truth(Path(first)),
                                          threshold=cfg.terrain.cost.threshold)
            except InputError:
                check = None
        threshold = cfg.terrain.cost.threshold
        run = TerrainRun(lg.reader.name, None, summary["lidar_topic"], summary["extrinsic"],
                         summary["scans"], summary["report"], threshold=threshold)
        run.notes = [*summary.get("read_lines", []), *summary["pose_lines"],
                     *_report_lines(ScanReport, summary["scans"]),
                     *summary["report"]["notices"], *self.notes]

        def each(result: TerrainResult) -> None:
            run.points += len(result.cloud)
            run.above_threshold += int(np.count_nonzero(result.cloud.height > threshold))
            if check is not None:
                check.add(result)
            if on_result is not None:
                on_result(result)

        results = self._read_entry(entry,
                                   lambda a: decode_terrain(a, cfg.terrain.cost))
        if out is not None:
            with self._clock.stage("write"):
                run.out = outputs.write_terrain_mcap(out, results, trajectory, each,
                                                     overwrite=self.overwrite)
        else:
            for r in results:
                each(r)
        if check is not None:
            run.truth_lines = check.report().lines()
        return run

    # ----------------------------------------------------------------------------- plan
    def plan(
        self,
        map_dir: str | Path,
        goal,
        start=None,
        weight: float | None = None,
        out_dir: str | Path | None = None,
        *,
        progress_text: Callable[[str], None] | None = None,
        on_improve: Callable[[float, np.ndarray, float], None] | None = None,
    ):
        """Plan on a map folder with the config's planner, waypoint and follower settings;
        writes the plan folder (default: ``plan/`` beside the map folder). The prepared
        planning map (downsampled map, k-d trees, edge raster) is cached, keyed by the map's
        content at this w and the preparation settings, so repeated plans pay for it once.
        ``on_improve(cost, path, t)`` sees every improvement of the best cost. Returns
        (:class:`~trailmap.planning.stage.PlanOutcome`, the files written)."""
        from trailmap.planning.stage import run_plan

        cfg = self.config
        target = Path(out_dir) if out_dir is not None else map_folder(map_dir).parent / "plan"
        outputs.check_output_folder(target, "plan", self.overwrite)
        tmap = load_map(map_dir)
        stamp_ns = int(load_map_meta(map_dir).get("stamp_ns", 0) or 0)
        outcome = run_plan(tmap, goal, start, weight, planner=cfg.planner,
                           waypoints=cfg.waypoints, follower=cfg.follower, stamp_ns=stamp_ns,
                           progress=progress_text, on_improve=on_improve,
                           prepare=self._prepared_map)
        if progress_text is not None:
            progress_text("writing outputs")
        paths = outputs.write_plan_folder(outcome, tmap, target, self.overwrite)
        return outcome, paths


    # ---------------------------------------------------------------------------- sweep
    def sweep(
        self,
        log_or_map: str | Path,
        out_dir: str | Path,
        *,
        weights: Sequence[float],
        runs: int,
        route: str | None = None,
        start=None,
        goal=None,
        seed: int | None = None,
        iterations: int = 6000,
        jobs: int = 1,
        progress: Callable[[int, int], None] | None = None,
        recover: bool = False,
    ):
        """The weight study (``trailmap sweep-weights``) on a map folder, or on a log whose map
        the pipeline builds (from its cache). ``route`` names a route of the recording's
        simulated world (start and goal its ends), else ``start`` and ``goal`` (map frame, m).
        With a simulator recording the runs are judged on its ground truth. Returns a
        :class:`~trailmap.pipeline.sweep.SweepResult`."""
        from trailmap.pipeline.sweep import SweepSpec, run_sweep, write_sweep_folder

        outputs.check_output_folder(out_dir, "sweep", self.overwrite)
        bad = [w for w in weights if not 0.0 <= float(w) <= 1.0]
        if bad or not weights:
            raise InputError(f"--weights {bad[0]:g}: every weight must lie in [0, 1]" if bad
                             else "--weights: give at least one weight, e.g. 0,0.5,1")
        path = Path(log_or_map)
        if not path.exists():
            raise InputError(f"{path}: not found (give a recording or a map folder)")
        truth = None
        log_file = None
        if (path.is_dir() and (path / "map.npz").is_file()) or path.suffix == ".npz":
            tmap = load_map(path)
        else:
            tmap = self.build_map(path, None, recover=recover).map
            log_file = path
        if log_file is not None:
            from trailmap.sim.truth import find_ground_truth, load_ground_truth

            try:
                truth = load_ground_truth(find_ground_truth(log_file))
            except InputError:
                truth = None
        if route is not None:
            start, goal = _route_ends(truth, route, tmap)
        elif start is None or goal is None:
            raise InputError("give --route NAME, or --start X Y Z and --goal X Y Z")
        spec = SweepSpec(tuple(float(w) for w in weights), int(runs),
                         int(self.config.planner.seed if seed is None else seed),
                         route or "custom", tuple(map(float, start)), tuple(map(float, goal)),
                         int(iterations))
        root = None if self.cache.ephemeral else str(self.cache.root)
        results = run_sweep(tmap, self.config, spec, truth=None if truth is None else
                            truth.raster, jobs=jobs, cache_root=root, progress=progress)
        counters = {k: dataclasses.asdict(v) for k, v in self.counters.items()}
        return write_sweep_folder(Path(out_dir), results, tmap, spec, self.config,
                                  {"log_or_map": str(path), "counters": counters,
                                   "jobs": jobs}, self.overwrite)

    def _prepared_map(self, points, traversability, params, labels):
        """:func:`~trailmap.planning.rrt_star.prepare_map` through the cache (stage
        ``planning``: one entry per map content, w and preparation settings)."""
        from trailmap.planning.rrt_star import PreparedMap, prepare_map, prepared_map_key

        key = prepared_map_key(points, traversability, params, labels)
        entry = self.cache.entry("planning", key)
        counter = self.counters["planning"]
        if entry.complete:
            try:
                pmap = PreparedMap.from_arrays(next(entry.iter_chunks()))
                counter.cached += 1
                return pmap
            except CacheCorruption as exc:
                self._damaged("planning", exc.path, exc.why)
        pmap = prepare_map(points, traversability, params, labels)
        counter.computed += 1
        entry.clear()
        entry.start({"log": "map"})
        entry.finish([entry.write_chunk(0, pmap.to_arrays())], 1, {})
        return pmap


def _resume_point(entry: CacheEntry, chunks: int, names: list[str]
                  ) -> tuple[int, list[str], dict[str, np.ndarray] | None]:
    """Where a stateful stage continues: (chunks kept, their names, the state snapshot after
    the last of them, or None to start over)."""
    snapshot = entry.latest_state() if chunks else None
    if snapshot is not None and snapshot[0] >= chunks:
        snapshot = None
    if chunks and snapshot is None:
        entry.truncate(0)  # no snapshot to continue from: start over
        return 0, [], None
    if snapshot is not None and snapshot[0] < chunks - 1:  # killed between chunk and snapshot
        chunks = snapshot[0] + 1
        names = names[:chunks]
        entry.truncate(chunks)
    return chunks, names, None if snapshot is None else snapshot[1]


def _without_cloud(result: TerrainResult) -> TerrainResult:
    """``result`` with an empty terrain cloud (what registration from the scan sample sends)."""
    cloud = TerrainCloud(result.stamp_ns, result.cloud.frame_id, np.zeros((0, 3)), np.zeros(0))
    return dataclasses.replace(result, cloud=cloud, cost=np.zeros(0))


def _feed_decoded(run: _ChunkedRun, item: EncodedRGBDFrame | EncodedScan) -> bool:
    """Decode ``item`` here (in the thread of the stage that uses it) and feed it to ``run``;
    False when it was corrupt (counted in the reading's report, not fed)."""
    frame = item.decode()
    if frame is None:
        return False
    run.feed(frame)
    return True


class _Branch:
    """One stage fed from its own thread: the camera branch (segmentation, semantic cloud) and
    the LiDAR branch (deskew, terrain analysis) of build-map run side by side, both cores busy
    (torch and OpenCV release the GIL in their kernels; the terrain stage itself runs in a
    process of its own, a :class:`StageProcess`, as much of its numpy work holds the GIL in
    short steps that the other threads would stall). Items arrive in log order
    through a bounded queue, so the stage sees exactly the sequence of a serial run and its
    results are identical. With ``decodes`` the items are encoded sensor frames, decoded here.
    An error in the branch stops the read at the next item."""

    _END = object()

    def __init__(self, stage: str, run: _ChunkedRun, progress: StageProgress,
                 depth: int = 8, *, decodes: bool = False) -> None:
        import queue
        import threading

        self.stage, self.run, self.progress, self.decodes = stage, run, progress, decodes
        self.seconds = self.cpu_seconds = 0.0  # wall and this thread's CPU in the stage
        self.error: BaseException | None = None
        self.stopping = False
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._thread = threading.Thread(target=self._work, name=f"trailmap-{stage}", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is self._END:
                return
            if self.error is not None or self.stopping:
                continue  # drain
            try:
                t0, c0 = time.perf_counter(), time.thread_time()
                if self.decodes:
                    fed = _feed_decoded(self.run, item)
                else:
                    self.run.feed(item)
                    fed = True
                self.seconds += time.perf_counter() - t0
                self.cpu_seconds += time.thread_time() - c0
                if fed:
                    self.progress.advance(self.stage)
            except BaseException as exc:  # re-raised in the reading thread
                self.error = exc

    def put(self, item: Any) -> None:
        self.raise_error()
        self._queue.put(item)

    def raise_error(self) -> None:
        if self.error is not None:
            raise self.error

    def close(self) -> None:
        """Let the branch finish its queue (or drop it when the read was interrupted)."""
        import sys

        self.stopping = sys.exc_info()[0] is not None
        self._queue.put(self._END)
        self._thread.join()


class _Join:
    """Fusion and registration of a cold build, beside the sensor branches: each semantic
    cloud and terrain result a branch computes is also handed here and turned into the form
    the cache gives back (encoded and decoded, so the results are those of a build that reads
    them from the cache). A fusion thread pairs them in stamp order (``pair_keyframes``) and
    fuses each pair; every terrain result also goes to a registration thread (a
    :class:`_Branch`) whose stage runs in a process of its own (Open3D's normal estimation
    and voxel grid hold the GIL for their whole call). Both stages write their cache entries
    as they go, so a killed build resumes from them as from any other.

    The queues from the branches are bounded well above how far one branch can run ahead of
    the other (the reader feeds both in log order through queues of 8), so the fusion thread,
    waiting for the other stream, never blocks a branch; after an error or the end of its
    pairs it drains both queues to their end."""

    _END = object()

    def __init__(self, pipe: Pipeline, keys: dict[str, str], lg: _Log,
                 depth: int = 64) -> None:
        import queue

        self.pipe, self.keys, self.lg = pipe, keys, lg
        self.attached = False
        self.error: BaseException | None = None
        self.stopping = False
        self.dropped: dict[str, int] = {}
        self.fusion_summary: dict[str, Any] = {}
        self._frames: queue.Queue = queue.Queue(maxsize=depth)
        self._clouds: queue.Queue = queue.Queue(maxsize=depth)
        self._ended: set[int] = set()
        self._thread = None
        self._registration: _Branch | None = None
        self._reg_run: _ChunkedRun | None = None
        # each item through the cache codec, as a later run reads it (in the fusion thread)
        self._frame_roundtrip: Callable[[Any], Any] | None = None
        self._cloud_roundtrip: Callable[[Any], Any] | None = None
        # registration in a process of its own (started now: its imports overlap the
        # trajectory's read), off the GIL that the LiDAR branch needs; see StageProcess
        self._worker: StageProcess | None = StageProcess(
            "trailmap-registration", preload=("trailmap.mapping.registration",)
        ).build(RegistrationStage, pipe.config.mapping.registration)

    def attach(self, runs: dict[str, _ChunkedRun]) -> None:
        """Tap the perception and terrain runs' outputs and start the threads."""
        import threading

        pipe, log_name = self.pipe, self.lg.reader.name
        cost = pipe.config.terrain.cost
        f_entry, chunks, names = pipe._entry("fusion", self.keys["fusion"], log_name)
        self._feed, self._finish = pipe._fusion_run(f_entry, chunks, names)
        r_entry, chunks, names = pipe._entry("registration", self.keys["registration"],
                                             log_name)
        self._reg_entry = r_entry
        self._reg_run = pipe._registration_run(r_entry, chunks, names, self._worker)
        info = self.lg.reader.topics.get(self.lg.roles["rgb"])
        pipe.progress.start("fusion", info.count if info else None, ITEM_UNITS["fusion"])
        pipe.progress.start("registration", None, ITEM_UNITS["registration"])
        self._registration = _Branch("registration", self._reg_run, pipe.progress, depth=256)

        def tap(run: _ChunkedRun, out: Any) -> None:
            compute = run.compute

            def computed(item: Any) -> Any:
                result = compute(item)
                if result is not None:
                    out.put(result)
                return result

            run.compute = computed

        def roundtrip_terrain(r: TerrainResult) -> TerrainResult:
            return decode_terrain(encode_terrain([r]), cost)[0]

        tap(runs["perception"], self._frames)
        tap(runs["terrain"], self._clouds)
        tap(runs["terrain"], self._registration)  # every scan, as the cache will give it
        if pipe.config.mapping.registration.source != "scan":
            register = self._reg_run.compute
            self._reg_run.compute = lambda r: register(roundtrip_terrain(r))
        # else registration reads the stamp, the sensor pose and the scan sample, which the
        # cache stores as they are (int64, float64, float32): the roundtrip (9 ms of CPU a
        # scan, almost all of it the terrain cloud) would give them back unchanged
        self._frame_roundtrip = lambda c: decode_perception(encode_perception([c]))[0]
        self._cloud_roundtrip = roundtrip_terrain
        self._thread = threading.Thread(target=self._work, name="trailmap-fusion", daemon=True)
        self._thread.start()
        self.attached = True

    def _stream(self, q, roundtrip: Callable[[Any], Any] | None = None) -> Iterator[Any]:
        while True:
            item = q.get()
            if item is self._END:
                self._ended.add(id(q))
                return
            yield item if roundtrip is None else roundtrip(item)

    def _work(self) -> None:
        max_dt = self.pipe.config.mapping.association.max_pair_dt_s
        roundtrip = self._cloud_roundtrip
        last: tuple[Any, Any] = (None, None)  # the last cloud paired, as the cache gives it
        try:
            # clouds are paired by stamp as computed and only the paired ones roundtripped
            # (with keyframes, 3 in 10 of them)
            for frame, cloud in pair_keyframes(self._stream(self._frames, self._frame_roundtrip),
                                               self._stream(self._clouds), max_dt,
                                               self.dropped):
                if self.stopping:
                    break
                if last[0] is not cloud:
                    last = (cloud, roundtrip(cloud))
                self._feed((frame, last[1]))
        except BaseException as exc:  # re-raised in the reading thread
            self.error = exc
        for q in (self._frames, self._clouds):
            if id(q) not in self._ended:
                for _ in self._stream(q):
                    pass

    def close(self) -> None:
        """The branches are done (or stopped): end both streams and wait for the threads."""
        import sys

        if not self.attached:
            return
        self.stopping = sys.exc_info()[0] is not None
        self._frames.put(self._END)
        self._clouds.put(self._END)
        self._thread.join()
        self._registration.close()
        self.release()

    def release(self) -> None:
        """End the registration worker (idempotent; also when the join never attached)."""
        if self._worker is not None:
            self.pipe._close_worker("registration", self._worker)
            self._worker = None

    def raise_error(self) -> None:
        if self.error is not None:
            raise self.error
        self._registration.raise_error()

    def finish(self) -> None:
        """Store what is left and the summaries (after :meth:`close`, without error)."""
        self.raise_error()
        pipe = self.pipe
        self.fusion_summary = self._finish(self.dropped)
        self._regs = pipe._registration_finish(self._reg_run, self._reg_entry)

    def registrations(self) -> dict[int, Registration]:
        return self._regs


class _ChunkedRun:
    """Feeds items to a stage's ``compute`` and stores its outputs in chunks of the entry.

    The first ``skip`` items that ``counts`` (a cheap test of whether ``compute`` would return
    a result) are already in the cache: they are passed over without computing. ``state``
    (stateful stages) is snapshotted after each chunk so that a resumed run can continue.
    ``summary`` values may be callables, evaluated at :meth:`finish`.
    """

    def __init__(self, entry: CacheEntry, stage: str, chunks: int, names: list[str],
                 compute: Callable[[Any], Any], counts: Callable[[Any], bool],
                 encode: Callable[[list], dict], *,
                 state: Callable[[], dict[str, np.ndarray]] | None = None,
                 summary: dict[str, Any] | None = None) -> None:
        self.entry, self.stage = entry, stage
        self.size = int(entry.info_json().get("chunk_items") or CHUNK_ITEMS[stage])
        self.skip = chunks * self.size
        self.names = list(names)
        self.items = self.skip
        self.compute, self.counts, self.encode, self.state = compute, counts, encode, state
        self.summary = dict(summary or {})
        self.buf: list[Any] = []

    def feed(self, item: Any) -> None:
        if self.skip:
            if self.counts(item):
                self.skip -= 1
            return
        out = self.compute(item)
        if out is None:
            return
        self.buf.append(out)
        self.items += 1
        if len(self.buf) >= self.size:
            self._flush()

    def _flush(self) -> None:
        if not self.buf:
            return
        index = len(self.names)
        self.names.append(self.entry.write_chunk(index, self.encode(self.buf)))
        self.buf = []
        if self.state is not None:
            self.entry.write_state(index, self.state())

    def finish(self, extra: dict[str, Any]) -> dict[str, Any]:
        if self.skip:
            raise InputError(
                f"the {self.stage} cache entry holds more items than this log gives; "
                "rerun with --force " + self.stage
            )
        if self.buf:
            index = len(self.names)
            self.names.append(self.entry.write_chunk(index, self.encode(self.buf)))
            self.buf = []
        summary = {k: (v() if callable(v) else v) for k, v in self.summary.items()}
        summary.update(extra)
        self.entry.finish(self.names, self.items, summary)
        return self.entry.summary


def _checked_model(model: str | Path | None) -> str | Path | None:
    """``model`` (a checkpoint path or None: the backend's default), if it is a file."""
    if model is not None and not Path(model).is_file():
        raise InputError(f"{model}: model file not found; pass --model PATH")
    return model


def _icp_stats(regs: list[Registration], params: RegistrationParams) -> IcpStats:
    runs = [r for r in regs if r.ran_icp]
    ok = [r for r in regs if r.accepted]
    rejected: dict[str, int] = {}
    for r in regs:
        if r.reason not in ("ok", "first", "disabled", "between keyframes"):
            rejected[r.reason] = rejected.get(r.reason, 0) + 1
    last = regs[-1] if regs else None
    enabled = params.enabled
    return IcpStats(
        enabled=enabled,
        estimator=params.estimator if enabled else None,
        registrations=len(regs),
        runs=len(runs),
        accepted=len(ok),
        rejected=rejected,
        mean_fitness=float(np.mean([r.fitness for r in ok])) if ok else None,
        mean_rmse=float(np.mean([r.rmse for r in ok])) if ok else None,
        max_step_m=max((r.step_translation_m for r in ok), default=0.0),
        max_step_deg=max((r.step_rotation_deg for r in ok), default=0.0),
        final_correction_m=last.correction_translation_m if last else 0.0,
        final_correction_deg=last.correction_rotation_deg if last else 0.0,
        source=params.source if enabled else None,
        median_sigma=_median_sigma(ok) if enabled else None,
        between_keyframes=sum(r.reason == "between keyframes" for r in regs),
    )


def _median_sigma(regs: list[Registration]) -> dict[str, float | None]:
    """Median ICP standard deviation per axis over ``regs`` (x, y, z in m, yaw in deg; an
    axis none of them constrained: None)."""
    sig = np.array([r.sigma for r in regs]).reshape(-1, 6)
    out: dict[str, float | None] = {}
    for name, axis, scale in (("x_m", 3, 1.0), ("y_m", 4, 1.0), ("z_m", 5, 1.0),
                              ("yaw_deg", 2, math.degrees(1.0))):
        col = sig[:, axis][np.isfinite(sig[:, axis])]
        out[name] = float(np.median(col)) * scale if len(col) else None
    return out


def _report_lines(cls, data: Mapping[str, Any]) -> list[str]:
    """The ``lines()`` of an io report dataclass rebuilt from its stored dict."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in data.items() if k in names}).lines()


def _route_ends(truth, route: str, tmap: TraversabilityMap, on_map_m: float = 0.5):
    """Start and goal (map frame = the simulated world's frame, m) of a route of the world the
    recording was made in: its first and last points that lie on the map (a map point within
    ``on_map_m``: the robot's own start is usually not mapped, the camera sees from 0.5 m
    ahead), at the map's height there."""
    from scipy.spatial import cKDTree

    from trailmap.sim.config import load_world
    from trailmap.sim.world import build_world

    if truth is None:
        raise InputError(f"--route {route}: only a simulator recording (with its ground truth "
                         "folder) names routes; give --start X Y Z and --goal X Y Z")
    world = build_world(load_world(Path(truth.path) / "world.yaml"))
    line = world.route(route)
    tree = cKDTree(np.asarray(tmap.points)[:, :2])
    dist, idx = tree.query(np.asarray(line.xy))
    on_map = np.flatnonzero(dist <= on_map_m)
    if len(on_map) < 2:
        raise InputError(f"--route {route}: the route does not run over this map (no map point "
                         f"within {on_map_m} m of it); give --start X Y Z and --goal X Y Z")
    ends = []
    for k in (on_map[0], on_map[-1]):
        xy = line.xy[k]
        ends.append((float(xy[0]), float(xy[1]), float(tmap.points[idx[k], 2])))
    return ends[0], ends[1]
