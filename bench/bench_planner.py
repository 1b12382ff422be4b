"""Benchmark trailmap's RRT* against OMPL's RRT* on a suite of generated trail fields.

Usage::

    .venv/bin/python bench/bench_planner.py --calibrate   # best-known costs, OMPL tuning
    .venv/bin/python bench/bench_planner.py [--quick] [--fields a,b] [--seeds N]

Writes bench/results/planner.json (with a ``figures`` list) and bench/results/planner.md (the
table for the README); ``--calibrate`` writes bench/data/planner_best_costs.json.

Fields (bench/planner_fields.py): jittered point grids of spacing 0.1, 0.25, 0.5 and 1 m, 20 m
to 300 m across, with winding, zigzag, switchback and straight trails (T = 1), grass
(T = 0.55), rough patches (T = 0.3) and 12 to 160 impassable disks (T = 0), start and goal at
5 % and 95 % of the diagonal. Planner settings per field: step (OMPL's range), W, goal bias
0.05; everything else is trailmap's defaults (voxel 0.25 m, derived gap and clearance).

Both planners get the same prepared map, edge cost (trailmap.planning.rrt_star.edge_costs,
paper form) and segment check (EdgeChecker, as OMPL's MotionValidator). OMPL plans in 2-D
(x, y) over the map's bounding box with its own uniform sampler (its Python bindings expose no
state-sampler allocator); a state's z and T are those of the nearest map point, and a state is
valid when that point is within max_gap / 2 and usable. Its neighbour mode (k-nearest or
radius) and rewire factor are tuned per field in ``--calibrate`` (one run per setting, the
setting with the lowest final cost kept).

Best-known cost per field (``--calibrate``): the least of an exact Dijkstra search on the graph
of usable planning points joined by every valid edge up to the step (the limit of trailmap's
search; on fields with more than 60 000 usable points a spread subset of them, which still
gives a feasible path), long trailmap runs, and the OMPL tuning runs. A bench run that finds a
cheaper path uses it (and says so).

Printed per field (medians over seeds): time to within 10 % of the best-known cost, success
(within 10 %) within 1, 2 and 5 s, cost at 5 s, for both planners; then whether trailmap's median
time-to-10 % is below 0.5 x OMPL's and its median cost at 5 s at most OMPL's. Times are search
times on the shared prepared map (its preparation time is reported per field, once).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

sys.path.insert(0, str(Path(__file__).resolve().parent))

from planner_fields import FIELDS, Field, make_field
from trailmap.planning.params import PlannerParams
from trailmap.planning.rrt_star import (
    EdgeChecker,
    edge_costs,
    plan_on_map,
    plan_path,
    prepare_map,
)

BENCH = Path(__file__).resolve().parent
BEST_FILE = BENCH / "data" / "planner_best_costs.json"
CHECK_TIMES = (1.0, 2.0, 5.0)
TOLERANCE = 0.10
OMPL_TUNING = ((True, 0.1), (True, 1.1), (False, 0.3), (False, 1.1))
DIJKSTRA_MAX_POINTS = 60_000


def field_params(f: Field, horizon: float | None) -> PlannerParams:
    return PlannerParams(
        step_m=f.step_m,
        traversability_weight=f.weight,
        max_iterations=None,
        convergence_window=None,
        stall_iterations=None,
        time_budget_s=horizon or 1.0,
    )


# --------------------------------------------------------------------------------------------
# metrics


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


def summarise(rs: list[dict], target: float) -> dict:
    """Medians over runs of the time to ``target``, success counts and cost at 5 s."""
    times = [time_to(r["history"], target) for r in rs]
    out = {"time_to_10pct_s": _median(times)}
    for t in CHECK_TIMES:
        out[f"success_{t:g}s"] = sum(x <= t for x in times)
    out["cost_at_5s"] = _median([cost_at(r["history"], 5.0) for r in rs])
    out["final_cost"] = _median([r["final"] for r in rs])
    out["iterations"] = _median([r["iterations"] for r in rs])
    return out


def _median(values) -> float:
    return float(statistics.median(values)) if values else math.inf


def _fmt(v: float, nd: int = 1) -> str:
    return "inf" if not math.isfinite(v) else f"{v:.{nd}f}"


def _finite(v):
    """JSON-safe copy: inf / nan -> None."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    return v


# --------------------------------------------------------------------------------------------
# planners


