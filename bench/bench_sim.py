"""Simulation speed at full sensor rate and resolution (HDL-32E 10 Hz x ~70k points, ZED 2i
640x360 at 15 Hz, odometry 10 Hz), written to one MCAP: the real-time factor (higher is
better; target >= 1.0 on the 2-core reference machine)."""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from trailmap.robot import load_profile
from trailmap.sim.config import SimConfig, load_world
from trailmap.sim.record import Output, simulate
from trailmap.sim.world import build_world

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds")
    parser.add_argument("--quick", action="store_true", help="3 simulated seconds")
    args = parser.parse_args()
    seconds = 3.0 if args.quick else args.seconds
    t0 = time.perf_counter()
    world = build_world(load_world(ROOT / "configs" / "worlds" / "trail_park.yaml"))
    build_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        summary = simulate(
            world, SimConfig(), load_profile(), "path1", 1, seconds, [Output(out, "mcap")]
        )
        size_mb = out.stat().st_size / 1e6
    ratio = summary.loop_realtime_factor
    result = {
        "name": "simulation",
        "figures": [
            {
                "metric": "real-time factor, sensor loop (full rate)",
                "value": round(ratio, 3),
                "unit": "x",
                "target": ">= 1.0",
                "ok": ratio >= 1.0,
            },
            {
                "metric": "real-time factor incl. start-up + truth",
                "value": round(summary.realtime_factor, 3),
                "unit": "x",
            },
            {"metric": "simulated seconds", "value": summary.duration_s, "unit": "s"},
            {"metric": "wall time", "value": round(summary.wall_s, 2), "unit": "s"},
            {
                "metric": "LiDAR points per turn",
                "value": int(np.mean(summary.lidar_points)),
                "unit": "points",
            },
            {"metric": "world build", "value": round(build_s, 2), "unit": "s"},
            {
                "metric": "MCAP size per simulated second",
                "value": round(size_mb / seconds, 1),
                "unit": "MB/s",
            },
        ],
    }
    results = ROOT / "bench" / "results"
    results.mkdir(parents=True, exist_ok=True)
    (results / "sim.json").write_text(json.dumps(result, indent=1))
    for f in result["figures"]:
        print(f"{f['metric']:<36} {f['value']:>10} {f['unit']}")


if __name__ == "__main__":
    main()
