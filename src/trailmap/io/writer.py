"""Writing logs: one writer interface for standalone MCAP (ROS2 CDR), ROS1 .bag and rosbag2.

Messages are given as plain nested dicts in ROS2 field naming (``k``, ``d``, ``p`` for
CameraInfo); :func:`build_message` turns them into the target typestore's classes, filling fields
the other ROS generation has (``seq``) with defaults and matching ``K``/``k`` case-insensitively.
No ROS install is needed: message definitions come from rosbags' bundled typestores.

Every writer writes to a temporary sibling path and renames it into place on :meth:`close`, so a
reader never sees a partial file and an interrupted run leaves nothing behind.
"""

from __future__ import annotations

import os
import queue
import shutil
import tempfile
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.base import Nodetype
from rosbags.typesys.store import Typestore

from trailmap import __version__
from trailmap.errors import InputError
from trailmap.fileio import check_output, forget_checks, place_output
from trailmap.geometry import quaternion_of
from trailmap.io.typestore import LogFormat, add_tf_types, add_velodyne_types
from trailmap.runtime import name_thread

# Durability for latched topics, as ROS 2 records it in offered_qos_profiles.
_LATCHED_QOS = (
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 1\n"
    "  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  liveliness: 1\n  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  avoid_ros_namespace_conventions: false\n"
)
LATCHED_TOPICS = frozenset({"/tf_static"})


def latched_qos() -> Any:
    """The offered QoS of a latched ROS 2 publisher (reliable, transient-local, as ``ros2 bag
    record`` stores it) for rosbag2 metadata, so ``ros2 bag play`` latches the topic."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    forever = QosTime(2147483647, 4294967295)
    return Qos(
        QosHistory.UNKNOWN,
        0,
        QosReliability.RELIABLE,
        QosDurability.TRANSIENT_LOCAL,
        forever,
        forever,
        QosLiveliness.AUTOMATIC,
        forever,
        False,
    )


def typestore_for(ros_version: int) -> Typestore:
    """The typestore used for writing ROS1 (Noetic) or ROS2 (Humble) messages."""
    if ros_version == 1:
        store = get_typestore(Stores.ROS1_NOETIC)
        add_tf_types(store)
    else:
        store = get_typestore(Stores.ROS2_HUMBLE)
    add_velodyne_types(store)
    return store


def format_from_path(path: Path) -> LogFormat:
    """Guess the output format from a path: ``.mcap``, ``.bag``, otherwise a rosbag2 folder."""
    suffix = path.suffix.lower()
    if suffix == ".mcap":
        return "mcap"
    if suffix == ".bag":
        return "ros1"
    if suffix == "":
        return "ros2"
    raise InputError(f"{path}: unknown output format; use .mcap, .bag or a folder name")


_MAGIC = {"mcap": b"\x89MCAP0\r\n", "ros1": b"#ROSBAG V2.0"}
_ROS2_FILES = (".yaml", ".db3", ".mcap", ".db3-shm", ".db3-wal", ".zstd")


def is_log_output(path: Path, fmt: LogFormat) -> bool:
    """Whether ``path`` holds a log of format ``fmt`` (what ``--overwrite`` may replace): an
    MCAP or ROS1 bag file by its magic bytes, a rosbag2 folder by its metadata.yaml with
    nothing in it but storage files."""
    if fmt == "ros2":
        return (path / "metadata.yaml").is_file() and all(
            p.is_file() and p.name.endswith(_ROS2_FILES) for p in path.iterdir())
    try:
        with open(path, "rb") as f:
            return f.read(len(_MAGIC[fmt])) == _MAGIC[fmt]
    except OSError:
        return False


_KIND_NAMES = {"mcap": "MCAP file", "ros1": "ROS1 bag", "ros2": "rosbag2 folder"}


def check_output_log(path: str | os.PathLike, fmt: LogFormat | None = None, *,
                     overwrite: bool = False) -> Path:
    """Refuse (InputError) a log output that may not be written, before any work: an existing
    path that is not a log of the same format, or one without ``overwrite``; an unwritable or
    file parent (:func:`trailmap.fileio.check_output`)."""
    path = Path(path)
    fmt = fmt or format_from_path(path)
    return check_output(path, _KIND_NAMES[fmt], folder=fmt == "ros2",
                        same_kind=lambda p: is_log_output(p, fmt), overwrite=overwrite)


_NUMPY_BASE = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "int8": np.int8,
    "uint8": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}


def _numeric_dtype(sub: tuple) -> Any | None:
    """The numpy type of an array's element node when it is a numeric (non-string) base type."""
    kind, spec = sub
    if int(kind) == Nodetype.BASE and spec[0] != "string":
        return _NUMPY_BASE[spec[0]]
    return None