def run_trailmap(pmap, f: Field, params: PlannerParams, seed: int, horizon: float) -> dict:
    p = params.model_copy(update={"seed": seed, "time_budget_s": horizon})
    res = plan_on_map(pmap, f.start, f.goal, p)
    return {
        "history": [(s, c) for s, _, c in res.cost_history],
        "iterations": res.iterations,
        "final": res.cost if res.reached else math.inf,
    }


class OmplProblem:
    """OMPL RRT* in (x, y) on a prepared planning map with trailmap's cost and edge check."""

    def __init__(self, pmap, f: Field, params: PlannerParams) -> None:
        from ompl import base as ob

        self.ob = ob
        self.pmap = pmap
        self.f = f
        self.params = params
        self.checker = EdgeChecker(pmap)
        lo = pmap.points.min(axis=0)
        hi = pmap.points.max(axis=0)
        self.space = ob.RealVectorStateSpace(2)
        bounds = ob.RealVectorBounds(2)
        for i in range(2):
            bounds.setLow(i, float(lo[i]))
            bounds.setHigh(i, float(hi[i]))
        self.space.setBounds(bounds)

    def run(self, seed: int, horizon: float, rewire: float, k_nearest: bool) -> dict:
        """One RRT* run for ``horizon`` seconds, its best cost read every 0.1 s."""
        ob = self.ob
        from ompl import geometric as og

        pmap, checker, params = self.pmap, self.checker, self.params
        kd_xy, usable, tmap, pts = pmap.kd_xy, pmap.usable, pmap.traversability, pmap.points
        radius = 0.5 * pmap.max_gap_m
        weight, form = params.traversability_weight, params.cost_form

        def lift(s):  # (x, y) state -> map point index, 3-D point
            d, j = kd_xy.query((s[0], s[1]))
            return d, j, np.array((s[0], s[1], pts[j, 2]))

        def valid(s) -> bool:
            d, j, _ = lift(s)
            return bool(d <= radius and usable[j])

        si = ob.SpaceInformation(self.space)
        si.setStateValidityChecker(valid)

        class Motion(ob.MotionValidator):
            def checkMotion(self, s1, s2, *args):
                if not valid(s2):
                    return False
                return checker.check(lift(s1)[2], lift(s2)[2])

        class Objective(ob.OptimizationObjective):
            def stateCost(self, s):
                return ob.Cost(0.0)

            def motionCost(self, s1, s2):
                _, ja, a = lift(s1)
                _, jb, b = lift(s2)
                d = float(np.linalg.norm(b - a))
                return ob.Cost(float(edge_costs(d, tmap[ja], tmap[jb], weight, form)))

        motion = Motion(si)
        si.setMotionValidator(motion)
        si.setup()
        pdef = ob.ProblemDefinition(si)
        start = si.allocState()
        goal = si.allocState()
        s_pt = pts[pmap.kd_xy.query(self.f.start)[1]]
        g_pt = pts[pmap.kd_xy.query(self.f.goal)[1]]
        for i in range(2):
            start[i] = float(s_pt[i])
            goal[i] = float(g_pt[i])
        pdef.setStartAndGoalStates(start, goal, 0.05)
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
            planner.solve(min(0.1, horizon - elapsed))
            elapsed = time.perf_counter() - t0
            c = planner.bestCost().value()
            if math.isfinite(c) and (not history or c < history[-1][1] - 1e-12):
                history.append((elapsed, c))
        iterations = planner.numIterations()
        final = history[-1][1] if history else math.inf
        del planner, pdef, objective, motion, si  # keep the bindings alive until here
        return {"history": history, "iterations": iterations, "final": final}


def _setting_key(k_nearest: bool, rewire: float) -> str:
    return f"{'k-nearest' if k_nearest else 'radius'}, rewire {rewire}"


# --------------------------------------------------------------------------------------------
# exact search (calibration)


