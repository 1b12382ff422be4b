"""Backend of ``trailmap info LOG``: what a log holds and what matters downstream.

Reads one message per topic (sizes, encodings, PointCloud2 fields), the odometry (pose
coverage) and TF (extrinsics); never the whole sensor data.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from rich.console import Console, Group, RenderableType
from rich.measure import Measurement
from rich.table import Table
from rich.text import Text

from trailmap.errors import InputError
from trailmap.io.decode import (
    RING_FIELDS,
    TIME_FIELDS,
    decode_camera_info,
    frame_id,
    image_size,
    pointcloud2_fields,
)
from trailmap.io.poses import (
    KIND_OF_TYPE,
    POSE_DECODERS,
    PoseSource,
    TfSeries,
    load_trajectory,
    pose_sources,
    read_tf_series,
    resolve_pose_source,
    tf_buffer,
)
from trailmap.io.reader import LogReader, open_log
from trailmap.io.roles import (
    CAMERA_INFO,
    COMPRESSED_IMAGE,
    IMAGE,
    POINTCLOUD2,
    POSE_TYPES,
    TF_TYPES,
    RoleAssignment,
    roles_for,
)
from trailmap.io.tf import TfEdge
from trailmap.io.velodyne import VELODYNE_SCAN, velodyne_scan_info


@dataclass
class TopicSummary:
    """One row of the topic table."""

    name: str
    msgtype: str
    count: int
    rate_hz: float | None
    roles: list[str]
    details: str
    decodable: bool = True
    size: tuple[int, int] | None = None
    fields: list[str] = field(default_factory=list)
    frame: str = ""
    serialization: str = "cdr"
    encoding: str = ""
    reason: str = ""


@dataclass
class PoseCoverage:
    """The pose source's span against the log span, and its largest gap between poses."""

    topic: str
    poses: int
    start_ns: int
    end_ns: int
    coverage: float
    largest_gap_s: float
    source: PoseSource | None = None


@dataclass
class LogInfo:
    """Everything ``trailmap info`` shows."""

    name: str
    format: str
    start_ns: int | None
    end_ns: int | None
    duration_s: float
    message_count: int
    topics: list[TopicSummary]
    roles: RoleAssignment
    pose: PoseCoverage | None = None
    warnings: list[str] = field(default_factory=list)
    paths: list[str] = field(default_factory=list)
    tf_edges: list[TfEdge] = field(default_factory=list)
    pose_sources: list[PoseSource] = field(default_factory=list)


def _details(reader: LogReader, topic: str, msgtype: str, row: TopicSummary) -> str:
    m = reader.first_message(topic)
    if m is None:
        return "first message corrupt" if reader.report.corrupt[topic] else "no messages"
    msg = m.msg
    try:
        if msgtype == POINTCLOUD2:
            row.fields = pointcloud2_fields(msg)
            row.frame = frame_id(msg.header.frame_id)
            return f"{msg.width}x{msg.height} pts; fields {' '.join(row.fields)}"
        if msgtype == IMAGE:
            row.size = (int(msg.width), int(msg.height))
            row.encoding = str(msg.encoding)
            row.frame = frame_id(msg.header.frame_id)
            return f"{msg.encoding} {msg.width}x{msg.height}"
        if msgtype == COMPRESSED_IMAGE:
            row.size = image_size(msg)
            row.encoding = str(msg.format)
            row.frame = frame_id(msg.header.frame_id)
            dims = f" {row.size[0]}x{row.size[1]}" if row.size else " (undecodable payload)"
            return f"{msg.format}{dims}"
        if msgtype == CAMERA_INFO:
            row.size = (int(msg.width), int(msg.height))
            k = decode_camera_info(msg)
            row.frame = k.frame_id
            return f"{k.width}x{k.height} fx {k.fx:.1f} fy {k.fy:.1f} {k.frame_id}"
        if msgtype in POSE_TYPES:
            pose = POSE_DECODERS[KIND_OF_TYPE[msgtype]](msg)
            row.frame = pose.frame_id
            return (
                f"{pose.frame_id} -> {pose.child_frame_id}"
                if pose.child_frame_id
                else (f"poses in {pose.frame_id}")
            )
        if msgtype == VELODYNE_SCAN:
            model, n = velodyne_scan_info(msg)
            row.encoding = model
            row.frame = frame_id(msg.header.frame_id)
            row.fields = ["x", "y", "z", "intensity", "ring", "time"]
            return f"{model} packets, {n} per scan"
        if msgtype in TF_TYPES:
            return f"{len(msg.transforms)} transform(s) per message"
    except InputError as exc:
        return f"unusable: {exc}"
    return ""


