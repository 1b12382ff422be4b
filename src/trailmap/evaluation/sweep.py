"""The semantic-vs-geometric weight study (the paper's Table I): metrics of one driven plan and
their mean ± std per route and weight.

A run plans at weight w with its own seed, drives the plan with the follower model and is
measured on what the robot drove (``follower.positions``, map frame = the simulator's world
frame, metres):

- ``time_s``: time to traverse (the follower's total time), ``distance_m``: distance driven;
- ``on_trail_pct``: share of the driven distance on trail or rough trail; judged on the
  simulator's ground-truth raster when there is one (``truth="ground truth"``), else on the
  map's labels (``truth="map labels"``, the map's belief);
- ``clearance_m``: smallest distance from the driven path to an obstacle cell (rock, tree
  trunk, structure standing over 0.2 m; ground truth) or to a T = 0 map point (map labels);
  ``collision``: the clearance is below the robot's half width;
- ``plan_time_s``, ``cost``, ``reached`` from the planner; a planner failure is a failed run
  with its ``error`` and no figures.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from trailmap.classes import TrailClass
from trailmap.geometry import resample_path
from trailmap.sim.truth import OBSTACLE_CLASSES, TruthRaster

__all__ = [
    "METRICS",
    "PAPER_TABLE_I",
    "SweepRun",
    "SweepSummary",
    "drive_metrics",
    "markdown_table",
    "summarise",
]

ON_TRAIL = (int(TrailClass.TRAIL), int(TrailClass.ROUGH_TRAIL))
METRICS = ("time_s", "distance_m", "on_trail_pct")
# The paper's Table I means (time s, distance m, on trail %), simulation, 5 runs per w;
# its routes P1 and P2 are this project's path1 and path2 (../shared/DESIGN.md §1)
PAPER_TABLE_I: dict[str, dict[float, tuple[float, float, float]]] = {
    "path1": {0.0: (118.98, 157.33, 24.93), 0.25: (119.14, 159.94, 32.16),
              0.5: (114.14, 140.8, 45.69), 0.75: (128.23, 146.35, 52.57),
              1.0: (123.25, 151.28, 67.47)},
    "path2": {0.0: (142.7, 186.27, 18.77), 0.25: (139.02, 178.87, 19.61),
              0.5: (108.47, 146.2, 31.83), 0.75: (119.89, 144.46, 46.57),
              1.0: (193.64, 225.1, 64.65)},
}
_DS_M = 0.1  # resampling step of the driven path (m)
_MIN_OBSTACLE_M = 0.2  # an obstacle cell stands at least this high above the ground


@dataclass(frozen=True)
class SweepRun:
    """One run of the study (see the module docstring for the figures)."""

    route: str
    weight: float
    run: int
    seed: int
    reached: bool = False
    time_s: float | None = None
    distance_m: float | None = None
    on_trail_pct: float | None = None
    plan_time_s: float | None = None
    cost: float | None = None
    clearance_m: float | None = None
    collision: bool | None = None
    straight_line_m: float | None = None
    truth: str = ""
    error: str = ""
    path_xy: list[list[float]] = field(default_factory=list, repr=False)

    @property
    def ok(self) -> bool:
        return not self.error

    def row(self) -> dict:
        """The run as a flat CSV / JSON row (without the driven path)."""
        d = asdict(self)
        d.pop("path_xy")
        return d


def _obstacle_distance(raster: TruthRaster) -> np.ndarray:
    """Distance (m) of every raster cell to the nearest obstacle cell."""
    import cv2

    obstacle = np.isin(raster.top_class, OBSTACLE_CLASSES) & (
        raster.height - raster.ground_height > _MIN_OBSTACLE_M
    )
    free = np.where(obstacle, 0, 255).astype(np.uint8)
    return cv2.distanceTransform(free, cv2.DIST_L2, 5).astype(np.float64) * raster.resolution


class DriveJudge:
    """Measures driven paths against the ground truth raster, or else against the map."""

    def __init__(self, map_points: np.ndarray, map_labels: np.ndarray,
                 map_traversability: np.ndarray, truth: TruthRaster | None,
                 half_width_m: float) -> None:
        self.truth = truth
        self.half_width = float(half_width_m)
        if truth is not None:
            self.kind = "ground truth"
            self.dist = _obstacle_distance(truth)
        else:
            self.kind = "map labels"
            self.tree = cKDTree(np.asarray(map_points, np.float64)[:, :2])
            self.on_trail = np.isin(map_labels, ON_TRAIL)
            blocked = np.asarray(map_points)[np.asarray(map_traversability) <= 0.0]
            self.blocked = cKDTree(blocked[:, :2]) if len(blocked) else None

    def judge(self, positions: np.ndarray) -> tuple[float, float, float]:
        """(distance m, on-trail %, clearance m) of a driven path (M, 3)."""
        arc, pts = resample_path(np.asarray(positions, np.float64), _DS_M)
        seg = np.diff(arc)
        mids = 0.5 * (pts[1:, :2] + pts[:-1, :2]) if len(pts) > 1 else pts[:, :2]
        total = float(seg.sum()) if len(seg) else 0.0
        if self.truth is not None:
            i, j, inside = self.truth.lookup(mids)
            trail = inside & np.isin(self.truth.ground_class[i, j], ON_TRAIL)
            ii, jj, inn = self.truth.lookup(pts[:, :2])
            clear = np.where(inn, self.dist[ii, jj], np.inf)
            clearance = float(clear.min()) if len(clear) else math.inf
        else:
            _, idx = self.tree.query(mids)
            trail = self.on_trail[idx]
            clearance = math.inf
            if self.blocked is not None:
                clearance = float(self.blocked.query(pts[:, :2])[0].min())
        share = 100.0 * float(seg[trail].sum()) / total if total > 0 and len(seg) else 0.0
        return total, share, clearance


def drive_metrics(judge: DriveJudge, positions: np.ndarray) -> dict:
    """distance_m, on_trail_pct, clearance_m and collision of one driven path."""
    distance, share, clearance = judge.judge(positions)
    return {
        "distance_m": distance,
        "on_trail_pct": share,
        "clearance_m": None if math.isinf(clearance) else clearance,
        "collision": bool(clearance < judge.half_width),
        "truth": judge.kind,
    }


@dataclass(frozen=True)
class SweepSummary:
    """Mean ± std (sample std, n − 1) of each metric over the successful runs of one route and
    weight, with the run and failure counts."""

    route: str
    weight: float
    runs: int
    failed: int
    reached: int
    collisions: int
    mean: dict[str, float | None]
    std: dict[str, float | None]


def summarise(runs: Iterable[SweepRun]) -> list[SweepSummary]:
    """One :class:`SweepSummary` per (route, weight), in route then weight order."""
    groups: dict[tuple[str, float], list[SweepRun]] = {}
    for r in runs:
        groups.setdefault((r.route, r.weight), []).append(r)
    out = []
    for (route, w), rs in sorted(groups.items()):
        ok = [r for r in rs if r.ok]
        mean: dict[str, float | None] = {}
        std: dict[str, float | None] = {}
        for m in (*METRICS, "plan_time_s", "cost", "clearance_m"):
            vals = np.array([getattr(r, m) for r in ok if getattr(r, m) is not None], float)
            mean[m] = float(vals.mean()) if len(vals) else None
            std[m] = float(vals.std(ddof=1)) if len(vals) > 1 else (0.0 if len(vals) else None)
        out.append(SweepSummary(route, w, len(rs), len(rs) - len(ok),
                                sum(r.reached for r in ok), sum(bool(r.collision) for r in ok),
                                mean, std))
    return out


def _pm(s: SweepSummary, metric: str) -> str:
    m, sd = s.mean[metric], s.std[metric]
    return "–" if m is None else f"{m:.2f} ± {sd:.2f}"


def markdown_table(summaries: Sequence[SweepSummary]) -> str:
    """The summaries in the layout of the paper's Table I: one row per w, per route the time
    (s), distance (m) and on-trail share (%) as mean ± std, plus failures."""
    routes = sorted({s.route for s in summaries})
    weights = sorted({s.weight for s in summaries})
    by = {(s.route, s.weight): s for s in summaries}
    head = ["w"]
    for r in routes:
        head += [f"{r} time s", f"{r} dist m", f"{r} on trail %", f"{r} failed"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for w in weights:
        cells = [f"{w:g}"]
        for r in routes:
            s = by.get((r, w))
            if s is None:
                cells += ["–"] * 4
                continue
            cells += [_pm(s, "time_s"), _pm(s, "distance_m"), _pm(s, "on_trail_pct"),
                      f"{s.failed}/{s.runs}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
