"""Real-size HDL-32E scan sequences for the terrain benchmark and profile (not a benchmark).

Scans come from a simulator recording (``trailmap simulate``; the standard sample
``data/samples/trail_p1.mcap`` when it is there, else a 12 s recording generated once into
``bench/recordings/``, git-ignored), decoded with the project's PointCloud2 decoder and de-skewed
into the world frame with the recording's true trajectory (ground truth beside the log), so the
analyser sees what the pipeline gives it: (N, 3) float64 map points, the map <- sensor pose
and the scan stamp.

Two sequences:

* ``static``: the sensor stays at the pose of the densest scan; every scan is that turn again
  with fresh range noise (sigma 2 cm along each ray, seeded), as a parked robot sees it.
* ``drive``: every k-th scan of the recording, k chosen so that the sensor moves ~0.5 m per
  scan, with stamps 0.1 s apart (a fast drive at 5 m/s, 10 Hz).
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
SAMPLE = ROOT / "data" / "samples" / "trail_p1.mcap"
DT_NS = 100_000_000  # 10 Hz


@dataclass
class ScanSequence:
    """Scans ready for :meth:`TerrainAnalyzer.process` (map frame, 4x4 map <- sensor poses)."""

    name: str
    points: list[np.ndarray]
    poses: list[np.ndarray]
    stamps_ns: list[int]
    step_m: float  # mean sensor displacement per scan

    def __len__(self) -> int:
        return len(self.points)


def recording() -> Path:
    """The sample recording, or one generated into bench/recordings/ (once)."""
    if SAMPLE.exists() and SAMPLE.with_suffix(".groundtruth").is_dir():
        return SAMPLE
    path = BENCH / "recordings" / "terrain_p1_12s.mcap"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        trailmap = Path(sys.executable).with_name("trailmap")
        subprocess.run([str(trailmap), "simulate", "--route", "path1", "--seed", "7",
                        "--duration", "12", "--out", str(path)], check=True)  # fmt: skip
    return path


def _raw_scans(log: Path, max_scans: int) -> tuple[list, np.ndarray, object]:
    """(LidarScan list, base_link <- sensor, true trajectory) of the first ``max_scans`` turns."""
    from trailmap.geometry import transform_from_rpy
    from trailmap.io.decode import decode_pointcloud2
    from trailmap.io.reader import open_log
    from trailmap.sim.truth import load_ground_truth

    gt = load_ground_truth(log)
    s = gt.meta["robot"]["sensors"]["velodyne"]
    t_base_sensor = transform_from_rpy(np.asarray(s["translation"], float), *s["rpy"])
    scans = []
    with open_log(log) as reader:
        topic = next(n for n, t in reader.topics.items() if t.msgtype.endswith("PointCloud2"))
        for m in reader.messages([topic]):
            scans.append(decode_pointcloud2(m.msg))
            if len(scans) >= max_scans:
                break
    return scans, t_base_sensor, gt.trajectory


def load_sequences(
    n_scans: int = 40, step_m: float = 0.5, seed: int = 0
) -> dict[str, ScanSequence]:
    """The ``static`` and ``drive`` sequences of ``n_scans`` scans each."""
    from trailmap.geometry import apply
    from trailmap.terrain.deskew import deskew_scan, sensor_pose_at

    log = recording()
    scans, t_bs, traj = _raw_scans(log, 250)
    poses = [sensor_pose_at(traj, sc.stamp_ns, t_bs) for sc in scans]
    pos = np.array([p[:3, 3] for p in poses])
    per_scan = float(np.median(np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1)))
    k = max(1, round(step_m / max(per_scan, 1e-6)))
    idx = list(range(0, len(scans), k))[:n_scans]
    drive_pts = [deskew_scan(scans[i].points, scans[i].time, scans[i].stamp_ns, traj, t_bs)
                 for i in idx]  # fmt: skip
    step = float(np.mean(np.linalg.norm(np.diff(pos[idx, :2], axis=0), axis=1)))
    stamps = [j * DT_NS for j in range(len(idx))]
    drive = ScanSequence("drive", drive_pts, [poses[i] for i in idx], stamps, step)

    # Static: the densest scan again and again, with fresh range noise along each ray.
    rng = np.random.default_rng(seed)
    best = max(range(len(scans)), key=lambda i: len(scans[i].points))
    base = scans[best].points.astype(np.float64)
    rng_m = np.linalg.norm(base, axis=1)
    unit = base / np.maximum(rng_m, 1e-9)[:, None]
    pose = poses[best]
    static_pts = [apply(pose, unit * (rng_m + rng.normal(0.0, 0.02, len(rng_m)))[:, None])
                  for _ in range(n_scans)]  # fmt: skip
    static = ScanSequence("static", static_pts, [pose] * n_scans,
                          [j * DT_NS for j in range(n_scans)], 0.0)  # fmt: skip
    return {"static": static, "drive": drive}
