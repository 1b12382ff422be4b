"""Parameters of the mapping stage (config section ``mapping:``): semantic cost per class,
association of the semantic and terrain clouds, ICP registration and the global voxel map.

Units: metres, seconds, degrees where a name says ``_deg``. Costs lie in [0, 1] (0 = best).
"""

from __future__ import annotations

import importlib.util
from typing import Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from trailmap.classes import CLASS_NAMES, UNKNOWN
from trailmap.settings import Settings


class _Params(Settings):
    """A settings model of this module (see :class:`trailmap.settings.Settings`)."""


class SemanticCostTable(_Params):
    """Semantic cost Cs per class, in [0, 1] (0 = best, 1 = not traversable).

    The paper does not publish its table; these defaults are this project's choice: trail is
    free, rough trail and roots cost a little, grass half, dense vegetation almost all, rocks,
    tree trunks and structures are not traversable; ``unknown`` (class 255, and any id outside
    the eight classes) is a cautious 0.6.
    """

    grass: float = Field(0.5, ge=0.0, le=1.0)
    rock: float = Field(1.0, ge=0.0, le=1.0)
    trail: float = Field(0.0, ge=0.0, le=1.0)
    root: float = Field(0.3, ge=0.0, le=1.0)
    structure: float = Field(1.0, ge=0.0, le=1.0)
    tree_trunk: float = Field(1.0, ge=0.0, le=1.0)
    vegetation: float = Field(0.9, ge=0.0, le=1.0)
    rough_trail: float = Field(0.3, ge=0.0, le=1.0)
    unknown: float = Field(0.6, ge=0.0, le=1.0)

    def lut(self) -> np.ndarray:
        """(256,) float64 lookup table: class id -> Cs (``unknown`` for ids without a class)."""
        table = np.full(256, self.unknown, dtype=np.float64)
        for cid, name in enumerate(CLASS_NAMES):
            table[cid] = getattr(self, name)
        table[UNKNOWN] = self.unknown
        return table


class AssociationParams(_Params):
    """Nearest-neighbour association of semantic points with terrain points (both map frame).

    ``radius_m``: a semantic point takes Cg from the nearest terrain point within this 3-D
    distance; farther → no geometric evidence (Cg = NaN on the fused point, never invented).
    ``max_pair_dt_s``: an RGB-D frame is fused with the terrain cloud nearest in time, if it is
    at most this far apart; else the frame is dropped (counted).
    ``unmatched``: what the exported map does with a voxel that never got a Cg: ``drop`` it
    (default: no map point without geometric evidence) or ``fill`` it with
    ``unmatched_geometric_cost``.
    """

    radius_m: float = Field(0.3, gt=0.0)
    max_pair_dt_s: float = Field(0.1, ge=0.0)
    unmatched: Literal["drop", "fill"] = "drop"
    unmatched_geometric_cost: float = Field(0.5, ge=0.0, le=1.0)


# matcher -> (import name, distribution name)
MATCHER_PACKAGES = {
    "small_gicp_gicp": ("small_gicp", "small_gicp"),
    "small_gicp_vgicp": ("small_gicp", "small_gicp"),
    "kiss_icp": ("kiss_icp", "kiss-icp"),
}


def missing_package(matcher: str) -> str | None:
    """The one-line reason ``matcher`` cannot run here (its package is not installed), or None
    (found without importing it)."""
    if matcher not in MATCHER_PACKAGES:
        return None
    module, dist = MATCHER_PACKAGES[matcher]
    if importlib.util.find_spec(module) is not None:
        return None
    return (f"the {matcher} matcher needs the {dist} package, which is not installed "
            f"(pip install 'trailmap[bench]', or mapping.registration.matcher: open3d)")



