"""Topic roles (lidar, rgb, depth, camera_info, odometry, labels, tf) from types and names.

Detection never hard-codes a topic: it filters by message type, ranks by name hints (ZED,
Velodyne and LIO-SAM conventions for ROS1 and ROS2), and takes the unique best candidate.
Any role can be set explicitly (config / ``--<role>-topic`` flags); a role that is missing or
ambiguous is only an error when a caller requires it, and the error lists ready-to-paste flags.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Literal

from trailmap.errors import InputError
from trailmap.io.reader import LogReader, TopicInfo

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
VELODYNE_SCAN = "velodyne_msgs/msg/VelodyneScan"
LASER_SCAN = "sensor_msgs/msg/LaserScan"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COVARIANCE = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE_TYPES = frozenset({ODOMETRY, POSE_STAMPED, POSE_COVARIANCE})
TF_TYPES = frozenset({"tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"})
IMAGE_TYPES = frozenset({IMAGE, COMPRESSED_IMAGE})

ROLES: tuple[str, ...] = (
    "lidar",
    "rgb",
    "depth",
    "camera_info",
    "depth_info",
    "odometry",
    "labels",
    "tf",
    "tf_static",
)
ROLE_TYPES: dict[str, frozenset[str]] = {
    "lidar": frozenset({POINTCLOUD2, VELODYNE_SCAN}),
    "rgb": IMAGE_TYPES,
    "depth": IMAGE_TYPES,
    "camera_info": frozenset({CAMERA_INFO}),
    "depth_info": frozenset({CAMERA_INFO}),
    "odometry": POSE_TYPES,  # detected among Odometry only; poses by --pose-source or flag
    "labels": IMAGE_TYPES,
    "tf": TF_TYPES,
    "tf_static": TF_TYPES,
}
ROLE_FLAGS: dict[str, str] = {r: f"--{r.replace('_', '-')}-topic" for r in ROLES}
"""CLI flag per role, e.g. ``rgb`` -> ``--rgb-topic``."""

LIO_SAM_ODOMETRY = "/lio_sam/mapping/odometry"
_LABEL_WORDS = ("label", "semantic", "ground_truth", "groundtruth", "segmentation", "/gt/")
_NOT_RGB = ("depth", "disparity", "confidence", "mask", "point_cloud", "normal", *_LABEL_WORDS)
_TRANSPORTS = ("compressed", "compresseddepth", "theora", "zstd")


@dataclass(frozen=True)
class PoseSpec:
    """A parsed ``--pose-source``: ``auto`` (detect), ``topic`` (an Odometry, PoseStamped,
    PoseWithCovarianceStamped or TF topic) or ``tf`` (a TF chain ``parent`` -> ``child``;
    both empty: the chain is detected)."""

    kind: Literal["auto", "topic", "tf"] = "auto"
    topic: str = ""
    parent: str = ""
    child: str = ""


POSE_SOURCE_HELP = (
    "auto, a pose topic (/odom: Odometry, PoseStamped or PoseWithCovarianceStamped), "
    "tf (detect the chain) or tf:PARENT:CHILD (e.g. tf:odom:base_link)"
)


def parse_pose_source(spec: str | PoseSpec | None) -> PoseSpec:
    """``--pose-source`` text -> :class:`PoseSpec`; bad text raises :class:`InputError`."""
    if isinstance(spec, PoseSpec):
        return spec
    text = (spec or "").strip()
    if text in ("", "auto"):
        return PoseSpec()
    if text.startswith("/"):
        return PoseSpec("topic", text)
    parts = text.split(":")
    if parts[0] == "tf" and len(parts) == 1:
        return PoseSpec("tf")
    if parts[0] == "tf" and len(parts) == 3 and all(p.strip() for p in parts[1:]):
        parent, child = (p.strip().lstrip("/") for p in parts[1:])
        if parent == child:
            raise InputError(f"--pose-source {text}: parent and child frame are the same")
        return PoseSpec("tf", parent=parent, child=child)
    raise InputError(f"--pose-source {text!r}: use {POSE_SOURCE_HELP}")


@dataclass(frozen=True)
class RoleAssignment:
    """The topic chosen per role, and the candidates of roles that could not be decided.

    ``topics`` maps role -> topic (decided roles only); ``candidates`` maps role -> the ranked
    candidates when several fit (ambiguous when none was chosen); ``compatible`` maps each
    undecided role -> the topics of a fitting type (hints for a missing role).
    """

    log_name: str
    topics: dict[str, str]
    candidates: dict[str, tuple[str, ...]] = field(default_factory=dict)
    overridden: frozenset[str] = frozenset()
    empty: bool = False
    compatible: dict[str, tuple[str, ...]] = field(default_factory=dict)
    pose_source: PoseSpec = PoseSpec()
    near: dict[str, tuple[str, ...]] = field(default_factory=dict)
    present: tuple[str, ...] = ()
    lidar_model: str | None = None

    def get(self, role: str) -> str | None:
        return self.topics.get(role)

    def __getitem__(self, role: str) -> str:
        return self.require(role)

    def require(self, role: str, alternative: str = "") -> str:
        """The topic of ``role``, or an :class:`InputError` that lists ready-to-paste flags.

        ``alternative`` is appended to the advice, e.g. ``"or set the camera intrinsics in the
        robot profile"``.
        """
        alt = f" {alternative}" if alternative else ""
        if self.empty:
            raise InputError(f"{self.log_name} has no messages: no {role} topic to use")
        if role in self.topics:
            return self.topics[role]
        flag = ROLE_FLAGS[role]
        cands = self.candidates.get(role, ())
        if len(cands) > 1:
            flags = " ".join(f"{flag} {c}" for c in cands)
            raise InputError(f"no unique {role} topic in {self.log_name}: pass one of {flags}{alt}")
        used = {t for r, t in self.topics.items() if r not in ("camera_info", "depth_info")}
        others = [c for c in self.compatible.get(role, ()) if c not in used and _may_be(role, c)]
        types = " or ".join(sorted(t.rsplit("/", 1)[-1] for t in ROLE_TYPES[role]))
        if others:
            flags = " ".join(f"{flag} {c}" for c in others)
            one = "" if len(others) == 1 else "one of "
            raise InputError(
                f"no {role} topic detected in {self.log_name}: pass {one}{flags} if it is "
                f"there{alt}"
            )
        fitting = self.compatible.get(role, ())
        if fitting:
            raise InputError(
                f"no {role} topic in {self.log_name}: its {types} topics are used by other "
                f"roles or look like other data ({' '.join(fitting)}): pass {flag} TOPIC if "
                f"one of them is {role}{alt}"
            )
        near = self.near.get(role, ())
        if near:
            raise InputError(
                f"no {role} topic: {self.log_name} has {', '.join(near)} and no usable {types} "
                f"topic for {flag}{alt}"
            )
        shown = ", ".join(self.present[:10]) + (", ..." if len(self.present) > 10 else "")
        raise InputError(
            f"no {role} topic: {self.log_name} has no {types} topic for {flag} (it has "
            f"{shown or 'no topics'}){alt}"
        )

    def roles_of(self, topic: str) -> list[str]:
        """Roles assigned to ``topic`` (for display)."""
        return [r for r, t in self.topics.items() if t == topic]

    def ambiguous(self) -> list[str]:
        """Roles left undecided although several candidates exist."""
        return [r for r, c in self.candidates.items() if len(c) > 1 and r not in self.topics]


def _may_be(role: str, topic: str) -> bool:
    """Whether a topic of a fitting type is worth suggesting for ``role`` (no label images
    offered as RGB or depth, no depth offered as RGB)."""
    n = topic.lower()
    if role == "rgb":
        return not _has(n, _NOT_RGB)
    if role == "depth":
        return not _has(n, _LABEL_WORDS)
    return True


def _near_misses(topics: Mapping[str, TopicInfo]) -> dict[str, tuple[str, ...]]:
    """Per role, topics that look like it but cannot serve: 2-D scans and old PointCloud for
    lidar, and topics of the role's types that are undecodable or empty."""
    near: dict[str, list[str]] = {}
    for t, i in sorted(topics.items()):
        short = i.msgtype.rsplit("/", 1)[-1]
        if i.msgtype == LASER_SCAN:
            near.setdefault("lidar", []).append(f"{short} {t} (2-D, not usable)")
        elif i.msgtype == "sensor_msgs/msg/PointCloud":
            near.setdefault("lidar", []).append(f"{short} {t} (old PointCloud, not supported)")
        for role, types in ROLE_TYPES.items():
            if i.msgtype not in types:
                continue
            if not i.decodable:
                near.setdefault(role, []).append(f"{short} {t} (undecodable: {i.reason})")
            elif i.count == 0:
                near.setdefault(role, []).append(f"{short} {t} (no messages)")
    return {r: tuple(v) for r, v in near.items()}


