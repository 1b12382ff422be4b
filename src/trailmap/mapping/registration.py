"""Registration of each keyframe into the global map: odometry guess, then ICP.

Frames: every cloud arrives in the ``map`` frame as placed by odometry (the odometry frame,
REP-105). A keyframe's *correction* C (4x4) is the rigid transform that moves those
odometry-placed points to where they belong in the global map: p_map = C · p_odom; the
registered robot pose is C · T_odom_base. The paper's scheme: odometry gives the initial guess
between the current and the previous cloud (the previous keyframe's correction applied to the
current odometry pose, i.e. C_init = C_prev), ICP refines it against the global map (here:
voxel means of the registered LiDAR points within ``target_radius_m`` of the sensor).

Estimators (``RegistrationParams.estimator``): ``point_to_point`` (the paper's, Open3D
``registration_icp`` with E = 1/N Σ |p_i − (R q_i + t)|²), ``point_to_plane`` (Open3D, with a
robust kernel, against normals of the map) and ``gicp`` (Open3D
``registration_generalized_icp``). The terrain cloud is mostly ground: on open flat ground
it constrains only z, roll and pitch, and an unconstrained ICP slides along the trail (or,
with point-to-point against voxel means of the same rolling cloud, creeps down by millimetres
per second). The step beyond the initial guess is therefore projected onto the directions the
correspondences constrain (eigen-analysis of the point-to-plane information, see
``RegistrationParams``; Zhang et al., "On degeneracy of optimization-based state
estimation problems", ICRA 2016). Implausible results (low fitness, a step beyond the guess
larger than the limits, too few points) are rejected and odometry is kept (C = C_init). Each
keyframe records fitness, inlier RMSE, the correction and how many of the six directions were
constrained.

What is registered (``RegistrationParams.source``) is the keyframe's de-skewed LiDAR sweep
(``TerrainResult.scan``, 360°, denser than the camera's) or, selectable, the terrain
analyser's rolling cloud; the registration map is the voxel means of the registered sources.
The caller applies the same correction to the keyframe's fused points. Open3D
runs on one thread here (:func:`single_threaded`), so a registration, and a build resumed from
a snapshot, is reproducible bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, replace

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from trailmap.geometry import apply, invert
from trailmap.mapping.global_map import VoxelPoints, voxel_keys, voxel_means
from trailmap.mapping.params import RegistrationParams
from trailmap.records import ScanSample, TerrainResult

__all__ = [
    "Registration",
    "RegistrationStage",
    "constraint_eigen",
    "estimate_normals",
    "icp_refine",
    "icp_sigma",
    "registration_scan_sample",
    "run_registration_stage",
    "single_threaded",
    "sparse_sweep_warnings",
    "systematic_correction_warnings",
]


@dataclass(frozen=True)
class Registration:
    """The registration of one keyframe (cloud stamp ``stamp_ns``).

    ``correction``: 4x4 applied to the odometry-placed cloud (map <- odometry-placed map);
    ``initial``: the odometry guess it started from; ``icp``: what ICP returned (used only if
    ``accepted``, else ``correction`` = ``initial``); ``fitness`` (share of source points with a
    correspondence within the maximum distance, 0..1) and ``rmse`` (m, of those correspondences)
    of the ICP result; ``reason``: ``ok``, ``first`` (empty map), ``disabled``, ``between
    keyframes`` (no ICP run: the previous correction kept, see
    ``RegistrationParams.keyframe_distance_m``), ``low fitness``, ``large correction``, ``too
    few points``, ``no improvement``; ``reused``: the same cloud as the previous keyframe's (not
    re-run); ``centre``: the sensor (odometry-placed, map frame, m); ``constrained``: how many
    of the six step directions the correspondences constrained (the others were left at the
    initial guess; see ``RegistrationParams.min_constraint``); ``axes`` (6,): the share of each
    map axis (rotation x, y, z, translation x, y, z, about / at the sensor) in the constrained
    directions, 1 = fully measured; ``gain`` (6,): the share of the ICP step taken per axis
    (same order; the adaptive gain, 1 = whole); ``sigma`` (6,): the ICP result's standard
    deviation per axis (same order, rad and m; :func:`icp_sigma`, from the point-to-plane
    information of its correspondences; inf where unconstrained or not computed: no normals, or
    no ICP run).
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
    constrained: int = 6
    axes: np.ndarray = field(default_factory=lambda: np.ones(6))
    gain: np.ndarray = field(default_factory=lambda: np.ones(6))
    sigma: np.ndarray = field(default_factory=lambda: np.full(6, np.inf))

    @property
    def ran_icp(self) -> bool:
        return self.reason not in ("first", "disabled", "too few points", "between keyframes")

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


