"""The base of every settings model (pipeline config sections, stage parameters, the simulator's
and the robot profile's models): unknown keys refused, values frozen, and every float finite —
NaN and ±Infinity (YAML ``.nan``, ``.inf``) are refused where they are read, with the key's
name, instead of running a build on them."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

__all__ = ["Settings"]


class Settings(BaseModel):
    """A frozen settings model whose floats (nested ones included) must be finite."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
