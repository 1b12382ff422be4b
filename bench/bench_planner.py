"""Benchmark trailmap's RRT* against OMPL's asymptotically optimal planners on trail fields.

Usage::

    .venv/bin/python bench/bench_planner.py --calibrate          # lattice optima (Dijkstra)
    .venv/bin/python bench/bench_planner.py [--quick] [--fields a,b] [--seeds N]
    .venv/bin/python bench/bench_planner.py --stop-rule [--quick]  # the stop rule, no OMPL

``--quick`` is the reduced set (two fields, two seeds, short budgets, a small OMPL sweep) for
a loaded machine; without it the full set (six fields, ten seeds, 20 s, the full sweep; about
3 h), which wants a quiet machine. Writes bench/results/planner.json (with a ``figures`` list) and
bench/results/planner.md (the table); ``--calibrate`` writes bench/data/planner_best_costs.json.

Fields (bench/planner_fields.py): jittered point grids of spacing 0.1, 0.25, 0.5 and 1 m, 20 m
to 300 m across (up to 361,201 points), with winding, zigzag, switchback and straight trails
(T = 1), grass (T = 0.55), rough patches (T = 0.3) and 12 to 160 impassable disks (T = 0),
start and goal at 5 % and 95 % of the diagonal. Settings per field: step (OMPL's range bound),
W, goal bias 0.05; everything else trailmap's defaults (voxel 0.25 m, derived gap and
clearance, continuous refinement on).

The problem is the same for both (bench/ompl_peer.py): states on the mapped ground, motions at
most a step long, trailmap's segment check and edge cost; OMPL plans in (x, y) with its own
uniform sampler and a precomputed-raster validity checker and motion validator (exact: what the
raster cannot settle goes to trailmap's EdgeChecker). Map preparation counts for both: every
history starts with the field's preparation time (trailmap's prepare_map; OMPL: the same plus
its lookup grids). OMPL's range (x step) and rewire factor, with k-nearest or radius
neighbours, are chosen per field and planner by a sweep (several seeds per setting, the lowest
median cost at the sweep's budget wins), then every planner runs interleaved with trailmap,
seed by seed.

Printed per field and planner (medians over seeds): time to within 10 % of the best-known
cost, success within 1, 2 and 5 s, cost at 5 s and at the longest budget, iterations, CPU share
(process time / wall time: below 1 on a loaded machine); the best cost any OMPL run reached
(its continuous optimum so far) beside the lattice optimum. The verdict compares trailmap
with the best OMPL planner on the field: time to 10 % < 0.5x, costs at 5 s and at the end <=.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import multiprocessing
import os
import platform
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

sys.path.insert(0, str(Path(__file__).resolve().parent))

from ompl_peer import PLANNERS, LeanGrid, run_ompl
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
DIJKSTRA_MAX_POINTS = 60_000
FULL = {
    "fields": [f.name for f in FIELDS],
    "seeds": 10,
    "horizon": 20.0,
    "planners": PLANNERS,
    # (range as a share of the step, rewire factor, k-nearest)
    "sweep": [(r, w, k) for r in (1.0, 0.5) for w in (0.1, 0.5, 1.1) for k in (True, False)],
    "sweep_seeds": 3,
    "sweep_horizon": 6.0,
}
QUICK = {
    "fields": ["forest-100m-0.5", "survey-200m-1"],
    "seeds": 2,
    "horizon": 6.0,
    "planners": ("RRTstar", "InformedRRTstar", "BITstar"),
    "sweep": [(1.0, 0.1, False), (1.0, 1.1, True)],
    "sweep_seeds": 2,
    "sweep_horizon": 3.0,
}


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


def summarise(rs: list[dict], target: float, horizon: float) -> dict:
    """Medians over runs: time to ``target``, success counts, costs at 5 s and at the end."""
    times = [time_to(r["history"], target) for r in rs]
    out = {"time_to_10pct_s": _median(times)}
    for t in CHECK_TIMES:
        out[f"success_{t:g}s"] = sum(x <= t for x in times)
    out["cost_at_5s"] = _median([cost_at(r["history"], 5.0) for r in rs])
    out["cost_at_end"] = _median([cost_at(r["history"], horizon) for r in rs])
    out["iterations"] = _median([r["iterations"] for r in rs])
    out["cpu_share"] = _median([r["cpu_share"] for r in rs])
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


def run_trailmap(pmap, f: Field, params: PlannerParams, seed: int, horizon: float,
                 offset: float) -> dict:
    """One trailmap run with ``horizon`` seconds in all (``offset``: the preparation time)."""
    p = params.model_copy(update={"seed": seed, "time_budget_s": max(horizon - offset, 0.01)})
    t0, c0 = time.perf_counter(), time.process_time()
    res = plan_on_map(pmap, f.start, f.goal, p)
    wall = time.perf_counter() - t0
    return {
        "history": [(offset + s, c) for s, _, c in res.cost_history],
        "iterations": res.iterations,
        "final": res.cost if res.reached else math.inf,
        "cpu_share": (time.process_time() - c0) / max(wall, 1e-9),
    }


def _ends(pmap, f: Field) -> tuple[np.ndarray, np.ndarray]:
    """trailmap's snapped start and goal (x, y), for OMPL too."""
    pts = pmap.points
    return pts[pmap.kd_xy.query(f.start)[1], :2], pts[pmap.kd_xy.query(f.goal)[1], :2]


