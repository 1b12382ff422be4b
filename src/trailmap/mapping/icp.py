"""ICP estimators of the registration: one keyframe's source cloud refined onto a target cloud.

Matchers (``RegistrationParams.matcher``): Open3D (default) or the libraries of
:mod:`trailmap.mapping.matchers` (small_gicp GICP / VGICP, KISS-ICP), all from the same
inputs to the same :class:`Registration`. Open3D's estimators
(``RegistrationParams.estimator``): ``point_to_point`` (the paper's, Open3D
``registration_icp`` with E = 1/N Σ |p_i − (R q_i + t)|²), ``point_to_plane`` (Open3D, with a
robust kernel, against normals of the map) and ``gicp`` (Open3D
``registration_generalized_icp``). The terrain cloud is mostly ground: on open flat ground
it constrains only z, roll and pitch, and an unconstrained ICP slides along the trail. The
step beyond the initial guess is therefore projected onto the directions the correspondences
constrain (eigen-analysis of the point-to-plane information, see ``RegistrationParams``;
Zhang et al., "On degeneracy of optimization-based state estimation problems", ICRA 2016).
Implausible results (low fitness, a step beyond the guess larger than the limits, too few
points) are rejected and the initial guess is kept. Clouds and transforms are in the map
frame (m, rad); Open3D runs on one thread (:func:`single_threaded`), so every result is
reproducible bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from trailmap.geometry import apply, invert
from trailmap.mapping.params import RegistrationParams

__all__ = [
    "Registration",
    "constraint_eigen",
    "estimate_normals",
    "icp_refine",
    "icp_sigma",
    "keep_initial",
    "rotation_angle_deg",
    "single_threaded",
    "step_to_twist",
    "twist_to_step",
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
        return rotation_angle_deg(self.icp @ invert(self.initial))

    @property
    def correction_translation_m(self) -> float:
        """How far the correction moves the sensor against pure odometry (m)."""
        return _moved(self.correction, np.eye(4), self.centre)

    @property
    def correction_rotation_deg(self) -> float:
        return rotation_angle_deg(self.correction)


def _moved(a: np.ndarray, b: np.ndarray, point: np.ndarray) -> float:
    q = np.asarray(point, dtype=np.float64)[None]
    return float(np.linalg.norm(apply(a, q) - apply(b, q)))


def rotation_angle_deg(t: np.ndarray) -> float:
    """Angle (deg) of the rotation of the 4x4 ``t``."""
    c = (np.trace(t[:3, :3]) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def keep_initial(stamp_ns: int, initial: np.ndarray, reason: str, n_src: int = 0, n_tgt: int = 0,
                 fitness: float = float("nan"), rmse: float = float("nan"),
                 icp: np.ndarray | None = None, centre: np.ndarray | None = None) -> Registration:
    """A registration that is not accepted: the correction is ``initial`` (odometry's guess),
    ``reason`` says why."""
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
    in parallel, in an order that changes from run to run; on one thread the order is fixed and
    every result (and a build resumed from a snapshot) is reproducible bit for bit. Why, and
    what it costs: docs/registration.md."""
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


def _open3d_match(src: np.ndarray, tgt: np.ndarray, init: np.ndarray, p: RegistrationParams,
                  normals: np.ndarray | None) -> tuple[np.ndarray, float, float, np.ndarray]:
    """Open3D ICP (``p.estimator``) of ``src`` onto ``tgt`` (with unit ``normals``, needed by
    point-to-plane) from ``init``: (4x4 result, fitness, inlier RMSE, (K, 2) correspondences
    source index, target index)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    if normals is not None:
        t.normals = o3d.utility.Vector3dVector(normals)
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
    corr = np.asarray(res.correspondence_set, dtype=np.int64).reshape(-1, 2)
    return (np.asarray(res.transformation, dtype=np.float64).copy(), float(res.fitness),
            float(res.inlier_rmse), corr)


def _nearest_correspondences(src: np.ndarray, tgt: np.ndarray, result: np.ndarray,
                             d_max: float) -> tuple[float, float, np.ndarray]:
    """Open3D's fitness, inlier RMSE and correspondence set of ``result``, for a matcher that
    reports none: each source point (moved by ``result``) paired with its nearest target point
    within ``d_max`` (m)."""
    if not np.isfinite(result).all():
        return 0.0, 0.0, np.empty((0, 2), np.int64)
    d, j = cKDTree(tgt).query(apply(result, src), k=1, distance_upper_bound=d_max)
    ok = np.isfinite(d)
    corr = np.c_[np.flatnonzero(ok), j[ok]].astype(np.int64)
    rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else 0.0
    return float(ok.mean()), rmse, corr


def icp_refine(
    source: np.ndarray,
    target: np.ndarray,
    initial: np.ndarray | None = None,
    params: RegistrationParams | None = None,
    *,
    stamp_ns: int = 0,
    centre: np.ndarray | None = None,
    target_normals: np.ndarray | None = None,
    kiss_sigma_m: float | None = None,
) -> Registration:
    """ICP of ``source`` (N, 3) onto ``target`` (M, 3) from ``initial`` (4x4, default identity)
    with the matcher (``params.matcher``; Open3D: its ``estimator``), degeneracy projection and
    plausibility checks of ``params``; rejected → ``initial``. ``centre`` (3,): where
    correction sizes are measured and rotations are taken about (the sensor; default: the
    source's mean), in the source's frame. ``target_normals`` (M, 3): unit normals of
    ``target`` (default: estimated here). ``kiss_sigma_m``: the ``kiss_icp`` matcher's
    adaptive threshold σ (m; default: :class:`~trailmap.mapping.matchers.KissThreshold`'s
    initial one)."""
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
        return keep_initial(stamp_ns, init, "too few points", len(src), len(tgt), centre=centre)
    normals = None
    if p.needs_normals:
        normals = estimate_normals(tgt, p) if target_normals is None else target_normals
    if p.matcher == "open3d":
        icp, fitness, rmse, corr = _open3d_match(src, tgt, init, p, normals)
    else:
        from trailmap.mapping import matchers

        if p.matcher == "kiss_icp":
            sigma = (matchers.KissThreshold(p).sigma if kiss_sigma_m is None
                     else kiss_sigma_m)
            icp = matchers.kiss_icp_match(src, tgt, init, p, sigma)
        else:
            icp = matchers.small_gicp_match(src, tgt, init, p)
        fitness, rmse, corr = _nearest_correspondences(src, tgt, icp, p.max_correspondence_m)
    centre = src.mean(axis=0) if centre is None else np.asarray(centre, dtype=np.float64)
    dofs, share, sigma = 6, np.ones(6), np.full(6, np.inf)
    if np.isfinite(icp).all() and normals is not None and len(corr) >= p.min_points:
        at_normals = normals[corr[:, 1]]
        pts = apply(icp, src[corr[:, 0]])
        at = apply(init, centre[None])[0]
        sigma = icp_sigma(pts, tgt[corr[:, 1]], at_normals, at)
        if p.min_constraint > 0:
            icp, dofs, share = _project_step(init, icp, at, pts, at_normals, p.min_constraint)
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
    return replace(keep_initial(stamp_ns, init, reason, len(src), len(tgt), fitness, rmse, icp,
                                centre), constrained=dofs, axes=share)


def step_to_twist(step: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(6,) rotation vector and translation at ``centre`` of the 4x4 ``step`` (map frame)."""
    return np.r_[_rotvec(step[:3, :3]), apply(step, centre[None])[0] - centre]


def twist_to_step(v: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The 4x4 step of a (6,) rotation vector and translation at ``centre`` (inverse of
    :func:`step_to_twist`)."""
    out = np.eye(4)
    out[:3, :3] = _rotation(v[:3])
    out[:3, 3] = centre + v[3:] - out[:3, :3] @ centre
    return out
