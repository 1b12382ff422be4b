"""Perception benchmark: CPU ms per RGB-D frame on one core, trailnet frames/s, semantic cloud.

- Real frames: the first ``--real-frames`` RGB-D frames (ZED 640x360) of the standard sample
  ``data/samples/trail_p1.mcap`` with their poses, through ``perceive_frame`` as build-map's
  camera branch runs it (the shipped model, torch and OpenCV on 1 thread): CPU ms per frame
  (``time.process_time``), segmentation and semantic cloud apart; target <= 40 ms in all.
- Synthetic: a random-weights trailnet at ``--threads`` threads (>= 15 frames/s for the full
  ``segment()``) and the semantic cloud of a synthetic 640x360 depth frame (<= 15 ms).

Writes bench/results/perception.json ({"figures": [...]} and the raw values).

    .venv/bin/python bench/bench_perception.py [--frames 30] [--real-frames 40]
"""

from __future__ import annotations

import os

# Idle OpenMP workers sleep instead of spinning: on a 2-core machine shared with other work,
# spinning torch threads otherwise stall each other (and the numpy code between forwards).
# Must be set before torch loads; override by exporting OMP_WAIT_POLICY=ACTIVE.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from trailmap.geometry import transform_from_rpy
from trailmap.perception.params import SemanticCloudParams
from trailmap.perception.segmenter import TrailnetSegmenter
from trailmap.perception.semantic_cloud import build_semantic_cloud
from trailmap.perception.trailnet import (
    build_model,
    count_parameters,
    make_checkpoint,
    save_checkpoint,
)
from trailmap.types import CameraIntrinsics

W, H = 640, 360
FPS_TARGET, MS_TARGET = 15.0, 15.0
FRAME_CPU_MS_TARGET = 40.0  # issue 14: perception per RGB-D frame on one core
ROOT = Path(__file__).resolve().parents[1]


def real_frames_cpu_ms(n: int) -> dict[str, float] | None:
    """CPU ms per frame (segmentation, semantic cloud, total) of the shipped model on the first
    ``n`` RGB-D frames of the standard sample, 1 torch/OpenCV thread; None without the sample."""
    import sys

    import cv2

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from profile_perception import load_frames
    from trailmap.perception.params import SegmenterParams
    from trailmap.perception.segmenter import make_segmenter

    log, model = ROOT / "data/samples/trail_p1.mcap", ROOT / "data/samples/models/trailnet.pt"
    if not log.exists() or not model.exists():
        return None
    threads = torch.get_num_threads(), cv2.getNumThreads()
    try:
        pairs, t_bc, sc = load_frames(log, n + 3)
        seg = make_segmenter(SegmenterParams(model=model, num_threads=1))
        for frame, _t_mb in pairs[:3]:  # warm-up
            s = seg.segment_frame(frame)
        c_seg = c_cloud = 0.0
        for frame, t_mb in pairs[3:]:
            c0 = time.process_time()
            s = seg.segment_frame(frame)
            c1 = time.process_time()
            build_semantic_cloud(frame.depth, s.labels, s.confidence, frame.intrinsics, t_bc,
                                 t_mb, frame.stamp_ns, sc)
            c_seg, c_cloud = c_seg + c1 - c0, c_cloud + time.process_time() - c1
    finally:
        torch.set_num_threads(threads[0])
        cv2.setNumThreads(threads[1])
    k = len(pairs) - 3
    return {"frames": k, "segment_cpu_ms": 1e3 * c_seg / k,
            "semantic_cloud_cpu_ms": 1e3 * c_cloud / k,
            "total_cpu_ms": 1e3 * (c_seg + c_cloud) / k}


