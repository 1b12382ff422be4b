"""Benchmark of the terrain analysis: CPU time per real-size HDL-32E scan, and a long drive.

Per-scan figures (the targets of issue 14: CMU's C++ node on this machine takes 16 ms per
69k-point scan with a static sensor and 61 ms on a fast drive of 0.5 m per scan; stretch 0.75x):
:meth:`TerrainAnalyzer.process` alone (no I/O), CPU time (``time.process_time``; the machine is
shared, wall time would measure the other users), median over the scans after a warm-up of
25 scans (the stored cloud fills up over the 2 s decay time), on two scan sources:

* ``recording``: scans of a simulator recording (~53-61k points; bench/terrain_scans.py),
  static (the densest turn again with fresh range noise) and every 5th scan (0.5 m per scan);
* ``synthetic``: the analytic HDL-32E below (~67k points), static and at 5 m/s (0.5 m per scan).

Long drive (``--minutes``, default 10): scans of the analytic HDL-32E (32 rings from +10.67 deg
to -30.67 deg, 0.16 deg azimuth steps, 72 000 rays), cast against a procedural heightfield, rock
boxes on and beside the trail and two vegetation walls along it; the sensor rides 0.75 m above
the ground, driving +x at 1 m/s, 10 Hz: time per scan in the first and the last minute.

Usage: ``.venv/bin/python bench/bench_terrain.py [--quick] [--minutes M] [--no-drive]``; prints
a table and writes ``bench/results/terrain.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from terrain_scans import load_sequences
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


TARGETS_MS = {"static": 16.0, "drive": 61.0}  # CMU's C++ node per 69k-point scan (issue 14)
STRETCH = 0.75
WARMUP = 25


def _cpu_per_scan(points, poses, stamps) -> tuple[float, float]:
    """Median and 90th percentile CPU ms of :meth:`TerrainAnalyzer.process` after the warm-up."""
    analyzer = TerrainAnalyzer(TerrainParams())
    cpu = []
    for i, (pts, pose, ns) in enumerate(zip(points, poses, stamps, strict=True)):
        c0 = time.process_time()
        analyzer.process(pts, pose, ns)
        if i >= WARMUP:
            cpu.append((time.process_time() - c0) * 1e3)
    return float(np.median(cpu)), float(np.percentile(cpu, 90))


def _synthetic(n_scans: int, step_m: float, seed: int = 0):
    """Scans of the analytic HDL-32E, the sensor moving ``step_m`` along +x per scan."""
    rng = np.random.default_rng(seed)
    scanner = HDL32Scanner(make_rocks(n_scans * step_m, rng), noise=0.01, rng=rng)
    points, poses = [], []
    for i in range(n_scans):
        x = i * step_m
        o = np.array([x, 0.0, float(terrain_z(np.array([x]), np.array([0.0]))[0]) + SENSOR_HEIGHT])
        pose = np.eye(4)
        pose[:3, 3] = o
        points.append(scanner.scan(o))
        poses.append(pose)
    return points, poses, [int(i * 1e9 / RATE_HZ) for i in range(n_scans)]


def per_scan(n_timed: int) -> dict:
    """CPU ms per scan, static and 0.5 m/scan, on recording and synthetic scans."""
    n = WARMUP + n_timed
    out: dict = {}
    seqs = load_sequences(n)
    for kind, seq in seqs.items():
        med, p90 = _cpu_per_scan(seq.points, seq.poses, seq.stamps_ns)
        out[f"recording_{kind}"] = {
            "scans_timed": len(seq) - WARMUP, "points_per_scan": float(np.mean(
                [len(p) for p in seq.points])), "step_m": seq.step_m,
            "cpu_median_ms": med, "cpu_p90_ms": p90}  # fmt: skip
    for kind, step in (("static", 0.0), ("drive", 0.5)):
        pts, poses, stamps = _synthetic(n, step)
        med, p90 = _cpu_per_scan(pts, poses, stamps)
        out[f"synthetic_{kind}"] = {
            "scans_timed": n - WARMUP, "points_per_scan": float(np.mean([len(p) for p in pts])),
            "step_m": step, "cpu_median_ms": med, "cpu_p90_ms": p90}  # fmt: skip
    return out


def main() -> None:
    tune_allocator()  # as the trailmap command line does
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a 20 s drive instead of 10 minutes")
    ap.add_argument("--minutes", type=float, default=10.0, help="drive duration (default 10)")
    ap.add_argument("--no-drive", action="store_true", help="per-scan figures only")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "terrain.json")
    args = ap.parse_args()
    load0 = _loadavg()
    scans = per_scan(15 if args.quick else 25)
    res: dict = {"per_scan": scans, "load_average_1min_at_start": load0,
                 "timing": "CPU time (time.process_time) of TerrainAnalyzer.process per scan, "
                 "median after a 25-scan warm-up; shared machine"}  # fmt: skip
    figures = []
    print("terrain analysis, CPU ms per scan (TerrainAnalyzer.process, shared machine)")
    for name, r in scans.items():
        kind = name.split("_", 1)[1]
        target = TARGETS_MS[kind]
        ok = r["cpu_median_ms"] <= target
        stretch = r["cpu_median_ms"] <= STRETCH * target
        print(f"  {name:<20} {r['points_per_scan']:>7.0f} pts  {r['step_m']:.2f} m/scan  "
              f"median {r['cpu_median_ms']:6.1f} ms  p90 {r['cpu_p90_ms']:6.1f} ms  "
              f"target {target:g} ({'met' if ok else 'NOT met'}), stretch "
              f"{STRETCH * target:g} ({'met' if stretch else 'not met'})")  # fmt: skip
        figures.append(_fig(f"{name} CPU per scan ({r['points_per_scan'] / 1e3:.0f}k points)",
                            r["cpu_median_ms"], "ms", f"<= {target:g}", ok))  # fmt: skip
        figures.append(_fig(f"{name} CPU per scan vs stretch", r["cpu_median_ms"], "ms",
                            f"<= {STRETCH * target:g}", stretch))  # fmt: skip
    if not args.no_drive:
        minutes = 1.0 / 3.0 if args.quick else args.minutes
        drive = run(minutes, args.seed)
        res.update(drive)
        rows = [
            ("scans", f"{drive['scans']}"),
            ("points / scan (mean)", f"{drive['points_per_scan_mean']:.0f}"),
            ("stored points (mean)", f"{drive['stored_points_mean']:.0f}"),
            ("output points (mean)", f"{drive['output_points_mean']:.0f}"),
            ("median ms / scan (wall)", f"{drive['median_ms']:.1f}"),
            ("median ms / scan (CPU)", f"{drive['cpu_median_ms']:.1f}"),
            (
                "first / last minute (CPU)",
                f"{drive['cpu_first_minute_median_ms']:.1f} / "
                f"{drive['cpu_last_minute_median_ms']:.1f}",
            ),
            ("load average at end", f"{drive['load_average_1min_at_end']}"),
        ]
        w = max(len(a) for a, _ in rows)
        print(f"long drive, synthetic HDL-32E, {drive['minutes']:.2f} min at 1 m/s")
        for a, b in rows:
            print(f"  {a:<{w}}  {b:>10}")
        drift = drive["cpu_last_minute_median_ms"] / drive["cpu_first_minute_median_ms"]
        figures += [
            _fig("long drive median per scan (CPU)", drive["cpu_median_ms"], "ms", "<= 30",
                 drive["cpu_median_ms"] <= 30),
            _fig("long drive first-minute median (CPU)", drive["cpu_first_minute_median_ms"],
                 "ms"),
            _fig("long drive last-minute median (CPU)", drive["cpu_last_minute_median_ms"], "ms"),
            _fig("long drive last / first minute (CPU)", drift, "", "flat (<= 1.2)",
                 drift <= 1.2),
        ]
    res["load_average_1min_at_end"] = _loadavg()
    figures.append(_fig("load average (1 min) at start / end",
                        f"{load0} / {res['load_average_1min_at_end']}", ""))  # fmt: skip
    res["figures"] = figures
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
