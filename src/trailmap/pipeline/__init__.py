"""The pipeline room: runs trailmap's stages with a content-keyed stage cache and writes the
outputs of each command (see :class:`Pipeline`)."""

from trailmap.pipeline.cache import CACHE_ENV, CacheCorruption, EntryInfo, StageCache
from trailmap.pipeline.progress import StageProgress
from trailmap.pipeline.runner import BuildResult, IcpStats, Pipeline, StageCounter, TerrainRun
from trailmap.pipeline.stages import STAGES

__all__ = [
    "CACHE_ENV",
    "STAGES",
    "BuildResult",
    "CacheCorruption",
    "EntryInfo",
    "IcpStats",
    "Pipeline",
    "StageCache",
    "StageCounter",
    "StageProgress",
    "TerrainRun",
]
