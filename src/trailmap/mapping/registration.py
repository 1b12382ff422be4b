"""Registration of each keyframe into the global map: odometry guess, then ICP.

Frames: every cloud arrives in the ``map`` frame as placed by odometry (the odometry frame,
REP-105). A keyframe's *correction* C (4x4) is the rigid transform that moves those
odometry-placed points to where they belong in the global map: p_map = C · p_odom; the
registered robot pose is C · T_odom_base. The paper's scheme: odometry gives the initial guess
between the current and the previous cloud (the previous keyframe's correction applied to the
current odometry pose, i.e. C_init = C_prev), ICP refines it against the global map (here:
voxel means of the registered LiDAR points within ``target_radius_m`` of the sensor). The ICP
estimators, the degeneracy projection and the plausibility checks are in
:mod:`trailmap.mapping.icp`; a rejected result keeps odometry (C = C_init). Each keyframe
records fitness, inlier RMSE, the correction and how many of the six directions were
constrained.

What is registered (``RegistrationParams.source``) is the keyframe's de-skewed LiDAR sweep
(``TerrainResult.scan``, 360°, denser than the camera's) or, selectable, the terrain
analyser's rolling cloud; the registration map is the voxel means of the registered sources.
The caller applies the same correction to the keyframe's fused points. A registration, and a
build resumed from a snapshot (:meth:`RegistrationStage.state`), is reproducible bit for bit.
Warnings over a drive's registrations: :func:`systematic_correction_warnings`,
:func:`sparse_sweep_warnings`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import fields, replace

import numpy as np

from trailmap.geometry import apply, invert
from trailmap.mapping.global_map import VoxelPoints, voxel_keys, voxel_means
from trailmap.mapping.icp import (
    Registration,
    estimate_normals,
    icp_refine,
    keep_initial,
    rotation_angle_deg,
    step_to_twist,
    twist_to_step,
)
from trailmap.mapping.matchers import KissThreshold
from trailmap.mapping.params import RegistrationParams
from trailmap.records import ScanSample, TerrainResult

__all__ = [
    "Registration",
    "RegistrationStage",
    "registration_scan_sample",
    "run_registration_stage",
    "sparse_sweep_warnings",
    "systematic_correction_warnings",
]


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
        step = step_to_twist(reg.correction @ invert(reg.initial), centre)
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
        corrected = twist_to_step(gain * step, centre) @ reg.initial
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
    only. The source is voxel means on the same grid as the map (:func:`voxel_means`, not
    Open3D's ``voxel_down_sample``, whose grid sits at the cloud's corner: see
    docs/registration.md). An accepted step beyond the initial guess is weighed
    against ICP's noise (per-axis adaptive gain, ``RegistrationParams``). :meth:`state` /
    :meth:`restore` carry the map, the gain's window, the map normals and the previous
    result across processes (the stage cache resumes from them)."""

    def __init__(self, params: RegistrationParams | None = None) -> None:
        self.params = params or RegistrationParams()
        self.reg_map = VoxelPoints(self.params.voxel_size_m)
        self.gain = _AdaptiveGain(self.params)
        self.normals = _NormalCache(self.params)
        self.kiss = KissThreshold(self.params)  # the kiss_icp matcher's adaptive threshold
        self.prev: Registration | None = None
        self.keyframe: np.ndarray | None = None  # sensor pose (odometry) of the last ICP

    def _between_keyframes(self, sensor_pose: np.ndarray) -> bool:
        """Whether the sensor moved less than the keyframe distance and turned less than its
        angle since the last sweep ICP ran on (never with both thresholds 0)."""
        p, last = self.params, self.keyframe
        if last is None or (p.keyframe_distance_m <= 0 and p.keyframe_angle_deg <= 0):
            return False
        moved = float(np.linalg.norm(sensor_pose[:3, 3] - last[:3, 3]))
        turned = rotation_angle_deg(invert(last) @ sensor_pose)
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
            reg = keep_initial(stamp, initial, "disabled", len(src), centre=sensor)
        elif len(self.reg_map) == 0:
            reg = keep_initial(stamp, initial, "first", len(src), centre=sensor)
            self.keyframe = sensor_pose
        elif self._between_keyframes(sensor_pose):
            reg = keep_initial(stamp, initial, "between keyframes", len(src), centre=sensor)
        else:
            self.keyframe = sensor_pose
            at = apply(initial, sensor[None])[0]
            if p.needs_normals:
                target, target_normals = self.normals.target(self.reg_map, at, stamp)
            else:
                target, target_normals = self.reg_map.within(at, p.target_radius_m), None
            reg = icp_refine(src, target, initial, p, stamp_ns=stamp, centre=sensor,
                             target_normals=target_normals, kiss_sigma_m=self.kiss.sigma)
            if reg.accepted:
                self.kiss.update(reg.step_translation_m, reg.step_rotation_deg)
                reg = self.gain.update(reg)
        if p.enabled:
            self.reg_map.add(apply(reg.correction, src))
        self.prev = reg
        return reg


    def state(self) -> dict[str, np.ndarray]:
        out = {f"map.{k}": v for k, v in self.reg_map.state().items()}
        out.update({f"gain.{k}": v for k, v in self.gain.state().items()})
        out.update({f"normals.{k}": v for k, v in self.normals.state().items()})
        if self.params.matcher == "kiss_icp":
            out.update({f"kiss.{k}": v for k, v in self.kiss.state().items()})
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
        self.kiss.restore(part("kiss."))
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
    (``median_sigma``: :func:`~trailmap.mapping.icp.icp_sigma` per axis, m) is above
    ``max_sigma_m``: sparse sweeps, whose noise then passes into the trajectory (figures:
    docs/registration.md)."""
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
        "sparse_lidar (or mapping.registration.icp_sigma_xy_m: 0.03, "
        "icp_sigma_yaw_deg: 0.3) or --registration off"
    ]