def _segments(topic: str) -> list[str]:
    return [s for s in topic.lower().split("/") if s]


def _base(topic: str) -> str:
    """Topic without an image_transport suffix (``/x/image/compressed`` -> ``/x/image``)."""
    segs = topic.rstrip("/").split("/")
    if len(segs) > 1 and segs[-1].lower() in _TRANSPORTS:
        return "/".join(segs[:-1])
    return topic


def _pick(cands: list[str], score: Callable[[str], float]) -> tuple[str | None, tuple[str, ...]]:
    """The unique best-scoring candidate (or None) and all candidates, best first."""
    ranked = sorted(cands, key=lambda t: (-score(t), t))
    if not ranked:
        return None, ()
    if len(ranked) == 1 or score(ranked[0]) > score(ranked[1]):
        return ranked[0], tuple(ranked)
    return None, tuple(ranked)


def _has(name: str, words: tuple[str, ...]) -> bool:
    return any(w in name for w in words)


def _lidar_score(t: str) -> float:
    n = t.lower()
    s = 0.0
    s += 3 * _has(n, ("velodyne", "ouster", "os_cloud", "livox", "hesai", "hdl"))
    s += 2 * _has(n, ("points_raw", "lidar"))
    s += 1 * ("points" in n)
    s -= 5 * _has(n, ("lio_sam", "zed", "camera", "trailmap", "semantic", "terrain"))
    s -= 3 * _has(n, ("map", "deskew", "registered", "global", "feature", "corner", "surface"))
    s -= 1 * _has(n, ("filtered", "downsampled"))
    return s


