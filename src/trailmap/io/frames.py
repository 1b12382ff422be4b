"""Frames for the pipeline: the odometry trajectory, RGB-D frames and LiDAR scans.

Everything is aligned on header stamps (ns), not log times. Streams are read once, in log
order, with a small reorder window so out-of-order stamps come out sorted; memory stays bounded
by that window whatever the log's length. Whatever is dropped (unpaired, outside pose coverage,
corrupt, late) is counted in a report dataclass the caller passes in: never silently.

With ``decode=False`` the iterators yield :class:`EncodedRGBDFrame` / :class:`EncodedScan`
(paired and ordered, not yet turned into arrays): the consumer decodes each in the thread that
uses it (build-map's camera and LiDAR branches), so the reading thread only reads, pairs and
orders. The same counts land in the reports either way.
"""

from __future__ import annotations

import bisect
import heapq
import math
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from itertools import count
from typing import Any

import numpy as np

from trailmap.io.decode import (
    CorruptMessage,
    UnsupportedMessage,
    decode_camera_info,
    decode_depth,
    decode_labels,
    decode_pointcloud2,
    decode_rgb,
    stamp_ns,
)
from trailmap.io.poses import PoseReport, load_trajectory
from trailmap.io.reader import LogReader, Message
from trailmap.io.roles import RoleAssignment
from trailmap.io.velodyne import VELODYNE_SCAN, decode_velodyne_scan
from trailmap.types import CameraIntrinsics, LidarScan, RGBDFrame, Trajectory

__all__ = [
    "EncodedRGBDFrame",
    "EncodedScan",
    "PoseReport",
    "RGBDReport",
    "ScanReport",
    "iter_lidar_scans",
    "iter_rgbd_frames",
    "iter_sensor_frames",
    "load_trajectory",
]


def _lines(report: Any, labels: dict[str, str]) -> list[str]:
    out = [f"{getattr(report, k)} {text}" for k, text in labels.items() if getattr(report, k)]
    return out + list(getattr(report, "notes", []))


def _header_stamp(msg: Any, log_time_ns: int) -> tuple[int, bool]:
    s = stamp_ns(msg.header)
    return (s, False) if s > 0 else (log_time_ns, True)


class _PoseGate:
    """Decides whether a stamp lies inside the trajectory and not within a large pose gap."""

    def __init__(self, trajectory: Trajectory | None, max_gap_s: float | None) -> None:
        self.traj = trajectory
        self.max_gap_ns = None if max_gap_s is None else int(max_gap_s * 1e9)

    def ok(self, stamp: int) -> bool:
        if self.traj is None:
            return True
        st = self.traj.stamps_ns
        if stamp < st[0] or stamp > st[-1]:
            return False
        if self.max_gap_ns is None:
            return True
        i = int(np.searchsorted(st, stamp))
        if i == 0 or st[i] == stamp:
            return True
        return int(st[i] - st[i - 1]) <= self.max_gap_ns

    def admit(self, stamp: int, last: float, report: RGBDReport | ScanReport) -> bool:
        """Whether a frame stamped ``stamp`` (ns) is kept: it must come after the ``last``
        yielded stamp and lie in pose coverage; a drop is counted in the report's ``late`` or
        ``outside_pose``."""
        if stamp <= last:
            report.late += 1
            return False
        if not self.ok(stamp):
            report.outside_pose += 1
            return False
        return True


_COUNT_LOCK = threading.Lock()


def _add(report: Any, name: str, n: int = 1) -> None:
    """``report.name += n`` under one lock: the reading thread and a decoding thread may both
    count the same field (``corrupt``)."""
    with _COUNT_LOCK:
        setattr(report, name, getattr(report, name) + n)


def _decode(func: Any, msg: Any, topic: str | None, reader: LogReader, **kwargs: Any) -> Any:
    """``func(msg, **kwargs)``; an :class:`UnsupportedMessage` is re-raised naming topic and log."""
    try:
        return func(msg, **kwargs)
    except UnsupportedMessage as exc:
        raise UnsupportedMessage(f"{topic} in {reader.name}: {exc}") from None


