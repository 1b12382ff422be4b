"""Registration of each keyframe into the global map: odometry guess, point-to-point ICP.

Frames: every cloud arrives in the ``map`` frame as placed by odometry (the odometry frame,
REP-105). A keyframe's *correction* C (4x4) is the rigid transform that moves those
odometry-placed points to where they belong in the global map: p_map = C · p_odom; the
registered robot pose is C · T_odom_base. The paper's scheme: odometry gives the initial guess
between the current and the previous cloud (the previous keyframe's correction applied to the
current odometry pose, i.e. C_init = C_prev), ICP (Open3D ``registration_icp``, point-to-point,
E = 1/N Σ |p_i − (R q_i + t)|²) refines it against the global map (here: voxel means of the
registered LiDAR terrain points within ``target_radius_m`` of the sensor). Implausible results
(low fitness, a step beyond the guess larger than the limits, too few points) are rejected and
odometry is kept (C = C_init). Each keyframe records fitness, inlier RMSE and the correction.

The LiDAR terrain cloud (360°, denser than the camera's) is what is registered; the caller
applies the same correction to the keyframe's semantic cloud.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, fields, replace

import numpy as np
from scipy.spatial import cKDTree

from trailmap.geometry import apply, invert
from trailmap.mapping.global_map import VoxelPoints, voxel_means
from trailmap.mapping.params import RegistrationParams
from trailmap.terrain.stage import TerrainResult

__all__ = ["Registration", "RegistrationStage", "icp_refine", "run_registration_stage"]


@dataclass(frozen=True)
class Registration:
    """The registration of one keyframe (cloud stamp ``stamp_ns``).

    ``correction``: 4x4 applied to the odometry-placed cloud (map <- odometry-placed map);
    ``initial``: the odometry guess it started from; ``icp``: what ICP returned (used only if
    ``accepted``, else ``correction`` = ``initial``); ``fitness`` (share of source points with
    a correspondence within the maximum distance, 0..1) and ``rmse`` (m, of those
    correspondences) of the ICP result; ``reason``:
    ``ok``, ``first`` (empty map), ``disabled``, ``low fitness``, ``large correction``,
    ``too few points``; ``reused``: the same cloud as the previous keyframe's (not re-run).
    """

    stamp_ns: int
    correction: np.ndarray
    initial: np.ndarray
    icp: np.ndarray
    fitness: float
    rmse: float
    accepted: bool
    reason: str
    source_points: int = 0
    target_points: int = 0
    reused: bool = False
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def ran_icp(self) -> bool:
        return self.reason not in ("first", "disabled", "too few points")

    @property
    def step_translation_m(self) -> float:
        """How far ICP moved the cloud's ``centre`` (the sensor, m) beyond the initial guess;
        measured at the robot, not at the map origin, where a small rotation looks large."""
        return _moved(self.icp, self.initial, self.centre)

    @property
    def step_rotation_deg(self) -> float:
        return _angle_deg(self.icp @ invert(self.initial))

    @property
    def correction_translation_m(self) -> float:
        """How far the correction moves the sensor against pure odometry (m)."""
        return _moved(self.correction, np.eye(4), self.centre)

    @property
    def correction_rotation_deg(self) -> float:
        return _angle_deg(self.correction)


def _moved(a: np.ndarray, b: np.ndarray, point: np.ndarray) -> float:
    q = np.asarray(point, dtype=np.float64)[None]
    return float(np.linalg.norm(apply(a, q) - apply(b, q)))


def _angle_deg(t: np.ndarray) -> float:
    c = (np.trace(t[:3, :3]) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def _odometry(stamp_ns: int, initial: np.ndarray, reason: str, n_src: int = 0, n_tgt: int = 0,
              fitness: float = float("nan"), rmse: float = float("nan"),
              icp: np.ndarray | None = None, centre: np.ndarray | None = None) -> Registration:
    return Registration(int(stamp_ns), initial.copy(), initial.copy(),
                        initial.copy() if icp is None else icp, fitness, rmse,
                        False, reason, n_src, n_tgt,
                        centre=np.zeros(3) if centre is None else np.asarray(centre, float))


def _truncated_cost(points: np.ndarray, tree: cKDTree, d_max: float) -> float:
    """Mean of min(d, d_max)² over ``points`` (d: distance to the nearest target point)."""
    d, _ = tree.query(points, k=1, distance_upper_bound=d_max)
    d = np.minimum(d, d_max)
    return float(np.mean(d * d))


def _improves(src: np.ndarray, tgt: np.ndarray, initial: np.ndarray, icp: np.ndarray,
              p: RegistrationParams) -> bool:
    """Whether ICP lowers the truncated squared alignment error of the whole source cloud by at
    least ``min_improvement`` (relative) against the initial guess."""
    tree = cKDTree(tgt)
    d = p.max_correspondence_m
    before = _truncated_cost(apply(initial, src), tree, d)
    after = _truncated_cost(apply(icp, src), tree, d)
    return after <= (1.0 - p.min_improvement) * before


def icp_refine(
    source: np.ndarray,
    target: np.ndarray,
    initial: np.ndarray | None = None,
    params: RegistrationParams | None = None,
    *,
    stamp_ns: int = 0,
    centre: np.ndarray | None = None,
) -> Registration:
    """Point-to-point ICP of ``source`` (N, 3) onto ``target`` (M, 3) from ``initial`` (4x4,
    default identity), with the plausibility checks of ``params``; rejected → ``initial``.
    ``centre`` (3,): where correction sizes are measured (the sensor; default: the source's
    mean), in the source's frame."""
    import open3d as o3d

    p = params or RegistrationParams()
    init = np.eye(4) if initial is None else np.asarray(initial, dtype=np.float64)
    src = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    tgt = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    src = src[np.isfinite(src).all(axis=1)]
    tgt = tgt[np.isfinite(tgt).all(axis=1)]
    if len(src) < p.min_points or len(tgt) < p.min_points:
        return _odometry(stamp_ns, init, "too few points", len(src), len(tgt), centre=centre)
    reg = o3d.pipelines.registration
    s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    res = reg.registration_icp(
        s,
        t,
        p.max_correspondence_m,
        init,
        reg.TransformationEstimationPointToPoint(),
        reg.ICPConvergenceCriteria(max_iteration=p.max_iterations),
    )
    icp = np.asarray(res.transformation, dtype=np.float64).copy()
    fitness, rmse = float(res.fitness), float(res.inlier_rmse)
    centre = src.mean(axis=0) if centre is None else np.asarray(centre, dtype=np.float64)
    out = Registration(int(stamp_ns), icp, init.copy(), icp, fitness, rmse, True, "ok",
                       len(src), len(tgt), centre=centre)
    if not np.isfinite(icp).all() or fitness < p.min_fitness:
        reason = "low fitness"
    elif (out.step_translation_m > p.max_correction_m
          or out.step_rotation_deg > p.max_correction_deg):
        reason = "large correction"
    elif p.min_improvement > 0 and not _improves(src, tgt, init, icp, p):
        reason = "no improvement"
    else:
        return out
    return _odometry(stamp_ns, init, reason, len(src), len(tgt), fitness, rmse, icp, centre)


