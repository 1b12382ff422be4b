"""Benchmark trailmap's RRT* against OMPL's RRT* on one synthetic trail field.

Usage: ``.venv/bin/python bench/bench_planner.py [--quick]``; writes bench/results/planner.json
and prints a table.

Field: 200 m x 200 m, points every 0.25 m (jittered) on gently rolling terrain (map frame,
metres), a winding trail (T = 1), grass (T = 0.55, i.e. w = 0.75 with Cs = 0.6, Cg = 0) and 140
impassable disks (T = 0); planned on the 0.5 m voxel copy. Both planners get the same prepared
map, the same edge cost (trailmap.planning.rrt_star.edge_costs, paper form) and the same segment
check (EdgeChecker, as OMPL's MotionValidator), the same step (range) and goal bias. OMPL: 3-D
RealVectorStateSpace over the map's bounding box, its own uniform state sampler (OMPL's
Python bindings expose no state-sampler allocator for RRT*), a state is valid when its nearest
map point is within max_gap / 2 and usable; its neighbour mode (k-nearest or radius) and
rewire factor are tuned on two runs each first (radius mode with rewire >= 1.1 is capped by
the range, 4 m, on this field).

Metrics per planner, over seeds (medians): cost at 1, 2 and 5 s; time to reach a path within
10 % of the best cost known (the best over every run here). Times are search times, after map
preparation (shared, reported once).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from trailmap.planning.params import PlannerParams
from trailmap.planning.rrt_star import EdgeChecker, edge_costs, plan_on_map, prepare_map

START = (10.0, 10.0)
GOAL = (190.0, 190.0)
CHECK_TIMES = (1.0, 2.0, 5.0)
TOLERANCE = 0.10


def make_field(size: float = 200.0, spacing: float = 0.25, seed: int = 7):
    """Points (N, 3) and traversability (N,) of the benchmark field (map frame, metres)."""
    rng = np.random.default_rng(seed)
    xs = np.arange(0.0, size, spacing)
    gx, gy = np.meshgrid(xs, xs)
    xy = np.c_[gx.ravel(), gy.ravel()] + rng.uniform(-0.3, 0.3, (gx.size, 2)) * spacing
    z = 1.5 * np.sin(xy[:, 0] / 23.0) * np.cos(xy[:, 1] / 31.0) + 0.02 * xy[:, 0]
    s = np.linspace(0.0, 1.0, 400)
    trail = np.c_[
        START[0] + (GOAL[0] - START[0]) * s + 25.0 * np.sin(4 * np.pi * s),
        START[1] + (GOAL[1] - START[1]) * s - 25.0 * np.sin(3 * np.pi * s),
    ]
    on_trail = cKDTree(trail).query(xy)[0] < 1.2
    cs = np.where(on_trail, 0.0, 0.6)
    cg = np.zeros(len(xy))
    centres = rng.uniform(5.0, size - 5.0, (140, 2))
    radii = rng.uniform(1.0, 4.0, 140)
    dd, jj = cKDTree(centres).query(xy, k=4)
    blocked = (dd < radii[jj]).any(axis=1)
    blocked &= np.hypot(xy[:, 0] - START[0], xy[:, 1] - START[1]) > 6.0
    blocked &= np.hypot(xy[:, 0] - GOAL[0], xy[:, 1] - GOAL[1]) > 6.0
    cs[blocked] = 1.0
    cg[blocked] = 1.0
    w = 0.75
    t = np.clip(1.0 - (w * cs + (1.0 - w) * cg), 0.0, 1.0)
    return np.c_[xy, z], t


def cost_at(history: list[tuple[float, float]], t: float) -> float:
    """Best cost reached by time ``t`` from (seconds, cost) improvements (inf if none)."""
    best = math.inf
    for s, c in history:
        if s <= t:
            best = min(best, c)
    return best


def time_to(history: list[tuple[float, float]], target: float) -> float:
    """First time the cost is at most ``target`` (inf if never)."""
    for s, c in history:
        if c <= target:
            return s
    return math.inf


def run_trailmap(pmap, checker, params: PlannerParams, seed: int, horizon: float) -> dict:
    p = params.model_copy(update={"seed": seed, "time_budget_s": horizon})
    res = plan_on_map(pmap, START, GOAL, p, checker)
    return {
        "history": [(s, c) for s, _, c in res.cost_history],
        "iterations": res.iterations,
        "vertices": len(res.tree_vertices),
        "final": res.cost if res.reached else math.inf,
        "first_solution_s": res.timing.first_solution_s,
    }


class _OmplProblem:
    """OMPL RRT* set up on a prepared planning map with trailmap's cost and edge check."""

    def __init__(self, pmap, checker: EdgeChecker, params: PlannerParams) -> None:
        from ompl import base as ob

        self.ob = ob
        self.pmap = pmap
        self.checker = checker
        self.params = params
        lo = pmap.points.min(axis=0)
        hi = pmap.points.max(axis=0)
        self.space = ob.RealVectorStateSpace(3)
        bounds = ob.RealVectorBounds(3)
        for i in range(3):
            pad = 1.0 if i == 2 else 0.0
            bounds.setLow(i, float(lo[i] - pad))
            bounds.setHigh(i, float(hi[i] + pad))
        self.space.setBounds(bounds)

    def run(
        self, seed: int, horizon: float, rewire: float, k_nearest: bool = True, chunk: float = 0.1
    ) -> dict:
        """One RRT* run for ``horizon`` seconds, its best cost read every ``chunk`` seconds."""
        ob = self.ob
        from ompl import geometric as og

        pmap, checker, params = self.pmap, self.checker, self.params
        kd, usable, tmap = pmap.kd, pmap.usable, pmap.traversability
        radius = 0.5 * params.max_gap_m
        weight, form = params.traversability_weight, params.cost_form

        def valid_point(p) -> bool:
            d, j = kd.query(p)
            return bool(d <= radius and usable[j])

        si = ob.SpaceInformation(self.space)
        si.setStateValidityChecker(lambda s: valid_point((s[0], s[1], s[2])))

        class Motion(ob.MotionValidator):
            def checkMotion(self, s1, s2, *args):
                b = np.array((s2[0], s2[1], s2[2]))
                if not valid_point(b):
                    return False
                return checker.check(np.array((s1[0], s1[1], s1[2])), b)

        class Objective(ob.OptimizationObjective):
            def stateCost(self, s):
                return ob.Cost(0.0)

            def motionCost(self, s1, s2):
                ab = np.array(((s1[0], s1[1], s1[2]), (s2[0], s2[1], s2[2])))
                _, j = kd.query(ab)
                d = float(np.linalg.norm(ab[1] - ab[0]))
                return ob.Cost(float(edge_costs(d, tmap[j[0]], tmap[j[1]], weight, form)))

        motion = Motion(si)
        si.setMotionValidator(motion)
        si.setup()
        pdef = ob.ProblemDefinition(si)
        start = si.allocState()
        goal = si.allocState()
        s_pt = pmap.points[pmap.kd.query((*START, 0.0))[1]]
        g_pt = pmap.points[pmap.kd.query((*GOAL, 0.0))[1]]
        for i in range(3):
            start[i] = float(s_pt[i])
            goal[i] = float(g_pt[i])
        pdef.setStartAndGoalStates(start, goal, 0.1)
        objective = Objective(si)
        pdef.setOptimizationObjective(objective)
        planner = og.RRTstar(si)
        planner.setRange(params.step_m)
        planner.setGoalBias(params.goal_bias)
        planner.setRewireFactor(rewire)
        planner.setKNearest(k_nearest)
        planner.setProblemDefinition(pdef)
        planner.setup()
        history: list[tuple[float, float]] = []
        t0 = time.perf_counter()
        elapsed = 0.0
        while elapsed < horizon:
            planner.solve(min(chunk, horizon - elapsed))
            elapsed = time.perf_counter() - t0
            c = planner.bestCost().value()
            if math.isfinite(c) and (not history or c < history[-1][1] - 1e-12):
                history.append((elapsed, c))
        iterations = planner.numIterations()
        final = history[-1][1] if history else math.inf
        # keep the bindings' objects alive until the planner is gone
        del planner, pdef, objective, motion, si
        return {
            "history": history,
            "iterations": iterations,
            "final": final,
            "first_solution_s": history[0][0] if history else None,
        }


