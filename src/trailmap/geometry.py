"""Rigid-transform helpers (REP-103: x forward, y left, z up; quaternions as x, y, z, w)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def transform_from(translation, quaternion_xyzw) -> np.ndarray:
    """4x4 homogeneous transform from a translation (m) and a unit quaternion (x, y, z, w)."""
    t = np.eye(4)
    t[:3, :3] = Rotation.from_quat(np.asarray(quaternion_xyzw, dtype=float)).as_matrix()
    t[:3, 3] = np.asarray(translation, dtype=float)
    return t


def transform_from_rpy(translation, roll: float, pitch: float, yaw: float) -> np.ndarray:
    """4x4 transform from a translation (m) and fixed-axis roll, pitch, yaw (rad, R = Rz Ry Rx)."""
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    t[:3, 3] = np.asarray(translation, dtype=float)
    return t


def quaternion_of(transform: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a 4x4 transform's rotation."""
    return Rotation.from_matrix(np.asarray(transform)[:3, :3]).as_quat()


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def invert(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    inv = np.eye(4)
    r = transform[:3, :3]
    inv[:3, :3] = r.T
    inv[:3, 3] = -r.T @ transform[:3, 3]
    return inv
