"""Benchmark of the pipeline's stage cache on a full-rate simulator recording.

Generates (once, into bench/recordings/, git-ignored) a recording of route path1 at the standard
sensor rates, then times: the cold build-map (empty cache), the warm rebuild with only the
fusion weight w changed (target <= 5 % of the cold time, and zero perception / terrain /
registration work by the pipeline's counters), and a rebuild with a changed terrain setting;
prints the cache size per minute of log, per stage.

Usage: ``.venv/bin/python bench/bench_pipeline.py [--quick] [--seconds S]``; prints a table and
writes ``bench/results/pipeline.json``. ``--quick`` uses a 10 s recording.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from trailmap.config import load_config
from trailmap.pipeline import STAGES, Pipeline, StageCache

BENCH = Path(__file__).resolve().parent


def _recording(seconds: float) -> Path:
    path = BENCH / "recordings" / f"pipeline_p1_{seconds:g}s.mcap"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        trailmap = Path(sys.executable).with_name("trailmap")
        subprocess.run([str(trailmap), "simulate", "--route", "path1", "--seed", "41",
                        "--duration", str(seconds), "--out", str(path)], check=True)
    return path


def _build(log: Path, cache: Path, out: Path, **options) -> tuple[float, Pipeline]:
    cfg = load_config().with_options(**options)
    pipe = Pipeline(cfg, cache=cache)
    t0 = time.perf_counter()
    pipe.build_map(log, out)
    return time.perf_counter() - t0, pipe


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    seconds = 10.0 if args.quick else args.seconds
    log = _recording(seconds)
    work = Path(tempfile.mkdtemp(prefix="trailmap-bench-pipeline-"))
    cache = work / "cache"
    try:
        cold_s, cold = _build(log, cache, work / "cold")
        warm_s, warm = _build(log, cache, work / "warm", fusion__weight=0.5)
        terr_s, terr = _build(log, cache, work / "terrain", terrain__cost__threshold=0.15)
        sizes: dict[str, int] = {}
        for e in StageCache(cache).entries():
            info = e.info()
            sizes[info.stage] = sizes.get(info.stage, 0) + info.size_bytes
        # the terrain rebuild added a second terrain / fusion / registration / map entry
        per_min = {s: sizes.get(s, 0) / 1e6 / (seconds / 60.0) for s in STAGES}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    upstream_work = sum(warm.counters[s].computed for s in ("perception", "terrain",
                                                            "registration"))
    ratio = warm_s / cold_s
    figures = [
        {"metric": "log length", "value": seconds, "unit": "s"},
        {"metric": "cold build", "value": round(cold_s, 1), "unit": "s"},
        {"metric": "warm rebuild (only w changed)", "value": round(warm_s, 2), "unit": "s"},
        {"metric": "warm / cold", "value": round(ratio, 4), "target": "<= 0.05",
         "ok": ratio <= 0.05},
        {"metric": "perception+terrain+registration items computed on the warm run",
         "value": upstream_work, "target": "0", "ok": upstream_work == 0},
        {"metric": "rebuild with a terrain setting changed", "value": round(terr_s, 1),
         "unit": "s"},
        {"metric": "perception items computed after the terrain change",
         "value": terr.counters["perception"].computed, "target": "0",
         "ok": terr.counters["perception"].computed == 0},
        *({"metric": f"cache size per minute of log: {s} (2 entries: terrain..map)"
           if s != "perception" else f"cache size per minute of log: {s}",
           "value": round(v, 1), "unit": "MB/min"} for s, v in per_min.items()),
        {"metric": "cold stage seconds", "value": cold._stage_seconds()},
    ]
    out = BENCH / "results"
    out.mkdir(exist_ok=True)
    (out / "pipeline.json").write_text(json.dumps({"figures": figures}, indent=1) + "\n")
    table = Table(title=f"pipeline cache, {seconds:g} s full-rate recording")
    for col in ("figure", "value", "target"):
        table.add_column(col)
    for f in figures:
        table.add_row(f["metric"], f"{f['value']} {f.get('unit', '')}", str(f.get("target", "")))
    Console().print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