def sweep(grid, f: Field, planner: str, cfg: dict, offset: float) -> tuple[dict, dict]:
    """The OMPL setting with the lowest median cost at the sweep's budget, and all medians."""
    a, b = _ends(grid.pmap, f)
    medians = {}
    for share, rewire, k_nearest in cfg["sweep"]:
        if planner == "BITstar" and share != cfg["sweep"][0][0]:
            continue  # BIT* has no range
        finals = [
            run_ompl(grid, a, b, planner, offset, cfg["sweep_horizon"], share * f.step_m,
                     rewire, k_nearest)["final"]
            for _ in range(cfg["sweep_seeds"])
        ]
        medians[_setting_key(share, rewire, k_nearest)] = _median(finals)
    best = min(medians, key=medians.get)  # the first setting when none found a path
    share, rewire, k_nearest = next(s for s in cfg["sweep"] if _setting_key(*s) == best)
    return {"range_share": share, "rewire": rewire, "k_nearest": k_nearest}, medians


def _label(planner: str, setting: dict) -> str:
    key = _setting_key(*setting.values())
    return key.split(", ", 1)[1] if planner == "BITstar" else key  # BIT* has no range


def _setting_key(share: float, rewire: float, k_nearest: bool) -> str:
    return f"range {share:g} step, rewire {rewire:g}, {'k-nearest' if k_nearest else 'radius'}"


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




def calibrate(fields) -> dict:
    """The lattice optimum (Dijkstra) per field, kept in BEST_FILE as the best-known cost
    until a run finds a cheaper path (continuous paths can beat it)."""
    data = json.loads(BEST_FILE.read_text()) if BEST_FILE.exists() else {}
    for f in fields:
        points, trav = make_field(f)
        params = field_params(f, None)
        pmap = prepare_map(points, trav, params)
        t = time.perf_counter()
        exact, n_nodes = dijkstra_cost(pmap, f, params)
        entry = data.get(f.name, {})
        entry.update({"points": len(points), "planning_points": len(pmap)})
        entry["dijkstra"] = {
            "cost": exact,
            "nodes": n_nodes,
            "exact": n_nodes >= int(pmap.usable.sum()),
            "seconds": time.perf_counter() - t,
        }
        entry["best_known_cost"] = min(exact, entry.get("best_known_cost") or math.inf)
        print(f"{f.name}: Dijkstra {_fmt(exact)} on {n_nodes} nodes", flush=True)
        data[f.name] = entry
        BEST_FILE.parent.mkdir(parents=True, exist_ok=True)
        BEST_FILE.write_text(json.dumps(_finite(data), indent=1))
    return data


# --------------------------------------------------------------------------------------------
# the stop rule


