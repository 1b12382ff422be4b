"""Scan matchers of the registration other than Open3D's (``RegistrationParams.matcher``).

Each takes the same inputs as Open3D's ICP in :func:`trailmap.mapping.icp.icp_refine` — the
source sample (N, 3), the target submap (M, 3), both in the map frame (m), and the initial
guess from odometry (4x4, map <- odometry-placed map) — and returns the refined 4x4; the
correspondences, fitness, degeneracy projection and plausibility checks are then the same for
every matcher (:mod:`trailmap.mapping.icp`).

* ``small_gicp_gicp`` / ``small_gicp_vgicp``: small_gicp's GICP (k-d tree correspondences of
  per-point covariances) and VGICP (Gaussian voxel map of the target, voxel
  ``matcher_voxel_m``), covariances from ``gicp_neighbors`` neighbours (small_gicp's
  ``preprocess_points`` default: 10), one thread (the sums are
  then in a fixed order: reproducible bit for bit).
* ``kiss_icp``: KISS-ICP's point-to-point ICP against its voxel hash map (voxel
  ``matcher_voxel_m``, built from the target submap) with its adaptive threshold σ
  (:class:`KissThreshold`: correspondences within 3σ, Geman-McClure kernel σ), one thread.

The packages are optional (the ``bench`` extra); each is imported only when its matcher runs,
and :func:`require` names what to install when it is missing.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
from types import ModuleType

import numpy as np

from trailmap.errors import ConfigError
from trailmap.mapping.params import MATCHER_PACKAGES, RegistrationParams, missing_package

__all__ = ["MATCHER_PACKAGES", "KissThreshold", "kiss_icp_match", "missing_package",
           "require", "small_gicp_match"]

def require(matcher: str) -> ModuleType:
    """The package of ``matcher``, imported; a :class:`ConfigError` naming what to install
    when it is missing."""
    reason = missing_package(matcher)
    if reason is not None:
        raise ConfigError(reason)
    return importlib.import_module(MATCHER_PACKAGES[matcher][0])


def small_gicp_match(source: np.ndarray, target: np.ndarray, initial: np.ndarray,
                     p: RegistrationParams) -> np.ndarray:
    """small_gicp GICP (``p.matcher == "small_gicp_gicp"``) or VGICP of ``source`` onto
    ``target`` from ``initial``; returns the 4x4 result (map frame)."""
    sg = require(p.matcher)
    src = sg.PointCloud(source)
    tgt = sg.PointCloud(target)
    k = p.gicp_neighbors
    sg.estimate_covariances(src, num_neighbors=k, num_threads=1)
    common = dict(max_correspondence_distance=p.max_correspondence_m, num_threads=1,
                  max_iterations=p.max_iterations)
    if p.matcher == "small_gicp_vgicp":
        sg.estimate_covariances(tgt, num_neighbors=k, num_threads=1)
        voxels = sg.GaussianVoxelMap(p.matcher_voxel_m)
        voxels.insert(tgt)
        res = sg.align(voxels, src, initial, **common)
    else:
        tree = sg.KdTree(tgt, num_threads=1)
        sg.estimate_covariances(tgt, tree, num_neighbors=k, num_threads=1)
        res = sg.align(tgt, src, tree, initial, registration_type="GICP", **common)
    return np.asarray(res.T_target_source, dtype=np.float64).copy()


class KissThreshold:
    """KISS-ICP's adaptive threshold (Vizzo et al., "KISS-ICP", RA-L 2023, eq. 6–7), seeded
    with the odometry prior: σ = √(mean e²) over the accepted steps beyond the initial guess,
    e = |Δt| + 2·r_max·sin(Δθ / 2) (m; Δt at the sensor, Δθ the step's rotation angle,
    r_max = ``source_max_range_m``); ``max_correspondence_m`` / 3 until the first step.
    Steps are those of ICP against odometry's guess, not of a constant-velocity model, so none
    is left out for small motion. :meth:`state` / :meth:`restore` carry it across processes."""

    def __init__(self, p: RegistrationParams) -> None:
        self.initial = p.max_correspondence_m / 3.0
        self.max_range = p.source_max_range_m
        self.sse = 0.0
        self.n = 0

    @property
    def sigma(self) -> float:
        return self.initial if self.n == 0 else math.sqrt(self.sse / self.n)

    def update(self, step_translation_m: float, step_rotation_deg: float) -> None:
        e = step_translation_m + 2.0 * self.max_range * math.sin(
            math.radians(step_rotation_deg) / 2.0)
        self.sse += e * e
        self.n += 1

    def state(self) -> dict[str, np.ndarray]:
        return {"sse": np.float64(self.sse), "n": np.int64(self.n)}

    def restore(self, state: dict[str, np.ndarray]) -> None:
        if state:
            self.sse, self.n = float(state["sse"]), int(state["n"])


def kiss_icp_match(source: np.ndarray, target: np.ndarray, initial: np.ndarray,
                   p: RegistrationParams, sigma: float) -> np.ndarray:
    """KISS-ICP's point-to-point ICP of ``source`` onto its voxel hash map of ``target`` from
    ``initial``, correspondences within 3·``sigma`` (m), kernel ``sigma``; returns the 4x4
    result (map frame)."""
    require("kiss_icp")
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.registration import Registration

    voxels = VoxelHashMap(voxel_size=p.matcher_voxel_m,
                          max_distance=p.target_radius_m + p.source_max_range_m,
                          max_points_per_voxel=p.kiss_points_per_voxel)
    voxels.add_points(target)
    icp = Registration(max_num_iterations=p.max_iterations,
                       convergence_criterion=p.convergence, max_num_threads=1)
    out = icp.align_points_to_map(points=source, voxel_map=voxels, initial_guess=initial,
                                  max_correspondance_distance=3.0 * sigma, kernel=sigma)
    return np.asarray(out, dtype=np.float64).copy()
