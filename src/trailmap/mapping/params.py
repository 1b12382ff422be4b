"""Parameters of the mapping stage (config section ``mapping:``): semantic cost per class,
association of the semantic and terrain clouds, ICP registration and the global voxel map.

Units: metres, seconds, degrees where a name says ``_deg``. Costs lie in [0, 1] (0 = best).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, model_validator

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


class RegistrationParams(_Params):
    """Registration of each keyframe's LiDAR terrain cloud against the registration map.

    The initial guess is odometry: the previous keyframe's correction applied to the current
    odometry pose. ``estimator``: ``point_to_point`` (the paper's: Open3D ICP minimising
    1/N Σ |p_i − (R q_i + t)|²), ``point_to_plane`` (Σ ((R q_i + t − p_i)·n_i)² against the
    map's normals) or ``gicp`` (Open3D generalized ICP, plane-to-plane covariances);
    ``enabled: false`` keeps odometry throughout (the CLI's ``--registration off``).
    ``source``: what is registered — ``scan``, the keyframe's de-skewed LiDAR sweep alone
    (voxel means at ``source_voxel_m`` of its points ``source_min_range_m`` to
    ``source_max_range_m`` from the sensor, kept by the terrain stage), or ``terrain``, the
    terrain analyser's cloud. The terrain cloud is a rolling accumulation of the last seconds of
    scans, so the map built from earlier ones already holds most of its points where odometry
    put them: ICP of it against that map finds the drift it was built with, not the
    odometry's error, and the registered trajectory stays at odometry's (measured,
    bench/bench_registration.py: APE 0.72 m with and without it at 20× drift on path2). A
    single sweep carries only its own stamp's odometry error.
    ``voxel_size_m``: the source cloud and the registration map are voxel means at this size;
    ``target_radius_m``: the target is the registration map within this distance of the
    sensor; ``max_correspondence_m`` / ``max_iterations``: Open3D ICP settings;
    ``convergence``: ICP stops when an iteration changes its fitness and inlier RMSE by less
    than this, relative (Open3D's default is 1e-6: at 1e-4 a sweep takes 19-20 instead of
    25-29 ms with the same APE and surface error to the millimetre on the bench's drives);
    ``robust_kernel`` / ``kernel_scale_m``: the M-estimator (Open3D ``TukeyLoss`` /
    ``HuberLoss``, scale in m) of point-to-plane and GICP (point-to-point has none);
    ``normal_radius_m`` / ``normal_max_nn``: neighbourhood of the map normals (and of the
    degeneracy check), re-estimated every ``normal_refresh_s`` of log time (0: every scan;
    map voxels newer than the last estimate are left out of the target until the next).

    Degeneracy (``min_constraint``): at the result, the point-to-plane information of the
    correspondences is split into a translation block Σ n nᵀ / N and a rotation block
    Σ (q×n)(q×n)ᵀ / (N·mean|q|²) (q: source point relative to the sensor); each block's
    eigenvalues lie in [0, 1]. The step beyond the initial guess (a rotation about the sensor
    and a translation of it) keeps only its components along eigenvectors with eigenvalue ≥
    ``min_constraint``: on open flat ground (normals all vertical) that is z, roll and pitch,
    and the unconstrained x, y and yaw stay odometry's; ``min_constraint: 0`` keeps all six.

    A result is rejected (odometry kept) when its fitness (share of source points with a
    correspondence) is below ``min_fitness``, when the (projected) step beyond the initial
    guess is larger than ``max_correction_m`` (measured at the sensor) or
    ``max_correction_deg`` — a keyframe step is 0.1 s of odometry drift, centimetres even at
    20 times LIO-SAM's drift —, when it lowers the truncated mean squared distance of the
    source to the target by less than ``min_improvement`` (relative; a deadband), or when
    source or target have fewer than ``min_points`` points.

    Adaptive gain: an accepted step is not always taken whole. ICP against a map built from
    the same rolling terrain cloud random-walks by about a millimetre a scan — more than
    LIO-SAM drifts — so per axis (rotation about and translation of the sensor, map axes)
    the step ν is scaled by K = max(0, 1 − σ²/E[ν²]), with σ = ``icp_sigma_m`` /
    ``icp_sigma_deg`` (ICP's per-scan noise in z, roll, pitch; ``icp_sigma_xy_m`` /
    ``icp_sigma_yaw_deg`` in x, y and yaw, None = the same) and E[ν²] the mean squared step
    over the last ``innovation_window_s`` (exponential window; unconstrained axes: gain 0). Where
    the odometry is accurate the steps stay at the noise level and are ignored; where it drifts,
    the offset grows until it is corrected (the residual error stays near σ). The gain is
    1 with σ = 0: with all four σ 0, ``min_constraint: 0``, ``estimator: point_to_point`` and
    ``source: terrain`` the scheme is the paper's. Defaults (measured,
    bench/bench_registration.py, scan source): 2 mm and 0.1 deg in z, roll, pitch (z at 1 cm,
    the residual height error followed it: vertical APE 8-11 instead of 2-4 mm at 5× drift,
    map surface p95 5.3 instead of 4.7 cm on path1; 0 or 3 mm in z: surface within 3 mm and
    APE within 2 mm of 2 mm's; 0.05 deg in roll and pitch lets the noise through: surface
    median 4.8-6.9 cm); 0 (the whole step) in
    x, y and yaw, where trunks, rocks and slopes constrain the sweep well (σ_xy 1 cm doubled
    path1's APE at 20× drift, 0.030 → 0.065 m); registration map and source at 0.4 m voxels
    (0.2 m: APE 0.030 instead of 0.067 m at 20× drift, but 80 instead of 37 ms a scan). On
    sparse sweeps (a few thousand points) the whole step lets ICP's noise through; there
    σ_xy 3 cm and σ_yaw 0.3 deg (configs/sparse_lidar.yaml) keep the APE at odometry's (0.014 m
    on the committed small sample, against 0.068 m with the whole step).

    Keyframes (``keyframe_distance_m`` / ``keyframe_angle_deg``): ICP runs on a sweep when the
    sensor (as odometry placed it) moved at least this far or turned at least this much since
    the last sweep ICP ran on (both 0, the default: every sweep); a sweep in between keeps the
    latest correction (reason ``between keyframes``) and still enters the registration map,
    placed by it. Measured (bench/bench_registration.py's drives): at 0.3 m / 10 deg the APE
    and surface error are those of every sweep at drift x1 and x5 for a third of the ICP
    time, but at x20 the APE of path2 60 s rises from 0.059 to 0.184 m, as the sweeps placed
    with a stale correction pull the next ICP towards it; with only the ICP'd sweeps in the
    map, the registered map of trail_p1 sinks by 3.4 cm.
    """

    enabled: bool = True
    estimator: Literal["point_to_point", "point_to_plane", "gicp"] = "point_to_plane"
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
