"""Trajectory and map-surface error against the simulator's ground truth.

Pose errors follow the definitions of the ``evo`` package (Grupp, github.com/MichaelGrupp/evo),
which ``tests/test_evaluation_trajectory.py`` checks these numbers against:

* APE (absolute pose error), no alignment: E_i = P_ref,i⁻¹ · P_est,i; translation error
  ‖trans(E_i)‖ (= ‖t_est − t_ref‖, m), rotation error = the angle of rot(E_i) (deg; evo's
  ``PoseRelation.rotation_angle_deg``). No alignment is right here: the simulator's odometry
  frame starts aligned with the world (``recording.json``: frames), so any offset is error.
* RPE (relative pose error) over a pair (i, j): E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j), P estimate, Q
  reference; translation ‖trans(E)‖ (m), rotation angle(rot(E)) (deg). Pairs are consecutive
  poses ``delta`` frames apart (evo's default ``delta_unit=frames``, ``all_pairs=False``) or,
  with ``delta_m``, each pose paired with the first later one at least ``delta_m`` of
  reference path length away (evo's ``delta_unit=meters``).

Statistics are evo's: rmse, mean, median, std (population), min, max over the per-pose errors.

Map surface error: for map points (map frame = odometry frame = world at the start) over raster
cells whose top class is open ground (grass, trail, rough trail: no object in the cell) and
that lie at least ``margin_m`` (0.3 m) from any cell with an object, |z − bare ground height|
of the cell; median and 95th percentile (m).

Poses: ``base_link`` in the world (truth) or map/odometry frame (estimate), 4x4, REP-105.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trailmap.sim.truth import GROUND_CLASSES, TruthRaster
from trailmap.types import Trajectory

__all__ = [
    "ErrorStats",
    "SurfaceError",
    "TrajectoryError",
    "absolute_pose_error",
    "evaluate_trajectory",
    "lowest_per_cell",
    "relative_pose_error",
    "surface_error",
    "trajectory_poses",
]


@dataclass(frozen=True)
class ErrorStats:
    """evo-style statistics of per-pose errors (unit of the error: m or deg)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    n: int

    @classmethod
    def of(cls, errors: np.ndarray) -> ErrorStats:
        e = np.asarray(errors, dtype=np.float64).reshape(-1)
        if len(e) == 0:
            nan = float("nan")
            return cls(nan, nan, nan, nan, nan, nan, 0)
        return cls(float(np.sqrt(np.mean(e * e))), float(e.mean()), float(np.median(e)),
                   float(e.std()), float(e.min()), float(e.max()), len(e))

    def as_dict(self) -> dict[str, float | int]:
        return {k: getattr(self, k) for k in ("rmse", "mean", "median", "std", "min", "max", "n")}


def _angles_deg(r: np.ndarray) -> np.ndarray:
    """Rotation angle (deg) of (N, 3, 3) rotation matrices."""
    c = (np.trace(r, axis1=1, axis2=2) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _inv(t: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), (len(t), 1, 1))
    rt = np.transpose(t[:, :3, :3], (0, 2, 1))
    out[:, :3, :3] = rt
    out[:, :3, 3] = -np.einsum("nij,nj->ni", rt, t[:, :3, 3])
    return out


def _stats(e: np.ndarray) -> tuple[ErrorStats, ErrorStats]:
    """Translation (m) and rotation (deg) statistics of (N, 4, 4) error transforms."""
    trans = np.linalg.norm(e[:, :3, 3], axis=1)
    return ErrorStats.of(trans), ErrorStats.of(_angles_deg(e[:, :3, :3]))


