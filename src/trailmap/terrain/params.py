"""Parameters of the CMU terrain analysis (terrain.md §2) and of the geometric cost mapping.

Lengths in metres, times in seconds, angles in degrees (as in the original launch files).
All relative heights are relative to the *sensor* origin (the odometry pose is the LiDAR's).

Two presets:

* ``cmu_launch`` (default): the values of ``terrain_analysis.launch`` of the CMU autonomous
  exploration development environment (noetic 2024), i.e. what "CMU defaults" usually means.
* ``cmu_cxx``: the C++ defaults (what the node uses without its launch file; also the launch
  values of the original ``ground_based_autonomy_basic``): ``use_sorting=True``,
  ``consider_drop=False``, ``clear_dy_obs=False``, ``min_rel_z=-1.5``, ``max_rel_z=0.2``.

A config may say ``preset: cmu_cxx`` and override single values; explicitly given values always
win over the preset.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, model_validator

from trailmap.settings import Settings

PresetName = Literal["cmu_launch", "cmu_cxx"]

#: Values in which the C++ defaults differ from the launch file (terrain.md §2).
CMU_CXX_OVERRIDES: dict[str, Any] = {
    "use_sorting": True,
    "consider_drop": False,
    "clear_dy_obs": False,
    "min_rel_z": -1.5,
    "max_rel_z": 0.2,
}


class CostParams(Settings):
    """Mapping of the terrain height above ground ``h`` (m) to the geometric cost Cg in [0, 1].

    ``linear``: Cg = clip(h / threshold, 0, 1) (default; 0.1 m = the paper's "not traversable").
    ``step``: Cg = 1 if h > threshold else 0 (threshold 0.15 = CMU local planner's
    ``obstacleHeightThre``; 0.1 = the paper's rule).
    """

    mode: Literal["linear", "step"] = "linear"
    threshold: float = Field(0.1, gt=0.0, description="m")


class TerrainParams(Settings):
    """All parameters of ``terrainAnalysis`` (snake_case of the ROS names) plus project extras."""

    preset: PresetName = "cmu_launch"

    scan_voxel_size: float = Field(0.05, gt=0.0, description="m, leaf of the voxel down-sampling")
    decay_time: float = Field(2.0, ge=0.0, description="s, stored points older than this decay")
    no_decay_dis: float = Field(4.0, ge=0.0, description="m, horizontal radius without decay")
    clearing_dis: float = Field(8.0, ge=0.0, description="m, radius of a clearing request")
    use_sorting: bool = Field(False, description="quantile ground (True) or minimum (False)")
    quantile_z: float = Field(0.25, ge=0.0, le=1.0)
    consider_drop: bool = Field(True, description="use |z - ground| (negative obstacles)")
    limit_ground_lift: bool = False
    max_ground_lift: float = Field(0.15, ge=0.0, description="m")
    clear_dy_obs: bool = Field(True, description="dynamic-obstacle removal (terrain.md §6)")
    min_dy_obs_dis: float = Field(0.3, ge=0.0, description="m")
    min_dy_obs_angle: float = Field(0.0, description="deg")
    min_dy_obs_rel_z: float = Field(-0.5, description="m")
    abs_dy_obs_rel_z_thre: float = Field(0.2, ge=0.0, description="m")
    min_dy_obs_vfov: float = Field(-16.0, description="deg")
    max_dy_obs_vfov: float = Field(16.0, description="deg")
    min_dy_obs_point_num: int = Field(1, ge=1)
    no_data_obstacle: bool = False
    no_data_block_skip_num: int = Field(0, ge=0)
    min_block_point_num: int = Field(10, ge=0)
    vehicle_height: float = Field(1.5, gt=0.0, description="m")
    voxel_point_update_thre: int = Field(100, ge=0)
    voxel_time_update_thre: float = Field(2.0, ge=0.0, description="s")
    min_rel_z: float = Field(-2.5, description="m, relative to the sensor z")
    max_rel_z: float = Field(1.0, description="m, relative to the sensor z")
    dis_ratio_z: float = Field(0.2, ge=0.0, description="band widening per metre (crop only)")

    # Hard-coded geometry of TA.cpp (terrain.md §2), exposed for experiments.
    terrain_voxel_size: float = Field(1.0, gt=0.0, description="m, bucket size")
    terrain_voxel_width: int = Field(21, ge=3, description="buckets per axis (odd)")
    planar_voxel_size: float = Field(0.2, gt=0.0, description="m, planar cell size")
    planar_voxel_width: int = Field(51, ge=3, description="planar cells per axis (odd)")

    # Project extras.
    cmu_compat: bool = Field(
        False,
        description="the C++ node's float32 points, pose and leaf indices and its 1000 m "
        "min-ground sentinel (times are float32 and the grid starts at the map origin in "
        "both modes)",
    )
    max_pose_jump_m: float | None = Field(
        20.0, gt=0.0, description="m; a larger sensor jump between scans resets the state"
    )
    cost: CostParams = Field(default_factory=CostParams)

    @model_validator(mode="before")
    @classmethod
    def _apply_preset(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("preset") == "cmu_cxx":
            return {**CMU_CXX_OVERRIDES, **data}
        return data

    @model_validator(mode="after")
    def _check(self) -> TerrainParams:
        if self.terrain_voxel_width % 2 != 1 or self.planar_voxel_width % 2 != 1:
            raise ValueError("terrain_voxel_width and planar_voxel_width must be odd")
        if self.min_rel_z >= self.max_rel_z:
            raise ValueError("min_rel_z must be below max_rel_z")
        if self.min_dy_obs_vfov >= self.max_dy_obs_vfov:
            raise ValueError("min_dy_obs_vfov must be below max_dy_obs_vfov")
        # Leaf indices are kept modulo 2**14 per axis within a bucket (terrain.store): the
        # points of one bucket must span fewer leaves than that.
        band = self.max_rel_z - self.min_rel_z + 3.0 * self.dis_ratio_z * self.crop_radius
        span = max(3.0 * self.terrain_voxel_size, band + 50.0)
        if span / self.scan_voxel_size >= 2**14:
            raise ValueError(
                f"scan_voxel_size {self.scan_voxel_size} m is too small for buckets spanning "
                f"{span:.0f} m: use at least {span / 2**14:.4f} m"
            )
        return self

    @classmethod
    def cmu_launch(cls, **overrides: Any) -> TerrainParams:
        """The launch-file preset (default), with optional overrides."""
        return cls(**{"preset": "cmu_launch", **overrides})

    @classmethod
    def cmu_cxx(cls, **overrides: Any) -> TerrainParams:
        """The C++-default preset, with optional overrides."""
        return cls(**{"preset": "cmu_cxx", **overrides})

    # Derived geometry -------------------------------------------------------------------------
    @property
    def terrain_half_width(self) -> int:
        """Half-width of the bucket array in buckets (10)."""
        return self.terrain_voxel_width // 2

    @property
    def planar_half_width(self) -> int:
        """Half-width of the planar grid in cells (25)."""
        return self.planar_voxel_width // 2

    @property
    def crop_radius(self) -> float:
        """Horizontal crop radius of incoming points, m (1.0 * (10 + 1) = 11)."""
        return self.terrain_voxel_size * (self.terrain_half_width + 1)

    @property
    def gather_half_width(self) -> int:
        """Half-width (buckets) of the gathered central block (5 -> indices 5..15 of 21)."""
        return self.terrain_half_width // 2