@contextmanager
def single_threaded() -> Iterator[None]:
    """Open3D on one thread inside the block (its previous limit restored after).

    Open3D's ICP and GICP sum their normal equations and the fitness over the correspondences
    in parallel (oneAPI TBB in Open3D 0.20), in an order that changes from run to run: the
    transforms then differ by ~1e-16 m per call, which the adaptive gain and the growing map
    amplify to ~1e-12 m over a drive, so a resumed build would not equal an uninterrupted
    one bit for bit. On one thread the order is fixed and every result is reproducible. Cost:
    on the project's 2-core machine (shared, loaded) 150 scans of path1 took 107-225 ms/scan
    on one thread against 114-181 ms/scan on Open3D's default two, no difference beyond the
    load's noise; on a many-core machine the parallel ICP would be faster."""
    import open3d as o3d

    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(previous)


def estimate_normals(points: np.ndarray, p: RegistrationParams) -> np.ndarray:
    """(N, 3) unit normals of (N, 3) points: Open3D, ``normal_radius_m`` / ``normal_max_nn``
    neighbourhoods (a point without neighbours gets (0, 0, 1))."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    with single_threaded():
        pc.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(p.normal_radius_m, p.normal_max_nn))
    return np.asarray(pc.normals).copy()


class _NormalCache:
    """Normals of the registration map around the robot, re-estimated every
    ``normal_refresh_s`` (the map changes slowly); a target voxel that is newer than the last
    refresh has no normal yet and is left out of that scan's target."""

    def __init__(self, p: RegistrationParams) -> None:
        self.p = p
        self.keys = np.empty(0, np.int64)
        self.normals = np.empty((0, 3))
        self.stamp: int | None = None

    def target(self, reg_map: VoxelPoints, centre: np.ndarray, stamp_ns: int
               ) -> tuple[np.ndarray, np.ndarray]:
        p = self.p
        if self.stamp is None or stamp_ns - self.stamp >= p.normal_refresh_s * 1e9:
            region = reg_map.within(centre, p.target_radius_m + 3.0)
            keys = voxel_keys(region, p.voxel_size_m)
            order = np.argsort(keys)
            self.keys, self.normals = keys[order], estimate_normals(region, p)[order]
            self.stamp = stamp_ns
        target = reg_map.within(centre, p.target_radius_m)
        if len(self.keys) == 0:
            return target[:0], self.normals[:0]
        keys = voxel_keys(target, p.voxel_size_m)
        i = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        found = self.keys[i] == keys
        return target[found], self.normals[i[found]]

    def state(self) -> dict[str, np.ndarray]:
        stamp = -1 if self.stamp is None else self.stamp
        return {"keys": self.keys, "normals": self.normals, "stamp": np.int64(stamp)}

    def restore(self, state: dict[str, np.ndarray]) -> None:
        if not state:
            return
        self.keys = np.asarray(state["keys"], np.int64)
        self.normals = np.asarray(state["normals"], np.float64).reshape(-1, 3)
        stamp = int(state["stamp"])
        self.stamp = None if stamp < 0 else stamp


def _kernel(p: RegistrationParams):
    import open3d as o3d

    reg = o3d.pipelines.registration
    if p.robust_kernel == "tukey":
        return reg.TukeyLoss(k=p.kernel_scale_m)
    if p.robust_kernel == "huber":
        return reg.HuberLoss(k=p.kernel_scale_m)
    return reg.L2Loss()


