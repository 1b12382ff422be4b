"""Benchmark of the terrain analysis on a synthetic HDL-32E scan stream (self-contained).

Scans: 32 rings from +10.67 deg to -30.67 deg, 0.16 deg azimuth steps (72 000 rays), cast
analytically (no Open3D) against a procedural heightfield, rock boxes on and beside the trail and
two vegetation walls along it; the sensor rides 0.75 m above the ground, driving +x at 1 m/s,
10 Hz. Points are given to :class:`TerrainAnalyzer` in the map frame (a registered scan).

Usage: ``.venv/bin/python bench/bench_terrain.py [--quick] [--minutes M]``; prints a table and
writes ``bench/results/terrain.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from trailmap.runtime import tune_allocator
from trailmap.terrain.analysis import TerrainAnalyzer
from trailmap.terrain.params import TerrainParams

RATE_HZ = 10.0
SPEED = 1.0  # m/s
SENSOR_HEIGHT = 0.75  # m above ground
MAX_RANGE = 100.0  # m
WALL_Y = 6.0  # m, vegetation walls at y = +-WALL_Y
WALL_TOP = 4.0  # m above z = 0


def terrain_z(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Procedural ground height (m) at map (x, y)."""
    return (
        0.35 * np.sin(0.21 * x) * np.cos(0.13 * y)
        + 0.08 * np.sin(1.3 * x + 0.7 * y)
        + 0.04 * np.cos(2.9 * y - 0.4 * x)
    )


def make_rocks(length: float, rng: np.random.Generator) -> np.ndarray:
    """(K, 6) axis-aligned boxes (xmin, ymin, zmin, xmax, ymax, zmax) along the drive."""
    xs = np.arange(-20.0, length + 40.0, 2.5) + rng.uniform(-1.0, 1.0, size=None)
    n = len(xs)
    cx = xs + rng.uniform(-1.0, 1.0, n)
    cy = rng.uniform(-5.0, 5.0, n)
    sx = rng.uniform(0.2, 1.2, n)
    sy = rng.uniform(0.2, 1.2, n)
    hz = rng.uniform(0.1, 0.8, n)
    z0 = terrain_z(cx, cy) - 0.1
    return np.stack([cx - sx / 2, cy - sy / 2, z0, cx + sx / 2, cy + sy / 2, z0 + 0.1 + hz], 1)


