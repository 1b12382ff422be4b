"""The simulator as a ground-truth source
(:class:`trailmap.evaluation.ground_truth.GroundTruthSource`): a recording made by
``trailmap simulate`` has its truth in ``<name>.groundtruth/`` beside it, with the world it
was recorded in (``world.yaml``) and so its routes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from trailmap.errors import InputError
from trailmap.sim.truth import GroundTruth, ground_truth_dir, load_ground_truth

__all__ = ["SimulatorTruth"]


class SimulatorTruth:
    """Ground truth and routes of the simulator's recordings."""

    def find(self, log: Path) -> GroundTruth | None:
        """The truth folder beside ``log`` loaded, or None when there is none."""
        if not ground_truth_dir(Path(log)).is_dir():
            return None
        try:
            return load_ground_truth(Path(log))
        except InputError:
            return None

    def route(self, truth: GroundTruth, name: str) -> np.ndarray | None:
        """(N, 2) x, y (world frame, m) of route ``name`` of the recording's world."""
        from trailmap.sim.config import load_world
        from trailmap.sim.world import build_world

        if not isinstance(truth, GroundTruth):
            return None
        world = build_world(load_world(Path(truth.path) / "world.yaml"))
        return np.asarray(world.route(name).xy)