def _default(store: Typestore, node: tuple) -> Any:
    kind, spec = node
    kind = int(kind)
    if kind == Nodetype.BASE:
        base = spec[0]
        if base == "string":
            return ""
        if base == "bool":
            return False
        if base in ("float32", "float64"):
            return 0.0
        return 0
    if kind == Nodetype.NAME:  # nested message
        return build_message(store, spec, {})
    if kind == Nodetype.ARRAY:  # fixed length
        sub, length = spec
        dtype = _numeric_dtype(sub)
        if dtype is not None:
            return np.zeros(length, dtype=dtype)
        return [_default(store, sub) for _ in range(length)]
    if kind == Nodetype.SEQUENCE:
        dtype = _numeric_dtype(spec[0])
        return np.zeros(0, dtype=dtype) if dtype is not None else []
    raise TypeError(f"unsupported field node {node!r}")


def _convert(store: Typestore, node: tuple, value: Any) -> Any:
    kind, spec = node
    kind = int(kind)
    if kind == Nodetype.NAME:
        return build_message(store, spec, value) if isinstance(value, Mapping) else value
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        sub = spec[0]
        dtype = _numeric_dtype(sub)
        if dtype is not None:
            return np.ascontiguousarray(value, dtype=dtype).ravel()
        return [_convert(store, sub, v) for v in value]
    return value


def build_message(store: Typestore, msgtype: str, values: Mapping[str, Any]) -> Any:
    """Instantiate ``msgtype`` of ``store`` from a dict; missing fields get ROS defaults.

    Field names match exactly or case-insensitively (ROS1 ``K`` = ROS2 ``k``); nested messages
    may be dicts; numeric arrays may be numpy arrays or lists.
    """
    try:
        _, fields = store.fielddefs[msgtype]
    except KeyError:
        raise InputError(f"message type {msgtype} is unknown to the typestore") from None
    lowered = {k.lower(): v for k, v in values.items()}
    kwargs = {}
    for name, node in fields:
        if name in values:
            kwargs[name] = _convert(store, node, values[name])
        elif name.lower() in lowered:
            kwargs[name] = _convert(store, node, lowered[name.lower()])
        else:
            kwargs[name] = _default(store, node)
    return store.types[msgtype](**kwargs)


