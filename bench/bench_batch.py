"""Benchmark of `trailmap batch`: four sample logs, cold (an empty cache each time), built
serially (``--jobs 1``: one log at a time, its branches side by side), by two local processes
(``--jobs 2``) and on a local two-node Ray cluster (one CPU per node, ``--executor ray``), as
the CLI runs them; the wall time of each and Ray's overhead against the local processes
(target <= 10 %). Each mode runs ``--repeats`` times, interleaved; the best wall time counts.

The Ray cluster is started (and its start not counted: a team's cluster is up before its
batches) inside a network namespace of its own, as tests/test_ray.py does: this script runs
itself again under ``unshare -n`` with a new Ray token (root only; otherwise the Ray row says
why it is missing). Prints the table; writes bench/results/batch.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
SAMPLES = REPO / "data" / "samples"
LOGS = [SAMPLES / "trail_p1.mcap", SAMPLES / "trail_p2.mcap",
        SAMPLES / "formats" / "trail_p1_short.mcap", SAMPLES / "small" / "trail_small.mcap"]
TRAILMAP = [sys.executable, "-m", "trailmap.cli"]


def _batch(work: Path, tag: str, *options: str) -> tuple[float, dict]:
    """One cold batch of LOGS: (wall s, its rows by name)."""
    out, cache = work / f"out-{tag}", work / f"cache-{tag}"
    shutil.rmtree(out, ignore_errors=True)
    shutil.rmtree(cache, ignore_errors=True)
    t0 = time.perf_counter()
    r = subprocess.run([*TRAILMAP, "batch", *map(str, LOGS), "--out", str(out),
                        "--cache-dir", str(cache), *options], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"batch {tag} failed: {r.stderr[-2000:]}")
    rows = {row["name"]: row for row in json.loads((out / "batch.json").read_text())["rows"]}
    shutil.rmtree(cache, ignore_errors=True)
    return wall, rows


def _inner(work: Path, repeats: int, result: Path) -> int:
    """Inside the namespace: a two-node cluster, then the three modes, interleaved."""
    from ray.cluster_utils import Cluster

    temp = tempfile.mkdtemp(prefix="tm-ray-")
    cluster = Cluster(initialize_head=True, head_node_args={
        "num_cpus": 1, "include_dashboard": False, "temp_dir": temp})
    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    walls: dict[str, list[float]] = {"serial": [], "jobs2": [], "ray": []}
    digests: dict[str, dict] = {}
    try:
        for k in range(repeats):
            for mode, options in (("serial", ()), ("jobs2", ("--jobs", "2")),
                                  ("ray", ("--executor", "ray", "--ray-address",
                                           cluster.address))):
                wall, rows = _batch(work, mode, *options)
                walls[mode].append(wall)
                digests[mode] = {n: r["map_digest"] for n, r in rows.items()}
                print(f"run {k + 1}: {mode} {wall:.1f} s", flush=True)
    finally:
        cluster.shutdown()
        shutil.rmtree(temp, ignore_errors=True)
    result.write_text(json.dumps({"walls": walls, "digests": digests}))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one run of each mode")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--_inner", nargs=2, metavar=("WORK", "RESULT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    repeats = 1 if args.quick else args.repeats
    if args._inner:
        return _inner(Path(args._inner[0]), repeats, Path(args._inner[1]))
    for log in LOGS:
        if not log.exists():
            raise SystemExit(f"{log} is missing: run `make samples` first")
    work = Path(tempfile.mkdtemp(prefix="trailmap-bench-batch-"))
    result = work / "result.json"
    ray_note = ""
    try:
        if os.geteuid() == 0 and shutil.which("unshare"):
            ray_cli = Path(sys.executable).with_name("ray")
            script = (
                "set -e; ip link set lo up; export HOME=$(mktemp -d) "
                f"RAY_USAGE_STATS_ENABLED=0; {ray_cli} get-auth-token --generate >/dev/null "
                f"2>&1; exec {sys.executable} {__file__} --_inner {work} {result} "
                f"--repeats {repeats}")
            r = subprocess.run(["unshare", "-n", "bash", "-c", script], cwd=REPO)
            if r.returncode != 0:
                raise SystemExit("the batch bench failed (see above)")
            data = json.loads(result.read_text())
        else:
            ray_note = "not measured: a private network namespace (unshare -n) needs root"
            walls = {"serial": [], "jobs2": []}
            digests = {}
            for _ in range(repeats):
                for mode, options in (("serial", ()), ("jobs2", ("--jobs", "2"))):
                    wall, rows = _batch(work, mode, *options)
                    walls[mode].append(wall)
                    digests[mode] = {n: r["map_digest"] for n, r in rows.items()}
            data = {"walls": walls, "digests": digests}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    best = {mode: min(w) for mode, w in data["walls"].items() if w}
    same = len({json.dumps(d, sort_keys=True) for d in data["digests"].values()}) == 1
    duration = "4 sample logs (25 + 25 + 4 + 5 s of drive)"
    figures = [
        {"metric": f"batch of {duration}, cold: serial (--jobs 1)",
         "value": round(best["serial"], 1), "unit": "s"},
        {"metric": "the same with --jobs 2 (two local processes)",
         "value": round(best["jobs2"], 1), "unit": "s",
         "target": "", "ok": None},
    ]
    if "ray" in best:
        overhead = 100.0 * (best["ray"] / best["jobs2"] - 1.0)
        figures += [
            {"metric": "the same on Ray (local 2-node cluster, 1 CPU per node)",
             "value": round(best["ray"], 1), "unit": "s"},
            {"metric": "Ray's overhead against --jobs 2", "value": round(overhead, 1),
             "unit": "%", "target": "<= 10 %", "ok": overhead <= 10.0},
        ]
    else:
        figures.append({"metric": "the same on Ray", "value": ray_note})
    figures.append({"metric": "maps identical in every mode (content digests)",
                    "value": "yes" if same else "no", "target": "yes", "ok": same})
    out = BENCH / "results"
    out.mkdir(exist_ok=True)
    (out / "batch.json").write_text(json.dumps({"figures": figures, "walls": data["walls"]},
                                               indent=1) + "\n")
    for f in figures:
        print(f"{f['metric']}: {f['value']} {f.get('unit', '')}"
              + (f" (target {f['target']})" if f.get("target") else ""))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