OMPL_TUNING = ((True, 0.1), (True, 1.1), (False, 0.3), (False, 1.1), (False, 3.0))


def _key(k_nearest: bool, rewire: float) -> str:
    return f"{'k-nearest' if k_nearest else 'radius'}, rewire {rewire}"


def summarise(rs: list[dict], target: float) -> dict:
    """Medians over runs of the time to ``target`` and the cost at the check times."""
    out = {
        "time_to_10pct_s": _median([time_to(r["history"], target) for r in rs]),
        "reached_10pct": sum(math.isfinite(time_to(r["history"], target)) for r in rs),
    }
    for t in CHECK_TIMES:
        out[f"cost_at_{t:g}s"] = _median([cost_at(r["history"], t) for r in rs])
    out["final_cost"] = _median([r["final"] for r in rs])
    out["iterations"] = _median([r["iterations"] for r in rs])
    firsts = [math.inf if r["first_solution_s"] is None else r["first_solution_s"] for r in rs]
    out["first_solution_s"] = _median(firsts)
    return out


def print_table(summary: dict[str, dict]) -> None:
    cols = list(next(iter(summary.values())))
    print("planner   " + "".join(f"{c:>18}" for c in cols))
    for name, row in summary.items():
        cells = []
        for c in cols:
            v = row[c]
            cells.append(f"{v:>18}" if isinstance(v, int) else f"{_fmt(v, 2):>18}")
        print(f"{name:<10}" + "".join(cells))


