"""Pose sources: where the robot's trajectory comes from, and reading it.

Four kinds, detected in this order of preference (REP-105 frames):

1. ``odometry``: a ``nav_msgs/Odometry`` topic (the odometry role, e.g. LIO-SAM's);
2. ``tf``: a chain ``parent -> child`` in ``/tf`` (e.g. ``odom -> base_link`` or
   ``odom -> base_footprint``), static edges of ``/tf_static`` chained in;
3. ``pose``: a ``geometry_msgs/PoseStamped`` topic;
4. ``pose_covariance``: a ``geometry_msgs/PoseWithCovarianceStamped`` topic (e.g. AMCL).

``--pose-source`` (:func:`~trailmap.io.roles.parse_pose_source`) overrides the detection.
Every kind is cleaned the same way (see :func:`clean_poses`): sorted by header stamp, NaN and
zero quaternions dropped, duplicate stamps dropped, backward jumps over a limit refused.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from trailmap.errors import InputError
from trailmap.geometry import transform_from
from trailmap.io.decode import (
    Pose,
    decode_odometry,
    decode_pose_stamped,
    decode_pose_with_covariance,
    decode_tf,
    frame_id,
)
from trailmap.io.reader import LogReader
from trailmap.io.roles import (
    ODOMETRY,
    POSE_COVARIANCE,
    POSE_STAMPED,
    POSE_TYPES,
    TF_TYPES,
    PoseSpec,
    RoleAssignment,
    parse_pose_source,
    roles_for,
)
from trailmap.io.tf import TfBuffer, load_tf
from trailmap.types import Trajectory

PoseKind = Literal["odometry", "tf", "pose", "pose_covariance"]
KIND_OF_TYPE: dict[str, PoseKind] = {
    ODOMETRY: "odometry",
    POSE_STAMPED: "pose",
    POSE_COVARIANCE: "pose_covariance",
}
POSE_DECODERS = {
    "odometry": decode_odometry,
    "pose": decode_pose_stamped,
    "pose_covariance": decode_pose_with_covariance,
}
_KIND_NAMES = {
    "odometry": "Odometry",
    "tf": "TF",
    "pose": "PoseStamped",
    "pose_covariance": "PoseWithCovarianceStamped",
}
BASE_FRAMES = ("base_link", "base_footprint")
"""Robot body frames a TF chain is looked for, after the profile's base frame."""


@dataclass(frozen=True)
class PoseSource:
    """One source of robot poses: ``kind`` on ``topic``; ``parent`` / ``child`` are the frames
    (for odometry and poses: the first message's frame ids, child may be empty)."""

    kind: PoseKind
    topic: str
    parent: str = ""
    child: str = ""

    @property
    def spec(self) -> str:
        """The ``--pose-source`` value that selects this source."""
        return f"tf:{self.parent}:{self.child}" if self.kind == "tf" else self.topic

    def describe(self) -> str:
        """e.g. ``TF odom -> base_link on /tf`` or ``Odometry /odom (odom -> base_link)``."""
        frames = f"{self.parent} -> {self.child}" if self.child else self.parent
        if self.kind == "tf":
            return f"TF {frames} on {self.topic}"
        return f"{_KIND_NAMES[self.kind]} {self.topic}" + (f" ({frames})" if frames else "")

    def as_dict(self) -> dict[str, str]:
        return {
            "kind": self.kind,
            "topic": self.topic,
            "parent": self.parent,
            "child": self.child,
            "spec": self.spec,
        }


def _lines(report: Any, labels: dict[str, str]) -> list[str]:
    out = [f"{getattr(report, k)} {text}" for k, text in labels.items() if getattr(report, k)]
    return out + list(getattr(report, "notes", []))