# --------------------------------------------------------------------------------------------
# RGB-D


@dataclass
class RGBDReport:
    """Counts of the RGB-D pairing: what was read, yielded and dropped (with the reason)."""

    rgb: int = 0
    depth: int = 0
    frames: int = 0
    unpaired_rgb: int = 0
    unpaired_depth: int = 0
    outside_pose: int = 0
    no_camera_info: int = 0
    corrupt: int = 0
    late: int = 0
    labels_matched: int = 0
    labels_missing: int = 0
    stamps_from_log_time: int = 0
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        return _lines(
            self,
            {
                "unpaired_rgb": "RGB images without depth within the tolerance dropped",
                "unpaired_depth": "depth images without RGB within the tolerance dropped",
                "outside_pose": "RGB-D frames outside pose coverage dropped",
                "no_camera_info": "RGB-D frames before the first camera_info dropped",
                "corrupt": "corrupt RGB-D messages skipped",
                "late": "RGB-D frames arriving after the reorder window dropped",
                "labels_missing": "frames without a matching labels image",
                "stamps_from_log_time": "images without header stamp (log time used)",
            },
        )

    @property
    def dropped(self) -> int:
        return self.unpaired_rgb + self.outside_pose + self.no_camera_info + self.late


def _pop_nearest(pending: list, stamp: int, tol: int) -> tuple[Any, int]:
    """Remove entries too old to match ``stamp``; pop the nearest within ``tol``."""
    old = 0
    while pending and pending[0][0] < stamp - tol:
        pending.pop(0)
        old += 1
    best = None
    for j, entry in enumerate(pending):
        if entry[0] > stamp + tol:
            break
        if best is None or abs(entry[0] - stamp) < abs(pending[best][0] - stamp):
            best = j
    return (pending.pop(best)[2] if best is not None else None), old


