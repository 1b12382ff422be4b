"""The stage graph: every stage of the pipeline declared once (:data:`GRAPH`).

A :class:`StageDecl` says what a stage is to the cache and to the executor: its name and code
version, the stages upstream of it, the log topic roles and the config sections it reads (and
how those enter its key), its codec, its chunk size and item unit, whether it is chunked and
whether it keeps state (snapshots). Everything else is derived from the list: the cache keys
(:func:`trailmap.pipeline.keys.graph_keys`), the downstream map (:meth:`StageGraph.downstream`),
``force`` validation, the stages ``trailmap cache`` lists and the stage table of
docs/pipeline.md (:meth:`StageGraph.markdown_table`).

The fusion weight w is applied at output time only: T(w) = 1 − (w·Cs + (1 − w)·Cg) from the
map's Cs and Cg, so no stage depends on it. Cs comes from the class labels and the cost table
in the map stage, so a new cost table redoes only the map stage.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trailmap.config import PipelineConfig
from trailmap.errors import ConfigKeyError
from trailmap.mapping.registration import registration_scan_sample
from trailmap.perception.params import SemanticCloudParams
from trailmap.pipeline import codecs
from trailmap.records import ScanSample
from trailmap.robot import RobotProfile

__all__ = [
    "GRAPH",
    "Codec",
    "KeyInputs",
    "StageDecl",
    "StageGraph",
    "checked_model",
    "scan_sample",
    "semantic_cloud_params",
]


@dataclass(frozen=True)
class Codec:
    """A stage's output as arrays: ``encode(items, ...) -> {name: array}``, ``decode(arrays,
    ...) -> items`` (the extra arguments are the stage's, e.g. terrain's cost parameters);
    ``as_stored(item, ...)``: one item as ``decode(encode([item]))`` gives it, computed
    directly (None: through the codec)."""

    encode: Callable[..., Any]
    decode: Callable[..., Any]
    as_stored: Callable[..., Any] | None = None


@dataclass(frozen=True)
class KeyInputs:
    """What a key reads besides the config: the opened log's identity and the run's options.

    ``digests``: topic -> digest of the topics the run digested; ``roles``: role -> topic;
    ``pose_digests``: ``pose:<topic>`` -> digest of every topic a trajectory may come from (all
    enter every sensor stage's key); ``source``: the run's pose source and LiDAR model;
    ``deskew``: the terrain command's choice (None: automatic)."""

    digests: Mapping[str, str]
    roles: Mapping[str, str]
    pose_digests: Mapping[str, str]
    profile: RobotProfile
    recover: bool
    source: Mapping[str, Any]
    deskew: bool | None = None

    def topics_of(self, roles: Iterable[str]) -> dict[str, str]:
        """Digests of the topics of ``roles`` and of every possible pose source."""
        out = {r: self.digests[t] for r in roles if (t := self.roles.get(r))}
        out.update(self.pose_digests)
        return out


KeyParts = Callable[[PipelineConfig, KeyInputs], dict[str, Any]]


@dataclass(frozen=True)
class StageDecl:
    """One stage. ``upstream``: stages whose outputs it reads (their keys enter its key);
    ``topics``: log topic roles it reads (their digests, the roles, the robot profile and the
    read mode enter its key); ``config``: the config sections it reads; ``key_parts``: what of
    them enters its key (None: the stage is keyed by the content it is given, ``content_key``);
    ``chunk_items`` items per cache chunk (``unit``); ``chunked``: written chunk by chunk as it
    runs (else one chunk at the end); ``stateful``: snapshots its state after each chunk, so a
    resumed run continues from it."""

    name: str
    version: int
    summary: str
    codec: Codec
    unit: str
    upstream: tuple[str, ...] = ()
    topics: tuple[str, ...] = ()
    config: tuple[str, ...] = ()
    key_parts: KeyParts | None = None
    chunk_items: int = 1
    chunked: bool = False
    stateful: bool = False
    content_key: str = ""


class StageGraph:
    """An ordered list of stages (each after the stages it reads) and what follows from it."""

    def __init__(self, stages: Iterable[StageDecl]) -> None:
        self.stages: tuple[StageDecl, ...] = tuple(stages)
        seen: set[str] = set()
        for s in self.stages:
            if s.name in seen:
                raise ValueError(f"stage {s.name} declared twice")
            missing = [u for u in s.upstream if u not in seen]
            if missing:
                raise ValueError(f"stage {s.name} reads {missing[0]}, which is not declared "
                                 "before it")
            seen.add(s.name)
        self._by_name = {s.name: s for s in self.stages}

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.stages)

    def __getitem__(self, name: str) -> StageDecl:
        return self._by_name[name]

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def __iter__(self):
        return iter(self.stages)

    def with_stage(self, stage: StageDecl) -> StageGraph:
        """A copy of this graph with ``stage`` added at the end (or replacing its namesake)."""
        if stage.name in self:
            return StageGraph(stage if s.name == stage.name else s for s in self.stages)
        return StageGraph((*self.stages, stage))

    def downstream(self, name: str) -> tuple[str, ...]:
        """``name`` and every stage that reads it, directly or not, in graph order: what a new
        output of ``name`` invalidates."""
        hit = {name}
        for s in self.stages:
            if any(u in hit for u in s.upstream):
                hit.add(s.name)
        return tuple(s.name for s in self.stages if s.name in hit)

    def expand_force(self, force: Iterable[str]) -> set[str]:
        """The stages to recompute for ``force`` (each named stage with its downstream); a name
        that is not a stage is a :class:`ConfigKeyError` of ``force``."""
        force = list(force)
        unknown = sorted(set(force) - set(self.names))
        if unknown:
            raise ConfigKeyError(f"{{force}} {unknown[0]}: not a stage; use one of "
                                 f"{', '.join(self.names)}")
        return {d for f in force for d in self.downstream(f)}

    def markdown_table(self) -> str:
        """The stage table of docs/pipeline.md."""
        rows = ["| stage | version | reads stages | reads topics | config | key | chunk | "
                "state | what it computes |", "|---|---|---|---|---|---|---|---|---|"]
        for s in self.stages:
            key = "inputs" if s.key_parts is not None else f"content ({s.content_key})"
            chunk = f"{s.chunk_items} {s.unit}" if s.chunked else f"one ({s.unit})"
            rows.append(
                f"| {s.name} | {s.version} | {', '.join(s.upstream) or '-'} | "
                f"{', '.join(s.topics) or '-'} | {', '.join(s.config) or '-'} | {key} | "
                f"{chunk} | {'snapshots' if s.stateful else '-'} | {s.summary} |")
        return "\n".join(rows) + "\n"


