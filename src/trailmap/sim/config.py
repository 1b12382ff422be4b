"""Configuration of the simulated hiking-trail world, its sensors and the recording.

World files are YAML (see ``configs/worlds/``), validated into :class:`WorldConfig`. Units are
metres, seconds and degrees where a name says ``_deg``; the world frame is ENU (REP-103).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import (
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    field_validator,
    model_serializer,
    model_validator,
)

from trailmap.classes import CLASS_NAMES
from trailmap.configfile import load_yaml, validation_message
from trailmap.errors import ConfigError
from trailmap.resources import resolve
from trailmap.settings import Settings


class _Model(Settings):
    """A settings model of this module (see :class:`trailmap.settings.Settings`)."""


class Hill(_Model):
    """A Gaussian hill: height (m) and standard deviation (m) at a world position."""

    x: float
    y: float
    height: float
    sigma: float = Field(gt=0)


class TerrainConfig(_Model):
    resolution: float = Field(0.25, gt=0.05, le=1.0, description="height-field mesh spacing, m")
    hills: tuple[Hill, ...] = ()
    random_hills: int = Field(8, ge=0, description="extra seeded hills")
    random_hill_height: tuple[float, float] = (0.5, 2.5)
    random_hill_sigma: tuple[float, float] = (8.0, 20.0)
    max_slope_deg: float = Field(15.0, gt=0, lt=45)
    grass_roughness: float = Field(0.01, ge=0, description="grass height noise, m")
    rough_trail_roughness: float = Field(0.03, ge=0, description="rough-trail height noise, m")
    trail_depression: float = Field(0.03, ge=0, description="how far trails sit below grass, m")


class TrailConfig(_Model):
    """A trail: a centre line through control points (m), smoothed by a Catmull-Rom spline."""

    name: str
    points: tuple[tuple[float, float], ...] = Field(min_length=2)
    width: tuple[float, float] = (1.0, 1.5)
    rough: tuple[tuple[float, float], ...] = Field(
        (), description="arc-length ranges (m, from the trail's start) of rough trail"
    )


class HazardConfig(_Model):
    """An impassable rock or fallen trunk on a trail, at arc length ``s`` (m)."""

    trail: str
    s: float = Field(ge=0)
    kind: Literal["rock", "log"]
    size: float = Field(0.5, gt=0, description="rock height or trunk radius·2, m")


class StructureConfig(_Model):
    """A human-made structure beside a trail (a bench or a sign post)."""

    trail: str
    s: float = Field(ge=0)
    kind: Literal["bench", "sign"] = "bench"
    offset: float = Field(1.6, description="lateral offset from the centre line, m (left +)")


class ClearingConfig(_Model):
    """A disc kept free of trees, bushes and rocks (e.g. a safe grass shortcut)."""

    x: float
    y: float
    radius: float = Field(gt=0)


class DensityConfig(_Model):
    trees_per_100m2: float = Field(1.6, ge=0)
    bushes_per_100m2: float = Field(2.5, ge=0)
    rocks_per_100m2: float = Field(0.6, ge=0)
    roots_per_10m: float = Field(1.4, ge=0, description="roots crossing the trail, per 10 m")
    leaning_tree_fraction: float = Field(0.2, ge=0, le=1)


class AppearanceConfig(_Model):
    """How the camera sees the world: sun, light levels, haze and surface colours.

    The defaults are the standard look (what a world without ``appearance`` renders); the LiDAR
    and the ground truth do not depend on it. Directions are in the world frame (ENU).
    """

    sun_azimuth: float = Field(
        0.8, ge=-2 * np.pi, le=2 * np.pi, description="sun direction, rad counter-clockwise from +x"
    )
    sun_elevation: float = Field(0.9, gt=0, le=np.pi / 2, description="sun above horizon, rad")
    ambient: float = Field(0.5, ge=0, le=1.5, description="light on faces turned from the sun")
    diffuse: float = Field(0.6, ge=0, le=1.5, description="extra light on faces lit head-on")
    haze_distance: float = Field(90.0, gt=0, description="m over which haze transmits 1/e")
    texture_scale: float = Field(
        1.0, gt=0, description="multiplies every class's texture tile size (m per tile)"
    )
    texture_contrast: float = Field(
        1.0, ge=0, le=2.0, description="multiplies every class's texture contrast"
    )
    tint: tuple[tuple[float, float, float], ...] | None = Field(
        None,
        description="RGB gain per class (8 rows in class-id order, 1 = standard colour)",
    )

    @model_validator(mode="after")
    def _check_tint(self) -> AppearanceConfig:
        if self.tint is not None and len(self.tint) != 8:
            raise ValueError("tint needs one RGB gain per class (8 rows)")
        return self


class WorldConfig(_Model):
    """A procedural hiking-trail world; deterministic from ``seed`` and these values."""

    name: str = "world"
    seed: int = 0
    bounds: tuple[float, float, float, float] = (-50.0, 50.0, -50.0, 50.0)
    terrain: TerrainConfig = TerrainConfig()
    trails: tuple[TrailConfig, ...] = Field(min_length=1)
    routes: dict[str, tuple[str, ...]] = Field(
        description="route name -> trails driven in order (each starts where the last ends)"
    )
    hazards: tuple[HazardConfig, ...] = ()
    structures: tuple[StructureConfig, ...] = ()
    clearings: tuple[ClearingConfig, ...] = ()
    density: DensityConfig = DensityConfig()
    raster_resolution: float = Field(0.1, gt=0, le=0.1, description="ground-truth raster, m")
    appearance: AppearanceConfig | None = Field(
        None, description="lighting and colours of the camera images (None: the standard look)"
    )

    @model_serializer(mode="wrap")
    def _drop_standard_look(self, handler: SerializerFunctionWrapHandler) -> dict:
        """Without ``appearance`` a dump is what it was before the field existed."""
        data = handler(self)
        if isinstance(data, dict) and data.get("appearance", 0) is None:
            del data["appearance"]
        return data

    @model_validator(mode="after")
    def _check_names(self) -> WorldConfig:
        names = {t.name for t in self.trails}
        if len(names) != len(self.trails):
            raise ValueError("trail names must be unique")
        for route, trails in self.routes.items():
            missing = [t for t in trails if t not in names]
            if missing or not trails:
                raise ValueError(f"route {route!r} names unknown trails {missing}")
        for item in (*self.hazards, *self.structures):
            if item.trail not in names:
                raise ValueError(f"{type(item).__name__} on unknown trail {item.trail!r}")
        xmin, xmax, ymin, ymax = self.bounds
        if not (xmin < xmax and ymin < ymax):
            raise ValueError("bounds must be (xmin, xmax, ymin, ymax) with min < max")
        return self


class WorldVariation(_Model):
    """Ranges :func:`~trailmap.sim.variation.generate_world` draws a park from, given a world seed.

    Each field is a (low, high) range drawn uniformly (counts: integers, both ends included),
    or a scale applied to the base world's value. Distances in metres, angles in radians.
    """

    symmetry: bool = Field(
        True,
        description="rotate the park by a random multiple of 90 deg about the bounds' centre "
        "and mirror it with probability 1/2 (quarter turns only when the bounds are square)",
    )
    point_jitter: float = Field(
        2.0, ge=0, description="m, each interior trail control point moves up to this far"
    )
    bend_offset: float = Field(
        2.0,
        ge=0,
        description="m, a new control point between two others (with probability 1/2) sits up "
        "to this far beside their midpoint: more and other curves",
    )
    width_low: tuple[float, float] = Field(
        (0.9, 1.2), description="m, range of each trail's narrowest width"
    )
    width_span: tuple[float, float] = Field(
        (0.2, 0.6), description="m, range of each trail's widest minus narrowest width"
    )
    rough_stretches: tuple[int, int] = Field((0, 3), description="rough stretches per trail")
    rough_length: tuple[float, float] = Field((8.0, 20.0), description="m, rough stretch length")
    hazards: tuple[int, int] = Field((2, 5), description="impassable rocks / trunks on trails")
    hazard_rock_size: tuple[float, float] = Field((0.45, 0.8), description="m, rock height")
    hazard_log_size: tuple[float, float] = Field((0.35, 0.5), description="m, trunk diameter")
    structures: tuple[int, int] = Field((2, 6), description="benches and signs beside trails")
    structure_offset: tuple[float, float] = Field(
        (1.3, 2.2), description="m, structure distance from the centre line (either side)"
    )
    hill_scale: tuple[float, float] = Field(
        (0.5, 1.5), description="scale of the base world's fixed hills' heights"
    )
    random_hills: tuple[int, int] = Field((4, 12), description="extra seeded hills")
    density_scale: tuple[float, float] = Field(
        (0.6, 1.6), description="scale of each density (trees, bushes, rocks, roots), drawn apart"
    )
    leaning_tree_fraction: tuple[float, float] = Field((0.05, 0.4), description="leaning trees")
    sun_elevation: tuple[float, float] = Field((0.45, 1.3), description="rad above the horizon")
    ambient: tuple[float, float] = Field((0.38, 0.62), description="see AppearanceConfig")
    diffuse: tuple[float, float] = Field((0.45, 0.75), description="see AppearanceConfig")
    haze_distance: tuple[float, float] = Field((60.0, 140.0), description="m, see Appearance")
    texture_scale: tuple[float, float] = Field((0.7, 1.4), description="see AppearanceConfig")
    texture_contrast: tuple[float, float] = Field((0.7, 1.3), description="see AppearanceConfig")
    tint: float = Field(
        0.08, ge=0, lt=0.5, description="each class's RGB gains lie in 1 +- this (drawn apart)"
    )


class LidarConfig(_Model):
    """Velodyne HDL-32E model: 32 lasers, spinning at ``rate_hz``."""

    topic: str = "/velodyne_points"
    frame_id: str = "velodyne"
    rate_hz: float = Field(10.0, gt=0)
    rings: int = Field(32, ge=1)
    min_elevation_deg: float = -30.67
    max_elevation_deg: float = 10.67
    azimuth_step_deg: float = Field(0.16, gt=0)
    min_range: float = 1.0
    max_range: float = 100.0
    range_noise: float = Field(0.02, ge=0, description="1-sigma range noise, m")
    laser_model: Literal["even", "hdl32e"] | None = Field(
        None,
        description=(
            "even: `rings` lasers evenly from min to max elevation, all firing at once per "
            "column; hdl32e: the HDL-32E's laser table, lasers fired one by one 1.152 us apart "
            "(what its packets describe). Default: hdl32e with `packets`, else even"
        ),
    )
    packets: bool = Field(
        False,
        description=(
            "record raw HDL-32E packets (velodyne_msgs/VelodyneScan on `packets_topic`, 2 mm "
            "range, 0.01 deg azimuth) instead of a PointCloud2 on `topic`"
        ),
    )
    packets_topic: str = "/velodyne_packets"

    @model_validator(mode="after")
    def _check_lasers(self) -> LidarConfig:
        if self.model() == "hdl32e" and self.rings != 32:
            raise ValueError("the hdl32e laser model has 32 rings")
        if self.packets:
            if self.model() != "hdl32e":
                raise ValueError("packets are HDL-32E packets: use laser_model hdl32e (or unset)")
            steps = 360.0 / self.azimuth_step_deg
            cdeg = self.azimuth_step_deg * 100
            if abs(cdeg - round(cdeg)) > 1e-9 or abs(steps - round(steps)) > 1e-9:
                raise ValueError("packets need azimuth_step_deg in 0.01 deg dividing 360")
        return self

    def model(self) -> str:
        """The laser model in use (``even`` or ``hdl32e``)."""
        return self.laser_model or ("hdl32e" if self.packets else "even")

    def elevations(self) -> np.ndarray:
        """Ring elevations (deg, ascending: ring 0 lowest)."""
        if self.model() == "hdl32e":
            from trailmap.io.velodyne import HDL32E_ELEVATIONS_BY_RING_DEG

            return np.asarray(HDL32E_ELEVATIONS_BY_RING_DEG, dtype=np.float64)
        return np.linspace(self.min_elevation_deg, self.max_elevation_deg, self.rings)


class CameraConfig(_Model):
    """ZED 2i left camera with registered depth (pinhole, no distortion after rectification)."""

    namespace: str = "/zed2i/zed_node"
    frame_id: str = "zed2i_left_camera_optical_frame"
    rate_hz: float = Field(15.0, gt=0)
    width: int = Field(640, ge=16)
    height: int = Field(360, ge=16)
    hfov_deg: float = Field(100.0, gt=10, lt=170)
    min_depth: float = 0.3
    max_depth: float = 20.0
    depth_noise: float = Field(0.002, ge=0, description="depth sigma = this * Z^2, m")
    depth_dropout: float = Field(0.003, ge=0, le=1, description="fraction of invalid pixels")
    pixel_noise: float = Field(3.0, ge=0, description="RGB noise sigma, 0-255 units")
    depth_encoding: Literal["32FC1", "16UC1"] = Field(
        "32FC1", description="32FC1 metres (ZED default) or 16UC1 millimetres (OpenNI mode)"
    )
    labels_topic: str = "/zed2i/zed_node/semantic/labels"
    compressed: bool = Field(
        False,
        description=(
            "record the images as image_transport's compressed transports do: RGB as JPEG "
            "(sensor_msgs/CompressedImage on <rgb topic>/compressed), depth as compressedDepth "
            "PNG (<depth topic>/compressedDepth; 32FC1 as quantised inverse depth up to "
            "`compressed_depth_max` m) and labels as PNG (<labels topic>/compressed): about an "
            "eighth of the raw images' bytes"
        ),
    )
    jpeg_quality: int = Field(95, ge=1, le=100, description="JPEG quality of compressed RGB")
    compressed_depth_max: float = Field(
        10.0, gt=0, description="compressedDepth of 32FC1: farther depth is stored as invalid, m"
    )


class OdometryConfig(_Model):
    """LIO-SAM-style mapping odometry with slow drift: random walks in x, y (``drift_xy``), z
    (``drift_z``) and yaw (``drift_yaw``), all scaled by ``drift_scale``, plus a constant
    heading drift ``yaw_bias_deg_per_min``. Defaults: today's drift (scale 1, no bias)."""

    topic: str = "/lio_sam/mapping/odometry"
    frame_id: str = "odom"
    child_frame_id: str = "odom_mapping"
    rate_hz: float = Field(10.0, gt=0)
    message: Literal["odometry", "tf", "pose", "pose_covariance"] = Field(
        "odometry",
        description=(
            "how the poses are recorded: nav_msgs/Odometry on `topic` plus /tf odom -> base_link "
            "(odometry), /tf alone (tf), or geometry_msgs/PoseStamped (pose) / "
            "PoseWithCovarianceStamped (pose_covariance) on `topic` without /tf"
        ),
    )
    drift_xy: float = Field(0.003, ge=0, description="position random walk, m/sqrt(s)")
    drift_z: float = Field(0.002, ge=0, description="height random walk, m/sqrt(s)")
    drift_yaw: float = Field(0.0005, ge=0, description="yaw random walk, rad/sqrt(s)")
    drift_scale: float = Field(
        1.0, ge=0, description="multiplies the three random walks (0: drift-free odometry)"
    )
    yaw_bias_deg_per_min: float = Field(
        0.0, description="constant heading drift rate, deg/min (added to the yaw random walk)"
    )
    yaw_about: Literal["origin", "path"] = Field(
        "origin",
        description="how the heading error moves the position: 'origin' rotates the odometry "
        "frame about the world origin (the built-in model), 'path' integrates the robot's "
        "motion with the erroneous heading (position error grows with distance driven, as a "
        "real odometry's does)",
    )


