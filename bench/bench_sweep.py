"""Benchmark of `trailmap sweep-weights` on cached maps: the paper's 5 weights x 5 runs on both
standard sample recordings (trail_p1, trail_p2; their maps built once through the stage
cache), 2 worker processes. Target: under 2 minutes on the project's 2-core machine, and no
perception, terrain or registration work during the sweep (the pipeline's counters).

Each route's start is the recording's first pose, its goal the traversable map point
farthest along the drive. Prints the table and the time; writes bench/results/sweep.json.
Usage: ``.venv/bin/python bench/bench_sweep.py [--quick]`` (``--quick``: 2 weights x 2 runs).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from trailmap.config import load_config
from trailmap.pipeline import Pipeline

BENCH = Path(__file__).resolve().parent
SAMPLES = BENCH.parent / "data" / "samples"


def _ends(tmap) -> tuple[tuple, tuple]:
    start = tmap.start[:3, 3]
    t = tmap.traversability()
    ok = np.flatnonzero(t >= 0.6)
    far = ok[np.argmax(np.linalg.norm(tmap.points[ok, :2] - start[:2], axis=1))]
    return tuple(map(float, start)), tuple(map(float, tmap.points[far]))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    weights = (0.0, 1.0) if args.quick else (0.0, 0.25, 0.5, 0.75, 1.0)
    runs = 2 if args.quick else 5
    cache = BENCH / "recordings" / "sweep-cache"
    work = Path(tempfile.mkdtemp(prefix="trailmap-bench-sweep-"))
    cfg = load_config()
    figures, tables = [], {}
    try:
        total = 0.0
        upstream = 0
        for name in ("trail_p1", "trail_p2"):
            log = SAMPLES / f"{name}.mcap"
            if not log.exists():
                print(f"{log} missing: run `make samples`", file=sys.stderr)
                return 1
            tmap = Pipeline(cfg, cache=cache).build_map(log, None).map  # once: then cached
            start, goal = _ends(tmap)
            pipe = Pipeline(cfg, cache=cache)
            t0 = time.perf_counter()
            res = pipe.sweep(log, work / name, weights=weights, runs=runs, start=start,
                             goal=goal, jobs=2)
            total += time.perf_counter() - t0
            upstream += sum(pipe.counters[s].computed for s in ("perception", "terrain",
                                                                  "registration"))
            tables[name] = res.table
            print(f"{name}: start {np.round(start, 2)}, goal {np.round(goal, 2)}")
            print(res.table)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    n = 2 * len(weights) * runs
    figures = [
        {"metric": f"sweep of {n} runs on cached maps (2 routes, jobs 2)",
         "value": round(total, 1), "unit": "s", "target": "< 120 s" if not args.quick else "",
         "ok": total < 120 if not args.quick else None},
        {"metric": "perception+terrain+registration items computed during the sweeps",
         "value": upstream, "target": "0", "ok": upstream == 0},
    ]
    out = BENCH / "results"
    out.mkdir(exist_ok=True)
    (out / "sweep.json").write_text(json.dumps({"figures": figures, "tables": tables},
                                               indent=1) + "\n")
    for f in figures:
        print(f"{f['metric']}: {f['value']} {f.get('unit', '')} (target {f.get('target')})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