@dataclass
class PoseReport:
    """How the poses were cleaned: counts of messages read, kept and dropped, and why."""

    topic: str = ""
    messages: int = 0
    kept: int = 0
    nan_dropped: int = 0
    duplicates_dropped: int = 0
    out_of_order: int = 0
    corrupt: int = 0
    stamps_from_log_time: int = 0
    notes: list[str] = field(default_factory=list)
    source: PoseSource | None = None

    def lines(self) -> list[str]:
        odom = self.source is None or self.source.kind == "odometry"
        what = "odometry" if odom else "pose"
        poses = "odometry poses" if odom else "poses"
        return _lines(
            self,
            {
                "nan_dropped": f"{poses} with NaN/inf or zero quaternion dropped",
                "duplicates_dropped": f"{poses} with a duplicate stamp dropped",
                "out_of_order": f"{what} messages out of stamp order (sorted)",
                "corrupt": f"corrupt {what} messages skipped",
                "stamps_from_log_time": f"{what} messages without header stamp (log time used)",
            },
        )


# --------------------------------------------------------------------------------------------
# Cleaning (the same for every kind)

Sample = tuple[int, bool, np.ndarray, np.ndarray]
"""(stamp ns, stamp taken from the log time, position (3,), quaternion x y z w (4,))."""


def clean_poses(
    samples: Iterable[Sample | None],
    report: PoseReport,
    what: str,
    *,
    frames: tuple[str, str],
    max_backward_s: float = 1.0,
    flag: str = "--pose-source",
) -> Trajectory:
    """A :class:`Trajectory` from raw samples (None: a corrupt message), counted in ``report``.

    Poses are sorted by stamp; NaN/inf poses and zero quaternions are dropped, duplicate
    stamps keep their first pose, quaternions are normalised. A backward jump over
    ``max_backward_s`` (clock reset, two runs in one log) or fewer than two valid poses raise
    :class:`InputError` naming ``what`` (e.g. ``odometry /odom in run.bag``).
    """
    stamps: list[int] = []
    pos: list[np.ndarray] = []
    quat: list[np.ndarray] = []
    prev = None
    for sample in samples:
        report.messages += 1
        if sample is None:
            report.corrupt += 1
            continue
        stamp, from_log, p, q = sample
        report.stamps_from_log_time += from_log
        if prev is not None and stamp < prev:
            report.out_of_order += 1
            if (prev - stamp) * 1e-9 > max_backward_s:
                raise InputError(
                    f"{what} jumps back {(prev - stamp) * 1e-9:.1f} s at message "
                    f"{report.messages} (clock reset or two runs in one log?): split the log "
                    f"or pass another {flag}"
                )
        prev = stamp if prev is None else max(prev, stamp)
        if not (np.isfinite(p).all() and np.isfinite(q).all()):
            report.nan_dropped += 1
            continue
        norm = float(np.linalg.norm(q))
        if norm < 1e-9:
            report.nan_dropped += 1
            continue
        stamps.append(stamp)
        pos.append(p)
        quat.append(q / norm)
    if len(stamps) < 2:
        raise InputError(
            f"{what} has {len(stamps)} valid pose(s) of {report.messages} messages: a "
            "trajectory needs at least two"
        )
    st = np.asarray(stamps, dtype=np.int64)
    order = np.argsort(st, kind="stable")
    st = st[order]
    keep = np.ones(len(st), dtype=bool)
    keep[1:] = np.diff(st) > 0
    report.duplicates_dropped += int((~keep).sum())
    idx = order[keep]
    report.kept = len(idx)
    return Trajectory(
        stamps_ns=st[keep],
        positions=np.asarray(pos)[idx],
        quaternions=np.asarray(quat)[idx],
        frame_id=frames[0],
        child_frame_id=frames[1],
    )


# --------------------------------------------------------------------------------------------
# TF


@dataclass
class _EdgeSeries:
    samples: list[Sample] = field(default_factory=list)
    corrupt: int = 0

    def changed(self) -> int | None:
        """Index of the first transform that differs from the first one (None: constant)."""
        if len(self.samples) < 2:
            return None
        v = np.array([np.concatenate([s[2], s[3]]) for s in self.samples])
        diff = np.flatnonzero(np.abs(v - v[0]).max(axis=1) > 1e-6)
        return int(diff[0]) if len(diff) else None

    def constant(self) -> bool:
        return self.changed() is None


