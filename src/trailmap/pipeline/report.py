"""What the commands report: the build's figures (build.json), the ICP statistics, the terrain
run's figures, and the result records of the Python API."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trailmap.errors import InputError
from trailmap.io import RGBDReport, ScanReport
from trailmap.mapping.params import RegistrationParams
from trailmap.mapping.registration import (
    Registration,
    sparse_sweep_warnings,
    systematic_correction_warnings,
)
from trailmap.pipeline.context import RunContext, StageCounter
from trailmap.pipeline.opened_log import OpenedLog
from trailmap.types import TraversabilityMap

__all__ = ["BuildResult", "IcpStats", "TerrainRun", "build_report", "icp_stats", "report_lines"]

TRAVERSABLE_T = 0.5  # the summary's "traversable" share counts points with T >= this


@dataclass(frozen=True)
class IcpStats:
    """ICP over the distinct registered clouds: the estimator and its source cloud (``scan`` or
    ``terrain``; both None when disabled), runs,
    accepted, rejections by reason, mean fitness and RMSE (m) of the accepted runs (None when
    none), largest accepted step (m, deg) and the final correction's size against pure
    odometry (m, deg); ``between_keyframes``: sweeps that kept the previous correction
    without an ICP run (``RegistrationParams.keyframe_distance_m``)."""

    enabled: bool
    estimator: str | None
    registrations: int
    runs: int
    accepted: int
    rejected: dict[str, int]
    mean_fitness: float | None
    mean_rmse: float | None
    max_step_m: float
    max_step_deg: float
    final_correction_m: float
    final_correction_deg: float
    source: str | None = None
    median_sigma: dict[str, float | None] | None = None
    between_keyframes: int = 0


@dataclass(frozen=True)
class BuildResult:
    """What a build-map run read, used, dropped (by reason), computed and wrote.

    ``report`` is what build.json holds (without the per-keyframe list); ``map`` the global
    map at the run's w; ``counters`` the stage counters; ``outputs`` the files written.
    """

    report: dict[str, Any]
    map: TraversabilityMap
    counters: dict[str, StageCounter]
    outputs: list[Path]
    notes: list[str]

    @property
    def out_dir(self) -> Path:
        return Path(self.report["out_dir"])


@dataclass
class TerrainRun:
    """What a terrain run read and wrote."""

    log: str
    out: Path | None
    lidar_topic: str
    extrinsic_source: str
    scans: dict[str, Any]
    stage: dict[str, Any]
    threshold: float  # the run's terrain.cost.threshold (m): above it is not ground
    points: int = 0
    above_threshold: int = 0
    notes: list[str] = field(default_factory=list)
    truth_lines: list[str] = field(default_factory=list)

    @property
    def fraction_above(self) -> float:
        return self.above_threshold / self.points if self.points else 0.0


def icp_stats(regs: list[Registration], params: RegistrationParams) -> IcpStats:
    """The ICP figures of ``regs`` (every registered sweep, in time order)."""
    runs = [r for r in regs if r.ran_icp]
    ok = [r for r in regs if r.accepted]
    rejected: dict[str, int] = {}
    for r in regs:
        if r.reason not in ("ok", "first", "disabled", "between keyframes"):
            rejected[r.reason] = rejected.get(r.reason, 0) + 1
    last = regs[-1] if regs else None
    enabled = params.enabled
    return IcpStats(
        enabled=enabled,
        estimator=params.estimator if enabled else None,
        registrations=len(regs),
        runs=len(runs),
        accepted=len(ok),
        rejected=rejected,
        mean_fitness=float(np.mean([r.fitness for r in ok])) if ok else None,
        mean_rmse=float(np.mean([r.rmse for r in ok])) if ok else None,
        max_step_m=max((r.step_translation_m for r in ok), default=0.0),
        max_step_deg=max((r.step_rotation_deg for r in ok), default=0.0),
        final_correction_m=last.correction_translation_m if last else 0.0,
        final_correction_deg=last.correction_rotation_deg if last else 0.0,
        source=params.source if enabled else None,
        median_sigma=_median_sigma(ok) if enabled else None,
        between_keyframes=sum(r.reason == "between keyframes" for r in regs),
    )


def _median_sigma(regs: list[Registration]) -> dict[str, float | None]:
    """Median ICP standard deviation per axis over ``regs`` (x, y, z in m, yaw in deg; an
    axis none of them constrained: None)."""
    sig = np.array([r.sigma for r in regs]).reshape(-1, 6)
    out: dict[str, float | None] = {}
    for name, axis, scale in (("x_m", 3, 1.0), ("y_m", 4, 1.0), ("z_m", 5, 1.0),
                              ("yaw_deg", 2, math.degrees(1.0))):
        col = sig[:, axis][np.isfinite(sig[:, axis])]
        out[name] = float(np.median(col)) * scale if len(col) else None
    return out


def report_lines(cls, data: Mapping[str, Any]) -> list[str]:
    """The ``lines()`` of an io report dataclass rebuilt from its stored dict."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in data.items() if k in names}).lines()