# ---------------------------------------------------------------------- what enters each key
def semantic_cloud_params(config: PipelineConfig, profile: RobotProfile) -> SemanticCloudParams:
    """The semantic cloud settings of a run: the robot's height from its profile unless the
    config sets one."""
    sc = config.semantic_cloud
    if "robot_height" not in sc.model_fields_set:
        sc = sc.model_copy(update={"robot_height": profile.height})
    return sc


def scan_sample(config: PipelineConfig) -> ScanSample:
    """What the terrain stage keeps of each scan for registration (always kept, so that
    switching registration or its estimator never recomputes terrain)."""
    return registration_scan_sample(config.mapping.registration)


def _log_parts(stage_topics: tuple[str, ...], inputs: KeyInputs) -> dict[str, Any]:
    return {"topics": inputs.topics_of(stage_topics), "roles": dict(inputs.roles),
            "profile": inputs.profile, "recover": inputs.recover, "source": dict(inputs.source)}


def checked_model(model: str | Path | None) -> str | Path | None:
    """``model`` (a checkpoint path or None: the backend's default), if it is a file."""
    if model is not None and not Path(model).is_file():
        raise ConfigKeyError(f"{model}: model file not found; pass {{segmenter.model}} PATH")
    return model


def _model_digest(config: PipelineConfig) -> str | None:
    from trailmap.perception.segmenter import file_digest

    model = checked_model(config.segmenter.model)
    return file_digest(model) if model is not None else None


_PERCEPTION_TOPICS = ("rgb", "depth", "camera_info", "depth_info", "labels", "odometry", "tf",
                      "tf_static")  # fmt: skip