def _median_s(fn, n: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def synthetic_scene(seed: int = 0):
    """ZED-like 640x360 depth (m) of sloped ground with tree trunks, 5 % invalid pixels."""
    k = np.array([[360.0, 0, 320], [0, 360.0, 180], [0, 0, 1]])
    t_bc = transform_from_rpy([0.3, 0.0, 0.75], 0.0, np.radians(12), 0.0)
    t_bc[:3, :3] = t_bc[:3, :3] @ np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - 320) / 360, (v - 180) / 360, np.ones((H, W))], -1) @ t_bc[:3, :3].T
    origin = t_bc[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(rays[..., 2] < -1e-3, -origin[2] / rays[..., 2], np.inf)
    depth_t = t_ground
    rng = np.random.default_rng(seed)
    for _ in range(8):  # vertical trunks: circles in x-y
        c = np.array([rng.uniform(1.5, 7.0), rng.uniform(-3, 3)])
        r = rng.uniform(0.1, 0.3)
        d = rays[..., :2]
        oc = origin[:2] - c
        a = (d * d).sum(-1)
        b = 2 * (d * oc).sum(-1)
        cc = (oc * oc).sum() - r * r
        disc = b * b - 4 * a * cc
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        depth_t = np.where((t > 0) & (t < depth_t), t, depth_t)
    depth = depth_t.astype(np.float32)  # ray has unit z in the optical frame: t == depth
    depth += rng.normal(0, 0.01, depth.shape).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = np.nan
    labels = rng.integers(0, 8, (H, W)).astype(np.uint8)
    conf = rng.random((H, W)).astype(np.float32)
    t_mb = transform_from_rpy([10.0, 5.0, 0.2], 0.02, -0.05, 1.0)
    return depth, labels, conf, CameraIntrinsics(W, H, k), t_bc, t_mb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--real-frames", type=int, default=40)
    ap.add_argument("--input-size", type=int, nargs=2, default=(384, 224),
                    metavar=("W", "H"), help="network input size (the training default)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results"
                    / "perception.json")
    args = ap.parse_args()
    real = real_frames_cpu_ms(args.real_frames)
    torch.set_num_threads(args.threads)

    torch.manual_seed(0)
    model = build_model().eval()
    n_params = count_parameters(model)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.pt"
        save_checkpoint(make_checkpoint(model, {}, input_size=tuple(args.input_size)), path)
        seg = TrailnetSegmenter(path)
    rgb = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    seg_s = _median_s(lambda: seg.segment(rgb), args.frames)
    x = torch.from_numpy(seg._prepare(rgb)[None]).permute(0, 3, 1, 2)  # NHWC memory
    with torch.inference_mode():
        net_s = _median_s(lambda: seg._net(x), args.frames)

    depth, labels, conf, intr, t_bc, t_mb = synthetic_scene()
    params = SemanticCloudParams()
    cloud = build_semantic_cloud(depth, labels, conf, intr, t_bc, t_mb, 0, params)
    cloud_s = _median_s(lambda: build_semantic_cloud(depth, labels, conf, intr, t_bc, t_mb, 0,
                                                     params), args.frames)
    results = {
        "image_size": [W, H],
        "input_size": list(args.input_size),
        "threads": args.threads,
        "trailnet_params": n_params,
        "segment_ms": 1e3 * seg_s,
        "segment_fps": 1.0 / seg_s,
        "network_forward_ms": 1e3 * net_s,
        "semantic_cloud_ms": 1e3 * cloud_s,
        "semantic_cloud_points": len(cloud),
        "targets": {"segment_fps_min": FPS_TARGET, "semantic_cloud_ms_max": MS_TARGET},
        "pass": {"segment_fps": 1.0 / seg_s >= FPS_TARGET,
                 "semantic_cloud_ms": 1e3 * cloud_s <= MS_TARGET},
        "real_frames": real,
        "machine": {"python": platform.python_version(), "torch": torch.__version__,
                    "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count(), "load_average_1min": os.getloadavg()[0],
                    "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY")},
    }
    table = Table(title=f"perception, {W}x{H}, torch {args.threads} threads")
    table.add_column("measure")
    table.add_column("value", justify="right")
    table.add_column("target", justify="right")
    table.add_column("ok")
    table.add_row("trailnet segment (fps)", f"{results['segment_fps']:.1f}", f">= {FPS_TARGET:g}",
                  "yes" if results["pass"]["segment_fps"] else "NO")
    table.add_row("  of which network forward (ms)", f"{1e3 * net_s:.1f}", "", "")
    table.add_row("trailnet parameters", f"{n_params:,}", "<= 2,000,000", "")
    table.add_row("semantic cloud (ms / frame)", f"{1e3 * cloud_s:.1f}", f"<= {MS_TARGET:g}",
                  "yes" if results["pass"]["semantic_cloud_ms"] else "NO")
    table.add_row("  points out", f"{len(cloud):,}", "", "")
    figures = []
    if real is not None:
        ok = real["total_cpu_ms"] <= FRAME_CPU_MS_TARGET
        table.add_row(f"real frames ({real['frames']}), CPU ms / RGB-D frame, 1 thread",
                      f"{real['total_cpu_ms']:.1f}", f"<= {FRAME_CPU_MS_TARGET:g}",
                      "yes" if ok else "NO")
        table.add_row("  of which segmentation", f"{real['segment_cpu_ms']:.1f}", "", "")
        table.add_row("  of which semantic cloud", f"{real['semantic_cloud_cpu_ms']:.1f}", "",
                      "")
        figures += [
            {"metric": "perception CPU per RGB-D frame (shipped model, 1 thread, trail_p1)",
             "value": round(real["total_cpu_ms"], 1), "unit": "ms",
             "target": f"<= {FRAME_CPU_MS_TARGET:g}", "ok": ok},
            {"metric": "  segmentation CPU per frame", "value": round(real["segment_cpu_ms"], 1),
             "unit": "ms"},
            {"metric": "  semantic cloud CPU per frame",
             "value": round(real["semantic_cloud_cpu_ms"], 1), "unit": "ms"},
        ]
    figures += [
        {"metric": f"trailnet segment, random weights, {args.threads} threads",
         "value": round(results["segment_fps"], 1), "unit": "frames/s",
         "target": f">= {FPS_TARGET:g}", "ok": results["pass"]["segment_fps"]},
        {"metric": "semantic cloud of a synthetic 640x360 frame (wall)",
         "value": round(1e3 * cloud_s, 1), "unit": "ms", "target": f"<= {MS_TARGET:g}",
         "ok": results["pass"]["semantic_cloud_ms"]},
        {"metric": "load average (1 min)", "value": round(os.getloadavg()[0], 2),
         "unit": f"on {os.cpu_count()} CPUs"},
    ]
    results = {"figures": figures, **results}
    console = Console()
    console.print(table)
    if os.getloadavg()[0] > 0.5 * (os.cpu_count() or 1):
        console.print(f"[yellow]load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs: "
                      "other work competes for the cores; timings are pessimistic[/]")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
