"""The simulated hiking-trail world and its recordings (``trailmap simulate``)."""

from __future__ import annotations

from pathlib import Path

from pydantic import ValidationError

from trailmap.configfile import load_yaml, validation_message
from trailmap.errors import ConfigError
from trailmap.resources import resolve
from trailmap.sim.config import SimConfig


def load_sim_config(path: str | Path | None) -> SimConfig:
    """Sensor/drive settings from a YAML file or a shipped sim config's name (None: the
    defaults, full HDL-32E and ZED 2i rates)."""
    if path is None:
        return SimConfig()
    path = resolve("sim", path)
    try:
        return SimConfig.model_validate(load_yaml(path))
    except ValidationError as exc:
        raise ConfigError(validation_message(path, exc)) from None