class _RGBDPairer:
    """Pairs RGB with depth (and labels) by stamp; fed messages, yields encoded frames in stamp
    order (:meth:`decode` turns one into arrays, in whichever thread uses it)."""

    def __init__(
        self,
        reader: LogReader,
        roles: RoleAssignment,
        gate: _PoseGate,
        tolerance_s: float,
        reorder_window_s: float,
        fallback: CameraIntrinsics | None,
        report: RGBDReport,
    ) -> None:
        self.rgb = roles.require("rgb")
        self.depth = roles.require("depth")
        self.info = roles.get("camera_info")
        self.dinfo = roles.get("depth_info") or self.info
        if self.dinfo is None and fallback is None:
            roles.require("camera_info", "or set the camera intrinsics in the robot profile")
        self.labels = roles.get("labels")
        self.topics = {t for t in (self.rgb, self.depth, self.info, self.dinfo, self.labels) if t}
        self.reader, self.gate, self.fallback, self.rep = reader, gate, fallback, report
        self.tol = int(tolerance_s * 1e9)
        self.window = int(reorder_window_s * 1e9)
        self.pend: dict[str, list] = {self.rgb: [], self.depth: []}
        if self.labels:
            self.pend[self.labels] = []
        self.known: dict[str, CameraIntrinsics] = {}
        self.seq = count()
        self.newest = -math.inf
        self.last = -math.inf
        self.noted = False
        self.before = {t: reader.report.corrupt[t] for t in self.pend}

    def feed(self, m: Message) -> Iterator[EncodedRGBDFrame]:
        if m.topic in (self.info, self.dinfo):
            try:
                self.known[m.topic] = _decode(decode_camera_info, m.msg, m.topic, self.reader)
            except CorruptMessage:
                _add(self.rep, "corrupt")
            return
        stamp, from_log = _header_stamp(m.msg, m.log_time_ns)
        self.rep.stamps_from_log_time += from_log
        if m.topic == self.rgb:
            self.rep.rgb += 1
        elif m.topic == self.depth:
            self.rep.depth += 1
        bisect.insort(self.pend[m.topic], (stamp, next(self.seq), m.msg))
        self.newest = max(self.newest, stamp)
        yield from self._flush(self.newest - self.window - self.tol)

    def finish(self) -> Iterator[EncodedRGBDFrame]:
        yield from self._flush(math.inf)
        self.rep.unpaired_depth += len(self.pend[self.depth])
        for t, n in self.before.items():
            _add(self.rep, "corrupt", self.reader.report.corrupt[t] - n)

    def _flush(self, limit: float) -> Iterator[EncodedRGBDFrame]:
        rep, queue = self.rep, self.pend[self.rgb]
        while queue and queue[0][0] <= limit:
            stamp, _, rmsg = queue.pop(0)
            dmsg, old = _pop_nearest(self.pend[self.depth], stamp, self.tol)
            rep.unpaired_depth += old
            lmsg = _pop_nearest(self.pend[self.labels], stamp, self.tol)[0] if self.labels else None
            if dmsg is None:
                rep.unpaired_rgb += 1
                continue
            if not self.gate.admit(stamp, self.last, rep):
                continue
            k_depth = (self.known.get(self.dinfo) if self.dinfo else None) or self.fallback
            k_rgb = (self.known.get(self.info) if self.info else None) or self.fallback or k_depth
            if k_depth is None:
                rep.no_camera_info += 1
                continue
            # the stamp holds its place in the order whether or not its images decode
            self.last = stamp
            yield EncodedRGBDFrame(stamp, rmsg, dmsg, lmsg, k_depth, k_rgb, self)

    def decode(self, enc: EncodedRGBDFrame) -> RGBDFrame | None:
        """The frame's arrays; None (counted ``corrupt``) when an image does not decode.
        Called from the thread that uses the frame, in stamp order."""
        rep = self.rep
        try:
            rgb_img = _decode(decode_rgb, enc.rgb, self.rgb, self.reader)
            depth_img = _decode(decode_depth, enc.depth, self.depth, self.reader)
            lab = None
            if enc.labels is not None:
                lab = _decode(decode_labels, enc.labels, self.labels, self.reader)
        except CorruptMessage:
            _add(rep, "corrupt")
            return None
        if self.labels:
            _add(rep, "labels_missing" if lab is None else "labels_matched")
        k_depth = enc.intrinsics
        size = (k_depth.width, k_depth.height)
        if size != (depth_img.shape[1], depth_img.shape[0]) and not self.noted:
            self.noted = True
            rep.notes.append(
                f"camera_info is {size[0]}x{size[1]} but depth is "
                f"{depth_img.shape[1]}x{depth_img.shape[0]}: intrinsics do not fit the depth"
            )
        _add(rep, "frames")
        return RGBDFrame(enc.stamp_ns, rgb_img, depth_img, k_depth, lab, enc.rgb_intrinsics)


@dataclass(frozen=True)
class EncodedRGBDFrame:
    """An RGB-D frame paired by stamp (ns) and admitted (pose coverage, order), its images
    still messages: :meth:`decode` gives the :class:`RGBDFrame`, or None when an image is
    corrupt (counted in the pairing's report)."""

    stamp_ns: int
    rgb: Any
    depth: Any
    labels: Any | None
    intrinsics: CameraIntrinsics
    rgb_intrinsics: CameraIntrinsics | None
    _pairer: _RGBDPairer = field(repr=False, compare=False)

    def decode(self) -> RGBDFrame | None:
        return self._pairer.decode(self)


def iter_rgbd_frames(
    reader: LogReader,
    roles: RoleAssignment,
    *,
    trajectory: Trajectory | None = None,
    tolerance_s: float = 0.02,
    reorder_window_s: float = 0.5,
    max_pose_gap_s: float | None = 1.0,
    intrinsics: CameraIntrinsics | None = None,
    report: RGBDReport | None = None,
    decode: bool = True,
) -> Iterator[RGBDFrame] | Iterator[EncodedRGBDFrame]:
    """RGB + depth (+ labels) paired by header stamp within ``tolerance_s``, in stamp order.

    ``intrinsics`` is the fallback (robot profile) when the log has no camera_info. With a
    ``trajectory``, frames outside its span or inside a pose gap over ``max_pose_gap_s`` are
    dropped. Counts land in ``report``. Missing roles raise :class:`InputError` right away.
    ``decode=False`` yields :class:`EncodedRGBDFrame` for the consumer to decode.
    """
    return _one_pass(
        reader,
        roles,
        _PoseGate(trajectory, max_pose_gap_s),
        reorder_window_s,
        decode,
        rgbd=report if report is not None else RGBDReport(),
        tolerance_s=tolerance_s,
        intrinsics=intrinsics,
    )