def _rgb_score(t: str, topics: Mapping[str, TopicInfo]) -> float:
    n = t.lower()
    s = 3.0 * _has(n, ("rgb", "color", "colour"))
    s += 1 * ("rgb" in n) + 1 * ("rect" in n)
    s -= 1 * ("raw" in n) + 2 * _has(n, ("right", "stereo", "mono", "gray"))
    if topics[t].msgtype == COMPRESSED_IMAGE and _base(t) in topics:
        s -= 2  # prefer the uncompressed twin
    return s


def _depth_score(t: str, topics: Mapping[str, TopicInfo]) -> float:
    n = t.lower()
    s = 2.0 * ("registered" in n) + 1 * ("depth_registered" in n) - 1 * ("raw" in n)
    if topics[t].msgtype == COMPRESSED_IMAGE and _base(t) in topics:
        s -= 2
    return s


def _odometry_score(t: str) -> float:
    n = t.lower()
    if t == LIO_SAM_ODOMETRY:
        return 10.0
    s = 4.0 * ("lio_sam" in n) + 3 * ("mapping" in n) + 1 * _has(n, ("slam", "lio", "loam"))
    s -= 2 * _has(n, ("incremental", "imu")) + 1 * _has(n, ("wheel", "velocity_controller"))
    return s