def stamp(ns: int) -> dict[str, int]:
    """builtin_interfaces/Time as a dict from integer nanoseconds."""
    return {"sec": int(ns // 1_000_000_000), "nanosec": int(ns % 1_000_000_000)}


def header(ns: int, frame_id: str) -> dict[str, Any]:
    """std_msgs/Header as a dict (``seq`` is filled with 0 for ROS1)."""
    return {"stamp": stamp(ns), "frame_id": frame_id}


#: sensor_msgs/PointField datatype of each little-endian numpy field type.
_POINTFIELD_DATATYPE = {
    "|i1": 1, "|u1": 2, "<i2": 3, "<u2": 4, "<i4": 5, "<u4": 6, "<f4": 7, "<f8": 8,
}  # fmt: skip


def pointcloud2_msg(stamp_ns: int, frame_id: str, points: np.ndarray) -> dict[str, Any]:
    """sensor_msgs/PointCloud2 dict of a structured array: one PointField per dtype field (its
    offset and type; little-endian scalar fields only), one row, ``is_dense``."""
    dt = points.dtype
    fields = [
        {
            "name": name,
            "offset": dt.fields[name][1],
            "datatype": _POINTFIELD_DATATYPE[dt.fields[name][0].str],
            "count": 1,
        }
        for name in dt.names
    ]
    return {
        "header": header(stamp_ns, frame_id),
        "height": 1,
        "width": len(points),
        "fields": fields,
        "is_bigendian": False,
        "point_step": dt.itemsize,
        "row_step": dt.itemsize * len(points),
        "data": points.view(np.uint8).reshape(-1),
        "is_dense": True,
    }


def transform_msg(stamp_ns: int, parent: str, child: str, t: np.ndarray) -> dict[str, Any]:
    """geometry_msgs/TransformStamped dict: ``parent`` <- ``child`` as the 4x4 transform ``t``."""
    q = quaternion_of(t)
    return {
        "header": header(stamp_ns, parent),
        "child_frame_id": child,
        "transform": {
            "translation": {"x": float(t[0, 3]), "y": float(t[1, 3]), "z": float(t[2, 3])},
            "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
        },
    }


def static_tf_msg(
    stamp_ns: int,
    parent: str = "map",
    child: str = "odom",
    transform: np.ndarray | None = None,
) -> dict[str, Any]:
    """tf2_msgs/TFMessage dict with one transform ``parent`` -> ``child`` (identity unless
    given), e.g. map -> odom on ``/tf_static`` so map-frame data shows in either frame (REP-105).
    """
    t = np.eye(4) if transform is None else transform
    return {"transforms": [transform_msg(stamp_ns, parent, child, t)]}


def robot_tf_msg(
    stamp_ns: int,
    t_map_base: np.ndarray,
    t_map_odom: np.ndarray | None = None,
    *,
    odom_frame: str = "odom",
    base_frame: str = "base_link",
) -> dict[str, Any]:
    """``/tf`` TFMessage dict of the robot's pose on the REP-105 chain map -> odom -> base_link.

    Given the pose in the map frame (``t_map_base``, 4x4) and the map -> odom transform that
    ``/tf_static`` (:func:`static_tf_msg`) carries (identity when None), it holds
    odom -> base_link = inv(T_map_odom) @ T_map_base, so that a TF lookup map -> base_link
    gives ``t_map_base`` back and no frame has two parents.
    """
    t_odom_base = t_map_base if t_map_odom is None else np.linalg.solve(t_map_odom, t_map_base)
    return {"transforms": [transform_msg(stamp_ns, odom_frame, base_frame, t_odom_base)]}


class LogWriter:
    """Writes messages to one log file or folder, atomically.

    Use as a context manager; on an exception the partial output is removed. ``write`` takes the
    topic, its message type (e.g. ``sensor_msgs/msg/Image``), the log time in ns and the message
    as a dict (see :func:`build_message`). An existing ``path`` is replaced only when it is a
    log of the same format and ``overwrite`` is set (:func:`check_output_log`), and only when
    the new one is complete (one rename or exchange, :func:`trailmap.fileio.place_output`:
    when something else appeared at ``path`` meanwhile, the new log is kept beside it).
    """

    def __init__(self, path: str | os.PathLike, fmt: LogFormat | None = None, *,
                 overwrite: bool = False) -> None:
        self.path = Path(path)
        self.format: LogFormat = fmt or format_from_path(self.path)
        check_output_log(self.path, self.format, overwrite=overwrite)
        self.ros_version = 1 if self.format == "ros1" else 2
        self.store = typestore_for(self.ros_version)
        parent = self.path.parent
        if not parent.exists():
            try:
                parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise InputError(
                    f"{parent}: cannot create output folder ({exc.strerror})"
                ) from None
        if not os.access(parent, os.W_OK):
            raise InputError(f"{parent}: output folder is not writable; choose another --out")
        self._tmp = Path(
            tempfile.mkdtemp(prefix=f".{self.path.name}.", suffix=".partial", dir=parent)
        )
        self._target = self._tmp / self.path.name
        self._topics: dict[str, Any] = {}
        self._open()

    # -- format back-ends ------------------------------------------------------------------
    def _open(self) -> None:
        if self.format == "mcap":
            from mcap.writer import CompressionType, Writer

            self._stream = open(self._target, "wb")
            self._mcap = Writer(
                self._stream, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD
            )
            self._mcap.start(profile="ros2", library=f"trailmap {__version__}")
            self._schemas: dict[str, int] = {}
            self._seq: dict[int, int] = {}
        elif self.format == "ros1":
            from rosbags.rosbag1 import Writer as Ros1Writer

            self._bag = Ros1Writer(self._target)
            self._bag.set_compression(Ros1Writer.CompressionFormat.LZ4)
            self._bag.open()
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Ros2Writer
            from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

            self._bag = Ros2Writer(self._target, version=9, storage_plugin=StoragePlugin.MCAP)
            self._bag.set_compression(CompressionMode.NONE, CompressionFormat.ZSTD)
            self._bag.open()

    def _register(self, topic: str, msgtype: str) -> Any:
        if self.format == "mcap":
            if msgtype not in self._schemas:
                msgdef, _ = self.store.generate_msgdef(msgtype, ros_version=2)
                self._schemas[msgtype] = self._mcap.register_schema(
                    name=msgtype, encoding="ros2msg", data=msgdef.encode()
                )
            metadata = {"offered_qos_profiles": _LATCHED_QOS if topic in LATCHED_TOPICS else ""}
            channel = self._mcap.register_channel(
                topic=topic,
                message_encoding="cdr",
                schema_id=self._schemas[msgtype],
                metadata=metadata,
            )
            self._seq[channel] = 0
            return channel
        if self.format == "ros1":
            return self._bag.add_connection(
                topic, msgtype, typestore=self.store, latching=1 if topic in LATCHED_TOPICS else 0
            )
        qos = (latched_qos(),) if topic in LATCHED_TOPICS else ()
        return self._bag.add_connection(
            topic, msgtype, typestore=self.store, offered_qos_profiles=qos
        )

    def write(self, topic: str, msgtype: str, log_time_ns: int, message: Mapping[str, Any]) -> None:
        """Serialise ``message`` (a dict) as ``msgtype`` and append it at ``log_time_ns``."""
        conn = self._topics.get(topic)
        if conn is None:
            conn = self._topics[topic] = (self._register(topic, msgtype), msgtype)
        handle, registered = conn
        if registered != msgtype:
            raise ValueError(f"{topic}: registered as {registered}, got {msgtype}")
        msg = build_message(self.store, msgtype, message)
        if self.ros_version == 1:
            data = self.store.serialize_ros1(msg, msgtype)
        else:
            data = self.store.serialize_cdr(msg, msgtype)
        if self.format == "mcap":
            seq = self._seq[handle]
            self._seq[handle] = seq + 1
            self._mcap.add_message(
                handle,
                log_time=int(log_time_ns),
                data=bytes(data),
                publish_time=int(log_time_ns),
                sequence=seq,
            )
        else:
            self._bag.write(handle, int(log_time_ns), data)

    # -- finishing -------------------------------------------------------------------------
    def close(self) -> Path:
        """Finish the log and move it into place (replacing an older one, see the class);
        returns the path."""
        if self.format == "mcap":
            self._mcap.finish()
            self._stream.close()
        else:
            self._bag.close()
        try:
            place_output(self._target, self.path, _KIND_NAMES[self.format])
        finally:
            shutil.rmtree(self._tmp, ignore_errors=True)
        return self.path

    def abort(self) -> None:
        """Drop the partial output."""
        forget_checks(self.path)
        try:
            if self.format == "mcap":
                self._stream.close()
        finally:
            shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class BackgroundWriter:
    """Feeds several :class:`LogWriter` from a worker thread (serialising and compressing while
    the caller computes the next messages). The queue is bounded, so memory stays bounded."""

    _STOP = object()

    def __init__(self, writers: list[LogWriter], depth: int = 32) -> None:
        self.writers = writers
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="trailmap-writer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        name_thread(threading.current_thread().name)
        while True:
            item = self._queue.get()
            if item is self._STOP:
                return
            if self._error is not None:
                continue
            try:
                for w in self.writers:
                    w.write(*item)
            except BaseException as exc:  # re-raised in the caller's thread
                self._error = exc

    def _check(self) -> None:
        if self._error is not None:
            raise self._error

    def write(self, topic: str, msgtype: str, log_time_ns: int, message: Mapping[str, Any]) -> None:
        self._check()
        self._queue.put((topic, msgtype, log_time_ns, message))

    def close(self) -> list[Path]:
        """Drain the queue, then finish every file; returns their paths."""
        self._queue.put(self._STOP)
        self._thread.join()
        self._check()
        return [w.close() for w in self.writers]

    def abort(self) -> None:
        """Stop the worker and drop every partial output."""
        if self._thread.is_alive():
            try:
                while True:
                    self._queue.get_nowait()
            except queue.Empty:
                pass
            self._queue.put(self._STOP)
            self._thread.join()
        for w in self.writers:
            w.abort()