def trajectory_poses(trajectory: Trajectory, stamps_ns: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses of ``trajectory`` interpolated at ``stamps_ns`` (inside its span)."""
    s = np.asarray(stamps_ns, dtype=np.int64)
    if not trajectory.covers(s).all():
        raise ValueError("stamps outside the reference trajectory's time span")
    return trajectory.transforms_at(s)


def absolute_pose_error(est: np.ndarray, ref: np.ndarray) -> tuple[ErrorStats, ErrorStats]:
    """APE (translation m, rotation deg) of (N, 4, 4) estimated poses against reference poses
    at the same stamps; no alignment (see the module docstring)."""
    est, ref = np.asarray(est, np.float64), np.asarray(ref, np.float64)
    if est.shape != ref.shape or est.ndim != 3:
        raise ValueError("est and ref must both be (N, 4, 4)")
    e = _inv(ref) @ est
    return _stats(e)


def _pairs(ref: np.ndarray, delta: int, delta_m: float | None) -> tuple[np.ndarray, np.ndarray]:
    n = len(ref)
    if delta_m is None:
        i = np.arange(0, n - delta, delta)
        return i, i + delta
    steps = np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(steps)])
    j = np.searchsorted(s, s + delta_m, side="left")
    # evo (filter_pairs_by_path, all_pairs=False): walk from i to the first j with path >= delta,
    # then continue from that j
    out_i, out_j = [], []
    k = 0
    while k < n and j[k] < n:
        out_i.append(k)
        out_j.append(int(j[k]))
        k = int(j[k])
    return np.asarray(out_i, np.int64), np.asarray(out_j, np.int64)


def relative_pose_error(est: np.ndarray, ref: np.ndarray, delta: int = 1,
                        delta_m: float | None = None) -> tuple[ErrorStats, ErrorStats]:
    """RPE (translation m, rotation deg) over pose pairs ``delta`` frames apart, or ``delta_m``
    metres of reference path apart (see the module docstring)."""
    est, ref = np.asarray(est, np.float64), np.asarray(ref, np.float64)
    if est.shape != ref.shape or est.ndim != 3:
        raise ValueError("est and ref must both be (N, 4, 4)")
    if delta < 1:
        raise ValueError("delta must be >= 1")
    i, j = _pairs(ref, delta, delta_m)
    if len(i) == 0:
        return ErrorStats.of(np.empty(0)), ErrorStats.of(np.empty(0))
    d_est = _inv(est[i]) @ est[j]
    d_ref = _inv(ref[i]) @ ref[j]
    e = _inv(d_ref) @ d_est
    return _stats(e)


@dataclass(frozen=True)
class TrajectoryError:
    """APE and RPE of one trajectory (``name``: e.g. "odometry", "registered") against the truth.

    ``rpe_delta_m``: RPE pairs are this far apart along the true path (m). ``ape_vertical``:
    statistics of |z_est − z_ref| (m), the part of the APE a ground-only registration can bias.
    """

    name: str
    ape_translation: ErrorStats
    ape_rotation_deg: ErrorStats
    rpe_translation: ErrorStats
    rpe_rotation_deg: ErrorStats
    ape_vertical: ErrorStats
    rpe_delta_m: float

    def lines(self) -> list[str]:
        a, r = self.ape_translation, self.rpe_translation
        return [
            f"{self.name}: APE {a.mean:.3f} m mean, {a.rmse:.3f} m rmse, {a.max:.3f} m max "
            f"(vertical {self.ape_vertical.mean:.3f} m), {self.ape_rotation_deg.mean:.2f} deg "
            f"mean over {a.n} poses; RPE per {self.rpe_delta_m:g} m {r.mean:.3f} m, "
            f"{self.rpe_rotation_deg.mean:.2f} deg"
        ]

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "ape_translation_m": self.ape_translation.as_dict(),
            "ape_rotation_deg": self.ape_rotation_deg.as_dict(),
            "ape_vertical_m": self.ape_vertical.as_dict(),
            "rpe_delta_m": self.rpe_delta_m,
            "rpe_translation_m": self.rpe_translation.as_dict(),
            "rpe_rotation_deg": self.rpe_rotation_deg.as_dict(),
        }


def evaluate_trajectory(name: str, stamps_ns: np.ndarray, poses: np.ndarray,
                        truth: Trajectory, rpe_delta_m: float = 1.0) -> TrajectoryError:
    """APE/RPE of ``poses`` (N, 4, 4: base_link in the map/odometry frame at ``stamps_ns``)
    against the true trajectory (base_link in the world frame), interpolated at the stamps."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    est = np.asarray(poses, dtype=np.float64)
    ref = trajectory_poses(truth, stamps)
    at, ar = absolute_pose_error(est, ref)
    rt, rr = relative_pose_error(est, ref, delta_m=rpe_delta_m)
    vz = ErrorStats.of(np.abs(est[:, 2, 3] - ref[:, 2, 3]))
    return TrajectoryError(name, at, ar, rt, rr, vz, float(rpe_delta_m))


@dataclass(frozen=True)
class SurfaceError:
    """|dz| of map points to the true bare ground over open-ground cells (m).

    ``points``: map points evaluated (on open ground inside the raster); ``skipped``: points
    outside the raster, over a cell with an object (tree, bush, rock, structure) or within
    the margin of one."""

    name: str
    median_m: float
    p95_m: float
    mean_m: float
    points: int
    skipped: int

    def lines(self) -> list[str]:
        if self.points == 0:
            return [f"{self.name} map surface: no map point over open ground of the truth"]
        return [
            f"{self.name} map surface: |dz| to the true ground median {self.median_m:.3f} m, "
            f"p95 {self.p95_m:.3f} m over {self.points} points on open ground"
        ]

    def as_dict(self) -> dict:
        return {"name": self.name, "median_m": self.median_m, "p95_m": self.p95_m,
                "mean_m": self.mean_m, "points": self.points, "skipped": self.skipped}


def lowest_per_cell(points: np.ndarray, cell_m: float) -> np.ndarray:
    """The lowest of (N, 3) points in each horizontal cell of ``cell_m`` (m): the ground
    surface of a LiDAR map, whose sweeps also hit canopy and leaves above open ground
    (a digital terrain model's lowest return per cell). Returns (M, 3), one point per cell."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return pts
    ij = np.floor(pts[:, :2] / float(cell_m)).astype(np.int64)
    order = np.lexsort((pts[:, 2], ij[:, 1], ij[:, 0]))  # by cell, then z ascending
    ij = ij[order]
    first = np.ones(len(ij), bool)
    first[1:] = (ij[1:] != ij[:-1]).any(axis=1)
    return pts[order[first]]


def surface_error(name: str, points: np.ndarray, raster: TruthRaster,
                  margin_m: float = 0.3) -> SurfaceError:
    """Map surface error of (N, 3) map points (see :class:`SurfaceError`): only points over
    open-ground cells at least ``margin_m`` from any cell with an object count (a trunk's or
    a rock's flank is not ground, wherever a small pose error puts it)."""
    from scipy.ndimage import binary_erosion

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    open_ground = np.isin(raster.top_class, GROUND_CLASSES)
    r = int(np.ceil(margin_m / raster.resolution))
    if r > 0:
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
        disc = xx * xx + yy * yy <= r * r
        open_ground = binary_erosion(open_ground, disc, border_value=1)
    i, j, inside = raster.lookup(pts[:, :2])
    ground = inside & open_ground[i, j]
    dz = np.abs(pts[ground, 2] - raster.ground_height[i[ground], j[ground]])
    if len(dz) == 0:
        nan = float("nan")
        return SurfaceError(name, nan, nan, nan, 0, len(pts))
    return SurfaceError(name, float(np.median(dz)), float(np.percentile(dz, 95)),
                        float(dz.mean()), int(len(dz)), int(len(pts) - len(dz)))
