"""cProfile of the perception stage per RGB-D frame (not run by bench/run.py).

Reads the first ``--frames`` RGB-D frames of a recording (default the standard sample
``data/samples/trail_p1.mcap``, ZED 640x360) with their poses as build-map does, then runs
:func:`~trailmap.perception.stage.perceive_frame` on each, as the pipeline's camera branch does,
under cProfile with CPU time (``time.process_time``: the machine is shared). Prints CPU ms per
frame (segmentation, semantic cloud, total) and the functions with the most own time.

Usage: ``.venv/bin/python bench/profile_perception.py [LOG] [--frames N] [--threads T]
[--model PATH] [--top K]``
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the CLI (trailmap.cli.common)

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_frames(log: Path, n: int):
    """The first ``n`` covered RGB-D frames of ``log`` as (frame, T_map_base) pairs, with the
    camera extrinsic and the semantic-cloud params build-map would use."""
    from trailmap.config import load_config
    from trailmap.io.frames import iter_rgbd_frames
    from trailmap.pipeline import GRAPH, Pipeline
    from trailmap.pipeline.graph import semantic_cloud_params
    from trailmap.pipeline.opened_log import open_run_log

    pipe = Pipeline(load_config(), cache=None)
    lg = open_run_log(pipe.ctx, log, None, False, ("rgb", "depth", "lidar"),
                      GRAPH["perception"].topics + GRAPH["terrain"].topics)
    with lg.reader:
        traj = lg.trajectory
        cam = lg.extrinsic("camera", "zed2i_left_camera_optical_frame")
        sc = semantic_cloud_params(pipe.config, lg.profile)
        pairs = []
        for frame in iter_rgbd_frames(lg.reader, lg.roles, trajectory=traj):
            if not bool(traj.covers([frame.stamp_ns])[0]):
                continue
            pairs.append((frame, traj.transforms_at([frame.stamp_ns])[0]))
            if len(pairs) >= n:
                break
    pipe.close()
    return pairs, cam.transform, sc


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", nargs="?", type=Path, default=ROOT / "data/samples/trail_p1.mcap")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--model", type=Path, default=ROOT / "data/samples/models/trailnet.pt")
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args()

    import torch

    from trailmap.perception.params import SegmenterParams
    from trailmap.perception.segmenter import make_segmenter
    from trailmap.perception.semantic_cloud import build_semantic_cloud
    from trailmap.perception.stage import perceive_frame
    from trailmap.runtime import tune_allocator

    tune_allocator()
    pairs, t_bc, sc = load_frames(args.log, args.frames + 3)
    seg = make_segmenter(SegmenterParams(model=args.model, num_threads=args.threads))
    f0 = pairs[0][0]
    print(f"{args.log.name}: {len(pairs) - 3} frames rgb {f0.rgb.shape[1]}x{f0.rgb.shape[0]}, "
          f"depth {f0.depth.shape[1]}x{f0.depth.shape[0]}; {seg.fingerprint()}; torch "
          f"{torch.get_num_threads()} thread(s); load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} CPUs")
    for frame, t_mb in pairs[:3]:  # warm-up (allocator, caches)
        perceive_frame(frame, t_mb, seg, t_bc, sc)
    pairs = pairs[3:]

    c_seg = c_cloud = 0.0
    for frame, t_mb in pairs:  # split timing, unprofiled
        c0 = time.process_time()
        s = seg.segment_frame(frame)
        c1 = time.process_time()
        build_semantic_cloud(frame.depth, s.labels, s.confidence, frame.intrinsics, t_bc, t_mb,
                             frame.stamp_ns, sc)
        c2 = time.process_time()
        c_seg, c_cloud = c_seg + c1 - c0, c_cloud + c2 - c1
    n = len(pairs)
    print(f"CPU ms per frame: segmentation {c_seg / n * 1e3:.1f}, semantic cloud "
          f"{c_cloud / n * 1e3:.1f}, total {(c_seg + c_cloud) / n * 1e3:.1f}")

    prof = cProfile.Profile(time.process_time)
    c0 = time.process_time()
    prof.enable()
    for frame, t_mb in pairs:
        perceive_frame(frame, t_mb, seg, t_bc, sc)
    prof.disable()
    print(f"profiled: {(time.process_time() - c0) / n * 1e3:.1f} ms CPU per frame")
    pstats.Stats(prof).sort_stats("tottime").print_stats(args.top)
    return 0


if __name__ == "__main__":
    sys.exit(main())