def dijkstra_cost(pmap, f: Field, params: PlannerParams) -> tuple[float, int]:
    """Least cost from start to goal over usable planning points joined by every valid edge
    up to the step; a spread subset of the points when there are more than 60 000."""
    checker = EdgeChecker(pmap)
    pts, tmap = pmap.points, pmap.traversability
    s_idx = int(pmap.kd_xy.query(f.start)[1])
    g_idx = int(pmap.kd_xy.query(f.goal)[1])
    nodes = np.flatnonzero(pmap.usable)
    if len(nodes) > DIJKSTRA_MAX_POINTS:
        keep = nodes[np.linspace(0, len(nodes) - 1, DIJKSTRA_MAX_POINTS).astype(np.intp)]
        nodes = np.union1d(keep, [s_idx, g_idx])
    from scipy.spatial import cKDTree

    sub = pts[nodes]
    kd = cKDTree(sub)
    rows, cols, costs = [], [], []
    for i, nb in enumerate(kd.query_ball_point(sub, params.step_m)):
        nb = np.asarray(nb, dtype=np.intp)
        nb = nb[nb > i]
        if not len(nb):
            continue
        ok = checker.check_from(sub[i], sub[nb], on_map=True)
        nb = nb[ok]
        d = np.linalg.norm(sub[nb] - sub[i], axis=1)
        c = edge_costs(d, tmap[nodes[i]], tmap[nodes[nb]], params.traversability_weight)
        rows.append(np.full(len(nb), i))
        cols.append(nb)
        costs.append(c)
    r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(costs)
    graph = coo_matrix((w, (r, c)), shape=(len(nodes),) * 2).tocsr()
    src = int(np.searchsorted(nodes, s_idx))
    dst = int(np.searchsorted(nodes, g_idx))
    dist = dijkstra(graph, directed=False, indices=src)
    return float(dist[dst]), len(nodes)


def calibrate(fields, horizon: float, long_s: float, have_ompl: bool) -> dict:
    data = json.loads(BEST_FILE.read_text()) if BEST_FILE.exists() else {}
    for f in fields:
        points, trav = make_field(f)
        params = field_params(f, None)
        pmap = prepare_map(points, trav, params)
        entry: dict = {"points": len(points), "planning_points": len(pmap)}
        t = time.perf_counter()
        exact, n_nodes = dijkstra_cost(pmap, f, params)
        entry["dijkstra"] = {
            "cost": exact,
            "nodes": n_nodes,
            "exact": n_nodes >= int(pmap.usable.sum()),
            "seconds": time.perf_counter() - t,
        }
        print(
            f"{f.name}: Dijkstra {_fmt(exact)} on {n_nodes} nodes "
            f"({entry['dijkstra']['seconds']:.0f} s)",
            flush=True,
        )
        longs = [run_trailmap(pmap, f, params, 900 + s, long_s)["final"] for s in range(2)]
        entry["trailmap_long_runs"] = {"seconds": long_s, "costs": longs}
        print(f"  trailmap {long_s:.0f} s runs: {[_fmt(c) for c in longs]}", flush=True)
        candidates = [exact, *longs]
        if have_ompl:
            problem = OmplProblem(pmap, f, params)
            tuning = {}
            for k_nearest, rf in OMPL_TUNING:
                r = problem.run(500, horizon, rf, k_nearest)
                tuning[_setting_key(k_nearest, rf)] = r["final"]
                candidates.append(r["final"])
                print(f"  OMPL {_setting_key(k_nearest, rf)}: {_fmt(r['final'])}", flush=True)
            best_setting = min(OMPL_TUNING, key=lambda kr: tuning[_setting_key(*kr)])
            entry["ompl_tuning"] = {"horizon_s": horizon, "final_costs": tuning}
            entry["ompl_setting"] = {"k_nearest": best_setting[0], "rewire": best_setting[1]}
        entry["best_known_cost"] = min(candidates)
        data[f.name] = entry
        BEST_FILE.parent.mkdir(parents=True, exist_ok=True)
        BEST_FILE.write_text(json.dumps(_finite(data), indent=1))
    return data


# --------------------------------------------------------------------------------------------
# preparation and budget figures


