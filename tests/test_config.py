"""The pipeline config: configs/default.yaml is valid and states the built-in defaults."""

from __future__ import annotations

import pytest

from trailmap.config import DEFAULT_CONFIG, PipelineConfig, load_config
from trailmap.configfile import load_yaml
from trailmap.errors import ConfigError


def _leaves(d, prefix=()):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _leaves(v, (*prefix, k))
        else:
            yield (*prefix, k), v


def test_default_yaml_equals_built_in_defaults():
    written = load_yaml(DEFAULT_CONFIG)
    defaults = PipelineConfig().model_dump(mode="json")
    for path, value in _leaves(written):
        expected = defaults
        for key in path:
            expected = expected[key]
        assert expected == value, ".".join(path)
    assert load_config() == PipelineConfig()


def test_papers_numbers_are_the_defaults():
    c = PipelineConfig()
    assert (c.semantic_cloud.min_range, c.semantic_cloud.max_range) == (0.5, 6.0)
    assert c.semantic_cloud.voxel_size == 0.1
    assert (c.semantic_cloud.sor_k, c.semantic_cloud.sor_alpha) == (10, 2.0)
    assert c.terrain.cost.threshold == 0.1 and c.fusion.weight == 0.75


def test_bad_config_values(tmp_path):
    bad = tmp_path / "c.yaml"
    bad.write_text("fusion:\n  weight: 1.5\n")
    with pytest.raises(ConfigError, match=r"fusion\.weight"):
        load_config(bad)
    bad.write_text("fusoin: {}\n")
    with pytest.raises(ConfigError, match="fusoin"):
        load_config(bad)