@dataclass
class TfSeries:
    """Every transform of one TF topic, per (parent, child) edge, in log order."""

    topic: str
    edges: dict[tuple[str, str], _EdgeSeries] = field(default_factory=dict)

    def dynamic(self) -> list[tuple[str, str]]:
        """Edges whose value changes over the log (candidates for a trajectory)."""
        return sorted(k for k, e in self.edges.items() if len(e.samples) > 1 and not e.constant())


def read_tf_series(reader: LogReader, topic: str) -> TfSeries:
    """One pass over ``topic`` (a TF topic) keeping every transform; a stamp of 0 is replaced
    by the message's log time. Undecodable messages are counted in ``reader.report``."""
    series = TfSeries(topic)
    for m in reader.messages([topic]):
        try:
            poses = decode_tf(m.msg)
        except Exception as exc:
            reader.report.add_corrupt(m.topic, exc)
            continue
        for p in poses:
            edge = series.edges.setdefault((p.frame_id, p.child_frame_id), _EdgeSeries())
            stamp, from_log = (p.stamp_ns, False) if p.stamp_ns > 0 else (m.log_time_ns, True)
            edge.samples.append((stamp, from_log, p.position, p.quaternion))
    return series


def tf_buffer(reader: LogReader, roles: RoleAssignment, series: TfSeries | None) -> TfBuffer:
    """``/tf_static`` and the edges of ``series`` (moving ones marked so) in one buffer,
    without reading ``/tf`` again."""
    buf = load_tf(reader, roles, dynamic=False)
    for (parent, child), e in (series.edges if series else {}).items():
        if not e.samples:
            continue
        _, _, p, q = e.samples[0]
        buf.add(parent, child, transform_from(p, q), static=False, count=len(e.samples))
        k = e.changed()
        if k is not None:
            _, _, p, q = e.samples[k]
            buf.add(parent, child, transform_from(p, q), static=False, count=0)
    return buf


def _fixed_edges(reader: LogReader, roles: RoleAssignment, series: TfSeries) -> dict:
    """T_parent_child of every edge that does not move: /tf_static, constant /tf edges."""
    fixed: dict[tuple[str, str], np.ndarray] = {}
    if roles.get("tf_static"):
        buf = load_tf(reader, roles, dynamic=False)
        for e in buf.edges():
            t = buf.lookup(e.parent, e.child)
            if t is not None:
                fixed[(e.parent, e.child)] = t
    for key, e in series.edges.items():
        if key not in fixed and e.samples and e.constant():
            fixed[key] = transform_from(e.samples[0][2], e.samples[0][3])
    return fixed


def _chain(
    parent: str, child: str, dynamic: Iterable[tuple[str, str]], fixed: Iterable[tuple[str, str]]
) -> list[tuple[tuple[str, str], bool]] | None:
    """Edges from ``parent`` to ``child`` (each with True when walked parent -> child)."""
    links: dict[str, list[tuple[str, tuple[str, str], bool]]] = {}
    for key in {*dynamic, *fixed}:
        a, b = key
        links.setdefault(a, []).append((b, key, True))
        links.setdefault(b, []).append((a, key, False))
    seen: dict[str, list] = {parent: []}
    queue = deque([parent])
    while queue:
        frame = queue.popleft()
        if frame == child:
            return seen[frame]
        for nxt, key, forward in links.get(frame, ()):
            if nxt not in seen:
                seen[nxt] = [*seen[frame], (key, forward)]
                queue.append(nxt)
    return None


