"""The pipeline configuration: one YAML file (the shipped ``default``, ``configs/default.yaml``)
validated into typed sections. Every section's defaults are the paper's (or CMU's launch)
values; a user's file only needs the keys it changes. Stage modules own their parameter
models; this module composes them.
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
from trailmap.resources import resolve, shipped, shipped_model
from trailmap.robot import DEFAULT_PROFILE
from trailmap.settings import Settings
from trailmap.terrain.params import TerrainParams
from trailmap.types import DEFAULT_WEIGHT

DEFAULT_CONFIG = shipped("config", "default")
"""The shipped default config (``trailmap config show`` prints it merged with a user's file)."""
DEFAULT_MODEL = shipped_model()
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


class SweepConfig(Settings):
    """The weight study (``trailmap sweep-weights``): weights w in [0, 1], runs (seeds) per
    weight, RRT* samples per run (an iteration limit and no time limit: repeatable)."""

    weights: tuple[float, ...] = Field((0.0, 0.25, 0.5, 0.75, 1.0), min_length=1)
    runs: int = Field(5, ge=1)
    iterations: int = Field(6000, ge=100)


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
    sweep: SweepConfig = SweepConfig()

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
    """Load a pipeline config: a YAML file, a shipped config's name (e.g. ``sparse_lidar``) or
    None (the shipped ``default``), with one-line errors."""
    path = DEFAULT_CONFIG if path is None else resolve("config", path)
    try:
        return PipelineConfig.model_validate(load_yaml(path))
    except ValidationError as exc:
        raise ConfigError(validation_message(path, exc)) from None


def effective_yaml(path: str | Path | None = None, section: str | None = None) -> str:
    """The effective config of ``path`` (see :func:`load_config`) as YAML with every key: a
    file a user can start from. The shipped model shows as ``model: null`` (what selects it)."""
    import yaml

    cfg = load_config(path)
    data = cfg.model_dump(mode="json")
    if cfg.segmenter.model is not None and Path(cfg.segmenter.model) == DEFAULT_MODEL:
        data["segmenter"]["model"] = None
    if section is not None:
        data = {section: data[section]}
    source = "the defaults" if path is None else f"{path}, merged with the defaults"
    head = f"# trailmap pipeline config: {source}\n"
    return head + yaml.safe_dump(data, sort_keys=False, allow_unicode=True)