class HDL32Scanner:
    """Analytic ray casting of an HDL-32E-like sensor (sensor axes = map axes)."""

    def __init__(self, rocks: np.ndarray, noise: float, rng: np.random.Generator) -> None:
        elev = np.radians(np.linspace(10.67, -30.67, 32))
        azim = np.radians(np.arange(0.0, 360.0, 0.16))
        self.n_az = len(azim)
        ce, se = np.cos(elev), np.sin(elev)
        # (n_az, 32) ray directions, column-major like the sensor fires.
        self.dx = (np.cos(azim)[:, None] * ce[None, :]).reshape(-1)
        self.dy = (np.sin(azim)[:, None] * ce[None, :]).reshape(-1)
        self.dz = np.broadcast_to(se[None, :], (self.n_az, 32)).reshape(-1).copy()
        self.azim = azim
        self.rocks = rocks
        self.noise = noise
        self.rng = rng

    def scan(self, o: np.ndarray) -> np.ndarray:
        """(N, 3) map-frame returns of one turn from sensor origin ``o``."""
        dx, dy, dz = self.dx, self.dy, self.dz
        n = len(dx)
        t = np.full(n, np.inf)
        # Ground: fixed-point iterations of t = (oz - h(o + t d)) / -dz on downward rays.
        down = dz < -1e-3
        td = (o[2] - terrain_z(np.full(1, o[0]), np.full(1, o[1]))[0]) / -dz[down]
        for _ in range(2):
            hx = o[0] + td * dx[down]
            hy = o[1] + td * dy[down]
            td = np.maximum((o[2] - terrain_z(hx, hy)) / -dz[down], 0.3)
        t[down] = td
        ground_hit = down.copy()
        # Vegetation walls (vertical planes y = +-WALL_Y, with gaps every 10 m).
        for wy in (WALL_Y, -WALL_Y):
            side = dy * (wy - o[1]) > 1e-9  # rays heading towards this wall
            tw = np.full(n, np.inf)
            tw[side] = (wy - o[1]) / dy[side]
            hx = o[0] + np.where(side, tw, 0.0) * dx
            hz = o[2] + np.where(side, tw, 0.0) * dz
            hit = side & (hz < WALL_TOP) & (np.mod(hx, 10.0) > 1.5) & (tw < t)
            t[hit] = tw[hit]
            ground_hit[hit] = False
        # Rocks: slab test, only on the azimuth columns that can see each rock.
        near = self.rocks[
            (np.abs(self.rocks[:, 0] - o[0]) < 25.0) & (np.abs(self.rocks[:, 1] - o[1]) < 25.0)
        ]
        for b in near:
            corners = np.array([[b[0], b[1]], [b[0], b[4]], [b[3], b[1]], [b[3], b[4]]]) - o[:2]
            ang = np.arctan2(corners[:, 1], corners[:, 0])
            ref = ang[0]
            rel = np.mod(ang - ref + np.pi, 2 * np.pi) - np.pi
            lo, hi = ref + rel.min(), ref + rel.max()
            c0 = int(np.floor(np.mod(lo, 2 * np.pi) / np.radians(0.16)))
            nc = int(np.ceil((hi - lo) / np.radians(0.16))) + 2
            cols = np.mod(np.arange(c0, c0 + nc), self.n_az)
            idx = (cols[:, None] * 32 + np.arange(32)[None, :]).reshape(-1)
            d = np.stack([dx[idx], dy[idx], dz[idx]], 1)
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / d
                t1 = (b[:3] - o) * inv
                t2 = (b[3:] - o) * inv
            tmin = np.nanmax(np.minimum(t1, t2), axis=1)
            tmax = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tmax >= np.maximum(tmin, 0.0)) & (tmin > 0) & (tmin < t[idx])
            t[idx[hit]] = tmin[hit]
            ground_hit[idx[hit]] = False
        ok = t < MAX_RANGE
        pts = np.stack([o[0] + t[ok] * dx[ok], o[1] + t[ok] * dy[ok], o[2] + t[ok] * dz[ok]], 1)
        # Ground hits lie exactly on the heightfield (the iteration is approximate).
        on_ground = ground_hit[ok]
        pts[on_ground, 2] = terrain_z(pts[on_ground, 0], pts[on_ground, 1])
        if self.noise > 0:
            pts += self.rng.normal(0.0, self.noise, pts.shape)
        return pts


def run(minutes: float, seed: int = 0) -> dict:
    """Drive for ``minutes`` and time every :meth:`TerrainAnalyzer.process` call."""
    rng = np.random.default_rng(seed)
    n_scans = round(minutes * 60 * RATE_HZ)
    length = n_scans / RATE_HZ * SPEED
    scanner = HDL32Scanner(make_rocks(length, rng), noise=0.01, rng=rng)
    analyzer = TerrainAnalyzer(TerrainParams())
    times = np.empty(n_scans)
    cpu = np.empty(n_scans)
    n_in = np.empty(n_scans, dtype=np.int64)
    n_out = np.empty(n_scans, dtype=np.int64)
    n_stored = np.empty(n_scans, dtype=np.int64)
    gen_s = 0.0
    for i in range(n_scans):
        x = i / RATE_HZ * SPEED
        o = np.array([x, 0.0, float(terrain_z(np.array([x]), np.array([0.0]))[0]) + SENSOR_HEIGHT])
        pose = np.eye(4)
        pose[:3, 3] = o
        t0 = time.perf_counter()
        pts = scanner.scan(o)
        t1 = time.perf_counter()
        c1 = time.process_time()
        out = analyzer.process(pts, pose, int(i * 1e9 / RATE_HZ))
        cpu[i] = (time.process_time() - c1) * 1e3
        t2 = time.perf_counter()
        gen_s += t1 - t0
        times[i] = (t2 - t1) * 1e3
        n_in[i], n_out[i] = len(pts), len(out)
        n_stored[i] = len(analyzer.stored_points()[1])
    per_min = int(60 * RATE_HZ)
    first = slice(0, min(per_min, n_scans))
    last = slice(max(n_scans - per_min, 0), n_scans)
    return {
        "scans": n_scans,
        "minutes": minutes,
        "points_per_scan_mean": float(n_in.mean()),
        "stored_points_mean": float(n_stored.mean()),
        "output_points_mean": float(n_out.mean()),
        "median_ms": float(np.median(times)),
        "p90_ms": float(np.percentile(times, 90)),
        "max_ms": float(times.max()),
        "first_minute_median_ms": float(np.median(times[first])),
        "last_minute_median_ms": float(np.median(times[last])),
        "cpu_median_ms": float(np.median(cpu)),
        "cpu_first_minute_median_ms": float(np.median(cpu[first])),
        "cpu_last_minute_median_ms": float(np.median(cpu[last])),
        "stored_points_first_minute_mean": float(n_stored[first].mean()),
        "stored_points_last_minute_mean": float(n_stored[last].mean()),
        "load_average_1min_at_end": _loadavg(),
        "scan_generation_ms_mean": gen_s / n_scans * 1e3,
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "numpy": np.__version__,
    }


