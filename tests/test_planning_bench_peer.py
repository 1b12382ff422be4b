"""The OMPL peer of the planner bench answers as trailmap's edge check does (no OMPL needed)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from ompl_peer import LeanGrid
from planner_fields import Field, make_field
from trailmap.planning import EdgeChecker, PlannerParams, prepare_map
from trailmap.planning.edges import edge_costs


def test_lean_motion_check_and_cost_are_trailmaps_on_the_lifted_states():
    f = Field("peer", 30.0, 0.5, "winding", 2.0, 14, 3, 3.0, 1.5)
    pts, t = make_field(f)
    p = PlannerParams(step_m=f.step_m, traversability_weight=f.weight)
    pmap = prepare_map(pts, t, p)
    grid = LeanGrid(pmap, p)
    checker = EdgeChecker(pmap)
    rng = np.random.default_rng(5)
    x0, y0, x1, y1 = grid.bounds
    a = rng.uniform((x0, y0), (x1, y1), (600, 2))
    ang = rng.uniform(0, 2 * math.pi, 600)
    r = rng.uniform(0.2, 1.1 * f.step_m, 600)
    b = np.clip(a + r[:, None] * np.c_[np.cos(ang), np.sin(ang)], (x0, y0), (x1, y1))
    got, want = [], []
    for (ax, ay), (bx, by) in zip(a, b, strict=True):
        ca, cb = grid.cell(ax, ay), grid.cell(bx, by)
        pa = np.array([ax, ay, grid.z[ca]])
        pb = np.array([bx, by, grid.z[cb]])
        ok = grid.valid[cb] and np.linalg.norm(pb - pa) <= f.step_m + 1e-9
        want.append(bool(ok and checker.check_from(pa, pb[None])[0]))
        got.append(grid.motion_ok(ax, ay, bx, by))
        d = np.linalg.norm(pb - pa)
        expect = float(edge_costs(d, grid.t[ca], grid.t[cb], f.weight))
        assert math.isclose(grid.motion_cost(ax, ay, bx, by), expect, rel_tol=1e-12)
    assert got == want
    assert 0.2 < np.mean(want) < 0.9  # both answers occur
    # the lift is the planning point nearest to the cell's centre
    c = grid.cell(*a[0])
    iy, ix = divmod(c, grid.nx)
    centre = (grid.ox + (ix + 0.5) * grid.h, grid.oy + (iy + 0.5) * grid.h)
    j = int(pmap.kd_xy.query(centre)[1])
    assert grid.z[c] == pmap.points[j, 2] and grid.t[c] == pmap.traversability[j]