def build_report(ctx: RunContext, lg: OpenedLog, sensor, fusion,
                 regs: dict[int, Registration], tmap: TraversabilityMap, stats
                 ) -> tuple[dict[str, Any], list[dict]]:
    """What build.json holds (without its per-keyframe list, returned beside it) of a build:
    what was read, used, dropped (by reason) and computed; an InputError when nothing could
    be fused or the map is empty."""
    cfg = ctx.config
    mp = cfg.mapping
    p_sum, t_sum = sensor["perception"], sensor["terrain"]
    rgbd, scans, treport = p_sum["rgbd"], t_sum["scans"], t_sum["report"]
    records = fusion["keyframes"]
    if not records:
        raise InputError(
            f"{lg.reader.name}: no RGB-D frame could be fused: {rgbd['frames']} frames, "
            f"{treport['processed']} terrain clouds, none within "
            f"{mp.association.max_pair_dt_s} s of each other"
        )
    if len(tmap) == 0:
        raise InputError(
            f"{lg.reader.name}: the map is empty: {stats['fused_points']} fused points, "
            f"{stats['unmatched_points']} without a terrain point within "
            f"{mp.association.radius_m} m"
        )
    ordered = [regs[s] for s in sorted(regs)]  # every registered sweep, in time order
    icp = icp_stats(ordered, mp.registration)
    frames_dropped = {
        "RGB without depth": rgbd["unpaired_rgb"], "outside pose coverage":
        rgbd["outside_pose"], "before camera_info": rgbd["no_camera_info"],
        "late": rgbd["late"], "corrupt": rgbd["corrupt"], **fusion["dropped"],
        "not a keyframe (motion)": (p_sum.get("keyframe_selection") or {}).get("skipped", 0),
    }  # fmt: skip
    scans_dropped = {
        "outside pose coverage": scans["outside_pose"] + treport["no_pose"],
        "corrupt": scans["corrupt"], "late": scans["late"],
    }  # fmt: skip
    read = dict.fromkeys([*p_sum.get("read_lines", []), *t_sum.get("read_lines", [])])
    notes = [*read, *p_sum["pose_lines"], *report_lines(RGBDReport, rgbd),
             *report_lines(ScanReport, scans), *treport["notices"], *ctx.notes]
    if icp.rejected:
        notes.append("ICP rejected (odometry kept): " + ", ".join(
            f"{n} {k}" for k, n in icp.rejected.items()))
    if icp.enabled:
        notes += systematic_correction_warnings(ordered)
        notes += sparse_sweep_warnings(icp.median_sigma, mp.registration)
    keyframes = []
    for r in records:
        reg = regs[r["terrain_stamp_ns"]]
        keyframes.append({**r, "fitness": reg.fitness, "rmse": reg.rmse,
                          "accepted": reg.accepted, "reason": reg.reason,
                          "correction": np.asarray(reg.correction).tolist()})
    t = tmap.traversability()
    report = {
        "log": lg.reader.name,
        "topics": dict(lg.roles.topics),
        "extrinsics": {"lidar": t_sum["extrinsic"], "camera": p_sum["extrinsic"]},
        "segmenter": p_sum["segmenter"],
        "keyframe_selection": p_sum.get("keyframe_selection"),
        "weight": float(cfg.fusion.weight),
        "frames_read": rgbd["rgb"],
        "frames_used": len(records),
        "frames_dropped": {k: int(v) for k, v in frames_dropped.items() if v},
        "scans_read": scans["messages"],
        "scans_analysed": treport["processed"],
        "scans_fused": len(fusion["terrain_stamps"]),
        "scans_dropped": {k: int(v) for k, v in scans_dropped.items() if v},
        "fused_points": stats["fused_points"],
        "unmatched_points": stats["unmatched_points"],
        "voxels": stats["voxels"],
        "map_points": len(tmap),
        "voxels_without_geometry": stats["voxels_without_geometry"],
        "traversable_fraction": float(np.mean(t >= TRAVERSABLE_T)),
        "traversable_threshold": TRAVERSABLE_T,
        "icp": dataclasses.asdict(icp),
        "counters": {k: dataclasses.asdict(v) for k, v in ctx.counters.items()},
        "notes": notes,
    }
    return report, keyframes
