"""Where a recording's ground truth comes from: the interface the pipeline judges through.

A :class:`GroundTruthSource` finds the ground truth of a recording (None for a real one) and
gives the polyline of a named route of the world it was recorded in. The pipeline asks
:func:`find_truth` and :func:`route_polyline` and never knows who answers. The sources are
those registered with :func:`register_source`, then the simulator's
(:class:`trailmap.sim.ground_truth.SimulatorTruth`: ``<log>.groundtruth/`` beside a recording
made by ``trailmap simulate``), which this package already reads its truth records from.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from trailmap.errors import InputError

__all__ = ["GroundTruthSource", "find_truth", "register_source", "route_polyline"]


class GroundTruthSource(Protocol):
    """Finds recordings' ground truth (a :class:`trailmap.sim.truth.GroundTruth`-like record:
    ``raster``, ``trajectory``, ``path``) and their worlds' routes."""

    def find(self, log: Path) -> Any | None:
        """The ground truth of the recording ``log``; None when this source has none."""
        ...

    def route(self, truth: Any, name: str) -> np.ndarray | None:
        """(N, 2) x, y of route ``name`` of the world of ``truth`` (its world frame = the map
        frame of a map built from the recording, m); None when ``truth`` is not this source's;
        an InputError naming the known routes when its world has none of that name."""
        ...


_REGISTERED: list[GroundTruthSource] = []


def register_source(source: GroundTruthSource) -> None:
    """Ask ``source`` first from now on (before the simulator's)."""
    _REGISTERED.insert(0, source)


def _sources() -> list[GroundTruthSource]:
    from trailmap.sim.ground_truth import SimulatorTruth

    return [*_REGISTERED, SimulatorTruth()]


def find_truth(log: str | Path | Sequence[Path]) -> Any | None:
    """The ground truth of ``log`` (the first log of several) from the first source that has
    one, or None (a real recording)."""
    first = Path(log[0] if isinstance(log, list | tuple) else log)
    for source in _sources():
        truth = source.find(first)
        if truth is not None:
            return truth
    return None


def route_polyline(truth: Any, name: str) -> np.ndarray:
    """(N, 2) x, y (m) of route ``name`` of the world of ``truth`` (from :func:`find_truth`)."""
    for source in _sources():
        line = source.route(truth, name)
        if line is not None:
            return np.asarray(line, np.float64)
    raise InputError(f"route {name!r}: no ground truth source knows the world of {truth.path}")
