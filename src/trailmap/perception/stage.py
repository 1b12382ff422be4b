"""Perception stage entry point: RGB-D frames with poses -> label images + semantic clouds.

Each frame comes with its pose T_map_base (4x4, base_link -> map at the frame's stamp) supplied
by the caller: ``run_perception_stage`` takes (frame, T_map_base) pairs; :func:`with_poses`
builds them from a :class:`~trailmap.types.Trajectory` or any ``stamp_ns -> 4x4`` callable.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from trailmap.perception.params import SemanticCloudParams
from trailmap.perception.segmenter import Segmenter
from trailmap.perception.semantic_cloud import build_semantic_cloud
from trailmap.types import RGBDFrame, SemanticCloud, Trajectory

PoseSource = Trajectory | Callable[[int], np.ndarray | None]


@dataclass(frozen=True)
class PerceptionResult:
    """One frame's perception output, cacheable per frame.

    ``labels`` (H, W) uint8 and ``confidence`` (H, W) float32 at the RGB image's size;
    ``cloud`` in the ``map`` frame; ``T_map_base`` the pose it was built with.
    """

    stamp_ns: int
    labels: np.ndarray
    confidence: np.ndarray
    cloud: SemanticCloud
    T_map_base: np.ndarray


def with_poses(frames: Iterable[RGBDFrame], poses: PoseSource
               ) -> Iterator[tuple[RGBDFrame, np.ndarray]]:
    """Pair frames with T_map_base at their stamps.

    ``poses``: a Trajectory of base_link in the map (or odom) frame, interpolated at each stamp
    (frames outside its time span are skipped), or a callable ``stamp_ns -> 4x4 | None``
    (None skips the frame).
    """
    for frame in frames:
        if isinstance(poses, Trajectory):
            if not bool(poses.covers([frame.stamp_ns])[0]):
                continue
            yield frame, poses.transforms_at([frame.stamp_ns])[0]
        else:
            t = poses(frame.stamp_ns)
            if t is not None:
                yield frame, np.asarray(t, dtype=np.float64)


class KeyframeSelector:
    """Keyframe selection by motion (``SemanticCloudParams.keyframe_distance_m`` /
    ``keyframe_angle_deg``): :meth:`accept` a pose T_map_base (4x4) when base_link moved at
    least ``distance_m`` (m) or turned at least ``angle_deg`` (deg, the angle of the relative
    rotation) since the last accepted pose; the first pose is accepted; a threshold of 0 is no
    criterion, both 0 accept every pose. Stateful: feed poses in time order. ``accepted`` /
    ``skipped`` count the decisions; :meth:`retract` takes the last accepted pose back."""

    def __init__(self, distance_m: float = 0.0, angle_deg: float = 0.0) -> None:
        self.distance_m, self.angle_deg = float(distance_m), float(angle_deg)
        self._cos = np.cos(np.radians(self.angle_deg))
        self._last: np.ndarray | None = None
        self._before: np.ndarray | None = None  # the accepted pose before the last
        self.accepted = self.skipped = 0

    @classmethod
    def from_params(cls, params: SemanticCloudParams) -> KeyframeSelector:
        return cls(params.keyframe_distance_m, params.keyframe_angle_deg)

    def accept(self, T_map_base: np.ndarray) -> bool:
        t = np.asarray(T_map_base, dtype=np.float64)
        take = self._last is None or not (self.distance_m > 0 or self.angle_deg > 0)
        if not take:
            last = self._last
            moved = self.distance_m > 0 and (
                np.linalg.norm(t[:3, 3] - last[:3, 3]) >= self.distance_m)
            # cos(angle of R_last^T R) = (trace - 1) / 2
            cos = (np.einsum("ij,ij->", last[:3, :3], t[:3, :3]) - 1.0) / 2.0
            turned = self.angle_deg > 0 and cos <= self._cos
            take = bool(moved or turned)
        if take:
            self._before, self._last = self._last, t.copy()
            self.accepted += 1
        else:
            self.skipped += 1
        return take

    def retract(self) -> None:
        """Take back the pose just accepted (its frame could not be used): the next pose is
        measured from the one accepted before, as if this one had never been offered. Only
        right after an :meth:`accept` that returned True."""
        self._last, self._before = self._before, None
        self.accepted -= 1


def perceive_frame(frame: RGBDFrame, T_map_base: np.ndarray, segmenter: Segmenter,
                   T_base_camera: np.ndarray, params: SemanticCloudParams | None = None
                   ) -> PerceptionResult:
    """Segment one RGB-D frame and build its semantic cloud in the map frame.

    ``T_map_base``: 4x4 base_link -> map at the frame's stamp; ``T_base_camera``: 4x4 depth
    camera optical frame -> base_link (static extrinsic). The label image is taken at the RGB
    size and resized (nearest) to the depth size for the cloud, so RGB and depth must be
    registered (same optical centre and field of view).
    """
    params = params or SemanticCloudParams()
    t_mb = np.asarray(T_map_base, dtype=np.float64)
    seg = segmenter.segment_frame(frame)
    cloud = build_semantic_cloud(frame.depth, seg.labels, seg.confidence, frame.intrinsics,
                                 np.asarray(T_base_camera, dtype=np.float64), t_mb,
                                 frame.stamp_ns, params)
    return PerceptionResult(stamp_ns=int(frame.stamp_ns), labels=seg.labels,
                            confidence=seg.confidence, cloud=cloud, T_map_base=t_mb)


def run_perception_stage(frames: Iterable[tuple[RGBDFrame, np.ndarray]], segmenter: Segmenter,
                         T_base_camera: np.ndarray, params: SemanticCloudParams | None = None,
                         progress: Callable[[int], None] | None = None
                         ) -> Iterator[PerceptionResult]:
    """:func:`perceive_frame` over (RGBDFrame, T_map_base) pairs, e.g. from :func:`with_poses`
    (lazy: one result per input pair, or per keyframe when ``params`` select keyframes by
    motion: :class:`KeyframeSelector`); ``progress(n)`` is called after each frame."""
    select = KeyframeSelector.from_params(params or SemanticCloudParams())
    for n, (frame, t_mb) in enumerate(frames, start=1):
        if select.accept(t_mb):
            yield perceive_frame(frame, t_mb, segmenter, T_base_camera, params)
        if progress is not None:
            progress(n)