def _labels_score(t: str) -> float:
    n = t.lower()
    return 2.0 * ("label" in n) + 1 * _has(n, ("ground_truth", "groundtruth", "/gt/"))


def match_camera_info(image_topic: str, info_topics: list[str]) -> tuple[str | None, tuple]:
    """CameraInfo topic of ``image_topic``: same namespace, else longest common prefix."""
    ns = _segments(_base(image_topic))[:-1]

    def score(t: str) -> float:
        parent = _segments(t)[:-1]
        common = 0
        for a, b in zip(ns, parent, strict=False):
            if a != b:
                break
            common += 1
        return common + (100 if parent == ns else 0)

    best, ranked = _pick(info_topics, score)
    if best is None and len(info_topics) == 1:
        best = info_topics[0]
    return best, ranked


def detect_roles(
    topics: Mapping[str, TopicInfo],
    overrides: Mapping[str, str | None] | None = None,
    *,
    log_name: str = "log",
    pose_source: str | PoseSpec | None = None,
    lidar_model: str | None = None,
) -> RoleAssignment:
    """Assign topics to roles from types and names; ``overrides`` (role -> topic) win.

    An override naming a topic that is absent or of the wrong type raises :class:`InputError`.
    ``pose_source`` (``--pose-source``, see :func:`parse_pose_source`) naming a topic sets the
    odometry role (Odometry, PoseStamped, PoseWithCovarianceStamped) or the tf role (TF).
    ``lidar_model`` (``--lidar-model``, e.g. ``HDL-32E``; None or ``auto``: detected from the
    packets) is how VelodyneScan packets are decoded.
    """
    from trailmap.io.velodyne import lidar_model_name

    model = lidar_model_name(lidar_model)
    chosen: dict[str, str] = {}
    cands: dict[str, tuple[str, ...]] = {}
    given = {r: t for r, t in (overrides or {}).items() if t}
    spec = parse_pose_source(pose_source)
    if spec.kind == "topic":
        info = topics.get(spec.topic)
        if info is None:
            same = sorted(t for t, i in topics.items() if i.msgtype in POSE_TYPES | TF_TYPES)
            hint = f"; pose topics there: {' '.join(same)}" if same else ""
            raise InputError(f"--pose-source {spec.topic}: no such topic in {log_name}{hint}")
        role = "tf" if info.msgtype in TF_TYPES else "odometry"
        if info.msgtype not in POSE_TYPES | TF_TYPES:
            raise InputError(
                f"--pose-source {spec.topic}: it is a {info.msgtype} in {log_name}; a pose "
                "source is Odometry, PoseStamped, PoseWithCovarianceStamped or TF"
            )
        if given.get(role, spec.topic) != spec.topic:
            raise InputError(
                f"--pose-source {spec.topic} and {ROLE_FLAGS[role]} {given[role]} disagree: "
                "pass one of them"
            )
        given[role] = spec.topic
    for role, topic in given.items():
        if role not in ROLE_TYPES:
            raise InputError(f"unknown topic role {role!r}: use one of {', '.join(ROLES)}")
        info = topics.get(topic)
        if info is None:
            same = sorted(t for t, i in topics.items() if i.msgtype in ROLE_TYPES[role])
            hint = f"; {role} candidates there: {' '.join(same)}" if same else ""
            raise InputError(f"{ROLE_FLAGS[role]} {topic}: no such topic in {log_name}{hint}")
        if info.msgtype not in ROLE_TYPES[role]:
            want = " or ".join(sorted(ROLE_TYPES[role]))
            raise InputError(
                f"{ROLE_FLAGS[role]} {topic}: it is a {info.msgtype} in {log_name}, "
                f"{role} needs {want}"
            )
        chosen[role] = topic

    def of(types: frozenset[str]) -> list[str]:
        return sorted(
            t for t, i in topics.items() if i.msgtype in types and i.decodable and i.count > 0
        )

    def decide(role: str, cand_list: list[str], score: Callable[[str], float]) -> None:
        if role in chosen:
            return
        best, ranked = _pick(cand_list, score)
        if best is not None:
            chosen[role] = best
        if len(ranked) > 1:
            cands[role] = ranked

    clouds = of(frozenset({POINTCLOUD2}))  # a cloud topic beats its raw packets
    decide("lidar", clouds or of(frozenset({VELODYNE_SCAN})), _lidar_score)
    decide("odometry", of(frozenset({ODOMETRY})), _odometry_score)
    images = of(IMAGE_TYPES)
    labels = [t for t in images if _has(t.lower(), _LABEL_WORDS)]
    decide("labels", labels, _labels_score)
    taken = {chosen.get("labels"), chosen.get("rgb"), chosen.get("depth")}
    rgb = [
        t
        for t in images
        if t not in taken
        and not _has(t.lower(), _NOT_RGB)
        and not (t.lower().endswith("compresseddepth"))
    ]
    decide("rgb", rgb, lambda t: _rgb_score(t, topics))
    depth = [
        t
        for t in images
        if t not in taken
        and t != chosen.get("rgb")
        and "depth" in t.lower()
        and not _has(t.lower(), ("confidence", "point_cloud", *_LABEL_WORDS))
        and (topics[t].msgtype == IMAGE or t.lower().endswith("compresseddepth"))
    ]
    decide("depth", depth, lambda t: _depth_score(t, topics))
    infos = of(ROLE_TYPES["camera_info"])
    for role, image_role in (("camera_info", "rgb"), ("depth_info", "depth")):
        if role in chosen or not infos:
            continue
        image = chosen.get(image_role)
        if image is None:
            if len(infos) == 1:
                chosen[role] = infos[0]
            continue
        best, ranked = match_camera_info(image, infos)
        if best is None and role == "depth_info" and "camera_info" in chosen:
            best = chosen["camera_info"]  # registered depth shares the RGB camera's intrinsics
        if best is not None:
            chosen[role] = best
        else:
            cands[role] = ranked
    tf = of(TF_TYPES)
    decide("tf", [t for t in tf if _segments(t)[-1:] == ["tf"]], lambda t: -len(t))
    decide("tf_static", [t for t in tf if _segments(t)[-1:] == ["tf_static"]], lambda t: -len(t))
    empty = sum(i.count for i in topics.values()) == 0
    compatible = {r: tuple(of(ROLE_TYPES[r])) for r in ROLES if r not in chosen}
    present = tuple(f"{i.msgtype.rsplit('/', 1)[-1]} {t}" for t, i in sorted(topics.items()))
    return RoleAssignment(
        log_name,
        chosen,
        cands,
        frozenset(given),
        empty,
        compatible,
        spec,
        _near_misses(topics),
        present,
        model,
    )


def roles_for(
    reader: LogReader,
    overrides: Mapping[str, str | None] | None = None,
    *,
    pose_source: str | PoseSpec | None = None,
    lidar_model: str | None = None,
) -> RoleAssignment:
    """:func:`detect_roles` on an open log; a ``lidar_model`` that contradicts the product id
    of the LiDAR's Velodyne packets is an :class:`InputError` here, before any work."""
    from trailmap.io.decode import CorruptMessage
    from trailmap.io.velodyne import VELODYNE_SCAN, check_model, packet_arrays

    roles = detect_roles(
        reader.topics,
        overrides,
        log_name=reader.name,
        pose_source=pose_source,
        lidar_model=lidar_model,
    )
    lidar = roles.get("lidar")
    if roles.lidar_model and lidar and reader.topics[lidar].msgtype == VELODYNE_SCAN:
        first = reader.first_message(lidar)
        if first is not None:
            try:
                data = packet_arrays(first.msg)[1]
            except CorruptMessage:
                return roles
            check_model(roles.lidar_model, data)
    return roles