def tf_chain_candidates(
    series: TfSeries, fixed: Iterable[tuple[str, str]], base_frame: str = "base_link"
) -> list[tuple[str, str]]:
    """(parent, child) TF chains that can serve as the robot trajectory, best first.

    A moving edge ending in ``base_frame``, ``base_link`` or ``base_footprint`` gives the chain
    from its parent (e.g. ``odom``) to ``base_frame`` when fixed edges link them, else to that
    frame. A ``map -> odom`` edge above is not chained in (odom is the smooth frame).
    """
    fixed = list(fixed)
    out: list[tuple[str, str]] = []
    dyn = series.dynamic()
    for body in dict.fromkeys((frame_id(base_frame), *BASE_FRAMES)):
        for parent, c in dyn:
            if c != body:
                continue
            child = body
            if body != base_frame and _chain(body, base_frame, (), fixed) is not None:
                child = base_frame
            if (parent, child) not in out:
                out.append((parent, child))
    return out


def _tf_samples(
    reader: LogReader,
    roles: RoleAssignment,
    series: TfSeries,
    parent: str,
    child: str,
    report: PoseReport,
    max_backward_s: float,
) -> Trajectory:
    """The chain ``parent -> child`` as a trajectory: the moving edge with the most transforms
    sets the stamps, other moving edges are interpolated there, fixed edges composed in."""
    fixed = _fixed_edges(reader, roles, series)
    dynamic = series.dynamic()
    path = _chain(parent, child, dynamic, fixed)
    if path is None:
        edges = " ".join(f"{a}->{b}" for a, b in sorted({*dynamic, *fixed})) or "none"
        raise InputError(
            f"no TF chain {parent} -> {child} in {series.topic} of {reader.name} "
            f"(edges: {edges}): pass --pose-source tf:PARENT:CHILD with linked frames"
        )
    moving = [key for key, _ in path if key not in fixed]
    if not moving:
        raise InputError(
            f"TF {parent} -> {child} in {reader.name} never changes: it is not a trajectory"
        )
    what = f"TF {parent} -> {child} on {series.topic} in {reader.name}"
    trajs: dict[tuple[str, str], Trajectory] = {}
    driver = max(moving, key=lambda k: len(series.edges[k].samples))
    for key in moving:
        rep = report if key == driver else PoseReport(topic=series.topic)
        trajs[key] = clean_poses(
            iter(series.edges[key].samples),
            rep,
            what if key == driver else f"TF {key[0]} -> {key[1]} on {series.topic}",
            frames=key,
            max_backward_s=max_backward_s,
        )
    stamps = trajs[driver].stamps_ns
    inside = np.ones(len(stamps), dtype=bool)
    for traj in trajs.values():
        inside &= traj.covers(stamps)
    if inside.sum() < 2:
        raise InputError(f"{what}: its moving edges overlap in time in fewer than two poses")
    if not inside.all():
        report.notes.append(
            f"{int((~inside).sum())} poses of {what} outside the span of its other moving edges "
            "dropped"
        )
        report.kept = int(inside.sum())
    stamps = stamps[inside]
    total = np.tile(np.eye(4), (len(stamps), 1, 1))
    for key, forward in path:
        t = trajs[key].transforms_at(stamps) if key in trajs else fixed[key][None]
        total = total @ (t if forward else np.linalg.inv(t))
    from scipy.spatial.transform import Rotation

    return Trajectory(
        stamps_ns=stamps,
        positions=total[:, :3, 3].copy(),
        quaternions=Rotation.from_matrix(total[:, :3, :3]).as_quat(),
        frame_id=parent,
        child_frame_id=child,
    )


# --------------------------------------------------------------------------------------------
# Detection and loading


def _message_samples(reader: LogReader, source: PoseSource) -> Iterator[Sample | None]:
    decode = POSE_DECODERS[source.kind]
    for m in reader.messages([source.topic]):
        try:
            pose: Pose = decode(m.msg)
        except Exception:
            yield None
            continue
        if pose.stamp_ns > 0:
            yield pose.stamp_ns, False, pose.position, pose.quaternion
        else:
            yield m.log_time_ns, True, pose.position, pose.quaternion


def _first_frames(reader: LogReader, topic: str, kind: PoseKind) -> tuple[str, str]:
    m = reader.first_message(topic)
    if m is None:
        return "", ""
    try:
        pose = POSE_DECODERS[kind](m.msg)
    except Exception:
        return "", ""
    return pose.frame_id, pose.child_frame_id


