"""A small TF buffer for static extrinsics (e.g. base_link -> velodyne), with profile fallback.

Edges come from ``/tf_static``, and from ``/tf`` when a transform there never changes (bags
recorded without ``/tf_static`` often repeat fixed joints on ``/tf``). Lookups chain through
intermediate frames in either direction. Transforms are 4x4, T_target_source maps points in the
source frame into the target frame.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from trailmap.errors import InputError
from trailmap.geometry import invert, transform_from, transform_from_rpy
from trailmap.io.decode import Pose, decode_tf, frame_id
from trailmap.io.reader import LogReader
from trailmap.io.roles import RoleAssignment

_SAME = 1e-6  # transforms equal within this (m for translation, unitless for rotation)


@dataclass
class _Edge:
    transform: np.ndarray  # T_parent_child
    static: bool
    constant: bool = True
    count: int = 1


@dataclass(frozen=True)
class TfEdge:
    """One parent -> child edge seen in the log's TF: from ``/tf_static`` (``static``), and
    whether its value never changed (``constant``); ``count`` transforms were read."""

    parent: str
    child: str
    static: bool
    constant: bool
    count: int


class TfBuffer:
    """Fixed transforms between frames, looked up by chaining edges."""

    def __init__(self) -> None:
        self._edges: dict[tuple[str, str], _Edge] = {}

    def __len__(self) -> int:
        return len(self._edges)

    @property
    def frames(self) -> set[str]:
        return {f for pair in self._edges for f in pair}

    def add(
        self, parent: str, child: str, transform: np.ndarray, *, static: bool = True, count: int = 1
    ) -> None:
        """Add T_parent_child (standing for ``count`` transforms read); a dynamic edge whose
        value changes is marked non-constant."""
        key = (frame_id(parent), frame_id(child))
        edge = self._edges.get(key)
        if edge is None or (static and not edge.static):
            self._edges[key] = _Edge(np.asarray(transform, dtype=np.float64), static, count=count)
            return
        edge.count += count
        if edge.static and not static:
            return
        if not np.allclose(edge.transform, transform, atol=_SAME):
            if static:
                edge.transform = np.asarray(transform, dtype=np.float64)  # latest static wins
            else:
                edge.constant = False

    def edges(self) -> list[TfEdge]:
        """Every edge seen, sorted by (parent, child)."""
        return [
            TfEdge(p, c, e.static, e.static or e.constant, e.count)
            for (p, c), e in sorted(self._edges.items())
        ]

    def add_poses(self, poses: Iterable[Pose], *, static: bool) -> None:
        for p in poses:
            self.add(
                p.frame_id,
                p.child_frame_id,
                transform_from(p.position, p.quaternion),
                static=static,
            )

    def _neighbours(self, frame: str) -> Iterable[tuple[str, np.ndarray]]:
        for (parent, child), edge in self._edges.items():
            if not (edge.static or edge.constant):
                continue
            if parent == frame:
                yield child, edge.transform
            elif child == frame:
                yield parent, invert(edge.transform)

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """T_target_source (4x4) chaining fixed edges, or None when the frames are not linked."""
        target, source = frame_id(target), frame_id(source)
        if target == source:
            return np.eye(4)
        # breadth-first from target: T_target_frame for each reached frame
        seen = {target: np.eye(4)}
        queue = deque([target])
        while queue:
            frame = queue.popleft()
            for nxt, t_frame_nxt in self._neighbours(frame):
                if nxt in seen:
                    continue
                seen[nxt] = seen[frame] @ t_frame_nxt
                if nxt == source:
                    return seen[nxt]
                queue.append(nxt)
        return None


def load_tf(reader: LogReader, roles: RoleAssignment, *, dynamic: bool = True) -> TfBuffer:
    """Read ``tf_static`` (and ``tf`` unless ``dynamic=False``) into a :class:`TfBuffer`.

    One pass over those topics only; ``tf_static`` alone is cheap (few chunks hold it).
    """
    buf = TfBuffer()
    topics = [t for t in (roles.get("tf_static"), roles.get("tf") if dynamic else None) if t]
    if not topics:
        return buf
    static_topic = roles.get("tf_static")
    for m in reader.messages(topics):
        try:
            poses = decode_tf(m.msg)
        except Exception as exc:
            reader.report.add_corrupt(m.topic, exc)
            continue
        buf.add_poses(poses, static=m.topic == static_topic)
    return buf


def sensor_frame(reader: LogReader, topic: str, default: str) -> str:
    """Frame id (leading ``/`` stripped) in the header of the first message on ``topic``;
    ``default`` when the topic has no readable message or its frame id is empty. A topic not in
    the log raises :class:`InputError`, as :meth:`LogReader.first_message` does."""
    m = reader.first_message(topic)
    header = getattr(m.msg, "header", None) if m is not None else None
    name = frame_id(str(header.frame_id)) if header is not None else ""
    return name or default


def extrinsic_from_profile(value: Any) -> np.ndarray:
    """A 4x4 transform from a profile entry: a 4x4 matrix, or a mapping with ``xyz`` (m) and
    ``rpy`` (rad) or ``quaternion``/``rotation`` (x, y, z, w)."""
    if isinstance(value, Mapping):
        xyz = value.get("xyz", value.get("translation", (0.0, 0.0, 0.0)))
        if "rpy" in value:
            roll, pitch, yaw = (float(v) for v in value["rpy"])
            return transform_from_rpy(xyz, roll, pitch, yaw)
        q = value.get("quaternion", value.get("rotation", (0.0, 0.0, 0.0, 1.0)))
        return transform_from(xyz, q)
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (4, 4):
        raise InputError(
            f"extrinsic must be a 4x4 matrix or xyz/rpy mapping, got shape {arr.shape}"
        )
    return arr


@dataclass(frozen=True)
class Extrinsic:
    """T_base_sensor and where it came from (``"tf"`` or ``"profile"``)."""

    transform: np.ndarray
    source: str
    base_frame: str
    sensor_frame: str


def resolve_extrinsic(
    tf: TfBuffer | None,
    base_frame: str,
    sensor_frame: str,
    fallback: Mapping[str, Any] | None = None,
    *,
    role: str | None = None,
) -> Extrinsic:
    """T_base_sensor from the log's TF, else from the robot profile's extrinsics.

    ``fallback`` maps a sensor frame id (or the role name, e.g. ``"lidar"``) to a 4x4 matrix or
    an ``xyz``/``rpy`` mapping. Raises :class:`InputError` when neither has it.
    """
    if tf is not None:
        found = tf.lookup(base_frame, sensor_frame)
        if found is not None:
            return Extrinsic(found, "tf", base_frame, sensor_frame)
    fallback = fallback or {}
    for key in (sensor_frame, frame_id(sensor_frame), role):
        if key is not None and key in fallback:
            return Extrinsic(
                extrinsic_from_profile(fallback[key]), "profile", base_frame, sensor_frame
            )
    known = ", ".join(sorted(tf.frames)) if tf is not None and len(tf) else "none"
    raise InputError(
        f"no transform {base_frame} -> {sensor_frame} in the log's TF (frames: {known}): "
        f"add {sensor_frame!r} to the robot profile's extrinsics"
    )
