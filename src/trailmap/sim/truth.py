"""Reading a recording's ground truth (``<name>.groundtruth/``) written by the simulator."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trailmap.classes import TrailClass
from trailmap.errors import InputError
from trailmap.types import Trajectory

GROUND_CLASSES = (TrailClass.GRASS, TrailClass.TRAIL, TrailClass.ROUGH_TRAIL)
OBSTACLE_CLASSES = (TrailClass.ROCK, TrailClass.TREE_TRUNK, TrailClass.STRUCTURE)


@dataclass(frozen=True)
class TruthRaster:
    """Top-down truth in the world frame; cell (i, j) covers x0 + j·res … and y0 + i·res …"""

    x0: float
    y0: float
    resolution: float
    ground_class: np.ndarray
    top_class: np.ndarray
    height: np.ndarray  # top surface z, m
    ground_height: np.ndarray  # bare terrain z, m

    def lookup(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row and column of (N, 2) world positions and whether they lie inside the raster."""
        j = np.floor((xy[:, 0] - self.x0) / self.resolution).astype(np.int64)
        i = np.floor((xy[:, 1] - self.y0) / self.resolution).astype(np.int64)
        inside = (i >= 0) & (j >= 0) & (i < self.top_class.shape[0]) & (j < self.top_class.shape[1])
        return np.where(inside, i, 0), np.where(inside, j, 0), inside


@dataclass(frozen=True)
class GroundTruth:
    """What the simulator knows about a recording."""

    path: Path
    raster: TruthRaster
    trajectory: Trajectory  # base_link in the world frame
    objects: list[dict]
    trails: dict
    meta: dict


def ground_truth_dir(log: Path) -> Path:
    """Where a recording's ground truth lives: ``<name>.groundtruth/`` beside it."""
    log = Path(log)
    return log.parent / f"{log.stem}.groundtruth"


def find_ground_truth(log: Path) -> Path:
    """The ground-truth folder beside a recording, or an InputError saying how to get one."""
    log = Path(log)
    gt = ground_truth_dir(log)
    if not gt.is_dir():
        raise InputError(
            f"{log}: no ground truth beside it ({gt.name}/); only recordings made by "
            "`trailmap simulate` have one"
        )
    return gt


def load_ground_truth(path: Path) -> GroundTruth:
    """Load ``<name>.groundtruth/`` (or the folder beside a given recording)."""
    path = Path(path)
    if not path.name.endswith(".groundtruth"):
        path = find_ground_truth(path)
    try:
        r = np.load(path / "raster.npz")
        t = np.load(path / "trajectory.npz")
        raster = TruthRaster(
            float(r["x0"]),
            float(r["y0"]),
            float(r["resolution"]),
            r["ground_class"],
            r["top_class"],
            r["height_mm"].astype(np.float32) / 1000,
            r["ground_height_mm"].astype(np.float32) / 1000,
        )
        trajectory = Trajectory(t["stamps_ns"], t["positions"], t["quaternions"], "world")
        objects = json.loads((path / "objects.json").read_text())
        trails = json.loads((path / "trails.json").read_text())
        meta = json.loads((path / "recording.json").read_text())
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(
            f"{path}: incomplete ground truth ({exc}); re-run trailmap simulate"
        ) from None
    return GroundTruth(path, raster, trajectory, objects, trails, meta)