def _topics_of(reader: LogReader, msgtype: str) -> list[str]:
    return sorted(
        t for t, i in reader.topics.items() if i.msgtype == msgtype and i.decodable and i.count
    )


def pose_sources(
    reader: LogReader,
    roles: RoleAssignment | None = None,
    *,
    base_frame: str = "base_link",
    tf_series: TfSeries | None = None,
) -> list[PoseSource]:
    """Every usable pose source of the log, in order of preference (the chosen odometry role
    first among Odometry topics). Reads one message per pose topic and, when the log has a TF
    topic, the whole TF topic (pass ``tf_series`` when it was read already)."""
    roles = roles or roles_for(reader)
    out: list[PoseSource] = []
    odoms = _topics_of(reader, ODOMETRY)
    chosen = roles.get("odometry")
    if chosen in odoms:
        odoms = [chosen, *(t for t in odoms if t != chosen)]
    out += [PoseSource("odometry", t, *_first_frames(reader, t, "odometry")) for t in odoms]
    tf_topic = roles.get("tf")
    if tf_topic:
        series = tf_series or read_tf_series(reader, tf_topic)
        fixed = _fixed_edges(reader, roles, series)
        for parent, child in tf_chain_candidates(series, fixed, base_frame):
            out.append(PoseSource("tf", tf_topic, parent, child))
    for msgtype in (POSE_STAMPED, POSE_COVARIANCE):
        kind = KIND_OF_TYPE[msgtype]
        out += [
            PoseSource(kind, t, *_first_frames(reader, t, kind))
            for t in _topics_of(reader, msgtype)
        ]
    return out


def _no_source_error(reader: LogReader, roles: RoleAssignment, series: TfSeries | None) -> str:
    have = []
    if series is not None:
        dyn = " ".join(f"{a}->{b}" for a, b in series.dynamic())
        have.append(f"TF {series.topic} moving edges: {dyn or 'none'}")
    else:
        have.append("no TF topic")
    others = sorted(
        f"{i.msgtype.rsplit('/', 1)[-1]} {t}"
        for t, i in reader.topics.items()
        if "pose" in i.msgtype.lower() or "odom" in t.lower()
    )
    if others:
        have.append("other pose-like topics: " + ", ".join(others))
    return (
        f"no pose source in {reader.name} (no Odometry, PoseStamped or "
        f"PoseWithCovarianceStamped topic, no TF chain to {'/'.join(BASE_FRAMES)}; "
        f"{'; '.join(have)}): frames cannot be placed in the map; pass --pose-source TOPIC or "
        "tf:PARENT:CHILD"
    )


def resolve_pose_source(
    reader: LogReader,
    roles: RoleAssignment | None = None,
    *,
    base_frame: str = "base_link",
    tf_series: TfSeries | None = None,
) -> tuple[PoseSource, TfSeries | None]:
    """The pose source to use: the one ``roles.pose_source`` (``--pose-source``) or the
    odometry role names, else the first of :func:`pose_sources` by preference. Returns it with
    the TF topic's transforms when they were read (to be handed to :func:`load_trajectory`).

    Two Odometry (or, without Odometry and TF, two PoseStamped) topics that name ranking cannot
    separate raise :class:`InputError` listing ready-to-paste flags, as does having none.
    """
    roles = roles or roles_for(reader)
    spec: PoseSpec = parse_pose_source(roles.pose_source)
    odom = roles.get("odometry")
    on_tf = spec.kind == "topic" and reader.topics[spec.topic].msgtype in TF_TYPES
    if spec.kind == "tf" or on_tf:
        tf_topic = spec.topic if spec.kind == "topic" else roles.require("tf")
        series = tf_series if tf_series and tf_series.topic == tf_topic else None
        series = series or read_tf_series(reader, tf_topic)
        if spec.parent:
            return PoseSource("tf", tf_topic, spec.parent, spec.child), series
        fixed = _fixed_edges(reader, roles, series)
        chains = tf_chain_candidates(series, fixed, base_frame)
        if not chains:
            raise InputError(_no_source_error(reader, roles, series))
        return PoseSource("tf", tf_topic, *chains[0]), series
    if odom is not None:
        kind = KIND_OF_TYPE[reader.topics[odom].msgtype]
        return PoseSource(kind, odom, *_first_frames(reader, odom, kind)), tf_series
    if "odometry" in roles.ambiguous():
        roles.require("odometry", "or --pose-source TOPIC")
    series = tf_series
    if roles.get("tf") and series is None:
        series = read_tf_series(reader, roles["tf"])
    found = pose_sources(reader, roles, base_frame=base_frame, tf_series=series)
    if not found:
        raise InputError(_no_source_error(reader, roles, series))
    first = found[0]
    same = [s for s in found if s.kind == first.kind]
    if first.kind != "tf" and len(same) > 1:
        flags = " ".join(f"--pose-source {s.spec}" for s in same)
        raise InputError(f"no unique pose source in {reader.name}: pass one of {flags}")
    return first, series


