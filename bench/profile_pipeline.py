"""cProfile of a whole cold build-map over a full-rate recording (not run by bench/run.py).

The build runs serially (``Pipeline(parallel=False)``: every stage in the profiled thread; the
parallel build's per-stage figures are bench/bench_pipeline.py's) with a throwaway cache, on
the recording bench_pipeline.py makes (``bench/recordings/pipeline_p1_60s.mcap``, generated
when missing) or on LOG. Prints the pipeline's own per-stage wall and CPU seconds, then the
functions with the most own time and the most cumulative time.

Usage: ``.venv/bin/python bench/profile_pipeline.py [LOG] [--seconds S] [--top K]
[--out FILE.prof]`` (``--out`` keeps the raw profile for snakeviz / pstats).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the CLI (trailmap.cli.common)

import argparse
import cProfile
import pstats
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_pipeline import _recording
from trailmap.config import load_config
from trailmap.pipeline import Pipeline
from trailmap.runtime import tune_allocator


def main() -> None:
    tune_allocator()  # as the CLI does
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", nargs="?", type=Path)
    ap.add_argument("--seconds", type=float, default=60.0,
                    help="length of the generated recording when no LOG is given")
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--out", type=Path, help="also write the raw profile here")
    args = ap.parse_args()
    log = args.log or _recording(args.seconds)
    import open3d  # noqa: F401  the heavy imports before the profile: it shows the build
    import torch  # noqa: F401
    with tempfile.TemporaryDirectory(prefix="trailmap-profile-") as tmp:
        pipe = Pipeline(load_config(), cache=None, parallel=False)
        prof = cProfile.Profile()
        t0, c0 = time.perf_counter(), time.process_time()
        prof.enable()
        with pipe:
            res = pipe.build_map(log, Path(tmp) / "map")
        prof.disable()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        seconds, cpu_seconds = pipe.stage_seconds(), pipe.stage_cpu_seconds()
    frames, scans = res.report["frames_read"], res.report["scans_read"]
    print(f"{log.name}: {frames} RGB-D frames, {scans} scans; serial cold build under cProfile "
          f"{wall:.1f} s wall, {cpu:.1f} s CPU")
    print(f"{'stage':<14}{'wall s':>9}{'CPU s':>9}{'share':>8}")
    for stage, s in seconds.items():
        print(f"{stage:<14}{s:>9.2f}{cpu_seconds.get(stage, float('nan')):>9.2f}"
              f"{100 * s / wall:>7.1f}%")
    rest = wall - sum(seconds.values())
    print(f"{'other':<14}{rest:>9.2f}{'':>9}{100 * rest / wall:>7.1f}%  (opening the log, the "
          "model, the report)")
    if args.out:
        prof.dump_stats(args.out)
        print(f"wrote {args.out}")
    st = pstats.Stats(prof)
    print(f"\n-- top {args.top} by own time")
    st.sort_stats("tottime").print_stats(args.top)
    print(f"-- top {args.top} by cumulative time")
    st.sort_stats("cumulative").print_stats(args.top)


if __name__ == "__main__":
    main()