def stop_rule(fields, iterations: int, seeds: int) -> list[dict]:
    """trailmap's default stop rule against the fixed window alone (convergence_pool_factor
    0), iteration-bounded (deterministic): the same cost on fields the tree cannot cover, a
    shorter search where it can."""
    rows = []
    for f in fields:
        pts, t = make_field(f)
        base = PlannerParams(step_m=f.step_m, traversability_weight=f.weight,
                             max_iterations=iterations, time_budget_s=None)
        pmap = prepare_map(pts, t, base)
        for seed in range(seeds):
            row = {"field": f.name, "seed": seed}
            for label, factor in (("fixed", 0.0), ("scaled", base.convergence_pool_factor)):
                p = base.model_copy(update={"seed": seed, "convergence_pool_factor": factor})
                t0 = time.perf_counter()
                r = plan_on_map(pmap, f.start, f.goal, p)
                row[label] = {"cost": r.cost, "iterations": r.iterations,
                              "stop": r.stop_reason, "seconds": time.perf_counter() - t0}
            print(
                f"{f.name} seed {seed}: "
                + " | ".join(
                    f"{k} {row[k]['cost']:.2f} after {row[k]['iterations']} it "
                    f"({row[k]['stop']}, {row[k]['seconds']:.1f} s)" for k in ("fixed", "scaled")
                ),
                flush=True,
            )
            rows.append(row)
    return rows


# --------------------------------------------------------------------------------------------
# main


def _select(cfg: dict, args) -> tuple[Field, ...] | None:
    names = args.fields.split(",") if args.fields else cfg["fields"]
    fields = tuple(f for f in FIELDS if f.name in names)
    if not fields:
        print(f"no such field; fields: {', '.join(f.name for f in FIELDS)}")
        return None
    return fields


def bench_field(f: Field, cfg: dict, best_data: dict, have_ompl: bool) -> dict:
    points, trav = make_field(f)
    horizon = cfg["horizon"]
    params = field_params(f, horizon)
    t0 = time.perf_counter()
    pmap = prepare_map(points, trav, params)
    t_prep = time.perf_counter() - t0
    print(f"\n{f.name}: {len(points)} points -> {len(pmap)} planning points, prepared in "
          f"{t_prep:.2f} s; {cfg['seeds']} seeds x {horizon:g} s", flush=True)
    runs: dict[str, list[dict]] = {"trailmap": []}
    settings, sweeps = {}, {}
    if have_ompl:
        grid = LeanGrid(pmap, params)
        o_prep = t_prep + grid.build_s
        print(f"  OMPL lookup grids {grid.nx} x {grid.ny} in {grid.build_s:.2f} s", flush=True)
        for name in cfg["planners"]:
            settings[name], sweeps[name] = sweep(grid, f, name, cfg, o_prep)
            runs[name] = []
            print(f"  sweep {name}: {_label(name, settings[name])} "
                  f"({', '.join(f'{k}: {_fmt(v)}' for k, v in sweeps[name].items())})",
                  flush=True)
        a, b = _ends(pmap, f)
    for seed in range(cfg["seeds"]):  # interleaved, seed by seed
        runs["trailmap"].append(run_trailmap(pmap, f, params, seed, horizon, t_prep))
        for name in settings:
            s = settings[name]
            runs[name].append(run_ompl(grid, a, b, name, o_prep, horizon - o_prep,
                                       s["range_share"] * f.step_m, s["rewire"],
                                       s["k_nearest"]))
    cal = best_data.get(f.name, {})
    lattice = (cal.get("dijkstra") or {}).get("cost") or math.inf
    found = min(r["final"] for rs in runs.values() for r in rs)
    best = min(cal.get("best_known_cost") or math.inf, found)
    summary = {name: summarise(rs, (1 + TOLERANCE) * best, horizon) for name, rs in runs.items()}
    ompl_best = min((r["final"] for n, rs in runs.items() if n != "trailmap" for r in rs),
                    default=math.inf)
    out = {
        "points": len(points), "planning_points": len(pmap), "prepare_s": t_prep,
        "best_known_cost": best, "lattice_optimum": lattice, "ompl_best_cost": ompl_best,
        "ompl_settings": settings, "ompl_sweep": sweeps, "summary": summary,
        "verdict": _verdict(summary, horizon), "runs": runs,
    }
    _print_field(f.name, out)
    return out


