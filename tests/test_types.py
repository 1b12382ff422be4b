"""Trajectory interpolation (linear + slerp) and the traversability of a map."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trailmap.types import Trajectory, TraversabilityMap


def _traj(n=50):
    stamps = np.arange(n, dtype=np.int64) * 100_000_000
    pos = np.stack([np.arange(n) * 0.1, np.zeros(n), np.zeros(n)], 1)
    quats = Rotation.from_euler("z", np.arange(n)[:, None] * 0.02).as_quat()
    return Trajectory(stamps, pos, quats)


@pytest.mark.parametrize("query", [[0], [4_900_000_000], [150_000_000, 155_000_000],
                                   [0, 4_900_000_000], [-10, 6_000_000_000]])
def test_interpolate_matches_analytic_motion(query):
    t = _traj()
    pos, quat = t.interpolate(query)
    s = np.clip(np.asarray(query, float), 0, 4.9e9) * 1e-9
    np.testing.assert_allclose(pos[:, 0], s, atol=1e-9)
    yaw = Rotation.from_quat(quat).as_euler("ZYX")[:, 0]
    np.testing.assert_allclose(yaw, s * 0.2, atol=1e-9)


def test_trajectory_validation_and_coverage():
    with pytest.raises(ValueError):
        Trajectory(np.array([1, 1]), np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)))
    t = _traj(3)
    assert list(t.covers([-1, 0, 200_000_000, 200_000_001])) == [False, True, True, False]


def test_traversability_blend():
    m = TraversabilityMap(np.zeros((3, 3)), np.array([0.0, 1.0, 0.5]), np.array([1.0, 0.0, 0.5]),
                          np.zeros(3, np.uint8), np.ones(3, np.uint16), weight=0.75)
    np.testing.assert_allclose(m.traversability(), [0.75, 0.25, 0.5])
    np.testing.assert_allclose(m.traversability(0.0), [0.0, 1.0, 0.5])