def prep_figures() -> list[dict]:
    """Preparation time of a 40k-point and a 1M-point map, and budget adherence."""
    figs = []
    for name, f, target in (
        ("prepare_40k_points", Field("p40k", 200.0, 1.0, "winding", 4.0, 30, 12, 5.0, 2.0), 0.2),
        ("prepare_1M_points", Field("p1M", 250.0, 0.25, "winding", 3.0, 80, 12, 4.0, 1.0), 3.0),
    ):
        pts, t = make_field(f)
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            prepare_map(pts, t, field_params(f, None))
            times.append(time.perf_counter() - t0)
        v = min(times)
        print(f"{name}: {len(pts)} points prepared in {v:.3f} s (best of 3; target <= {target})")
        figs.append(
            {
                "metric": name,
                "value": round(v, 3),
                "unit": "s",
                "target": f"<= {target}",
                "ok": v <= target,
                "points": len(pts),
            }
        )
    f = FIELDS[3]
    pts, t = make_field(f)
    worst = 0.0
    for budget in (1.0, 2.0):
        p = field_params(f, budget)
        res = plan_path(pts, t, f.start, f.goal, p)
        err = abs(res.timing.total_s - budget) / budget
        worst = max(worst, err)
        print(
            f"budget {budget} s on {f.name}: took {res.timing.total_s:.3f} s "
            f"(preparation {res.timing.prepare_s:.3f} s), reached {res.reached}"
        )
    figs.append(
        {
            "metric": "time_budget_error",
            "value": round(100 * worst, 2),
            "unit": "%",
            "target": "<= 5",
            "ok": worst <= 0.05,
        }
    )
    return figs


# --------------------------------------------------------------------------------------------
# main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 seeds, 6 s per run")
    ap.add_argument("--calibrate", action="store_true", help="best-known costs, OMPL tuning")
    ap.add_argument("--fields", default=None, help="comma-separated field names")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--horizon", type=float, default=None, help="seconds per run")
    ap.add_argument("--long", type=float, default=30.0, help="calibration run length (s)")
    ap.add_argument("--out", type=Path, default=BENCH / "results/planner.json")
    args = ap.parse_args(argv)
    seeds = args.seeds or (3 if args.quick else 10)
    horizon = args.horizon or (6.0 if args.quick else 10.0)
    fields = FIELDS
    if args.fields:
        want = set(args.fields.split(","))
        fields = tuple(f for f in FIELDS if f.name in want)
        if not fields:
            print(f"no such field; fields: {', '.join(f.name for f in FIELDS)}")
            return 2
    try:
        from ompl import util as ou

        ou.setLogLevel(ou.LOG_ERROR)
        ou.RNG.setSeed(12345)  # once, before any OMPL sampling: runs differ, the bench repeats
        have_ompl = True
    except ImportError as exc:  # reported, not hidden
        print(f"OMPL not importable ({exc}): pip install -e '.[bench]'; trailmap alone")
        have_ompl = False

    if args.calibrate:
        calibrate(fields, horizon, args.long, have_ompl)
        print(f"wrote {BEST_FILE}")
        return 0
    if not BEST_FILE.exists():
        print(f"{BEST_FILE} missing: run bench/bench_planner.py --calibrate first")
        return 2
    best_data = json.loads(BEST_FILE.read_text())

    figures = prep_figures()
    results: dict = {}
    for f in fields:
        cal = best_data.get(f.name)
        if cal is None:
            print(f"{f.name}: not calibrated, skipped (run --calibrate --fields {f.name})")
            continue
        points, trav = make_field(f)
        params = field_params(f, horizon)
        t0 = time.perf_counter()
        pmap = prepare_map(points, trav, params)
        t_prep = time.perf_counter() - t0
        print(
            f"\n{f.name}: {len(points)} points -> {len(pmap)} planning points, "
            f"prepared in {t_prep:.2f} s; {seeds} seeds x {horizon:g} s",
            flush=True,
        )
        runs = {"trailmap": [run_trailmap(pmap, f, params, s, horizon) for s in range(seeds)]}
        setting = cal.get("ompl_setting")
        if have_ompl and setting:
            problem = OmplProblem(pmap, f, params)
            runs["ompl"] = [
                problem.run(s, horizon, setting["rewire"], setting["k_nearest"])
                for s in range(seeds)
            ]
        best = cal["best_known_cost"]
        found = min(r["final"] for rs in runs.values() for r in rs)
        improved = found < best
        best = min(best, found)
        target = (1.0 + TOLERANCE) * best
        summary = {name: summarise(rs, target) for name, rs in runs.items()}
        verdict = {}
        if "ompl" in summary:
            a, b = summary["trailmap"], summary["ompl"]
            t_b = b["time_to_10pct_s"]
            verdict = {
                "time_ratio": a["time_to_10pct_s"] / (t_b if math.isfinite(t_b) else horizon),
                "time_ratio_is_bound": not math.isfinite(t_b),
                # OMPL never within 10 %: its time is only known to exceed the horizon, so
                # the target counts as met only if trailmap took less than half the horizon
                "time_ok": a["time_to_10pct_s"] < 0.5 * (t_b if math.isfinite(t_b) else horizon),
                "cost_ok": a["cost_at_5s"] <= b["cost_at_5s"],
            }
        results[f.name] = {
            "points": len(points),
            "planning_points": len(pmap),
            "prepare_s": t_prep,
            "best_known_cost": best,
            "best_known_improved_here": improved,
            "ompl_setting": setting,
            "summary": summary,
            "verdict": verdict,
            "runs": runs,
        }
        _print_field(f.name, best, summary, verdict, improved, setting)
        if verdict:
            figures.append(
                {
                    "metric": f"{f.name}.time_to_10pct_ratio",
                    "value": round(verdict["time_ratio"], 3),
                    "unit": "x OMPL" + (" (bound)" if verdict["time_ratio_is_bound"] else ""),
                    "target": "< 0.5",
                    "ok": verdict["time_ok"],
                }
            )
            figures.append(
                {
                    "metric": f"{f.name}.cost_at_5s_ratio",
                    "value": round(
                        summary["trailmap"]["cost_at_5s"] / summary["ompl"]["cost_at_5s"], 3
                    )
                    if math.isfinite(summary["ompl"]["cost_at_5s"])
                    else 0.0,
                    "unit": "x OMPL",
                    "target": "<= 1",
                    "ok": verdict["cost_ok"],
                }
            )
    md = _markdown(results, seeds, horizon)
    print("\n" + md)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    out = {
        "figures": figures,
        "seeds": seeds,
        "horizon_s": horizon,
        "fields": results,
        "machine": {
            "python": sys.version.split()[0],
            "platform": platform.platform(),
            "note": f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f} at the end",
        },
    }
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(_finite(out), indent=1))
    tmp.replace(args.out)
    args.out.with_suffix(".md").write_text(md + "\n")
    print(f"wrote {args.out} and {args.out.with_suffix('.md')}")
    return 0


