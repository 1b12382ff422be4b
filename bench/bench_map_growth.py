"""Benchmark of the voxel stores on a drive that keeps reaching new ground: the registration map
(``VoxelPoints``, 0.4 m voxel means of every registered scan sample) and the global map
(``GlobalMap``, 0.1 m voxels of every fused keyframe cloud), whose voxels grow with the mapped
area.

A straight drive of the synthetic HDL-32E of ``bench_terrain.py`` (+x at 1 m/s, 10 Hz,
heightfield, rocks, vegetation walls): the stores take a scan sample every 2 m (0.2 m voxel
means 1-25 m from the sensor, as the terrain stage keeps for registration) and a keyframe
cloud every 2 m (its points 0.5-6 m ahead within the camera's 110 degrees), then, at 0.1, 1 and
3.6 km (an hour's drive), 20 scans and keyframes at the full rate beyond: CPU ms of each add,
and of the registration map's ball query (the ICP target, 20 m). Two layouts of the stores'
sorted key index side by side, fed the same clouds: trailmap's (new keys in a small index of
their own, merged into the main one past 32·sqrt(n) keys) and a single sorted index that every
new key is inserted into (its copy grows with the map). Target: an add at 3.6 km within 10 %
of one at 0.1 km.

Usage: ``.venv/bin/python bench/bench_map_growth.py [--quick]`` (``--quick``: 0.1 and 0.5 km);
prints a table and writes ``bench/results/map_growth.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from bench_terrain import SENSOR_HEIGHT, HDL32Scanner, make_rocks, terrain_z
from tables import print_figures
from trailmap.geometry import voxel_means, voxel_means_around
from trailmap.mapping.fusion import FusedCloud
from trailmap.mapping.global_map import GlobalMap, VoxelPoints

BENCH = Path(__file__).resolve().parent
FILL_STEP_M = 2.0
TIMED = 20  # full-rate scans and keyframes timed at each distance


class _OneIndex:
    """The single sorted index: the new keys' index is never merged, so it is the only one
    and each new key is inserted into all of it."""

    _NEW_MIN = sys.maxsize


class OneIndexPoints(_OneIndex, VoxelPoints):
    pass


class OneIndexMap(_OneIndex, GlobalMap):
    pass


def _keyframe(points: np.ndarray, o: np.ndarray, stamp: int, rng) -> FusedCloud:
    """A keyframe's fused cloud: the scan's points 0.5-6 m ahead of the camera (+x, 110 deg)."""
    d = points - o
    r = np.linalg.norm(d, axis=1)
    ahead = (r >= 0.5) & (r <= 6.0) & (np.abs(np.arctan2(d[:, 1], d[:, 0])) <= np.radians(55))
    p = points[ahead]
    n = len(p)
    return FusedCloud(stamp, stamp, "map", p, rng.choice(np.array([0, 2, 5], np.uint8), n),
                      rng.uniform(0, 1, n), rng.uniform(0, 1, n), np.zeros(n))


def run(distances_km: list[float], seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    length = 1e3 * max(distances_km) + 30.0
    scanner = HDL32Scanner(make_rocks(length, rng), noise=0.01, rng=rng)
    stores = {"trailmap": (VoxelPoints(0.4), GlobalMap(0.1)),
              "one index": (OneIndexPoints(0.4), OneIndexMap(0.1))}
    out: dict = {name: [] for name in stores}

    def scan_at(x: float) -> tuple[np.ndarray, np.ndarray]:
        o = np.array([x, 0.0, float(terrain_z(np.array([x]), np.array([0.0]))[0])
                      + SENSOR_HEIGHT])
        return o, scanner.scan(o)

    def add(name: str, o: np.ndarray, pts: np.ndarray, stamp: int, timed: dict | None) -> None:
        reg_map, global_map = stores[name]
        sample = voxel_means_around(pts, 0.2, o, 1.0, 25.0)
        cloud = _keyframe(pts, o, stamp, rng)
        c = time.process_time()
        reg_map.add(voxel_means(sample, 0.4))
        c1 = time.process_time()
        reg_map.within(o, 20.0)
        c2 = time.process_time()
        global_map.integrate(cloud)
        c3 = time.process_time()
        if timed is not None:
            timed["registration map add"].append(1e3 * (c1 - c))
            timed["registration map ball query"].append(1e3 * (c2 - c1))
            timed["global map integrate"].append(1e3 * (c3 - c2))

    x, stamp = 0.0, 0
    for km in sorted(distances_km):
        while x < 1e3 * km:  # the drive up to here, a cloud every FILL_STEP_M
            o, pts = scan_at(x)
            for name in stores:
                add(name, o, pts, stamp, None)
            x += FILL_STEP_M
            stamp += int(FILL_STEP_M * 1e9)
        for name in stores:
            timed = {"registration map add": [], "registration map ball query": [],
                     "global map integrate": []}
            for k in range(TIMED):  # then the full rate: 0.1 m a scan
                o, pts = scan_at(x + 0.1 * k)
                add(name, o, pts, stamp + int(k * 1e8), timed)
            reg_map, global_map = stores[name]
            out[name].append({"km": km, "registration map voxels": len(reg_map),
                              "global map voxels": len(global_map),
                              **{k: float(np.median(v)) for k, v in timed.items()}})
        x += 0.1 * TIMED
        stamp += int(TIMED * 1e8)
        print(f"{km:g} km: registration map {len(stores['trailmap'][0])} voxels, global map "
              f"{len(stores['trailmap'][1])}", flush=True)
    return out


def figures(res: dict) -> list[dict]:
    figs = []
    for name, rows in res.items():
        for r in rows:
            figs.append({"metric": f"{name}: at {r['km']:g} km (registration map "
                         f"{r['registration map voxels'] / 1e6:.2f} M voxels, global map "
                         f"{r['global map voxels'] / 1e6:.2f} M)",
                         "value": ", ".join(f"{k} {r[k]:.2f}" for k in (
                             "registration map add", "registration map ball query",
                             "global map integrate")), "unit": "CPU ms"})
        first, last = rows[0], rows[-1]
        for k in ("registration map add", "global map integrate"):
            ratio = last[k] / max(first[k], 1e-9)
            f = {"metric": f"{name}: {k}, {last['km']:g} km / {first['km']:g} km",
                 "value": round(ratio, 3)}
            if name == "trailmap":
                f.update(target="<= 1.1", ok=ratio <= 1.1)
            figs.append(f)
    return figs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="0.1 and 0.5 km")
    args = ap.parse_args()
    res = run([0.1, 0.5] if args.quick else [0.1, 1.0, 3.6])
    figs = figures(res)
    out = BENCH / "results"
    out.mkdir(exist_ok=True)
    (out / "map_growth.json").write_text(json.dumps({"runs": res, "figures": figs}, indent=1)
                                         + "\n")
    print_figures("voxel stores on a drive that keeps reaching new ground, CPU ms (median of "
                  f"{TIMED} full-rate adds)", figs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