def _fig(metric: str, value, unit: str, target: str = "", ok: bool | None = None) -> dict:
    """One row for bench/run.py's table."""
    v = round(value, 2) if isinstance(value, float) else value
    return {"metric": metric, "value": v, "unit": unit, "target": target, "ok": ok}


def _loadavg() -> float | None:
    """1-minute load average (other processes share the CPUs), None where unknown."""
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def main() -> None:
    tune_allocator()  # as the trailmap command line does
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a 20 s drive instead of 10 minutes")
    ap.add_argument("--minutes", type=float, default=10.0, help="drive duration (default 10)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "terrain.json")
    args = ap.parse_args()
    minutes = 1.0 / 3.0 if args.quick else args.minutes
    res = run(minutes, args.seed)
    rows = [
        ("scans", f"{res['scans']}"),
        ("points / scan (mean)", f"{res['points_per_scan_mean']:.0f}"),
        ("stored points (mean)", f"{res['stored_points_mean']:.0f}"),
        ("output points (mean)", f"{res['output_points_mean']:.0f}"),
        ("median ms / scan (wall)", f"{res['median_ms']:.1f}"),
        ("p90 ms / scan (wall)", f"{res['p90_ms']:.1f}"),
        ("first-minute median ms (wall)", f"{res['first_minute_median_ms']:.1f}"),
        ("last-minute median ms (wall)", f"{res['last_minute_median_ms']:.1f}"),
        ("median ms / scan (CPU)", f"{res['cpu_median_ms']:.1f}"),
        (
            "first / last minute (CPU)",
            f"{res['cpu_first_minute_median_ms']:.1f} / {res['cpu_last_minute_median_ms']:.1f}",
        ),
        ("load average at end", f"{res['load_average_1min_at_end']}"),
        ("scan generation ms (mean)", f"{res['scan_generation_ms_mean']:.1f}"),
    ]
    w = max(len(a) for a, _ in rows)
    print(f"terrain analysis, synthetic HDL-32E, {res['minutes']:.2f} min at 1 m/s")
    for a, b in rows:
        print(f"  {a:<{w}}  {b:>10}")
    drift = res["last_minute_median_ms"] / res["first_minute_median_ms"]
    res["figures"] = [
        _fig("median per scan (wall)", res["median_ms"], "ms", "<= 30", res["median_ms"] <= 30),
        _fig(
            "median per scan (CPU)", res["cpu_median_ms"], "ms", "<= 30", res["cpu_median_ms"] <= 30
        ),
        _fig("first-minute median (wall)", res["first_minute_median_ms"], "ms"),
        _fig("last-minute median (wall)", res["last_minute_median_ms"], "ms"),
        _fig("last / first minute", drift, "", "flat (<= 1.2)", drift <= 1.2),
        _fig("points per scan", res["points_per_scan_mean"], ""),
        _fig("load average at end", res["load_average_1min_at_end"], ""),
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