def _rotvec(r: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(r).as_rotvec()


def _rotation(v: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(v).as_matrix()


def constraint_eigen(points: np.ndarray, normals: np.ndarray, centre: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Eigen-decomposition of the point-to-plane information of correspondences.

    ``points`` (N, 3): source points (map frame, at the result), ``normals`` (N, 3): unit
    normals of their target points, ``centre`` (3,): the sensor. Returns (λ_t, V_t, λ_r, V_r):
    eigenvalues (ascending, each in [0, 1]) and eigenvectors (columns) of the translation block
    Σ n nᵀ / N and of the rotation block Σ (q×n)(q×n)ᵀ / (N·mean|q|²), q = point − centre.
    """
    n = np.asarray(normals, dtype=np.float64)
    q = np.asarray(points, dtype=np.float64) - np.asarray(centre, dtype=np.float64)
    m = max(len(n), 1)
    h_t = n.T @ n / m
    qxn = np.cross(q, n)
    scale = max(float(np.mean(np.einsum("ij,ij->i", q, q))), 1e-9) if len(q) else 1.0
    h_r = qxn.T @ qxn / (m * scale)
    lt, vt = np.linalg.eigh(h_t)
    lr, vr = np.linalg.eigh(h_r)
    return lt, vt, lr, vr


def icp_sigma(points: np.ndarray, targets: np.ndarray, normals: np.ndarray, centre: np.ndarray
              ) -> np.ndarray:
    """(6,) standard deviation of a point-to-plane ICP result per map axis — rotation about x,
    y, z (rad) then translation along x, y, z (m), about / at ``centre`` — from its
    correspondences: ``points`` (N, 3) at the result, ``targets`` (N, 3) and their unit
    ``normals`` (N, 3), map frame. It is the diagonal of s²·H⁻¹, H = Σ J Jᵀ, J = (q×n, n),
    q = point − centre, s² = Σ r²/(N − 6) of the plane residuals r = n·(point − target).
    An axis the correspondences do not constrain gets inf."""
    n = np.asarray(normals, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    r = np.einsum("ij,ij->i", p - np.asarray(targets, dtype=np.float64), n)
    s2 = float(r @ r) / max(len(r) - 6, 1)
    jac = np.hstack([np.cross(p - np.asarray(centre, dtype=np.float64), n), n])
    w, v = np.linalg.eigh(jac.T @ jac)
    ok = w > 1e-9 * max(float(w[-1]), 1e-300)
    var = (v * v) @ np.where(ok, 1.0 / np.where(ok, w, 1.0), 0.0)
    var[(v * v)[:, ~ok].sum(axis=1) > 1e-6] = np.inf
    return np.sqrt(s2 * var)


def _project_step(initial: np.ndarray, result: np.ndarray, centre: np.ndarray,
                  points: np.ndarray, normals: np.ndarray, min_constraint: float
                  ) -> tuple[np.ndarray, int, np.ndarray]:
    """The step result·initial⁻¹, as a rotation about ``centre`` (map frame) and a translation
    of it, restricted to the constrained eigen-directions; returns (correction, number of
    constrained directions of 6, (6,) share of each map axis — rotation x, y, z then
    translation x, y, z — that lies in the constrained subspace)."""
    step = result @ invert(initial)
    lt, vt, lr, vr = constraint_eigen(points, normals, centre)
    keep_t, keep_r = vt[:, lt >= min_constraint], vr[:, lr >= min_constraint]
    rot = keep_r @ (keep_r.T @ _rotvec(step[:3, :3]))
    moved = apply(step, centre[None])[0] - centre
    trans = keep_t @ (keep_t.T @ moved)
    out = np.eye(4)
    out[:3, :3] = _rotation(rot)
    out[:3, 3] = centre + trans - out[:3, :3] @ centre
    share = np.r_[(keep_r * keep_r).sum(axis=1), (keep_t * keep_t).sum(axis=1)]
    return out @ initial, int(keep_t.shape[1] + keep_r.shape[1]), share


def icp_refine(
    source: np.ndarray,
    target: np.ndarray,
    initial: np.ndarray | None = None,
    params: RegistrationParams | None = None,
    *,
    stamp_ns: int = 0,
    centre: np.ndarray | None = None,
    target_normals: np.ndarray | None = None,
) -> Registration:
    """ICP of ``source`` (N, 3) onto ``target`` (M, 3) from ``initial`` (4x4, default identity)
    with the estimator, degeneracy projection and plausibility checks of ``params``; rejected
    → ``initial``. ``centre`` (3,): where correction sizes are measured and rotations are
    taken about (the sensor; default: the source's mean), in the source's frame.
    ``target_normals`` (M, 3): unit normals of ``target`` (default: estimated here)."""
    import open3d as o3d

    p = params or RegistrationParams()
    init = np.eye(4) if initial is None else np.asarray(initial, dtype=np.float64)
    src = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    tgt = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    src = src[np.isfinite(src).all(axis=1)]
    ok = np.isfinite(tgt).all(axis=1)
    tgt = tgt[ok]
    if target_normals is not None:
        target_normals = np.asarray(target_normals, dtype=np.float64).reshape(-1, 3)[ok]
    if len(src) < p.min_points or len(tgt) < p.min_points:
        return _odometry(stamp_ns, init, "too few points", len(src), len(tgt), centre=centre)
    reg = o3d.pipelines.registration
    s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    need_normals = p.estimator == "point_to_plane" or p.min_constraint > 0
    if need_normals:
        t.normals = o3d.utility.Vector3dVector(
            estimate_normals(tgt, p) if target_normals is None else target_normals)
    criteria = reg.ICPConvergenceCriteria(relative_fitness=p.convergence,
                                          relative_rmse=p.convergence,
                                          max_iteration=p.max_iterations)
    with single_threaded():  # bit-for-bit reproducible (see single_threaded)
        if p.estimator == "point_to_point":
            res = reg.registration_icp(s, t, p.max_correspondence_m, init,
                                       reg.TransformationEstimationPointToPoint(), criteria)
        elif p.estimator == "point_to_plane":
            res = reg.registration_icp(
                s, t, p.max_correspondence_m, init,
                reg.TransformationEstimationPointToPlane(_kernel(p)), criteria)
        else:
            res = reg.registration_generalized_icp(
                s, t, p.max_correspondence_m, init,
                reg.TransformationEstimationForGeneralizedICP(1e-3, _kernel(p)), criteria)
    icp = np.asarray(res.transformation, dtype=np.float64).copy()
    fitness, rmse = float(res.fitness), float(res.inlier_rmse)
    centre = src.mean(axis=0) if centre is None else np.asarray(centre, dtype=np.float64)
    dofs, share, sigma = 6, np.ones(6), np.full(6, np.inf)
    if np.isfinite(icp).all() and need_normals:
        corr = np.asarray(res.correspondence_set, dtype=np.int64).reshape(-1, 2)
        if len(corr) >= p.min_points:
            normals = np.asarray(t.normals)[corr[:, 1]]
            pts = apply(icp, src[corr[:, 0]])
            at = apply(init, centre[None])[0]
            sigma = icp_sigma(pts, tgt[corr[:, 1]], normals, at)
            if p.min_constraint > 0:
                icp, dofs, share = _project_step(init, icp, at, pts, normals, p.min_constraint)
    out = Registration(int(stamp_ns), icp, init.copy(), icp, fitness, rmse, True, "ok",
                       len(src), len(tgt), centre=centre, constrained=dofs, axes=share,
                       sigma=sigma)
    if not np.isfinite(icp).all() or fitness < p.min_fitness:
        reason = "low fitness"
    elif (out.step_translation_m > p.max_correction_m
          or out.step_rotation_deg > p.max_correction_deg):
        reason = "large correction"
    elif p.min_improvement > 0 and not _improves(src, tgt, init, icp, p):
        reason = "no improvement"
    else:
        return out
    return replace(_odometry(stamp_ns, init, reason, len(src), len(tgt), fitness, rmse, icp,
                             centre), constrained=dofs, axes=share)


def _twist(step: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(6,) rotation vector and translation at ``centre`` of the 4x4 ``step`` (map frame)."""
    return np.r_[_rotvec(step[:3, :3]), apply(step, centre[None])[0] - centre]


def _from_twist(v: np.ndarray, centre: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = _rotation(v[:3])
    out[:3, 3] = centre + v[3:] - out[:3, :3] @ centre
    return out


class _AdaptiveGain:
    """Per-axis gain on the registration step (see ``RegistrationParams``): the step ν (the
    offset ICP measures between the current estimate and the map) is scaled by
    K = max(0, 1 − σ²/E[ν²]), E[ν²] an exponential mean over ``innovation_window_s`` of log
    time. Steps at ICP's noise level (σ) are ignored; an offset that keeps growing (drift)
    is taken whole."""

    def __init__(self, p: RegistrationParams) -> None:
        rp = math.radians(p.icp_sigma_deg) ** 2
        xy = p.sigma_xy_m
        self.r = np.array([rp, rp, math.radians(p.sigma_yaw_deg) ** 2, xy ** 2, xy ** 2,
                           p.icp_sigma_m ** 2])
        self.window_ns = p.innovation_window_s * 1e9
        self.m2: np.ndarray | None = None
        self.stamp: int | None = None

    def update(self, reg: Registration) -> Registration:
        centre = apply(reg.initial, reg.centre[None])[0]
        step = _twist(reg.correction @ invert(reg.initial), centre)
        measured = reg.axes >= 0.5
        sq = step * step
        if self.m2 is None or self.window_ns <= 0:
            self.m2 = sq
        else:
            dt = max(reg.stamp_ns - (self.stamp or reg.stamp_ns), 0)
            a = min(dt / self.window_ns, 1.0)
            self.m2 = np.where(measured, (1 - a) * self.m2 + a * sq, self.m2)
        self.stamp = reg.stamp_ns
        gain = np.clip(1.0 - self.r / np.maximum(self.m2, 1e-300), 0.0, 1.0)
        gain = np.where(measured, gain, 0.0)
        corrected = _from_twist(gain * step, centre) @ reg.initial
        return replace(reg, correction=corrected, gain=gain)

    def state(self) -> dict[str, np.ndarray]:
        if self.m2 is None:
            return {}
        return {"m2": self.m2, "stamp": np.int64(self.stamp or 0)}

    def restore(self, state: dict[str, np.ndarray]) -> None:
        if state:
            self.m2 = np.asarray(state["m2"], np.float64)
            self.stamp = int(state["stamp"])


class RegistrationStage:
    """Registration one terrain result at a time (time order, map frame): :meth:`process`
    returns its :class:`Registration`. The registration map holds voxel means
    (``voxel_size_m``) of every registered cloud, so its memory grows with the mapped area
    only. The source is voxel means on the same grid as the map (:func:`voxel_means`): with
    Open3D's ``voxel_down_sample`` (grid at the cloud's corner) the paper's point-to-point slid
    tens of metres along path1 in 60 s. An accepted step beyond the initial guess is weighed
    against ICP's noise (per-axis adaptive gain, ``RegistrationParams``). :meth:`state` /
    :meth:`restore` carry the map, the gain's window, the map normals and the previous
    result across processes (the stage cache resumes from them)."""

    def __init__(self, params: RegistrationParams | None = None) -> None:
        self.params = params or RegistrationParams()
        self.reg_map = VoxelPoints(self.params.voxel_size_m)
        self.gain = _AdaptiveGain(self.params)
        self.normals = _NormalCache(self.params)
        self.prev: Registration | None = None
        self.keyframe: np.ndarray | None = None  # sensor pose (odometry) of the last ICP

    def _between_keyframes(self, sensor_pose: np.ndarray) -> bool:
        """Whether the sensor moved less than the keyframe distance and turned less than its
        angle since the last sweep ICP ran on (never with both thresholds 0)."""
        p, last = self.params, self.keyframe
        if last is None or (p.keyframe_distance_m <= 0 and p.keyframe_angle_deg <= 0):
            return False
        moved = float(np.linalg.norm(sensor_pose[:3, 3] - last[:3, 3]))
        turned = _angle_deg(invert(last) @ sensor_pose)
        return moved < p.keyframe_distance_m and turned < p.keyframe_angle_deg

    def process(self, result: TerrainResult) -> Registration:
        p, prev = self.params, self.prev
        stamp = int(result.stamp_ns)
        if prev is not None and stamp == prev.stamp_ns:
            return replace(prev, reused=True)
        initial = np.eye(4) if prev is None else prev.correction
        if p.source == "scan":
            if result.scan is None:
                raise ValueError(
                    "registration source 'scan' needs TerrainResult.scan (a TerrainStage "
                    "with scan_sample=registration_scan_sample(params)); or set source: terrain")
            src = voxel_means(result.scan, p.voxel_size_m)
        else:
            src = voxel_means(result.cloud.points, p.voxel_size_m)
        sensor_pose = np.asarray(result.sensor_pose, dtype=np.float64)
        sensor = sensor_pose[:3, 3]
        if not p.enabled:
            reg = _odometry(stamp, initial, "disabled", len(src), centre=sensor)
        elif len(self.reg_map) == 0:
            reg = _odometry(stamp, initial, "first", len(src), centre=sensor)
            self.keyframe = sensor_pose
        elif self._between_keyframes(sensor_pose):
            reg = _odometry(stamp, initial, "between keyframes", len(src), centre=sensor)
        else:
            self.keyframe = sensor_pose
            at = apply(initial, sensor[None])[0]
            if p.estimator == "point_to_plane" or p.min_constraint > 0:
                target, target_normals = self.normals.target(self.reg_map, at, stamp)
            else:
                target, target_normals = self.reg_map.within(at, p.target_radius_m), None
            reg = icp_refine(src, target, initial, p, stamp_ns=stamp, centre=sensor,
                             target_normals=target_normals)
            if reg.accepted:
                reg = self.gain.update(reg)
        if p.enabled:
            self.reg_map.add(apply(reg.correction, src))
        self.prev = reg
        return reg


    def state(self) -> dict[str, np.ndarray]:
        out = {f"map.{k}": v for k, v in self.reg_map.state().items()}
        out.update({f"gain.{k}": v for k, v in self.gain.state().items()})
        out.update({f"normals.{k}": v for k, v in self.normals.state().items()})
        if self.keyframe is not None:
            out["keyframe"] = self.keyframe
        if self.prev is not None:
            for f in fields(Registration):
                out[f"prev.{f.name}"] = np.asarray(getattr(self.prev, f.name))
        return out

    def restore(self, state: dict[str, np.ndarray]) -> None:
        def part(prefix: str) -> dict[str, np.ndarray]:
            return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}

        self.reg_map.restore(part("map."))
        self.gain.restore(part("gain."))
        self.normals.restore(part("normals."))
        self.keyframe = (np.asarray(state["keyframe"], np.float64).reshape(4, 4)
                         if "keyframe" in state else None)
        prev = part("prev.")
        self.prev = None if not prev else Registration(**{
            k: (v.item() if v.ndim == 0 else np.array(v)) for k, v in prev.items()})


def registration_scan_sample(params: RegistrationParams) -> ScanSample:
    """What the terrain stage keeps of each scan for ``params`` (its source voxel and range)."""
    return ScanSample(params.source_voxel_m, params.source_min_range_m,
                      params.source_max_range_m)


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


def systematic_correction_warnings(
    registrations: Sequence[Registration],
    base_poses: np.ndarray | None = None,
    *,
    min_total_m: float = 0.05,
    min_ratio: float = 4.0,
) -> list[str]:
    """Warning lines when the corrections accumulate steadily in one direction.

    Per registered keyframe k (in time order, reused ones skipped) the step of the correction
    at the sensor, d_k = C_k(c_k) − C_{k−1}(c_k) (map frame, m), is split into its vertical
    part and its along-track part (along the robot's heading: the x axis of ``base_poses[k]``
    (N, 4, 4, base_link in the odometry frame, one per registration) or, without them, the
    direction of travel of the sensor). Noise (and the correction of a random-walk drift)
    adds up like a random walk, |Σ d| ≈ √(Σ d²); a bias adds up linearly. A component warns
    when |Σ d| ≥ ``min_total_m`` and |Σ d| ≥ ``min_ratio``·√(Σ d²). The line gives the total
    and its rate (mm/s) — a registration artefact (the point-to-point ICP creeping down) or a
    systematic odometry error; only ground truth can tell which.
    """
    regs = [r for r in registrations if not r.reused]
    if len(regs) < 3:
        return []
    idx = [k for k, r in enumerate(registrations) if not r.reused]
    c = np.stack([r.correction for r in regs])
    centres = np.stack([np.asarray(r.centre, dtype=np.float64) for r in regs])
    now = np.einsum("nij,nj->ni", c[1:, :3, :3], centres[1:]) + c[1:, :3, 3]
    before = np.einsum("nij,nj->ni", c[:-1, :3, :3], centres[1:]) + c[:-1, :3, 3]
    d = now - before
    if base_poses is not None:
        heading = np.asarray(base_poses, dtype=np.float64)[idx][1:, :3, 0]
    else:
        heading = np.diff(centres, axis=0)
    heading = heading.copy()
    heading[:, 2] = 0.0
    norm = np.linalg.norm(heading, axis=1)
    heading = np.where(norm[:, None] > 1e-9, heading / np.maximum(norm, 1e-9)[:, None], 0.0)
    seconds = max((regs[-1].stamp_ns - regs[0].stamp_ns) * 1e-9, 1e-9)
    lines = []
    for name, comp, signs in (
        ("vertical", d[:, 2], ("up", "down")),
        ("along-track", np.einsum("ij,ij->i", d, heading), ("forward", "back")),
    ):
        total = float(comp.sum())
        noise = float(np.sqrt(np.sum(comp * comp)))
        if abs(total) >= min_total_m and abs(total) >= min_ratio * noise:
            lines.append(
                f"registration moved the robot {signs[total < 0]} by {abs(total):.3f} m over "
                f"{seconds:.0f} s ({1000 * total / seconds:+.1f} mm/s), steadily rather than as "
                f"noise ({name} correction {abs(total) / max(noise, 1e-12):.0f}x its random-walk "
                "size): either the odometry has a systematic error or the registration is "
                "biased; compare with --registration off"
            )
    return lines


def sparse_sweep_warnings(
    median_sigma: dict[str, float | None] | None,
    params: RegistrationParams,
    *,
    max_sigma_m: float = 0.003,
) -> list[str]:
    """A warning line when the gain takes ICP's step in x / y (nearly) whole
    (its σ in x / y below ``max_sigma_m``) while ICP's own median standard deviation there
    (``median_sigma``: :func:`icp_sigma` per axis, m) is above ``max_sigma_m``: sparse sweeps,
    whose noise then passes into the trajectory (the committed small sample: σ 4.6 mm, registered
    APE 0.068 m against odometry's 0.014 m; full-rate HDL-32E sweeps: σ about 2 mm)."""
    if not params.enabled or not median_sigma:
        return []
    xy = [s for s in (median_sigma.get("x_m"), median_sigma.get("y_m")) if s is not None]
    assumed = params.sigma_xy_m
    if not xy or max(xy) <= max_sigma_m or assumed >= max_sigma_m:
        return []
    return [
        f"ICP's median σ in x / y is {1000 * max(xy):.1f} mm (full-rate sweeps: about 2 mm) "
        f"while the registration takes its step there whole (icp_sigma_xy_m {assumed:g} m): "
        "sparse sweeps let ICP's noise into the trajectory; build with --config "
        "configs/sparse_lidar.yaml (or mapping.registration.icp_sigma_xy_m: 0.03, "
        "icp_sigma_yaw_deg: 0.3) or --registration off"
    ]
