"""The pipeline configuration: one YAML file (``configs/default.yaml``) validated into typed
sections. Every section's defaults are the paper's (or CMU's launch) values; a user's file only
needs the keys it changes. Stage modules own their parameter models; this module composes them.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from trailmap.configfile import load_yaml, validation_message
from trailmap.errors import ConfigError
from trailmap.mapping.params import MappingParams
from trailmap.perception.params import SegmenterParams, SemanticCloudParams, TrainParams
from trailmap.planning.params import FollowerParams, PlannerParams, WaypointParams
from trailmap.terrain.params import TerrainParams

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CONFIG = REPO_ROOT / "configs" / "default.yaml"


class TopicsConfig(BaseModel):
    """Topic per role; unset roles are detected from message types and names."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    lidar: str | None = None
    rgb: str | None = None
    depth: str | None = None
    camera_info: str | None = None
    depth_info: str | None = None
    odometry: str | None = None
    labels: str | None = None

    def overrides(self) -> dict[str, str]:
        return {k: v for k, v in self.model_dump().items() if v}


class FusionConfig(BaseModel):
    """Fusion C = w·Cs + (1 − w)·Cg; the field test used w = 0.75."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    weight: float = Field(0.75, ge=0.0, le=1.0)


class PipelineConfig(BaseModel):
    """All settings of a trailmap run."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    robot: str = "husky_hdl32e_zed2i"
    topics: TopicsConfig = TopicsConfig()
    segmenter: SegmenterParams = SegmenterParams()
    semantic_cloud: SemanticCloudParams = SemanticCloudParams()
    train: TrainParams = TrainParams()
    terrain: TerrainParams = TerrainParams()
    fusion: FusionConfig = FusionConfig()
    mapping: MappingParams = MappingParams()
    planner: PlannerParams = PlannerParams()
    waypoints: WaypointParams = WaypointParams()
    follower: FollowerParams = FollowerParams()


def load_config(path: str | Path | None = None) -> PipelineConfig:
    """Load a pipeline config (None: ``configs/default.yaml``) with one-line errors."""
    path = DEFAULT_CONFIG if path is None else Path(path)
    try:
        return PipelineConfig.model_validate(load_yaml(path))
    except ValidationError as exc:
        raise ConfigError(validation_message(path, exc)) from None
