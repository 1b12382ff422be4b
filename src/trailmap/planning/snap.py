"""Start and goal snapping to usable map points, and the start's edge probe (map frame, m)."""

from __future__ import annotations

import math

import numpy as np

from trailmap.planning.edges import EdgeChecker
from trailmap.planning.params import PlannerParams
from trailmap.planning.prepared import PreparedMap, derived_max_gap
from trailmap.planning.results import (
    GoalInObstacleError,
    GoalOffMapError,
    NoValidEdgeError,
    PlanningError,
    StartInObstacleError,
    StartOffMapError,
)

_START_PROBE = 256  # edges out of the start tried before the search (clear error if none)


def _where(q: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:.2f}" for v in q) + ")"


def snap_to_map(pmap: PreparedMap, query, tol: float, what: str) -> tuple[int, float]:
    q = np.asarray(query, dtype=np.float64).ravel()
    if q.shape not in ((2,), (3,)) or not np.isfinite(q).all():
        raise PlanningError(f"{what} must be finite (x, y) or (x, y, z) in the map frame")
    pts = pmap.points[:, : len(q)]
    tree = pmap.kd if len(q) == 3 else pmap.kd_xy
    near = np.asarray(tree.query_ball_point(q, tol), dtype=np.intp)
    where = _where(q)
    if len(near) == 0:
        err = GoalOffMapError if what == "goal" else StartOffMapError
        d, _ = tree.query(q)
        below = pmap.kd_xy.query_ball_point(q[:2], tol) if len(q) == 3 else []
        if len(below):  # mapped there, only at another height: say which z to give
            z = float(np.median(pmap.points[below, 2]))
            raise err(
                f"{what} {where} is off the map: no map point within {tol} m, but the map "
                f"surface at this (x, y) lies at z = {z:.2f} m ({z - q[2]:+.2f} m); give "
                f"that z"
            )
        raise err(
            f"{what} {where} is off the map: the nearest map point is {d:.2f} m away "
            f"(snap tolerance {tol} m); pick a {what} on the mapped area"
        )
    err = GoalInObstacleError if what == "goal" else StartInObstacleError
    d_near = np.linalg.norm(pts[near] - q, axis=1)
    free = pmap.traversability[near] > pmap.settings["obstacle_threshold"]
    d_free = d_near[free].min() if free.any() else math.inf
    d_obst = d_near[~free].min() if (~free).any() else math.inf
    if pmap.obstacle_kd is not None:  # the full-resolution obstacle points
        r = d_free if math.isfinite(d_free) else tol
        cand = np.asarray(pmap.obstacle_kd.query_ball_point(q[:2], r), dtype=np.intp)
        if len(cand):
            d2 = np.sum((pmap.obstacle_xy[cand] - q[:2]) ** 2, axis=1)
            if len(q) == 3:
                d2 = d2 + (pmap.obstacle_z[cand] - q[2]) ** 2
            d_obst = min(d_obst, float(np.sqrt(d2.min())))
    if d_obst < d_free:
        raise err(
            f"{what} {where} is inside an obstacle (T = 0): the nearest map point, "
            f"{d_obst:.2f} m away, is not traversable; move the {what} off the obstacle"
        )
    ok = near[pmap.usable[near]]
    if len(ok) == 0:
        raise err(
            f"{what} {where} is too close to an obstacle: no traversable map point with "
            f"{pmap.clearance_m:.2f} m clearance within {tol} m; move the {what} or raise "
            "snap_tolerance_m"
        )
    d = np.linalg.norm(pts[ok] - q, axis=1)
    j = int(np.argmin(d))
    return int(ok[j]), float(d[j])


def probe_start(pmap: PreparedMap, validator, s_idx: int, params: PlannerParams) -> None:
    """Raise :class:`NoValidEdgeError` (saying why) if no edge out of the start is valid."""
    a = pmap.points[s_idx]
    nb = np.asarray(pmap.kd.query_ball_point(a, params.step_m), dtype=np.intp)
    nb = nb[pmap.usable[nb] & (nb != s_idx)]
    head = "no edge out of the start is valid"
    if len(nb) == 0:
        raise NoValidEdgeError(
            f"{head}: no usable map point within step_m {params.step_m:g} m of the start "
            f"{_where(a)}; raise step_m or move the start"
        )
    if len(nb) > _START_PROBE:
        nb = nb[np.linspace(0, len(nb) - 1, _START_PROBE).astype(np.intp)]
    b = pmap.points[nb]
    if not isinstance(validator, EdgeChecker):
        if np.asarray(validator.check_from(a, b), dtype=bool).any():
            return
        raise NoValidEdgeError(f"{head} under the given edge validator (start {_where(a)})")
    ok = validator.check_from(a, b, on_map=True)
    s = pmap.spacing_m
    g = pmap.max_gap_m
    gap_ok = validator.check_from(a, b, on_map=True, obstacles=False)
    if g < 1.5 * s and gap_ok.mean() < 0.5:
        # a gap threshold below the map's own spacing: say so even if some edges pass
        rel = "below" if g < s else "too close to"
        lead = (
            head
            if not ok.any()
            else (
                f"max_gap_m rejects {len(ok) - int(gap_ok.sum())} of the {len(ok)} edges out of "
                "the start"
            )
        )
        raise NoValidEdgeError(
            f"{lead}: max_gap_m {g:g} is {rel} the map's point spacing {s:.2f} m (edges "
            f"need about 1.5 x the spacing); leave max_gap_m unset to derive it "
            f"({derived_max_gap(s, pmap.settings['voxel_size_m']):.2f} m) or raise it"
        )
    if ok.any():
        return
    if not gap_ok.any():
        raise NoValidEdgeError(
            f"{head}: every edge crosses an unmapped gap wider than max_gap_m {g:g} m; "
            "move the start or raise max_gap_m"
        )
    raise NoValidEdgeError(
        f"{head}: every edge within step_m {params.step_m:g} m passes within clearance "
        f"{pmap.clearance_m:.2f} m of an obstacle point; move the start or raise step_m"
    )