def _field_job(f: Field, cfg: dict, best_data: dict, have_ompl: bool) -> tuple[dict, str]:
    """:func:`bench_field` in a worker process, its printout kept for the parent to print."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        out = bench_field(f, cfg, best_data, have_ompl)
    return out, buf.getvalue()


def run_fields(fields, cfg: dict, best_data: dict, have_ompl: bool) -> dict:
    """Every field's results, ``cfg["jobs"]`` fields at a time (in the fields' order)."""
    if cfg["jobs"] == 1:
        return {f.name: bench_field(f, cfg, best_data, have_ompl) for f in fields}
    done = {}
    ctx = multiprocessing.get_context("fork")  # OMPL as imported and seeded here
    with ProcessPoolExecutor(cfg["jobs"], mp_context=ctx) as pool:
        jobs = {pool.submit(_field_job, f, cfg, best_data, have_ompl): f for f in fields}
        for job in as_completed(jobs):
            done[jobs[job].name], text = job.result()
            print(text, end="", flush=True)
    return {f.name: done[f.name] for f in fields}


def _verdict(summary: dict, horizon: float) -> dict:
    peers = {k: v for k, v in summary.items() if k != "trailmap"}
    if not peers:
        return {}
    a = summary["trailmap"]
    fastest = min(peers, key=lambda k: peers[k]["time_to_10pct_s"])
    t_b = peers[fastest]["time_to_10pct_s"]
    bound = not math.isfinite(t_b)
    t_ref = horizon if bound else t_b
    c5 = min(v["cost_at_5s"] for v in peers.values())
    ce = min(v["cost_at_end"] for v in peers.values())
    return {
        "fastest_peer": fastest,
        "time_ratio": a["time_to_10pct_s"] / t_ref,
        "time_ratio_is_bound": bound,
        "time_ok": a["time_to_10pct_s"] < 0.5 * t_ref,
        "cost_5s_ratio": a["cost_at_5s"] / c5 if math.isfinite(c5) else math.nan,
        "cost_end_ratio": a["cost_at_end"] / ce if math.isfinite(ce) else math.nan,
        "cost_ok": a["cost_at_5s"] <= c5 and a["cost_at_end"] <= ce,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the reduced set (loaded machine)")
    ap.add_argument("--calibrate", action="store_true", help="lattice optima (Dijkstra)")
    ap.add_argument("--stop-rule", action="store_true", help="the stop rule against the fixed "
                    "window, iteration-bounded, trailmap only")
    ap.add_argument("--fields", default=None, help="comma-separated field names")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--horizon", type=float, default=None, help="seconds per run")
    ap.add_argument("--no-prep-figures", action="store_true")
    ap.add_argument("--jobs", type=int, default=1, help="fields benchmarked at a time, each in "
                    "a process of its own (at most one per core; every planner of a field "
                    "still runs interleaved in that process)")
    ap.add_argument("--out", type=Path, default=BENCH / "results/planner.json")
    args = ap.parse_args(argv)
    cfg = dict(QUICK if args.quick else FULL)
    if args.seeds:
        cfg["seeds"] = args.seeds
    if args.horizon:
        cfg["horizon"] = args.horizon
    fields = _select(cfg, args)
    if fields is None:
        return 2
    if args.stop_rule:
        stop_rule(fields, 30_000 if args.quick else 100_000, cfg["seeds"])
        return 0
    if args.calibrate:
        calibrate(fields)
        print(f"wrote {BEST_FILE}")
        return 0
    try:
        from ompl import util as ou

        ou.setLogLevel(ou.LOG_ERROR)
        ou.RNG.setSeed(12345)  # once, before any OMPL sampling: runs differ, the bench repeats
        have_ompl = True
    except ImportError as exc:  # reported, not hidden
        print(f"OMPL not importable ({exc}): pip install -e '.[bench]'; trailmap alone")
        have_ompl = False
    best_data = json.loads(BEST_FILE.read_text()) if BEST_FILE.exists() else {}
    figures = [] if args.no_prep_figures else prep_figures()
    cfg["jobs"] = max(1, min(args.jobs, len(fields), os.cpu_count() or 1))
    results = run_fields(fields, cfg, best_data, have_ompl)
    for name, r in results.items():
        v = r["verdict"]
        if not v:
            continue
        figures.append({"metric": f"{name}.time_to_10pct_ratio",
                        "value": round(v["time_ratio"], 3),
                        "unit": "x " + v["fastest_peer"] + (" (bound)" if v[
                            "time_ratio_is_bound"] else ""),
                        "target": "< 0.5", "ok": v["time_ok"]})
        figures.append({"metric": f"{name}.cost_ratios_5s_end",
                        "value": [round(v["cost_5s_ratio"], 3), round(v["cost_end_ratio"], 3)],
                        "unit": "x best OMPL", "target": "<= 1", "ok": v["cost_ok"]})
    md = _markdown(results, cfg)
    print("\n" + md)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    out = {
        "figures": figures,
        "config": {k: v for k, v in cfg.items()},
        "quick": args.quick,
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


def _print_field(name: str, r: dict) -> None:
    best = r["best_known_cost"]
    print(f"  best known {best:.2f} (lattice optimum {_fmt(r['lattice_optimum'], 2)}, best "
          f"OMPL run {_fmt(r['ompl_best_cost'], 2)}); 10 % target {(1 + TOLERANCE) * best:.2f}")
    for planner, s in r["summary"].items():
        print(
            f"  {planner:<15} t10 {_fmt(s['time_to_10pct_s'], 2):>6} s  success 1/2/5 s "
            f"{s['success_1s']}/{s['success_2s']}/{s['success_5s']}  cost@5s "
            f"{_fmt(s['cost_at_5s'], 2)}  cost@end {_fmt(s['cost_at_end'], 2)}  "
            f"it {s['iterations']:.0f}  cpu {100 * s['cpu_share']:.0f} %"
        )
    v = r["verdict"]
    if v:
        print(
            f"  vs {v['fastest_peer']}: t10 ratio {v['time_ratio']:.2f}"
            f"{' (bound)' if v['time_ratio_is_bound'] else ''} (< 0.5: "
            f"{'met' if v['time_ok'] else 'NOT met'}); cost ratios at 5 s / end "
            f"{v['cost_5s_ratio']:.3f} / {v['cost_end_ratio']:.3f} (<= 1: "
            f"{'met' if v['cost_ok'] else 'NOT met'})"
        )


def _markdown(results: dict, cfg: dict) -> str:
    h = cfg["horizon"]
    lines = [
        f"Medians over {cfg['seeds']} seeds, {h:g} s per run (preparation included), "
        f"interleaved; {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the "
        "end"
        + (f"; {cfg['jobs']} fields at a time, one process each" if cfg.get("jobs", 1) > 1
           else "")
        + "; CPU share = process time / wall time.",
        "",
        f"| field | points | planner (setting) | time to 10 % (s) | success 1/2/5 s | "
        f"cost at 5 s | cost at {h:g} s | CPU share | best known / lattice optimum |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        for planner, s in r["summary"].items():
            setting = r["ompl_settings"].get(planner)
            label = planner if setting is None else f"{planner} ({_label(planner, setting)})"
            lines.append(
                f"| {name} | {r['points']} | {label} | {_fmt(s['time_to_10pct_s'], 2)} | "
                f"{s['success_1s']}/{s['success_2s']}/{s['success_5s']} of {cfg['seeds']} | "
                f"{_fmt(s['cost_at_5s'], 2)} | {_fmt(s['cost_at_end'], 2)} | "
                f"{100 * s['cpu_share']:.0f} % | {r['best_known_cost']:.2f} / "
                f"{_fmt(r['lattice_optimum'], 2)} |"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
