"""A log opened for one run: the reader, its topic roles, the robot profile, the topic digests
the keys need, and (loaded on first use, memoised in the stage cache) the trajectory and the
sensor extrinsics."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trailmap.errors import ConfigKeyError, InputError
from trailmap.io import (
    LogReader,
    load_tf,
    load_trajectory,
    open_log,
    resolve_extrinsic,
    roles_for,
    sensor_frame,
)
from trailmap.pipeline.context import RunContext
from trailmap.pipeline.graph import KeyInputs
from trailmap.pipeline.keys import stage_key, topic_digests
from trailmap.pipeline.memo import load_npz_memo, save_npz_memo
from trailmap.robot import RobotProfile, load_profile
from trailmap.types import Trajectory

__all__ = ["POSE_TYPES", "OpenedLog", "open_run_log"]

# every topic a trajectory may come from (the pose source): they all enter both sensor keys
POSE_TYPES = frozenset({"nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped",
                        "geometry_msgs/msg/PoseWithCovarianceStamped", "tf2_msgs/msg/TFMessage"})


@dataclass
class OpenedLog:
    """A log opened for one run: reader, roles, what the keys need, and (loaded on first use)
    the trajectory and the extrinsics."""

    reader: LogReader
    roles: Any
    profile: RobotProfile
    digests: dict[str, str]
    recover: bool
    source: dict[str, Any]
    memo: Callable[[str], Path] | None = None  # StageCache.memo_path (None: no memo)
    hold_memo: bool = False  # keep new memos unwritten until save_memo()
    held: list[Callable[[], Any]] = field(default_factory=list)  # memo writes not yet made
    _trajectory: tuple[Trajectory, list[str]] | None = None
    _unsaved: Path | None = None
    _tf: Any = None

    def key_inputs(self, deskew: bool | None = None) -> KeyInputs:
        """What the stage keys read of this log (:class:`~trailmap.pipeline.graph.KeyInputs`)."""
        poses = {f"pose:{t}": d for t, d in self.digests.items()
                 if self.reader.topics[t].msgtype in POSE_TYPES}
        return KeyInputs(self.digests, dict(self.roles.topics), poses, self.profile,
                         self.recover, self.source, deskew)

    @property
    def trajectory(self) -> Trajectory:
        """The robot trajectory from the pose source; memoised in the cache
        (``logs/<key>.trajectory.npz``, keyed by the digests of the topics this run read, the
        roles and the base frame), so a rebuild from the cache need not read the log again."""
        if self._trajectory is None:
            memo = None
            if self.memo is not None:
                key = stage_key("trajectory", 1, digests=self.digests,
                                roles=dict(sorted(self.roles.topics.items())),
                                pose_source=repr(self.roles.pose_source),
                                base_frame=self.profile.base_frame)
                memo = self.memo(f"{key}.trajectory.npz")
                self._trajectory = _load_trajectory_memo(memo)
            if self._trajectory is None:
                traj, report = load_trajectory(self.reader, self.roles,
                                               base_frame=self.profile.base_frame)
                self._trajectory = (traj, report.lines())
                self._unsaved = memo
        if not self.hold_memo:
            self.save_memo()
        return self._trajectory[0]

    def save_memo(self) -> None:
        """Write the memos held back (the topic digests', the trajectory's; see ``hold_memo``)."""
        self.hold_memo = False
        for write in self.held:
            write()
        self.held.clear()
        if self._unsaved is not None and self._trajectory is not None:
            _save_trajectory_memo(self._unsaved, *self._trajectory)
            self._unsaved = None

    @property
    def pose_lines(self) -> list[str]:
        _ = self.trajectory
        assert self._trajectory is not None
        return list(self._trajectory[1])

    def extrinsic(self, role: str, default_frame: str):
        if self._tf is None:
            self._tf = load_tf(self.reader, self.roles, dynamic=False)
        topic = self.roles[role if role != "camera" else "depth"]
        frame = sensor_frame(self.reader, topic, default_frame)
        return resolve_extrinsic(self._tf, self.profile.base_frame, frame,
                                 self.profile.extrinsics(), role=role)


def open_run_log(ctx: RunContext, log, overrides: Mapping[str, str] | None, recover: bool,
                 required: Iterable[str], topic_roles: Iterable[str],
                 pose_source: str | None = None, lidar_model: str | None = None) -> OpenedLog:
    """Open ``log`` for a run: its roles (the config's topics, then ``overrides``), each role of
    ``required`` checked, and the digests of the topics of ``topic_roles`` and of every pose
    source (memoised in the cache)."""
    cfg = ctx.config
    reader = open_log(log, recover=recover)
    try:
        roles = roles_for(reader, {**cfg.topics.overrides(), **(overrides or {})},
                          pose_source=pose_source, lidar_model=lidar_model)
        for role in required:
            roles.require(role)
        if "rgb" in required and cfg.segmenter.backend == "labels":
            try:
                roles.require("labels")
            except InputError as exc:
                raise ConfigKeyError(f"{exc} or use {{segmenter.backend}} trailnet ('labels' "
                                     "reads ground-truth images)") from None
        profile = load_profile(cfg.robot)
        topics = [t for r in topic_roles if (t := roles.get(r))]
        topics += [t for t, info in reader.topics.items() if info.msgtype in POSE_TYPES]
        memo = None if ctx.cache.ephemeral else ctx.cache.memo_path
        held: list[Callable[[], Any]] = []  # written with the trajectory's memo
        digests = topic_digests(reader, topics, memo, recover=recover, held=held)
    except BaseException:
        reader.close()
        raise
    return OpenedLog(reader, roles, profile, digests, recover,
                     {"pose_source": pose_source, "lidar_model": roles.lidar_model}, memo,
                     held=held)


def _load_trajectory_memo(path: Path) -> tuple[Trajectory, list[str]] | None:
    """A memoised trajectory and its pose report lines (None when absent, damaged or
    unreadable: see :func:`~trailmap.pipeline.memo.load_npz_memo`)."""
    z = load_npz_memo(path)
    if z is None:
        return None
    try:
        traj = Trajectory(z["stamps_ns"], z["positions"], z["quaternions"],
                          str(z["frame_id"]), str(z["child_frame_id"]))
        return traj, [str(line) for line in z["lines"]]
    except (ValueError, KeyError):
        return None


def _save_trajectory_memo(path: Path, traj: Trajectory, lines: list[str]) -> None:
    save_npz_memo(path, {"stamps_ns": traj.stamps_ns, "positions": traj.positions,
                         "quaternions": traj.quaternions, "frame_id": np.array(traj.frame_id),
                         "child_frame_id": np.array(traj.child_frame_id),
                         "lines": np.array(lines, dtype=str)})
