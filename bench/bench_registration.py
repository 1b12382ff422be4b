"""Benchmark of the registration stage against the simulator's ground truth (issue 17).

For each recording (``trailmap simulate`` output with its ``.groundtruth/``): the terrain stage
runs once and its results are cached (``--cache``, one ``.npz`` per recording, keyed by the
recording's size and mtime); then, per estimator (off = odometry only, point-to-point (the
paper's), point-to-plane, gicp), ``run_registration_stage`` registers every terrain cloud and
the bench reports

* APE / RPE (translation and rotation, evo definitions: trailmap.evaluation.trajectory) of the
  registered base_link trajectory (correction · odometry pose) at the terrain stamps, against
  the true trajectory;
* the map surface error: median / p95 |dz| to the true bare ground of the lowest voxel mean
  (0.1 m voxels) per 0.2 m cell of all registered LiDAR sweeps (``TerrainResult.scan``: single
  sweeps, as the camera's points that build-map fuses are single frames; the lowest per cell
  is the ground under canopy and leaves) — the figure the targets use — and, for
  information, of all registered terrain clouds (each a rolling accumulation of seconds of
  scans placed by the drifting odometry, so it is smeared by the drift of its window whatever
  the registration does);
* registration time per scan: the stage's wall clock per cloud (ms, ``run_registration_stage``,
  with the voxel means, the map normals and the map update) and the matcher's CPU and wall
  time per ICP run (``icp_refine``: the matcher itself, the correspondences, the degeneracy
  projection and the checks; ms, one thread);
* the 1-minute load average before and after each estimator (the machine is shared).

Estimators: the Open3D ones (``point_to_plane`` is the default) and the other matchers of
``RegistrationParams.matcher`` (small_gicp GICP / VGICP, KISS-ICP), each from the same odometry
guess, source sample and target submap; all of them run on each recording one after the other
in the same process, so their times are comparable (a matcher whose package is missing is
left out with a note).

Recordings: ``--recordings`` (files) or, by default, ``--generate``: the drift levels × routes ×
durations below, simulated once into ``--data`` (minutes each on a small machine). The drift
levels are sim configs (configs/sim/ format): x1 = the built-in odometry drift; x5 / x20 = the
random walks ×5 / ×20, the heading error integrated along the path (``yaw_about: path``) and a
heading bias of 0.5 / 2 deg/min. Cameras are reduced (64x36 at 1 Hz): the bench reads only the
LiDAR and odometry.

Usage: ``.venv/bin/python bench/bench_registration.py [--quick] [--recordings A.mcap ...]
[--estimators NAME ...]``; prints a table (and a Markdown one per estimator and drive) and
writes ``bench/results/registration.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trailmap.evaluation.trajectory import evaluate_trajectory, lowest_per_cell, surface_error
from trailmap.mapping import registration as registration_module
from trailmap.mapping.global_map import VoxelPoints
from trailmap.mapping.matchers import missing_package
from trailmap.mapping.params import RegistrationParams
from trailmap.mapping.registration import (
    run_registration_stage,
    systematic_correction_warnings,
)
from trailmap.sim.truth import load_ground_truth
from trailmap.terrain.stage import TerrainResult
from trailmap.types import TerrainCloud

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
DRIFT = {
    "x1": {},
    "x5": {"drift_scale": 5, "yaw_about": "path", "yaw_bias_deg_per_min": 0.5},
    "x20": {"drift_scale": 20, "yaw_about": "path", "yaw_bias_deg_per_min": 2.0},
}
SEEDS = {"path1": 401, "path2": 402}
MAP_VOXEL_M = 0.1
GROUND_CELL_M = 0.2


@dataclass
class TerrainRun:
    """Cached terrain results of one recording and the odometry base poses at their stamps."""

    name: str
    results: list[TerrainResult]
    base_poses: np.ndarray  # (N, 4, 4) base_link in the odometry frame at the result stamps


def _sim_yaml(level: str) -> str:
    lines = ["camera: {width: 64, height: 36, rate_hz: 1}"]
    if DRIFT[level]:
        items = ", ".join(f"{k}: {v}" for k, v in DRIFT[level].items())
        lines.append(f"odometry: {{{items}}}")
    return "\n".join(lines) + "\n"


def generate(data: Path, route: str, duration: float, level: str) -> Path:
    """Simulate one bench recording (if missing) and return its path."""
    out = data / f"{route}_{duration:g}_{level}.mcap"
    if out.exists() and (data / f"{out.stem}.groundtruth").is_dir():
        return out
    data.mkdir(parents=True, exist_ok=True)
    cfg = data / f"sim_{level}.yaml"
    cfg.write_text(_sim_yaml(level))
    exe = Path(sys.executable).parent / "trailmap"
    subprocess.run([str(exe), "simulate", "--route", route, "--seed", str(SEEDS[route]),
                    "--duration", str(duration), "--sim-config", str(cfg), "--out", str(out)],
                   check=True, stdout=subprocess.DEVNULL)
    return out


def load_terrain(recording: Path, cache_dir: Path) -> TerrainRun:
    """Terrain results of ``recording`` (cached in ``cache_dir``: the points only, float32;
    height and Cg are zeros, registration does not read them)."""
    from trailmap.config import PipelineConfig
    from trailmap.pipeline import Pipeline
    from trailmap.robot import load_profile

    st = recording.stat()
    cache = cache_dir / f"{recording.stem}.{st.st_size}.{int(st.st_mtime)}.terrain-v2.npz"
    if not cache.exists():
        robot = load_profile()
        stamps, points, poses, n_points, scans = [], [], [], [], []

        def keep(r: TerrainResult) -> None:
            # copies (float32: mm at 100 km), so no buffer of the analyser is held
            stamps.append(r.stamp_ns)
            points.append(np.array(r.cloud.points, dtype=np.float32))
            poses.append(np.array(r.sensor_pose))
            n_points.append(r.n_points)
            scans.append(np.array(r.scan, dtype=np.float32))

        with Pipeline(PipelineConfig()) as pipe:  # a throwaway stage cache
            pipe.terrain(recording, None, truth=False, on_result=keep)
        cache_dir.mkdir(parents=True, exist_ok=True)
        np.savez(cache, stamps=np.array(stamps, np.int64),
                 sizes=np.array([len(p) for p in points], np.int64),
                 points=np.concatenate(points), sensor_pose=np.stack(poses),
                 t_base_sensor=robot.extrinsics()["velodyne"],
                 n_points=np.array(n_points, np.int64),
                 scan_sizes=np.array([len(p) for p in scans], np.int64),
                 scans=np.concatenate(scans))
        del points
    z = np.load(cache)
    bounds = np.concatenate([[0], np.cumsum(z["sizes"])])
    sb = np.concatenate([[0], np.cumsum(z["scan_sizes"])])
    all_points, all_scans = z["points"], z["scans"]
    results = []
    for k, stamp in enumerate(z["stamps"]):
        pts = all_points[bounds[k]:bounds[k + 1]]
        zeros = np.zeros(len(pts), np.float32)  # height and Cg: not used by registration
        cloud = TerrainCloud(int(stamp), "map", pts, zeros)
        results.append(TerrainResult(int(stamp), cloud, zeros, z["sensor_pose"][k], True,
                                     False, int(z["n_points"][k]),
                                     scan=all_scans[sb[k]:sb[k + 1]]))
    base = z["sensor_pose"] @ np.linalg.inv(z["t_base_sensor"])
    return TerrainRun(recording.stem, results, base)


@contextmanager
def timed_matcher() -> Iterator[tuple[list[float], list[float]]]:
    """CPU and wall seconds of each ``icp_refine`` call of the registration stage inside the
    block (lists filled as it runs)."""
    original = registration_module.icp_refine
    cpu: list[float] = []
    wall: list[float] = []

    def timed(*args, **kwargs):
        c, w = time.process_time(), time.perf_counter()
        out = original(*args, **kwargs)
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
        return out

    registration_module.icp_refine = timed
    try:
        yield cpu, wall
    finally:
        registration_module.icp_refine = original


def evaluate(run: TerrainRun, truth, params: RegistrationParams, label: str) -> dict:
    """Register ``run`` with ``params`` and evaluate against ``truth``."""
    corrections, times, regs = [], [], []
    load_before = os.getloadavg()[0]
    with timed_matcher() as (matcher_cpu, matcher_wall):
        t_prev = time.perf_counter()
        for reg in run_registration_stage(run.results, params):
            now = time.perf_counter()
            times.append(now - t_prev)
            corrections.append(reg.correction)
            regs.append(reg)
            t_prev = time.perf_counter()
    load_after = os.getloadavg()[0]
    c = np.stack(corrections)
    poses = c @ run.base_poses
    stamps = np.array([r.stamp_ns for r in run.results], np.int64)
    traj = evaluate_trajectory(label, stamps, poses, truth.trajectory)
    vox, vox_terrain = VoxelPoints(MAP_VOXEL_M), VoxelPoints(MAP_VOXEL_M)
    for corr, res in zip(c, run.results, strict=True):
        vox.add(res.scan @ corr[:3, :3].T + corr[:3, 3])
        vox_terrain.add(res.cloud.points @ corr[:3, :3].T + corr[:3, 3])
    surf = surface_error(label, lowest_per_cell(vox.means(), GROUND_CELL_M), truth.raster)
    surf_terrain = surface_error(label, vox_terrain.means(), truth.raster)
    accepted = sum(r.accepted for r in regs)
    ran = [t for t, r in zip(times, regs, strict=True) if r.ran_icp]
    return {
        "estimator": label,
        "trajectory": traj.as_dict(),
        "surface": surf.as_dict(),
        "surface_terrain_clouds": surf_terrain.as_dict(),
        "accepted": accepted,
        "scans": len(regs),
        "ms_per_scan": 1000 * float(np.mean(ran)) if ran else 0.0,
        "ms_per_scan_p95": 1000 * float(np.percentile(ran, 95)) if ran else 0.0,
        "matcher_cpu_ms": 1000 * float(np.mean(matcher_cpu)) if matcher_cpu else 0.0,
        "matcher_wall_ms": 1000 * float(np.mean(matcher_wall)) if matcher_wall else 0.0,
        "matcher_calls": len(matcher_cpu),
        "load_1min": [round(load_before, 2), round(load_after, 2)],
        "warnings": systematic_correction_warnings(regs, run.base_poses),
        "lines": traj.lines() + surf.lines(),
    }


ESTIMATORS = {
    "off": RegistrationParams(enabled=False),
    # the paper's scheme: point-to-point of the terrain cloud, every accepted step whole, no
    # degeneracy projection
    "point_to_point_paper": RegistrationParams(
        estimator="point_to_point", source="terrain", voxel_size_m=0.2, min_constraint=0.0,
        icp_sigma_m=0.0, icp_sigma_deg=0.0, icp_sigma_xy_m=0.0, icp_sigma_yaw_deg=0.0),
    # the previous default: point-to-plane of the terrain cloud
    "point_to_plane_terrain": RegistrationParams(
        estimator="point_to_plane", source="terrain", voxel_size_m=0.2, icp_sigma_xy_m=0.03,
        icp_sigma_yaw_deg=0.3),
    "point_to_point": RegistrationParams(estimator="point_to_point"),
    "point_to_plane": RegistrationParams(estimator="point_to_plane"),
    "gicp": RegistrationParams(estimator="gicp"),
    # the other libraries, from the same guess, source and target as point_to_plane
    "small_gicp_gicp": {"matcher": "small_gicp_gicp"},
    "small_gicp_vgicp": {"matcher": "small_gicp_vgicp"},
    "kiss_icp": {"matcher": "kiss_icp"},
}
LABELS = {"point_to_plane": "Open3D point-to-plane (default)",
          "small_gicp_gicp": "small_gicp GICP", "small_gicp_vgicp": "small_gicp VGICP",
          "kiss_icp": "KISS-ICP", "off": "odometry only"}


def estimator_params(name: str) -> RegistrationParams | str:
    """The parameters of estimator ``name``, or why it cannot run here (a missing package)."""
    spec = ESTIMATORS[name]
    if isinstance(spec, RegistrationParams):
        return spec
    reason = missing_package(spec["matcher"])
    return reason if reason else RegistrationParams(**spec)


def markdown(runs: dict[str, dict]) -> str:
    """One Markdown row per drive and estimator: APE (m), surface median / p95 (cm), the
    matcher's CPU ms per ICP run and the stage's wall ms per scan."""
    lines = ["| drive | estimator | APE | surface median / p95 | matcher CPU per scan "
             "| stage wall per scan |", "|---|---|---|---|---|---|"]
    for drive, rows in runs.items():
        name = drive.replace("_", " ", 1).replace("_", " s ×").replace("x", "", 1)
        for est, r in rows.items():
            ape = r["trajectory"]["ape_translation_m"]["mean"]
            s = r["surface"]
            cpu = f"{r['matcher_cpu_ms']:.1f} ms" if r["matcher_calls"] else ""
            wall = f"{r['ms_per_scan']:.1f} ms" if r["matcher_calls"] else ""
            lines.append(f"| {name} | {LABELS.get(est, est)} | {ape:.3f} m | "
                         f"{100 * s['median_m']:.1f} / {100 * s['p95_m']:.1f} cm | {cpu} | "
                         f"{wall} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="60 s drives of path1 only")
    ap.add_argument("--recordings", nargs="*", type=Path, help="use these recordings")
    ap.add_argument("--data", type=Path, default=REPO / "out" / "bench_registration")
    ap.add_argument("--cache", type=Path, default=REPO / "out" / "bench_registration" / "cache")
    ap.add_argument("--estimators", nargs="*", choices=list(ESTIMATORS),
                    default=list(ESTIMATORS))
    ap.add_argument("--out", type=Path, default=RESULTS / "registration.json")
    args = ap.parse_args()

    if args.recordings:
        recordings = list(args.recordings)
    else:
        routes = ["path1"] if args.quick else ["path1", "path2"]
        durations = [60.0] if args.quick else [60.0, 160.0]
        recordings = [generate(args.data, r, d, lv) for d in durations for lv in DRIFT
                      for r in routes]
    out: dict = {"machine": f"{platform.node()} ({platform.processor() or platform.machine()})",
                 "cpus": os.cpu_count(), "load_1min_start": round(os.getloadavg()[0], 2),
                 "note": "timings on a shared, loaded 2-core machine", "runs": {}, "figures": [],
                 "skipped": {}}
    params = {}
    for name in args.estimators:
        p = estimator_params(name)
        if isinstance(p, str):
            print(f"{name}: left out: {p}")
            out["skipped"][name] = p
        else:
            params[name] = p
    for rec in recordings:
        truth = load_ground_truth(rec)
        run = load_terrain(rec, args.cache)
        rows = {}
        for name, p in params.items():
            rows[name] = evaluate(run, truth, p, name)
            r = rows[name]
            t, s, st = r["trajectory"], r["surface"], r["surface_terrain_clouds"]
            print(f"{rec.stem:>16} {name:>22}: APE {t['ape_translation_m']['mean']:.3f} m "
                  f"(z {t['ape_vertical_m']['mean']:.3f}) rot "
                  f"{t['ape_rotation_deg']['mean']:.2f} deg, RPE/1m "
                  f"{t['rpe_translation_m']['mean']:.3f} m; surface median {s['median_m']:.3f}"
                  f" p95 {s['p95_m']:.3f} m (terrain clouds {st['median_m']:.3f} / "
                  f"{st['p95_m']:.3f}); {r['accepted']}/{r['scans']} accepted, "
                  f"{r['ms_per_scan']:.1f} ms/scan, matcher {r['matcher_cpu_ms']:.1f} CPU ms "
                  f"/ {r['matcher_wall_ms']:.1f} wall ms; load {r['load_1min'][0]:.2f} → "
                  f"{r['load_1min'][1]:.2f}", flush=True)
            for w in r["warnings"]:
                print(f"{'':>34}warning: {w}")
        out["runs"][rec.stem] = rows
        out["figures"].extend(_figures(rec.stem, rows))
        out["load_1min_end"] = round(os.getloadavg()[0], 2)
        out["table_md"] = markdown(out["runs"])
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1))  # after each recording: partial results
    print(out.get("table_md", ""))
    print(f"load average (1 min): {out['load_1min_start']} at the start, "
          f"{out.get('load_1min_end')} at the end, {os.cpu_count()} CPUs")
    return 0


def _figures(name: str, rows: dict) -> list[dict]:
    """The issue's targets, per estimator against odometry only (``off``): drift-free (x1)
    surface median and p95 within +10 % of odometry's; drifted (x5, x20) APE (translation,
    mean) and surface median and p95 lowered by >= 30 %; time per scan <= 40 ms for the
    default estimator (the others' times are information); the matcher's CPU per ICP run
    <= 10 ms for each."""
    if "off" not in rows:
        return []
    default = RegistrationParams().estimator
    off = rows["off"]
    drifted = not name.endswith("_x1")
    figs = []
    for est, reg in rows.items():
        if est == "off":
            continue
        for key in ("median_m", "p95_m"):
            a, b = off["surface"][key], reg["surface"][key]
            if drifted:
                figs.append({"metric": f"{name} {est} surface {key} lowered",
                             "value": round(1 - b / a, 3), "unit": "", "target": ">= 0.30",
                             "ok": bool(b <= 0.7 * a)})
            else:
                figs.append({"metric": f"{name} {est} surface {key} reg/odom",
                             "value": round(b / a, 3), "unit": "", "target": "<= 1.10",
                             "ok": bool(b <= 1.1 * a)})
        a = off["trajectory"]["ape_translation_m"]["mean"]
        b = reg["trajectory"]["ape_translation_m"]["mean"]
        if drifted:
            figs.append({"metric": f"{name} {est} APE lowered", "value": round(1 - b / a, 3),
                         "unit": "", "target": ">= 0.30", "ok": bool(b <= 0.7 * a)})
        else:
            figs.append({"metric": f"{name} {est} APE reg/odom", "value": round(b / a, 3),
                         "unit": "", "target": "(info)", "ok": None})
        ms = round(reg["ms_per_scan"], 1)
        figs.append({"metric": f"{name} {est} time per scan", "value": ms, "unit": "ms",
                     "target": "<= 40" if est == default else "(info)",
                     "ok": bool(ms <= 40) if est == default else None})
        cpu = round(reg["matcher_cpu_ms"], 1)
        figs.append({"metric": f"{name} {est} matcher CPU per scan", "value": cpu,
                     "unit": "ms", "target": "<= 10", "ok": bool(cpu <= 10)})
    return figs


if __name__ == "__main__":
    raise SystemExit(main())