@dataclass
class ScanReport:
    """Counts of the LiDAR stream: scans read, yielded and dropped (with the reason)."""

    messages: int = 0
    scans: int = 0
    outside_pose: int = 0
    corrupt: int = 0
    late: int = 0
    without_time: int = 0
    without_ring: int = 0
    stamps_from_log_time: int = 0
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        return _lines(
            self,
            {
                "outside_pose": "LiDAR scans outside pose coverage dropped",
                "corrupt": "corrupt LiDAR scans skipped",
                "late": "LiDAR scans arriving after the reorder window dropped",
                "without_time": "LiDAR scans without per-point time (no deskew)",
                "without_ring": "LiDAR scans without ring field",
                "stamps_from_log_time": "LiDAR scans without header stamp (log time used)",
            },
        )


class _ScanOrderer:
    """Orders LiDAR scans by stamp within a window; fed messages, yields encoded scans
    (:meth:`decode` turns one into a :class:`LidarScan`)."""

    def __init__(
        self,
        reader: LogReader,
        roles: RoleAssignment,
        gate: _PoseGate,
        reorder_window_s: float,
        report: ScanReport,
    ) -> None:
        self.topic = roles.require("lidar")
        self.topics = {self.topic}
        self.packets = reader.topics[self.topic].msgtype == VELODYNE_SCAN
        self.model = roles.lidar_model
        self.reader, self.gate, self.rep = reader, gate, report
        self.window = int(reorder_window_s * 1e9)
        self.heap: list[tuple[int, int, Any]] = []
        self.seq = count()
        self.last = -math.inf
        self.newest = -math.inf
        self.before = reader.report.corrupt[self.topic]

    def feed(self, m: Message) -> Iterator[EncodedScan]:
        self.rep.messages += 1
        stamp, from_log = _header_stamp(m.msg, m.log_time_ns)
        self.rep.stamps_from_log_time += from_log
        heapq.heappush(self.heap, (stamp, next(self.seq), m.msg))
        self.newest = max(self.newest, stamp)
        yield from self._emit(self.newest - self.window)

    def finish(self) -> Iterator[EncodedScan]:
        yield from self._emit(math.inf)
        _add(self.rep, "corrupt", self.reader.report.corrupt[self.topic] - self.before)

    def _emit(self, limit: float) -> Iterator[EncodedScan]:
        while self.heap and self.heap[0][0] <= limit:
            stamp, _, msg = heapq.heappop(self.heap)
            if not self.gate.admit(stamp, self.last, self.rep):
                continue
            self.last = stamp  # its place in the order, whether or not it decodes
            yield EncodedScan(stamp, msg, self)

    def decode(self, enc: EncodedScan) -> LidarScan | None:
        """The scan's arrays; None (counted ``corrupt``) when the message does not decode.
        The stamp may be the log time: point times are relative to it."""
        rep = self.rep
        try:
            if self.packets:
                scan = _decode(decode_velodyne_scan, enc.msg, self.topic, self.reader,
                               stamp=enc.stamp_ns, model=self.model)
            else:
                scan = _decode(decode_pointcloud2, enc.msg, self.topic, self.reader,
                               stamp=enc.stamp_ns)
        except CorruptMessage:
            _add(rep, "corrupt")
            return None
        rep.without_time += scan.time is None
        rep.without_ring += scan.ring is None
        rep.scans += 1
        return scan