class RegistrationParams(_Params):
    """Registration of each keyframe's LiDAR sweep (or terrain cloud) against the registration
    map, all in the map frame. Units: m, s of log time, deg where a name says ``_deg``. Why the
    defaults are what they are, with the measurements behind them: docs/registration.md.

    The initial guess is odometry: the previous keyframe's correction applied to the current
    odometry pose. ``enabled: false`` keeps odometry throughout (``--registration off``).
    ``estimator``: ``point_to_point`` (the paper's: Open3D ICP minimising
    1/N Σ |p_i − (R q_i + t)|²), ``point_to_plane`` (Σ ((R q_i + t − p_i)·n_i)² against the
    map's normals) or ``gicp`` (Open3D generalized ICP, plane-to-plane covariances).
    ``matcher``: the library that refines the guess — ``open3d`` (the ``estimator`` above),
    ``small_gicp_gicp`` / ``small_gicp_vgicp`` (small_gicp's GICP / VGICP, plane-to-plane
    covariances of ``gicp_neighbors`` neighbours, VGICP voxels of ``matcher_voxel_m``) or
    ``kiss_icp`` (KISS-ICP's point-to-point ICP with its adaptive threshold against its voxel
    hash map: voxels of ``matcher_voxel_m``, at most ``kiss_points_per_voxel`` points each);
    all take the same source, target and odometry guess, and their results pass the same
    degeneracy projection and checks (:mod:`trailmap.mapping.matchers`; small_gicp and kiss-icp
    are the ``bench`` extra).
    ``source``: what is registered — ``scan``, the keyframe's de-skewed LiDAR sweep (voxel means
    at ``source_voxel_m`` of its points ``source_min_range_m`` to ``source_max_range_m`` from the
    sensor, kept by the terrain stage), or ``terrain``, the terrain analyser's rolling cloud.

    ``voxel_size_m``: the source cloud and the registration map are voxel means at this size;
    ``target_radius_m``: the target is the registration map within this distance of the
    sensor; ``max_correspondence_m`` / ``max_iterations``: Open3D ICP settings;
    ``convergence``: ICP stops when an iteration changes its fitness and inlier RMSE by less
    than this, relative; ``robust_kernel`` / ``kernel_scale_m``: the M-estimator (Open3D
    ``TukeyLoss`` / ``HuberLoss``, scale in m) of point-to-plane and GICP (point-to-point has
    none); ``normal_radius_m`` / ``normal_max_nn``: neighbourhood of the map normals (and of the
    degeneracy check), re-estimated every ``normal_refresh_s`` (0: every scan; map voxels newer
    than the last estimate are left out of the target until the next).

    Degeneracy (``min_constraint``): the point-to-plane information of the correspondences at
    the result is split into a translation block Σ n nᵀ / N and a rotation block
    Σ (q×n)(q×n)ᵀ / (N·mean|q|²) (q: source point relative to the sensor), eigenvalues in
    [0, 1]. The step beyond the initial guess (a rotation about the sensor and a translation of
    it) keeps only its components along eigenvectors with eigenvalue ≥ ``min_constraint``;
    0 keeps all six.

    Rejection (odometry kept): fitness (share of source points with a correspondence) below
    ``min_fitness``; a (projected) step beyond the initial guess larger than
    ``max_correction_m`` (at the sensor) or ``max_correction_deg``; a relative decrease of the
    truncated mean squared distance of source to target below ``min_improvement`` (a deadband);
    source or target with fewer than ``min_points`` points.

    Adaptive gain: per axis (rotation about and translation of the sensor, map axes) an
    accepted step ν is scaled by K = max(0, 1 − σ²/E[ν²]); σ is ``icp_sigma_m`` /
    ``icp_sigma_deg`` in z, roll and pitch and ``icp_sigma_xy_m`` / ``icp_sigma_yaw_deg`` in x, y
    and yaw (None: the same as z / roll and pitch); E[ν²] is the mean squared step over the last
    ``innovation_window_s`` (exponential window); unconstrained axes get gain 0. With all four
    σ 0, ``min_constraint: 0``, ``estimator: point_to_point`` and ``source: terrain`` the scheme
    is the paper's.

    Keyframes: ICP runs on a sweep when the sensor (as odometry placed it) moved at least
    ``keyframe_distance_m`` or turned at least ``keyframe_angle_deg`` since the last sweep ICP
    ran on (both 0: every sweep); a sweep in between keeps the latest correction (reason
    ``between keyframes``) and still enters the registration map, placed by it.
    """

    enabled: bool = True
    estimator: Literal["point_to_point", "point_to_plane", "gicp"] = "point_to_plane"
    matcher: Literal["open3d", "small_gicp_gicp", "small_gicp_vgicp", "kiss_icp"] = "open3d"
    matcher_voxel_m: float = Field(0.8, gt=0.0)
    gicp_neighbors: int = Field(10, ge=5)
    kiss_points_per_voxel: int = Field(20, ge=1)
    source: Literal["scan", "terrain"] = "scan"
    source_voxel_m: float = Field(0.2, gt=0.0)
    source_min_range_m: float = Field(1.0, ge=0.0)
    source_max_range_m: float = Field(25.0, gt=0.0)
    voxel_size_m: float = Field(0.4, gt=0.0)
    target_radius_m: float = Field(20.0, gt=0.0)
    max_correspondence_m: float = Field(0.5, gt=0.0)
    max_iterations: int = Field(30, ge=1)
    convergence: float = Field(1e-4, gt=0.0, lt=1.0)
    robust_kernel: Literal["none", "huber", "tukey"] = "tukey"
    kernel_scale_m: float = Field(0.15, gt=0.0)
    normal_radius_m: float = Field(0.6, gt=0.0)
    normal_max_nn: int = Field(20, ge=3)
    normal_refresh_s: float = Field(1.0, ge=0.0)
    min_constraint: float = Field(0.003, ge=0.0, lt=1.0)
    min_fitness: float = Field(0.3, ge=0.0, le=1.0)
    max_correction_m: float = Field(0.5, gt=0.0)
    max_correction_deg: float = Field(5.0, gt=0.0)
    min_improvement: float = Field(0.0, ge=0.0, lt=1.0)
    min_points: int = Field(50, ge=3)
    icp_sigma_m: float = Field(0.002, ge=0.0)
    icp_sigma_deg: float = Field(0.1, ge=0.0)
    icp_sigma_xy_m: float | None = Field(0.0, ge=0.0)
    icp_sigma_yaw_deg: float | None = Field(0.0, ge=0.0)
    innovation_window_s: float = Field(1.0, ge=0.0)
    keyframe_distance_m: float = Field(0.0, ge=0.0)
    keyframe_angle_deg: float = Field(0.0, ge=0.0, le=180.0)

    @property
    def sigma_xy_m(self) -> float:
        """σ of the gain in x and y (m): ``icp_sigma_xy_m``, or ``icp_sigma_m`` when None."""
        return self.icp_sigma_m if self.icp_sigma_xy_m is None else self.icp_sigma_xy_m

    @property
    def sigma_yaw_deg(self) -> float:
        """σ of the gain in yaw (deg): ``icp_sigma_yaw_deg``, or ``icp_sigma_deg`` when None."""
        return self.icp_sigma_deg if self.icp_sigma_yaw_deg is None else self.icp_sigma_yaw_deg

    @property
    def needs_normals(self) -> bool:
        """Whether the target's normals are needed: Open3D point-to-plane, or the degeneracy
        projection (``min_constraint`` > 0)."""
        return ((self.matcher == "open3d" and self.estimator == "point_to_plane")
                or self.min_constraint > 0)

    @field_validator("matcher")
    @classmethod
    def _matcher_installed(cls, value: str) -> str:
        reason = missing_package(value)
        if reason is not None:
            raise ValueError(reason)
        return value

    @model_validator(mode="after")
    def _source_range(self) -> RegistrationParams:
        if self.source_min_range_m >= self.source_max_range_m:
            raise ValueError(
                f"source_min_range_m {self.source_min_range_m} must be below "
                f"source_max_range_m {self.source_max_range_m}"
            )
        return self


class MappingParams(_Params):
    """The mapping stage: costs, association, registration and the global voxel map.

    ``voxel_size_m``: edge of the global map's voxels; each voxel keeps running means of x, y,
    z, Cs and Cg, its majority label and observation count. ``min_observations``: voxels with
    fewer fused points are left out of the exported map.
    """

    semantic_cost: SemanticCostTable = SemanticCostTable()
    association: AssociationParams = AssociationParams()
    registration: RegistrationParams = RegistrationParams()
    voxel_size_m: float = Field(0.1, gt=0.0, le=5.0)
    min_observations: int = Field(1, ge=1)


__all__ = ["AssociationParams", "MappingParams", "RegistrationParams", "SemanticCostTable"]