class RegistrationStage:
    """Registration one terrain result at a time (time order, map frame): :meth:`process`
    returns its :class:`Registration`. The registration map holds voxel means
    (``voxel_size_m``) of every registered cloud, so its memory grows with the mapped area
    only. :meth:`state` / :meth:`restore` carry it across processes (the stage cache resumes
    from them)."""

    def __init__(self, params: RegistrationParams | None = None) -> None:
        self.params = params or RegistrationParams()
        self.reg_map = VoxelPoints(self.params.voxel_size_m)
        self.prev: Registration | None = None

    def process(self, result: TerrainResult) -> Registration:
        p, prev = self.params, self.prev
        stamp = int(result.stamp_ns)
        if prev is not None and stamp == prev.stamp_ns:
            return replace(prev, reused=True)
        initial = np.eye(4) if prev is None else prev.correction
        src = voxel_means(result.cloud.points, p.voxel_size_m)
        sensor = np.asarray(result.sensor_pose, dtype=np.float64)[:3, 3]
        if not p.enabled:
            reg = _odometry(stamp, initial, "disabled", len(src), centre=sensor)
        elif len(self.reg_map) == 0:
            reg = _odometry(stamp, initial, "first", len(src), centre=sensor)
        else:
            target = self.reg_map.within(apply(initial, sensor[None])[0], p.target_radius_m)
            reg = icp_refine(src, target, initial, p, stamp_ns=stamp, centre=sensor)
        if p.enabled:
            self.reg_map.add(apply(reg.correction, src))
        self.prev = reg
        return reg

    def state(self) -> dict[str, np.ndarray]:
        out = {f"map.{k}": v for k, v in self.reg_map.state().items()}
        if self.prev is not None:
            for f in fields(Registration):
                out[f"prev.{f.name}"] = np.asarray(getattr(self.prev, f.name))
        return out

    def restore(self, state: dict[str, np.ndarray]) -> None:
        self.reg_map.restore({k[4:]: v for k, v in state.items() if k.startswith("map.")})
        prev = {k[5:]: v for k, v in state.items() if k.startswith("prev.")}
        self.prev = None if not prev else Registration(**{
            k: (v.item() if v.ndim == 0 else np.array(v)) for k, v in prev.items()})


def run_registration_stage(
    clouds: Iterable[TerrainResult],
    params: RegistrationParams | None = None,
) -> Iterator[Registration]:
    """:class:`RegistrationStage` over terrain results (time order, map frame); one
    :class:`Registration` per input. An input with the same stamp as the previous one (a
    terrain cloud shared by two RGB-D keyframes) repeats that registration (``reused``)."""
    stage = RegistrationStage(params)
    for result in clouds:
        yield stage.process(result)