def describe(
    reader: LogReader,
    overrides: Mapping[str, str | None] | None = None,
    *,
    base_frame: str = "base_link",
    fallback_extrinsics: Mapping[str, Any] | None = None,
    pose_source: str | None = None,
    lidar_model: str | None = None,
) -> LogInfo:
    """Summarise an open log: topics, roles, pose coverage and downstream warnings.

    ``pose_source`` / ``lidar_model`` are ``--pose-source`` / ``--lidar-model`` (see
    :func:`~trailmap.io.roles.detect_roles`).
    """
    reader.verify()
    roles = roles_for(reader, overrides, pose_source=pose_source, lidar_model=lidar_model)
    warn: list[str] = []
    dur = reader.duration_s
    rows: list[TopicSummary] = []
    for name, t in sorted(reader.topics.items()):
        span = reader.topic_span(name) if t.count > 1 else None
        span_s = (span[1] - span[0]) * 1e-9 if span else dur
        rate = (t.count - 1) / span_s if t.count > 1 and span_s > 0 else None
        row = TopicSummary(
            name,
            t.msgtype,
            t.count,
            rate,
            roles.roles_of(name),
            "",
            t.decodable,
            serialization=t.encoding,
            reason=t.reason,
        )
        if not t.decodable:
            row.details = f"undecodable ({t.reason})"
        elif t.count:
            row.details = _details(reader, name, t.msgtype, row)
        rows.append(row)
    by_name = {r.name: r for r in rows}
    info = LogInfo(
        reader.name,
        reader.format,
        reader.start_ns,
        reader.end_ns,
        dur,
        reader.message_count,
        rows,
        roles,
        warnings=warn,
        paths=[str(p) for p in reader.paths],
    )
    if info.message_count == 0:
        warn.append(f"{reader.name} holds no messages")
    undecodable = [r.name for r in rows if not r.decodable]
    if undecodable:
        warn.append(f"undecodable topics skipped: {' '.join(undecodable)}")
    for role in roles.ambiguous():
        try:
            roles.require(role)
        except InputError as exc:
            warn.append(str(exc))
    for role, need in (("lidar", "terrain analysis"), ("rgb", "segmentation"), ("depth", "")):
        if role not in roles.topics and role not in roles.ambiguous() and info.message_count:
            try:
                roles.require(role)
            except InputError as exc:
                warn.append(f"{exc}: {need or 'semantic cloud'} is not possible")
    lidar = by_name.get(roles.get("lidar") or "")
    if lidar is not None and lidar.fields:
        missing = [
            k
            for k, names in (("ring", RING_FIELDS), ("time", TIME_FIELDS))
            if not set(names) & set(lidar.fields)
        ]
        if missing:
            warn.append(
                f"no {'/'.join(missing)} field on {lidar.name}: no deskew "
                "(LIO-SAM needs ring and time)"
            )
    rgb = by_name.get(roles.get("rgb") or "")
    depth = by_name.get(roles.get("depth") or "")
    if rgb and depth and rgb.size and depth.size and rgb.size != depth.size:
        warn.append(
            f"depth {depth.size[0]}x{depth.size[1]} and RGB {rgb.size[0]}x{rgb.size[1]} "
            "differ in size"
        )
    no_info = []
    for image, info_role in ((rgb, "camera_info"), (depth, "depth_info")):
        if image is None:
            continue
        cam = by_name.get(roles.get(info_role) or "")
        if cam is None:
            no_info.append(image.name)
        elif cam.size and image.size and cam.size != image.size:
            warn.append(
                f"{cam.name} is {cam.size[0]}x{cam.size[1]} but {image.name} is "
                f"{image.size[0]}x{image.size[1]}"
            )
    if no_info:
        warn.append(
            f"camera_info missing for {' '.join(no_info)}: pass --camera-info-topic or set the "
            "camera intrinsics in the robot profile"
        )
    series = read_tf_series(reader, roles["tf"]) if roles.get("tf") else None
    if info.message_count:
        try:
            info.pose_sources = pose_sources(reader, roles, base_frame=base_frame, tf_series=series)
            source, series = resolve_pose_source(
                reader, roles, base_frame=base_frame, tf_series=series
            )
            traj, rep = load_trajectory(
                reader, roles, source=source, base_frame=base_frame, tf_series=series
            )
            gaps = (traj.stamps_ns[1:] - traj.stamps_ns[:-1]) * 1e-9
            span = (traj.end_ns - traj.start_ns) * 1e-9
            info.pose = PoseCoverage(
                source.topic,
                len(traj),
                traj.start_ns,
                traj.end_ns,
                min(1.0, span / dur) if dur > 0 else 1.0,
                float(gaps.max()) if len(gaps) else 0.0,
                source,
            )
            warn.extend(rep.lines())
            if info.pose.coverage < 0.9:
                warn.append(
                    f"{source.describe()} covers only {100 * info.pose.coverage:.0f} % of the log"
                )
        except InputError as exc:
            warn.append(str(exc))
    info.tf_edges = _tf_warnings(reader, roles, series, rows, base_frame, fallback_extrinsics, warn)
    warn.extend(reader.report.lines())
    return info


