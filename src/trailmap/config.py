"""The pipeline configuration: one YAML file (``configs/default.yaml``) validated into typed
sections. Every section's defaults are the paper's (or CMU's launch) values; a user's file only
needs the keys it changes. Stage modules own their parameter models; this module composes them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError, model_validator

from trailmap.configfile import load_yaml, validation_message
from trailmap.errors import ConfigError
from trailmap.mapping.params import MappingParams
from trailmap.perception.params import SegmenterParams, SemanticCloudParams, TrainParams
from trailmap.planning.params import FollowerParams, PlannerParams, WaypointParams
from trailmap.robot import DEFAULT_PROFILE
from trailmap.settings import Settings
from trailmap.terrain.params import TerrainParams
from trailmap.types import DEFAULT_WEIGHT

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CONFIG = REPO_ROOT / "configs" / "default.yaml"
DEFAULT_MODEL = REPO_ROOT / "data" / "samples" / "models" / "trailnet.pt"
"""The shipped trailnet model: the segmenter's model when the config names none."""


class TopicsConfig(Settings):
    """Topic per role; unset roles are detected from message types and names."""

    lidar: str | None = None
    rgb: str | None = None
    depth: str | None = None
    camera_info: str | None = None
    depth_info: str | None = None
    odometry: str | None = None
    labels: str | None = None

    def overrides(self) -> dict[str, str]:
        return {k: v for k, v in self.model_dump().items() if v}


class FusionConfig(Settings):
    """Fusion C = w·Cs + (1 − w)·Cg; the field test used w = 0.75."""

    weight: float = Field(DEFAULT_WEIGHT, ge=0.0, le=1.0)


class PipelineConfig(Settings):
    """All settings of a trailmap run."""

    robot: str = DEFAULT_PROFILE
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

    @model_validator(mode="before")
    @classmethod
    def _default_model(cls, data: Any) -> Any:
        """The trailnet backend without a model uses the shipped one (:data:`DEFAULT_MODEL`)."""
        if not isinstance(data, dict):
            return data
        seg = data.get("segmenter", {})
        if isinstance(seg, SegmenterParams):
            seg = seg.model_dump(exclude_unset=True)
        if isinstance(seg, dict) and seg.get("backend", "trailnet") == "trailnet" and (
            seg.get("model") is None
        ):
            data = {**data, "segmenter": {**seg, "model": DEFAULT_MODEL}}
        return data

    def with_options(self, **updates: Any) -> PipelineConfig:
        """This config with ``section__key=value`` updates (None values ignored), validated
        again (a ConfigError names a bad value); e.g. ``with_options(fusion__weight=0.5)``."""
        data = self.model_dump(exclude_unset=True)  # unset keys keep their derived defaults
        for path, value in updates.items():
            if value is None:
                continue
            *parents, last = path.split("__")
            node = data
            for name in parents:
                node = node.setdefault(name, {})
            node[last] = value
        if updates.get("segmenter__backend") not in (None, "trailnet") and (
            "segmenter__model" not in updates or updates["segmenter__model"] is None
        ):
            data["segmenter"].pop("model", None)  # the shipped trailnet model is not theirs
        try:
            return PipelineConfig.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(validation_message("options", exc)) from None


def load_config(path: str | Path | None = None) -> PipelineConfig:
    """Load a pipeline config (None: ``configs/default.yaml``) with one-line errors."""
    path = DEFAULT_CONFIG if path is None else Path(path)
    try:
        return PipelineConfig.model_validate(load_yaml(path))
    except ValidationError as exc:
        raise ConfigError(validation_message(path, exc)) from None
