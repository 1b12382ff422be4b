"""Robot profiles: footprint, height and sensor extrinsics (shipped: configs/robots/*.yaml).

A profile supplies base_link -> sensor transforms when a log has no TF for a sensor, the robot's
height for the semantic cloud's height filter and the footprint for planning and simulation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import Field, ValidationError

from trailmap.configfile import load_yaml, validation_message
from trailmap.errors import ConfigError
from trailmap.geometry import transform_from_rpy
from trailmap.resources import resolve
from trailmap.settings import Settings

DEFAULT_PROFILE = "husky_hdl32e_zed2i"

# optical frame axes (z forward, x right, y down) expressed in a camera body frame (REP-103)
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


class Extrinsic(Settings):
    translation: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    optical: bool = False

    def matrix(self) -> np.ndarray:
        """4x4 transform base_link <- sensor frame."""
        r, p, y = np.radians(self.rpy)
        t = transform_from_rpy(self.translation, r, p, y)
        if self.optical:
            t[:3, :3] = t[:3, :3] @ R_BODY_OPTICAL
        return t


class RobotProfile(Settings):
    """A wheeled robot and its sensors; lengths in metres, extrinsics relative to base_link."""

    name: str
    base_frame: str = "base_link"
    length: float = Field(gt=0)
    width: float = Field(gt=0)
    height: float = Field(gt=0, description="top of the robot above the ground, m")
    wheelbase: float = Field(gt=0)
    track: float = Field(gt=0)
    max_speed: float = Field(1.0, gt=0)
    max_yaw_rate: float = Field(1.0, gt=0)
    sensors: dict[str, Extrinsic] = Field(default_factory=dict)

    def extrinsic(self, frame_id: str) -> np.ndarray:
        """base_link <- ``frame_id`` from the profile, or a ConfigError naming the frame."""
        try:
            return self.sensors[frame_id].matrix()
        except KeyError:
            known = ", ".join(sorted(self.sensors)) or "none"
            raise ConfigError(
                f"robot profile {self.name!r} has no extrinsic for frame {frame_id!r} "
                f"(it has: {known}); add it under sensors: in the profile"
            ) from None

    def extrinsics(self) -> dict[str, np.ndarray]:
        """base_link <- sensor frame of every sensor in the profile (the TF fallback)."""
        return {name: e.matrix() for name, e in self.sensors.items()}


def load_profile(name_or_path: str | Path = DEFAULT_PROFILE) -> RobotProfile:
    """Load a profile from a YAML file or by a shipped profile's name."""
    path = resolve("robot", name_or_path)
    data = load_yaml(path)
    try:
        return RobotProfile.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(validation_message(path, exc)) from None