def _print_field(name, best, summary, verdict, improved, setting) -> None:
    note = " (found in this run)" if improved else ""
    print(f"  best known {best:.1f}{note}; 10 % target {(1 + TOLERANCE) * best:.1f}")
    for planner, s in summary.items():
        print(
            f"  {planner:<9} t10 {_fmt(s['time_to_10pct_s'], 2):>6} s  success 1/2/5 s "
            f"{s['success_1s']}/{s['success_2s']}/{s['success_5s']}  cost@5s "
            f"{_fmt(s['cost_at_5s'])}  it {s['iterations']:.0f}"
        )
    if verdict:
        t = "met" if verdict["time_ok"] else "NOT met"
        c = "met" if verdict["cost_ok"] else "NOT met"
        bound = " (OMPL never got there: bound)" if verdict["time_ratio_is_bound"] else ""
        print(
            f"  time-to-10 % ratio {verdict['time_ratio']:.2f}{bound} (< 0.5: {t}); "
            f"cost at 5 s <= OMPL's: {c} "
            f"(OMPL {_setting_key(setting['k_nearest'], setting['rewire'])})"
        )


def _markdown(results: dict, seeds: int, horizon: float) -> str:
    lines = [
        f"Medians over {seeds} seeds, {horizon:g} s per run; {os.cpu_count()} cores, "
        f"load average {os.getloadavg()[0]:.1f} at the end.",
        "",
        "| field | points | planner | time to 10 % (s) | success 1/2/5 s | cost at 5 s | "
        "targets (t10 < 0.5x OMPL, cost <= OMPL) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        v = r["verdict"]
        for planner, s in r["summary"].items():
            tgt = ""
            if planner == "trailmap" and v:
                tgt = (
                    f"{'met' if v['time_ok'] else 'NOT met'} ({v['time_ratio']:.2f}x"
                    f"{', bound' if v['time_ratio_is_bound'] else ''}), "
                    f"{'met' if v['cost_ok'] else 'NOT met'}"
                )
            lines.append(
                f"| {name} | {r['points']} | {planner} | {_fmt(s['time_to_10pct_s'], 2)} | "
                f"{s['success_1s']}/{s['success_2s']}/{s['success_5s']} of {seeds} | "
                f"{_fmt(s['cost_at_5s'])} (best {r['best_known_cost']:.1f}) | {tgt} |"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