def _tf_warnings(
    reader: LogReader,
    roles: RoleAssignment,
    series: TfSeries | None,
    rows: list[TopicSummary],
    base_frame: str,
    fallback: Mapping[str, Any] | None,
    warn: list[str],
) -> list[TfEdge]:
    """Warnings for sensor frames the log's TF does not link to ``base_frame``; returns the
    TF edges (``/tf`` as read in ``series``, ``/tf_static`` read here)."""
    try:
        tf = tf_buffer(reader, roles, series)
    except InputError as exc:
        warn.append(str(exc))
        return []
    sensor_roles = {"lidar", "camera_info", "depth_info"}
    sensors = {r.frame for r in rows if r.frame and sensor_roles & set(roles.roles_of(r.name))}
    for frame in sorted(sensors):
        if tf.lookup(base_frame, frame) is None:
            where = (
                "robot profile extrinsics will be used"
                if fallback and frame in fallback
                else "add it to the robot profile's extrinsics"
            )
            warn.append(f"no TF {base_frame} -> {frame} in the log: {where}")
    return tf.edges()


def _time(ns: int | None) -> str:
    if ns is None:
        return "-"
    if ns < 10**15:  # simulation clock, not wall time
        return f"{ns * 1e-9:.3f} s"
    return datetime.fromtimestamp(ns * 1e-9, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")


def info_renderables(info: LogInfo) -> list[RenderableType]:
    """Rich renderables: a header line, the topic table, pose coverage, warnings."""
    head = Text.assemble(
        (info.name, "bold"),
        f"  {info.format}  {info.duration_s:.1f} s  {info.message_count} messages  "
        f"start {_time(info.start_ns)}",
    )
    table = Table(show_lines=False, header_style="bold")
    # identifiers are pasted into flags and grepped: folded when space is short, never cut
    for col, just in (
        ("topic", "left"),
        ("type", "left"),
        ("count", "right"),
        ("Hz", "right"),
        ("role", "left"),
        ("details", "left"),
    ):
        table.add_column(col, justify=just, overflow="fold")  # type: ignore[arg-type]
    for r in info.topics:
        table.add_row(
            r.name,
            r.msgtype.replace("/msg/", "/"),
            str(r.count),
            f"{r.rate_hz:.1f}" if r.rate_hz is not None else "-",
            ", ".join(r.roles),
            r.details if r.decodable else Text(r.details, style="red"),
        )
    out: list[RenderableType] = [head, table]
    if info.pose is not None:
        p = info.pose
        src = p.source.describe() if p.source else p.topic
        out.append(
            Text(
                f"pose coverage: {p.poses} poses from {src}, {100 * p.coverage:.0f} % of the "
                f"log, largest gap {p.largest_gap_s:.2f} s"
            )
        )
    else:
        out.append(Text("pose coverage: none (no usable pose source)", style="yellow"))
    used = info.pose.source if info.pose is not None else None
    others = [s for s in info.pose_sources if s != used]
    if others:
        flags = ", ".join(f"--pose-source {s.spec} ({s.describe()})" for s in others)
        out.append(Text(f"other pose sources: {flags}"))
    for w in info.warnings:
        out.append(Text(f"warning: {w}", style="yellow"))
    return out


def inspect_log(
    paths: Path | str | Sequence[Path | str],
    overrides: Mapping[str, str | None] | None = None,
    *,
    recover: bool = False,
    base_frame: str = "base_link",
    fallback_extrinsics: Mapping[str, Any] | None = None,
    pose_source: str | None = None,
    lidar_model: str | None = None,
) -> LogInfo:
    """Open, :func:`describe` and close a log."""
    with open_log(paths, recover=recover) as reader:
        return describe(
            reader,
            overrides,
            base_frame=base_frame,
            fallback_extrinsics=fallback_extrinsics,
            pose_source=pose_source,
            lidar_model=lidar_model,
        )


def print_info(
    paths: Path | str | Sequence[Path | str],
    console: Console | None = None,
    overrides: Mapping[str, str | None] | None = None,
    *,
    recover: bool = False,
    base_frame: str = "base_link",
    fallback_extrinsics: Mapping[str, Any] | None = None,
    pose_source: str | None = None,
    lidar_model: str | None = None,
) -> LogInfo:
    """``trailmap info``: print the log's summary to ``console`` and return it."""
    info = inspect_log(
        paths,
        overrides,
        recover=recover,
        base_frame=base_frame,
        fallback_extrinsics=fallback_extrinsics,
        pose_source=pose_source,
        lidar_model=lidar_model,
    )
    render_info(info, console or Console())
    return info


def render_info(info: LogInfo, console: Console) -> None:
    """Print ``info`` to ``console``. On a terminal the table fits its width (long names fold
    onto further lines); elsewhere (a pipe, a file) the output is as wide as its content, so
    every topic and type name stays on one line, whole."""
    group = Group(*info_renderables(info))
    if console.is_terminal:
        console.print(group)
        return
    wide = console.options.update(width=100_000)
    width = max(console.width, Measurement.get(console, wide, group).maximum)
    old = console.width
    console.width = width
    try:
        console.print(group, crop=False)
    finally:
        console.width = old


INFO_SCHEMA = "info.schema.json"
"""File name of the JSON Schema of :func:`info_to_dict` output (in ``trailmap/data``)."""
INFO_SCHEMA_ID = "trailmap.info/1"


def info_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) that ``trailmap info --json`` output validates against."""
    from importlib.resources import files

    return json.loads(files("trailmap").joinpath("data", INFO_SCHEMA).read_text())


def info_to_dict(info: LogInfo) -> dict[str, Any]:
    """The whole report as plain JSON types (``trailmap info --json``); see :func:`info_schema`.

    Times are integer ns (log clock), durations s, rates Hz; ``size`` is [width, height] px.
    """
    topics = [
        {
            "name": r.name,
            "type": r.msgtype,
            "count": r.count,
            "rate_hz": r.rate_hz,
            "roles": list(r.roles),
            "decodable": r.decodable,
            "reason": r.reason,
            "serialization": r.serialization,
            "encoding": r.encoding,
            "size": list(r.size) if r.size else None,
            "fields": list(r.fields),
            "frame": r.frame,
            "details": r.details,
        }
        for r in info.topics
    ]
    pose = None
    if info.pose is not None and info.pose.source is not None:
        p = info.pose
        pose = {
            "source": p.source.as_dict(),
            "poses": p.poses,
            "start_ns": p.start_ns,
            "end_ns": p.end_ns,
            "coverage": p.coverage,
            "largest_gap_s": p.largest_gap_s,
        }
    roles = info.roles
    return {
        "schema": INFO_SCHEMA_ID,
        "name": info.name,
        "paths": list(info.paths),
        "format": info.format,
        "start_ns": info.start_ns,
        "end_ns": info.end_ns,
        "duration_s": info.duration_s,
        "message_count": info.message_count,
        "topics": topics,
        "roles": dict(sorted(roles.topics.items())),
        "ambiguous": {r: list(roles.candidates[r]) for r in sorted(roles.ambiguous())},
        "overridden": sorted(roles.overridden),
        "pose": pose,
        "pose_sources": [s.as_dict() for s in info.pose_sources],
        "tf": [
            {
                "parent": e.parent,
                "child": e.child,
                "static": e.static,
                "constant": e.constant,
                "count": e.count,
            }
            for e in info.tf_edges
        ],
        "warnings": list(info.warnings),
    }


def info_json(
    paths: Path | str | Sequence[Path | str],
    overrides: Mapping[str, str | None] | None = None,
    *,
    recover: bool = False,
    base_frame: str = "base_link",
    fallback_extrinsics: Mapping[str, Any] | None = None,
    pose_source: str | None = None,
    lidar_model: str | None = None,
) -> dict[str, Any]:
    """``trailmap info LOG --json``: :func:`inspect_log` as :func:`info_to_dict`."""
    return info_to_dict(
        inspect_log(
            paths,
            overrides,
            recover=recover,
            base_frame=base_frame,
            fallback_extrinsics=fallback_extrinsics,
            pose_source=pose_source,
            lidar_model=lidar_model,
        )
    )