_TERRAIN_TOPICS = ("lidar", "odometry", "tf", "tf_static")


def _perception_parts(cfg: PipelineConfig, inputs: KeyInputs) -> dict[str, Any]:
    return {**_log_parts(_PERCEPTION_TOPICS, inputs),
            "segmenter": cfg.segmenter.model_dump(mode="json", exclude={"model"}),
            "model": _model_digest(cfg),
            "semantic_cloud": semantic_cloud_params(cfg, inputs.profile)}


def _terrain_parts(cfg: PipelineConfig, inputs: KeyInputs) -> dict[str, Any]:
    return {**_log_parts(_TERRAIN_TOPICS, inputs), "terrain": cfg.terrain,
            "deskew": inputs.deskew, "scan_sample": dataclasses.asdict(scan_sample(cfg))}


def _registration_parts(cfg: PipelineConfig, _inputs: KeyInputs) -> dict[str, Any]:
    """The registration settings; those of the other matchers do not enter with Open3D's
    (they do not change its result, so such a build keys as before they existed)."""
    reg = cfg.mapping.registration
    unused = set() if reg.matcher != "open3d" else {
        "matcher", "matcher_voxel_m", "gicp_neighbors", "kiss_points_per_voxel"}
    return {"registration": reg.model_dump(mode="json", exclude=unused)}


def _map_parts(cfg: PipelineConfig, inputs: KeyInputs) -> dict[str, Any]:
    mp = cfg.mapping
    return {"semantic_cost": mp.semantic_cost, "voxel_size_m": mp.voxel_size_m,
            "min_observations": mp.min_observations, "unmatched": mp.association.unmatched,
            "unmatched_geometric_cost": mp.association.unmatched_geometric_cost}


# --------------------------------------------------------------------------------- the graph
# bump a stage's version when what it computes changes: its entries (and those downstream,
# whose keys contain its key) are then recomputed
GRAPH = StageGraph([
    StageDecl(
        "perception", 2, "RGB-D frames -> semantic clouds (map frame)",
        Codec(codecs.encode_perception, codecs.decode_perception), "RGB-D frames",
        topics=_PERCEPTION_TOPICS, config=("segmenter", "semantic_cloud", "robot"),
        key_parts=_perception_parts, chunk_items=32, chunked=True),
    StageDecl(
        "terrain", 5, "LiDAR scans -> terrain clouds with height and Cg, scan samples",
        Codec(codecs.encode_terrain, codecs.decode_terrain, codecs.terrain_as_stored), "scans",
        topics=_TERRAIN_TOPICS, config=("terrain", "mapping.registration", "robot"),
        key_parts=_terrain_parts, chunk_items=32, chunked=True, stateful=True),
    StageDecl(
        "fusion", 1, "semantic clouds x terrain clouds -> fused keyframes (labels, Cg)",
        Codec(codecs.encode_fusion, codecs.decode_fusion), "keyframes",
        upstream=("perception", "terrain"), config=("mapping.association",),
        key_parts=lambda cfg, _i: {"association": cfg.mapping.association},
        chunk_items=64, chunked=True),
    StageDecl(
        # every scan is registered, whichever RGB-D frames are fused: perception is no input
        "registration", 5, "every scan's terrain result -> ICP corrections",
        Codec(codecs.encode_registrations, codecs.decode_registrations), "scans",
        upstream=("terrain",), config=("mapping.registration",),
        key_parts=_registration_parts, chunk_items=256, chunked=True, stateful=True),
    StageDecl(
        "map", 1, "fused keyframes x corrections x Cs table -> global voxel map",
        Codec(codecs.encode_map, codecs.decode_map), "map",
        upstream=("fusion", "registration"),
        config=("mapping.semantic_cost", "mapping.voxel_size_m", "mapping.min_observations",
                "mapping.association.unmatched*"), key_parts=_map_parts),
    StageDecl(
        "planning", 2, "map at w -> prepared planning map (downsampled, k-d trees, edges)",
        Codec(codecs.encode_prepared_map, codecs.decode_prepared_map), "map",
        upstream=("map",), config=("planner",),
        content_key="planning.rrt_star.prepared_map_key: map arrays at w, preparation "
                    "settings"),
])