class DriveConfig(_Model):
    speed: float = Field(1.0, gt=0, le=3.0, description="cruise speed, m/s")
    max_lateral_accel: float = Field(0.4, gt=0, description="slows the robot in turns, m/s^2")
    wander: float = Field(0.12, ge=0, description="lateral wander amplitude, m")
    detour_clearance: float = Field(0.75, ge=0, description="margin around on-trail hazards, m")
    out_and_back: bool = Field(
        False, description="past the route's end, turn in place and drive it back (and again) "
        "until the duration; off: a drive ends at the route's end")
    turn_rate: float = Field(0.5, gt=0, description="rad/s of the turns in place (out_and_back)")


class DatasetNearConfig(_Model):
    """Extra data-set frames where rare classes are in view (training data only: a set meant
    for evaluation keeps the plain every-n-th sampling, the distribution users drive)."""

    classes: tuple[str, ...] = Field(("structure",), min_length=1,
                                     description="class names whose objects call for frames")
    within_m: float = Field(10.0, gt=0, description="m, object distance along the optical axis")
    every: int = Field(5, ge=1, description="export every n-th camera frame with one in view")

    @field_validator("classes")
    @classmethod
    def _known(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [c for c in v if c not in CLASS_NAMES]
        if unknown:
            raise ValueError(f"unknown class {unknown[0]!r} (one of {', '.join(CLASS_NAMES)})")
        return v


class SimConfig(_Model):
    """Everything ``trailmap simulate`` needs besides the world."""

    lidar: LidarConfig = LidarConfig()
    camera: CameraConfig = CameraConfig()
    odometry: OdometryConfig = OdometryConfig()
    drive: DriveConfig = DriveConfig()
    dataset_every: int = Field(5, ge=1, description="export every n-th camera frame")
    dataset_near: tuple[DatasetNearConfig, ...] = Field(
        (), description="also export frames with objects of rare classes in view: one rule, or a "
        "list of rules (each with its classes, distance and step)"
    )

    @field_validator("dataset_near", mode="before")
    @classmethod
    def _one_or_many(cls, v):
        if v is None:
            return ()
        return [v] if isinstance(v, dict | DatasetNearConfig) else v


def load_world(path: str | Path) -> WorldConfig:
    """Load and validate a world: a YAML file or a shipped world's name (``trail_park``)."""
    path = resolve("world", path)
    data = load_yaml(path)
    try:
        return WorldConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(validation_message(path, exc)) from None
