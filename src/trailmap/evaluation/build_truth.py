"""A built map judged against the simulator's ground truth: what build-map reports for a
recording made by ``trailmap simulate`` (a ``<log>.groundtruth/`` folder beside it).

Figures (definitions in :mod:`trailmap.evaluation.trajectory`, evo's):

* APE / RPE (translation m, rotation deg; RPE per 1 m of true path) of the raw odometry
  (base_link in the odometry frame, as the pose source gives it) and of the registered
  trajectory (the keyframe's correction · that pose), at the registered keyframes' terrain
  stamps, against the true base_link trajectory — no alignment: the simulator's odometry
  frame starts at the world's;
* the map's surface error: median and 95th percentile |dz| (m) of the map's points over open
  ground to the true bare ground;
* the map's class accuracy: the share of its points (inside the truth raster) whose label is
  the raster's top class under them, overall and per true class.

Everything is strict JSON: a figure that cannot be computed is None, never NaN.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trailmap.evaluation.ground_truth import find_truth
from trailmap.evaluation.trajectory import evaluate_trajectory, surface_error
from trailmap.types import Trajectory

__all__ = ["BuildTruth", "class_accuracy", "evaluate_build", "find_build_truth"]


def find_build_truth(log: str | Path | Sequence[Path]):
    """The ground truth of a simulator recording (the first log of several), or None when the
    log has none (a real recording)."""
    return find_truth(log)


def _finite(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


@dataclass(frozen=True)
class BuildTruth:
    """The figures of :func:`evaluate_build`: ``report`` (strict JSON, for build.json) and
    ``lines`` (for the summary)."""

    report: dict[str, Any]
    lines: list[str]


def class_accuracy(labels: np.ndarray, points: np.ndarray, raster) -> dict[str, Any]:
    """Map labels (M,) at ``points`` (M, 3, map frame) against the truth raster's top class:
    ``points`` inside the raster, ``accuracy`` (share labelled right, None when no point is
    inside) and ``per_class`` {true class name: share} for the classes under any point."""
    from trailmap.classes import CLASS_NAMES

    i, j, inside = raster.lookup(np.asarray(points, dtype=np.float64).reshape(-1, 3)[:, :2])
    top = raster.top_class[i[inside], j[inside]]
    right = np.asarray(labels).reshape(-1)[inside] == top
    per = {CLASS_NAMES[c]: float(right[top == c].mean()) for c in np.unique(top)
           if c < len(CLASS_NAMES)}
    return {"points": int(inside.sum()),
            "accuracy": float(right.mean()) if len(right) else None, "per_class": per}


def evaluate_build(truth, odometry: Trajectory, stamps_ns: Sequence[int],
                   corrections: np.ndarray, map_points: np.ndarray,
                   map_labels: np.ndarray | None = None,
                   *, rpe_delta_m: float = 1.0) -> BuildTruth:
    """APE/RPE of raw odometry and of the registered trajectory and the map's surface error.

    ``truth``: :class:`~trailmap.sim.truth.GroundTruth`; ``odometry``: the build's pose source
    (base_link in the odometry frame); ``stamps_ns`` (N,): the registered keyframes' terrain
    stamps; ``corrections`` (N, 4, 4): their corrections (map <- odometry-placed);
    ``map_points`` (M, 3): the exported map's points (map frame, m), ``map_labels`` (M,) their
    classes (None: no class accuracy). Stamps outside either
    trajectory's span are left out (counted as ``poses``)."""
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    c = np.asarray(corrections, dtype=np.float64).reshape(-1, 4, 4)
    keep = odometry.covers(stamps) & truth.trajectory.covers(stamps)
    stamps, c = stamps[keep], c[keep]
    report: dict[str, Any] = {"ground_truth": str(truth.path), "poses": int(len(stamps)),
                              "rpe_delta_m": float(rpe_delta_m)}
    lines: list[str] = []
    if len(stamps) >= 2:
        raw = odometry.transforms_at(stamps)
        for name, poses in (("odometry", raw), ("registered", c @ raw)):
            err = evaluate_trajectory(name, stamps, poses, truth.trajectory, rpe_delta_m)
            report[name] = _finite(err.as_dict())
            lines += err.lines()
    else:
        report["odometry"] = report["registered"] = None
        lines.append("trajectory error: fewer than 2 keyframes inside the true trajectory")
    surf = surface_error("built", map_points, truth.raster)
    report["map_surface"] = _finite(surf.as_dict())
    lines += surf.lines()
    if map_labels is not None:
        acc = class_accuracy(map_labels, map_points, truth.raster)
        report["map_classes"] = acc
        if acc["accuracy"] is None:
            lines.append("map classes: no map point inside the true world")
        else:
            worst = sorted(acc["per_class"].items(), key=lambda kv: kv[1])[:3]
            lines.append(
                f"map classes: {100 * acc['accuracy']:.1f} % of {acc['points']} points labelled "
                "as the truth (lowest: "
                + ", ".join(f"{name} {100 * v:.1f} %" for name, v in worst) + ")")
    return BuildTruth(report, lines)
