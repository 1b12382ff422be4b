"""cProfile of :meth:`TerrainAnalyzer.process` on real-size HDL-32E scans (not run by bench/run.py).

Usage: ``.venv/bin/python bench/profile_terrain.py [--sequence static|drive] [--scans N]
[--top K]``; prints the functions with the most cumulative and own time over the sequence
(scans from bench/terrain_scans.py; the first 5 warm the state up and are not profiled).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from terrain_scans import load_sequences
from trailmap.runtime import tune_allocator
from trailmap.terrain.analysis import TerrainAnalyzer
from trailmap.terrain.params import TerrainParams


def main() -> None:
    tune_allocator()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", choices=("static", "drive"), default="static")
    ap.add_argument("--scans", type=int, default=30)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--cmu-compat", action="store_true")
    args = ap.parse_args()
    seq = load_sequences(args.scans + 5)[args.sequence]
    an = TerrainAnalyzer(TerrainParams(cmu_compat=args.cmu_compat))
    for i in range(5):
        an.process(seq.points[i], seq.poses[i], seq.stamps_ns[i])
    prof = cProfile.Profile(time.process_time)  # CPU time: the machine is shared
    c0 = time.process_time()
    prof.enable()
    for i in range(5, len(seq)):
        an.process(seq.points[i], seq.poses[i], seq.stamps_ns[i])
    prof.disable()
    n = len(seq) - 5
    print(f"{args.sequence}: {n} scans, {sum(len(p) for p in seq.points) / len(seq):.0f} "
          f"points/scan, {(time.process_time() - c0) / n * 1e3:.1f} ms CPU/scan (profiled)")
    st = pstats.Stats(prof)
    st.sort_stats("tottime").print_stats(args.top)


if __name__ == "__main__":
    main()