def load_trajectory(
    reader: LogReader,
    roles: RoleAssignment | None = None,
    *,
    topic: str | None = None,
    source: PoseSource | None = None,
    base_frame: str = "base_link",
    max_backward_s: float = 1.0,
    tf_series: TfSeries | None = None,
) -> tuple[Trajectory, PoseReport]:
    """The robot trajectory from its pose source (one pass over that topic).

    The source is ``source``, else ``topic`` (an Odometry, PoseStamped or
    PoseWithCovarianceStamped topic), else :func:`resolve_pose_source` on ``roles``
    (``--pose-source``, the odometry role, detection). Cleaning is :func:`clean_poses`'; counts
    land in the returned :class:`PoseReport` (``report.source`` says which source was used).
    The trajectory's frames are the source's (LIO-SAM: ``odom`` / ``odom_mapping``; TF: the
    chain's parent and child; PoseStamped: its frame_id and ``base_frame``).
    """
    roles = roles or roles_for(reader)
    if source is None and topic is not None:
        info = reader.topics.get(topic)
        if info is not None and info.msgtype in TF_TYPES:
            raise InputError(f"{topic} is a TF topic: pass --pose-source tf:PARENT:CHILD")
        if info is None or info.msgtype not in POSE_TYPES:
            reader.check_topic(topic)  # absent / undecodable: its own message
            raise InputError(
                f"--pose-source {topic}: it is a {info.msgtype if info else '?'} in "
                f"{reader.name}; a pose source is Odometry, PoseStamped or "
                "PoseWithCovarianceStamped"
            )
        kind = KIND_OF_TYPE[info.msgtype]
        source = PoseSource(kind, topic, *_first_frames(reader, topic, kind))
    if source is None:
        source, tf_series = resolve_pose_source(
            reader, roles, base_frame=base_frame, tf_series=tf_series
        )
    report = PoseReport(topic=source.topic, source=source)
    if source.kind == "tf":
        series = tf_series if tf_series and tf_series.topic == source.topic else None
        series = series or read_tf_series(reader, source.topic)
        before = reader.report.corrupt[source.topic]
        traj = _tf_samples(
            reader, roles, series, source.parent, source.child, report, max_backward_s
        )
        report.corrupt += reader.report.corrupt[source.topic] - before
        return traj, report
    before = reader.report.corrupt[source.topic]
    what = f"{'odometry' if source.kind == 'odometry' else _KIND_NAMES[source.kind]} "
    what += f"{source.topic} in {reader.name}"
    flag = "--odometry-topic" if source.kind == "odometry" else "--pose-source"
    parent = source.parent or "odom"
    child = source.child or (base_frame if source.kind != "odometry" else "base_link")
    traj = clean_poses(
        _message_samples(reader, source),
        report,
        what,
        frames=(parent, child),
        max_backward_s=max_backward_s,
        flag=flag,
    )
    report.corrupt += reader.report.corrupt[source.topic] - before
    return traj, report
