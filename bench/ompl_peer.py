"""OMPL as a peer of trailmap's planner on a prepared map (map frame, metres).

The problem is trailmap's: states are horizontal positions (x, y) in the map's bounding box,
*lifted* to a planning point for their height and traversability; a state is valid when that
point is usable and within ``max_gap_m / 2``; a motion is valid when it is at most ``step_m``
long and passes trailmap's segment check (:class:`~trailmap.planning.edges.EdgeChecker`);
its cost is trailmap's edge cost (paper form) on the lifted end points.

Made as lean as the Python bindings allow (they call back once per state and per motion, no
batches): everything is precomputed on the edge-check raster of the prepared map (one cell
per ``raster.h`` metres): per cell the planning point nearest to its centre (the lift), whether
a state there is valid, and the raster's "certainly clear" and "certainly covered" answers as
flat Python lists. A motion is then a scalar loop over the same samples as the EdgeChecker's;
only a motion that the raster cannot settle goes to the exact EdgeChecker (the same answer as
trailmap gets). The grids' build time is part of OMPL's preparation.
"""

from __future__ import annotations

import math
import time

import numpy as np

from trailmap.planning.edges import EdgeChecker

RANGE_SLACK = 0.97
"""OMPL's range is a horizontal (state-space) distance and trailmap's step boundary a 3-D one:
the range is this share of the step, so that an extension on the fields' slopes stays within
the step (the motion validator rejects longer motions)."""

PLANNERS = ("RRTstar", "InformedRRTstar", "SORRTstar", "BITstar")
"""The asymptotically optimal planners the bindings offer for this problem (AIT* and ABIT*
are not in the ompl 2.0 Python bindings)."""


class LeanGrid:
    """The precomputed lookups of one prepared map (see the module)."""

    def __init__(self, pmap, params) -> None:
        t0 = time.perf_counter()
        r = pmap.raster
        self.pmap, self.params = pmap, params
        self.h, self.inv_h = r.h, 1.0 / r.h
        self.ox, self.oy = float(r.origin[0]), float(r.origin[1])
        self.ny, self.nx = r.shape
        iy, ix = np.divmod(np.arange(self.ny * self.nx), self.nx)
        centres = np.c_[self.ox + (ix + 0.5) * r.h, self.oy + (iy + 0.5) * r.h]
        d, j = pmap.kd_xy.query(centres)
        gap_r = 0.5 * pmap.max_gap_m
        self.valid = ((d <= gap_r) & pmap.usable[j]).tolist()
        self.z = pmap.points[j, 2].tolist()
        self.t = pmap.traversability[j].tolist()
        self.checker = EdgeChecker(pmap)
        need = self.checker.need_clear
        clear = np.ones(len(j), bool) if r.clear_lb is None else r.clear_lb >= need
        self.clear = clear.tolist()
        self.cov_lo = r.cov_lo.tolist()
        self.cov_hi = r.cov_hi.tolist()
        self.sample_step = self.checker.step
        lo = pmap.points[:, :2].min(axis=0)
        hi = pmap.points[:, :2].max(axis=0)
        self.bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        self.build_s = time.perf_counter() - t0

    def cell(self, x: float, y: float) -> int:
        ix = min(max(int((x - self.ox) * self.inv_h), 0), self.nx - 1)
        iy = min(max(int((y - self.oy) * self.inv_h), 0), self.ny - 1)
        return iy * self.nx + ix

    def motion_ok(self, x0, y0, x1, y1) -> bool:
        c0, c1 = self.cell(x0, y0), self.cell(x1, y1)
        if not self.valid[c1]:
            return False
        z0, z1 = self.z[c0], self.z[c1]
        dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        if length > self.params.step_m + 1e-9:
            return False
        ns = max(1, math.ceil(length / self.sample_step))
        clear, lo, hi = self.clear, self.cov_lo, self.cov_hi
        for i in range(ns + 1):
            f = i / ns
            c = self.cell(x0 + f * dx, y0 + f * dy)
            z = z0 + f * dz
            if not (clear[c] and lo[c] <= z <= hi[c]):  # the raster cannot settle it
                a = np.array((x0, y0, z0))
                b = np.array([[x1, y1, z1]])
                return bool(self.checker.check_from(a, b)[0])
        return True

    def motion_cost(self, x0, y0, x1, y1) -> float:
        c0, c1 = self.cell(x0, y0), self.cell(x1, y1)
        dx, dy, dz = x1 - x0, y1 - y0, self.z[c1] - self.z[c0]
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        ta, tb = self.t[c0], self.t[c1]
        p = self.params
        if p.cost_form == "paper":
            if ta >= 1.0 and tb >= 1.0:
                return d
            return d + p.traversability_weight / max(0.5 * (ta + tb), 1e-9)
        return d * (1.0 + p.traversability_weight * (1.0 / max(0.5 * (ta + tb), 1e-9) - 1.0))