def compare(summary: dict[str, dict], runs: dict[str, list[dict]], horizon: float) -> dict:
    """trailmap / OMPL ratios; OMPL's time to 10 % is bounded by the horizon if it never got
    there (the ratio is then an upper bound)."""
    a, b = summary["trailmap"], summary["ompl"]
    t_b = b["time_to_10pct_s"]
    out: dict = {
        "time_to_10pct": a["time_to_10pct_s"] / (t_b if math.isfinite(t_b) else horizon),
        "time_to_10pct_is_bound": not math.isfinite(t_b),
    }
    for t in CHECK_TIMES:
        k = f"cost_at_{t:g}s"
        out[k] = a[k] / b[k] if math.isfinite(b[k]) else 0.0
    pairs = zip(runs["trailmap"], runs["ompl"], strict=True)
    out["not_worse_at_5s"] = sum(
        cost_at(x["history"], 5.0) <= cost_at(y["history"], 5.0) for x, y in pairs
    )
    return out


def _finite(v):
    """JSON-safe copy: inf / nan -> None."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    return v


def _median(values) -> float:
    return float(statistics.median(values))


def _fmt(v: float, nd: int = 1) -> str:
    return "inf" if not math.isfinite(v) else f"{v:.{nd}f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--quick", action="store_true", help="3 seeds, 5 s, OMPL untuned (radius, rewire 3.0)"
    )
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--horizon", type=float, default=None, help="seconds per run")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results/planner.json")
    args = ap.parse_args(argv)
    seeds = args.seeds or (3 if args.quick else 10)
    horizon = args.horizon or (5.0 if args.quick else 10.0)

    try:
        from ompl import util as ou

        ou.setLogLevel(ou.LOG_WARN)
        ou.RNG.setSeed(12345)  # must precede any OMPL sampling in the process
        have_ompl = True
    except ImportError as exc:  # pragma: no cover - reported, not hidden
        print(f"OMPL not importable ({exc}); benchmarking trailmap alone")
        have_ompl = False

    t = time.perf_counter()
    points, trav = make_field()
    t_field = time.perf_counter() - t
    params = PlannerParams(
        step_m=4.0,
        voxel_size_m=0.5,
        max_gap_m=1.2,
        max_iterations=None,
        convergence_window=None,
        stall_iterations=None,
        time_budget_s=horizon,
    )
    t = time.perf_counter()
    pmap = prepare_map(points, trav, params)
    checker = EdgeChecker(pmap, params)
    t_prep = time.perf_counter() - t
    print(
        f"field: {len(points)} points -> {len(pmap)} voxels (0.5 m), made in {t_field:.1f} s, "
        f"prepared (voxels, k-d trees, edge raster) in {t_prep:.1f} s; "
        f"{seeds} seeds x {horizon:.0f} s"
    )

    runs: dict[str, list[dict]] = {"trailmap": []}
    for seed in range(seeds):
        runs["trailmap"].append(run_trailmap(pmap, checker, params, seed, horizon))
        r = runs["trailmap"][-1]
        print(f"  trailmap seed {seed}: {r['iterations']} it, cost {_fmt(r['final'])}")

    tuning: dict[str, float] = {}
    ompl_setting = "not run"
    if have_ompl:
        problem = _OmplProblem(pmap, checker, params)
        setting = (False, 3.0)  # what the full run's tuning picked on this field
        if not args.quick:
            for k_nearest, rf in OMPL_TUNING:
                finals = [problem.run(100 + i, horizon, rf, k_nearest)["final"] for i in range(2)]
                key = f"{'k-nearest' if k_nearest else 'radius'}, rewire {rf}"
                tuning[key] = _median(finals)
                print(f"  OMPL tuning {key}: median cost {_fmt(tuning[key])}")
            setting = min(OMPL_TUNING, key=lambda kr: tuning[_key(*kr)])
        ompl_setting = _key(*setting)
        runs["ompl"] = []
        for seed in range(seeds):
            runs["ompl"].append(problem.run(seed, horizon, setting[1], setting[0]))
            r = runs["ompl"][-1]
            print(f"  OMPL seed {seed}: {r['iterations']} it, cost {_fmt(r['final'])}")

    best = min(r["final"] for rs in runs.values() for r in rs)
    target = (1.0 + TOLERANCE) * best
    summary = {name: summarise(rs, target) for name, rs in runs.items()}
    print(f"\nbest known cost {best:.1f}; 10 % target {target:.1f}; medians over {seeds} seeds")
    print_table(summary)
    ratios = compare(summary, runs, horizon) if "ompl" in summary else {}
    if ratios:
        bound = "<" if ratios["time_to_10pct_is_bound"] else ""
        print(
            f"\nratios trailmap / OMPL: time to 10 % {bound}{ratios['time_to_10pct']:.3f} "
            "(target < 0.5"
            + ("; OMPL never got there, its horizon used as its time" if bound else "")
            + "), "
            + ", ".join(f"cost at {t:g} s {ratios[f'cost_at_{t:g}s']:.3f}" for t in CHECK_TIMES)
            + f"; runs where trailmap is not worse at 5 s: {ratios['not_worse_at_5s']}/{seeds}"
            + f" (OMPL: {ompl_setting})"
        )

    args.out.parent.mkdir(parents=True, exist_ok=True)
    out = {
        "field": {"points": len(points), "voxels": len(pmap), "prepare_s": t_prep},
        "params": params.model_dump(),
        "seeds": seeds,
        "horizon_s": horizon,
        "best_known_cost": best,
        "ompl": {"available": have_ompl, "setting": ompl_setting, "tuning": tuning},
        "summary": summary,
        "ratios": ratios,
        "runs": runs,
        "machine": {"python": sys.version.split()[0], "platform": platform.platform()},
    }
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(_finite(out), indent=1))
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