@dataclass(frozen=True)
class EncodedScan:
    """A LiDAR scan ordered by stamp (ns) and admitted, still a message: :meth:`decode` gives
    the :class:`LidarScan` (sensor frame), or None when it is corrupt (counted)."""

    stamp_ns: int
    msg: Any
    _orderer: _ScanOrderer = field(repr=False, compare=False)

    def decode(self) -> LidarScan | None:
        return self._orderer.decode(self)


def iter_lidar_scans(
    reader: LogReader,
    roles: RoleAssignment,
    *,
    trajectory: Trajectory | None = None,
    reorder_window_s: float = 0.5,
    max_pose_gap_s: float | None = 1.0,
    report: ScanReport | None = None,
    decode: bool = True,
) -> Iterator[LidarScan] | Iterator[EncodedScan]:
    """LiDAR scans (sensor frame) in header-stamp order; counts land in ``report``.

    With a ``trajectory``, scans outside its span or inside a pose gap are dropped and counted.
    ``decode=False`` yields :class:`EncodedScan` for the consumer to decode.
    """
    return _one_pass(
        reader,
        roles,
        _PoseGate(trajectory, max_pose_gap_s),
        reorder_window_s,
        decode,
        scans=report if report is not None else ScanReport(),
    )


def iter_sensor_frames(
    reader: LogReader,
    roles: RoleAssignment,
    *,
    trajectory: Trajectory | None = None,
    tolerance_s: float = 0.02,
    reorder_window_s: float = 0.5,
    max_pose_gap_s: float | None = 1.0,
    intrinsics: CameraIntrinsics | None = None,
    rgbd_report: RGBDReport | None = None,
    scan_report: ScanReport | None = None,
    decode: bool = True,
) -> Iterator[RGBDFrame | LidarScan] | Iterator[EncodedRGBDFrame | EncodedScan]:
    """RGB-D frames and LiDAR scans from ONE pass over the log (each kind in stamp order).

    Same options as :func:`iter_rgbd_frames` and :func:`iter_lidar_scans`; a standalone MCAP
    interleaves all topics in its chunks, so one pass reads (and decompresses) it once.
    """
    return _one_pass(
        reader,
        roles,
        _PoseGate(trajectory, max_pose_gap_s),
        reorder_window_s,
        decode,
        rgbd=rgbd_report if rgbd_report is not None else RGBDReport(),
        scans=scan_report if scan_report is not None else ScanReport(),
        tolerance_s=tolerance_s,
        intrinsics=intrinsics,
    )


def _one_pass(
    reader: LogReader,
    roles: RoleAssignment,
    gate: _PoseGate,
    reorder_window_s: float,
    decode: bool,
    *,
    rgbd: RGBDReport | None = None,
    scans: ScanReport | None = None,
    tolerance_s: float = 0.02,
    intrinsics: CameraIntrinsics | None = None,
) -> Iterator[Any]:
    """RGB-D pairing (when ``rgbd`` is given) and scan ordering (when ``scans`` is) in one pass.

    The processors are built here, before iteration, so missing roles raise right away.
    """
    procs: list[Any] = []
    if rgbd is not None:
        procs.append(
            _RGBDPairer(reader, roles, gate, tolerance_s, reorder_window_s, intrinsics, rgbd)
        )
    if scans is not None:
        procs.append(_ScanOrderer(reader, roles, gate, reorder_window_s, scans))
    items = _run(reader, procs)
    return _decoded(items) if decode else items


def _run(reader: LogReader, procs: list[Any]) -> Iterator[Any]:
    """One pass over the processors' topics, each message fed to the processors that want it."""
    topics = sorted(set().union(*(p.topics for p in procs)))
    messages = reader.messages(topics)
    try:
        for m in messages:
            for p in procs:
                if m.topic in p.topics:
                    yield from p.feed(m)
    finally:  # a pass ended early ends the read at once (its read-ahead threads with it)
        close = getattr(messages, "close", None)
        if close is not None:
            close()
    for p in procs:
        yield from p.finish()


def _decoded(items: Iterator[EncodedRGBDFrame | EncodedScan]) -> Iterator[Any]:
    """The items decoded where they are read; the corrupt ones (counted) left out."""
    for item in items:
        out = item.decode()
        if out is not None:
            yield out