def run_ompl(grid: LeanGrid, start, goal, planner: str, seed_offset: float, horizon: float,
             range_m: float | None, rewire: float, k_nearest: bool) -> dict:
    """One run of an OMPL planner for ``horizon`` seconds; its best cost read every 0.1 s.

    Times in the returned history count from the start of this call plus ``seed_offset``
    (the preparation time, added by the caller). ``range_m`` is the RRT family's range
    (times :data:`RANGE_SLACK`).
    """
    from ompl import base as ob
    from ompl import geometric as og

    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    x0, y0, x1, y1 = grid.bounds
    bounds.setLow(0, x0)
    bounds.setHigh(0, x1)
    bounds.setLow(1, y0)
    bounds.setHigh(1, y1)
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    valid, cell = grid.valid, grid.cell
    si.setStateValidityChecker(lambda s: valid[cell(s[0], s[1])])

    class Motion(ob.MotionValidator):
        def checkMotion(self, s1, s2, *args):
            return grid.motion_ok(s1[0], s1[1], s2[0], s2[1])

    class Objective(ob.PathLengthOptimizationObjective):  # its heuristics stay admissible
        def motionCost(self, s1, s2):
            return ob.Cost(grid.motion_cost(s1[0], s1[1], s2[0], s2[1]))

    motion = Motion(si)
    si.setMotionValidator(motion)
    si.setup()
    pdef = ob.ProblemDefinition(si)
    a, b = si.allocState(), si.allocState()
    for i in range(2):
        a[i], b[i] = float(start[i]), float(goal[i])
    pdef.setStartAndGoalStates(a, b, 0.05)
    objective = Objective(si)
    pdef.setOptimizationObjective(objective)
    pl = getattr(og, planner)(si)
    if hasattr(pl, "setRange") and range_m:
        pl.setRange(RANGE_SLACK * range_m)
    if hasattr(pl, "setGoalBias"):
        pl.setGoalBias(grid.params.goal_bias)
    pl.setRewireFactor(rewire)
    if hasattr(pl, "setKNearest"):
        pl.setKNearest(k_nearest)
    elif hasattr(pl, "setUseKNearest"):
        pl.setUseKNearest(k_nearest)
    pl.setProblemDefinition(pdef)
    pl.setup()
    history: list[tuple[float, float]] = []
    t0, c0 = time.perf_counter(), time.process_time()
    elapsed = 0.0
    while elapsed < horizon:
        pl.solve(min(0.1, horizon - elapsed))
        elapsed = time.perf_counter() - t0
        c = pl.bestCost().value()
        if math.isfinite(c) and (not history or c < history[-1][1] - 1e-12):
            history.append((seed_offset + elapsed, c))
    cpu = time.process_time() - c0
    iterations = pl.numIterations() if hasattr(pl, "numIterations") else -1
    final = history[-1][1] if history else math.inf
    del pl, pdef, objective, motion, si  # keep the bindings alive until here
    return {"history": history, "iterations": iterations, "final": final,
            "cpu_share": cpu / max(elapsed, 1e-9)}
