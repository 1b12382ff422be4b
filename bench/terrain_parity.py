"""Agreement of the terrain analysis with a model of CMU's node on a recorded drive (not timed).

The scans are bench/terrain_scans.py's ``drive`` sequence: every k-th de-skewed scan of
``data/samples/trail_p1.mcap`` (~0.5 m per scan, stamps 0.1 s apart; the drive starts ~60 m
from the map origin), what the terrain stage hands its analyser. Each scan goes through
:class:`TerrainAnalyzer` (default mode and ``cmu_compat``) and through
``tests/terrain_node_reference.py``'s :class:`NodeReference` (the node step by step, written
from terrain.md); per frame, the share of points the two outputs have in common
(:func:`agreement`: mutual nearest neighbours within 1 mm and 1 mm in height, over the larger
cloud), against the model with float64 positions and against the model with the scan's
points and the pose rounded to float32 as the node receives them. ``--start-at-origin``
translates scans and poses so that the drive starts at the map origin (x, y).

Usage: ``.venv/bin/python bench/terrain_parity.py [--frames 50] [--start-at-origin]``; prints
the worst, mean and pooled agreement and the frames below 99 %, and writes
``bench/results/terrain_parity.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))
sys.path.insert(0, str(BENCH.parent))

from tests.terrain_node_reference import NodeReference, agreement  # noqa: E402

from terrain_scans import load_sequences  # noqa: E402
from trailmap.terrain.analysis import TerrainAnalyzer  # noqa: E402
from trailmap.terrain.params import TerrainParams  # noqa: E402


def parity(frames: int, start_at_origin: bool) -> dict:
    """Per-frame agreement of default and cmu_compat mode with the node model."""
    seq = load_sequences(frames)["drive"]
    off = np.zeros(3)
    if start_at_origin:
        off[:2] = -seq.poses[0][:2, 3]
    modes = {"default": TerrainParams(), "cmu_compat": TerrainParams(cmu_compat=True)}
    analysers = {m: TerrainAnalyzer(p) for m, p in modes.items()}
    ref = NodeReference(TerrainParams())
    ref32 = NodeReference(TerrainParams(), float32_positions=True)
    rows: dict[str, list] = {m: [] for m in modes}
    rows32: dict[str, list] = {m: [] for m in modes}
    sizes: dict[str, list] = {m: [] for m in modes}
    n_ref = []
    for pts, pose, ns in zip(seq.points, seq.poses, seq.stamps_ns, strict=True):
        pts = pts + off
        pose = pose.copy()
        pose[:3, 3] += off
        expect = ref.process(pts, pose, ns)
        expect32 = ref32.process(pts, pose, ns)
        n_ref.append(len(expect))
        for m, an in analysers.items():
            out = an.process(pts, pose, ns)
            rows[m].append(agreement(out.points, out.height, expect[:, :3], expect[:, 3]))
            rows32[m].append(agreement(out.points, out.height, expect32[:, :3], expect32[:, 3]))
            sizes[m].append(len(out))
    res: dict = {"frames": len(seq), "step_m": seq.step_m, "start_at_origin": start_at_origin,
                 "first_pose_xy": (seq.poses[0][:2, 3] + off[:2]).tolist(),
                 "reference_points_mean": float(np.mean(n_ref))}  # fmt: skip
    nr = np.asarray(n_ref, dtype=float)
    for m in modes:
        a = np.asarray(rows[m])
        n = np.asarray(sizes[m], dtype=float)
        res[m] = {"worst": float(a.min()), "mean": float(a.mean()),
                  "pooled": float((a * np.maximum(n, nr)).sum() / np.maximum(n, nr).sum()),
                  "frames_below_99": int((a < 0.99).sum()),
                  "max_point_deficit": float(((nr - n) / np.maximum(nr, 1)).max()),
                  "worst_vs_float32_positions": float(np.min(rows32[m])),
                  "mean_vs_float32_positions": float(np.mean(rows32[m])),
                  "per_frame": a.round(5).tolist()}  # fmt: skip
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--start-at-origin", action="store_true")
    ap.add_argument("--out", type=Path, default=BENCH / "results" / "terrain_parity.json")
    args = ap.parse_args()
    res = parity(args.frames, args.start_at_origin)
    x, y = res["first_pose_xy"]
    print(f"terrain parity with the node model: {res['frames']} frames, "
          f"{res['step_m']:.2f} m/scan, first pose at ({x:.1f}, {y:.1f}) m")  # fmt: skip
    for m in ("default", "cmu_compat"):
        r = res[m]
        print(f"  {m:<10}  worst frame {100 * r['worst']:6.2f} %  mean {100 * r['mean']:6.2f} %"
              f"  pooled {100 * r['pooled']:6.2f} %  frames < 99 %: {r['frames_below_99']}"
              f"  largest point deficit {100 * r['max_point_deficit']:.1f} %")  # fmt: skip
        print(f"  {'':<10}  vs the model with float32 positions: worst frame "
              f"{100 * r['worst_vs_float32_positions']:6.2f} %  mean "
              f"{100 * r['mean_vs_float32_positions']:6.2f} %")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
