"""Typed containers passed between pipeline stages.

Units: metres, seconds, radians; timestamps are integer nanoseconds (header.stamp).
Frames follow REP-103/REP-105: ``map``/``odom`` world frames, ``base_link`` on the robot,
sensor frames (camera optical frames are z forward, x right, y down).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

DEFAULT_WEIGHT = 0.75
"""The paper's field-test fusion weight w in C = w·Cs + (1 − w)·Cg (the config's default)."""


@dataclass(frozen=True)
class Trajectory:
    """Time-ordered poses of ``child_frame_id`` in ``frame_id`` (e.g. base_link in odom).

    ``positions`` is (N, 3) in metres, ``quaternions`` is (N, 4) as x, y, z, w.
    """

    stamps_ns: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray
    frame_id: str = "odom"
    child_frame_id: str = "base_link"

    def __post_init__(self) -> None:
        n = len(self.stamps_ns)
        if self.positions.shape != (n, 3) or self.quaternions.shape != (n, 4):
            raise ValueError("trajectory arrays must be (N,), (N, 3) and (N, 4)")
        if n > 1 and np.any(np.diff(self.stamps_ns) <= 0):
            raise ValueError("trajectory stamps must be strictly increasing")

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def start_ns(self) -> int:
        return int(self.stamps_ns[0])

    @property
    def end_ns(self) -> int:
        return int(self.stamps_ns[-1])

    def covers(self, stamps_ns) -> np.ndarray:
        """Boolean mask: which stamps lie within the trajectory's time span."""
        s = np.asarray(stamps_ns)
        return (s >= self.stamps_ns[0]) & (s <= self.stamps_ns[-1])

    def interpolate(self, stamps_ns) -> tuple[np.ndarray, np.ndarray]:
        """Positions (linear) and quaternions (slerp) at ``stamps_ns`` (clamped to the span)."""
        s = np.clip(np.asarray(stamps_ns, dtype=np.int64), self.stamps_ns[0], self.stamps_ns[-1])
        if len(self) == 1:
            return (np.repeat(self.positions, len(s), 0), np.repeat(self.quaternions, len(s), 0))
        # only the key poses around the queried span take part (keeps long trajectories cheap)
        lo = min(max(int(np.searchsorted(self.stamps_ns, s.min(), "right")) - 1, 0), len(self) - 2)
        hi = min(int(np.searchsorted(self.stamps_ns, s.max(), "left")) + 1, len(self) - 1)
        hi = max(hi, lo + 1)
        keys = self.stamps_ns[lo : hi + 1]
        ref = (keys - keys[0]).astype(np.float64) * 1e-9
        q = (s - keys[0]).astype(np.float64) * 1e-9
        p = self.positions[lo : hi + 1]
        pos = np.stack([np.interp(q, ref, p[:, i]) for i in range(3)], axis=1)
        rot = Slerp(ref, Rotation.from_quat(self.quaternions[lo : hi + 1]))(q)
        return pos, rot.as_quat()

    def transforms_at(self, stamps_ns) -> np.ndarray:
        """(N, 4, 4) transforms frame_id <- child_frame_id at ``stamps_ns``."""
        pos, quat = self.interpolate(stamps_ns)
        t = np.tile(np.eye(4), (len(pos), 1, 1))
        t[:, :3, :3] = Rotation.from_quat(quat).as_matrix()
        t[:, :3, 3] = pos
        return t


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of one camera (pixels); ``k`` is the 3x3 camera matrix."""

    width: int
    height: int
    k: np.ndarray
    d: np.ndarray = field(default_factory=lambda: np.zeros(5))
    distortion_model: str = "plumb_bob"
    frame_id: str = ""

    @property
    def fx(self) -> float:
        return float(self.k[0, 0])

    @property
    def fy(self) -> float:
        return float(self.k[1, 1])

    @property
    def cx(self) -> float:
        return float(self.k[0, 2])

    @property
    def cy(self) -> float:
        return float(self.k[1, 2])


@dataclass(frozen=True)
class LidarScan:
    """One LiDAR turn in its sensor frame, as the driver published it (motion skew included).

    ``time`` (s) is per-point time relative to ``stamp_ns``; ``ring`` the laser index.
    Either may be None when the recording lacks the field.
    """

    stamp_ns: int
    frame_id: str
    points: np.ndarray
    intensity: np.ndarray | None = None
    ring: np.ndarray | None = None
    time: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class RGBDFrame:
    """An RGB image with its registered depth, as published by the camera.

    ``rgb`` is (H, W, 3) uint8 in RGB order; ``depth`` is (h, w) float32 metres in the depth
    camera's optical frame, NaN where invalid; ``labels`` an optional ground-truth class image.
    """

    stamp_ns: int
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: CameraIntrinsics
    labels: np.ndarray | None = None
    rgb_intrinsics: CameraIntrinsics | None = None


@dataclass(frozen=True)
class SemanticCloud:
    """Labelled points (N, 3) in ``frame_id`` with class ids (255 = unknown) and confidence."""

    stamp_ns: int
    frame_id: str
    points: np.ndarray
    labels: np.ndarray
    confidence: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class TerrainCloud:
    """Terrain-analysis output: points (N, 3) in ``frame_id`` with height above ground (m)."""

    stamp_ns: int
    frame_id: str
    points: np.ndarray
    height: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class TraversabilityMap:
    """The global traversability map: points (N, 3) in ``frame_id`` (m) with the semantic cost
    Cs and geometric cost Cg kept apart (each in [0, 1]), the majority class label (255 =
    unknown) and the number of observations per point. ``weight`` is the w the map was built
    with; T(w) = 1 − (w·Cs + (1 − w)·Cg) for any w is computed on demand. ``start`` is the
    robot's first pose (4x4, ``frame_id`` <- base_link), the default start for planning."""

    points: np.ndarray
    semantic_cost: np.ndarray
    geometric_cost: np.ndarray
    labels: np.ndarray
    observations: np.ndarray
    weight: float = DEFAULT_WEIGHT
    frame_id: str = "map"
    start: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.points)
        if self.points.shape != (n, 3):
            raise ValueError("map points must be (N, 3)")
        for name in ("semantic_cost", "geometric_cost", "labels", "observations"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"map field {name} must have one value per point")

    def __len__(self) -> int:
        return len(self.points)

    def traversability(self, weight: float | None = None) -> np.ndarray:
        """T(w) in [0, 1] per point (0 = not traversable, 1 = best)."""
        w = self.weight if weight is None else float(weight)
        cost = w * self.semantic_cost + (1.0 - w) * self.geometric_cost
        return np.clip(1.0 - cost, 0.0, 1.0)

    def digest(self) -> str:
        """SHA-256 (hex) of the map's content: each array's dtype, shape and bytes, the
        weight, the frame and the start pose (equal for equal maps, whatever wrote them)."""
        import hashlib

        h = hashlib.sha256(f"{self.weight!r}|{self.frame_id}|".encode())
        for a in (self.points, self.semantic_cost, self.geometric_cost, self.labels,
                  self.observations, self.start):
            if a is not None:
                a = np.ascontiguousarray(a)
                h.update(f"{a.dtype.str}|{a.shape}|".encode())
                h.update(a.tobytes())
        return h.hexdigest()
