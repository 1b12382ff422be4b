"""The pipeline room: runs trailmap's stages with a content-keyed stage cache and writes the
outputs of each command (see :class:`Pipeline`, and docs/pipeline.md for the stage graph,
the executor interface and the cache keys)."""

from trailmap.pipeline.api import Pipeline
from trailmap.pipeline.cache import CACHE_ENV, CacheCorruption, EntryInfo, StageCache
from trailmap.pipeline.context import StageCounter
from trailmap.pipeline.executor import Executor, LocalExecutor
from trailmap.pipeline.graph import GRAPH, StageDecl, StageGraph
from trailmap.pipeline.progress import StageProgress
from trailmap.pipeline.report import BuildResult, IcpStats, TerrainRun

STAGES = GRAPH.names

__all__ = [
    "CACHE_ENV",
    "GRAPH",
    "STAGES",
    "BuildResult",
    "CacheCorruption",
    "EntryInfo",
    "Executor",
    "IcpStats",
    "LocalExecutor",
    "Pipeline",
    "StageCache",
    "StageCounter",
    "StageDecl",
    "StageGraph",
    "StageProgress",
    "TerrainRun",
]
