"""Message types for reading and writing logs: rosbags typestores with the types trailmap
needs registered (tf2_msgs/TFMessage, ROS1 tf/tfMessage, velodyne_msgs), and per-channel
deserialisers built from the schema text a log stores. Shared by the readers and the writer."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Literal

LogFormat = Literal["mcap", "ros1", "ros2"]

_IDL_SEP = "=" * 80 + "\n"

VELODYNE_SCAN = "velodyne_msgs/msg/VelodyneScan"
VELODYNE_PACKET = "velodyne_msgs/msg/VelodynePacket"
VELODYNE_MSGDEFS = {
    VELODYNE_PACKET: "time stamp\nuint8[1206] data\n",
    VELODYNE_SCAN: "std_msgs/Header header\nvelodyne_msgs/VelodynePacket[] packets\n",
}


def add_velodyne_types(store: Any) -> None:
    """Register velodyne_msgs/msg/VelodynePacket and VelodyneScan in ``store`` where absent
    (rosbags' stores lack them; logs without message definitions need them)."""
    from rosbags.typesys import get_types_from_msg

    for name in (VELODYNE_PACKET, VELODYNE_SCAN):
        if name not in store.fielddefs:
            store.register(get_types_from_msg(VELODYNE_MSGDEFS[name], name))


def add_tf_types(store: Any) -> None:
    """Register tf2_msgs/msg/TFMessage and ROS1 tf/msg/tfMessage in ``store`` where absent
    (rosbags' Noetic store lacks both; its ROS2 stores have the first), and velodyne_msgs'
    VelodynePacket / VelodyneScan (in none of them)."""
    from rosbags.typesys import get_types_from_msg

    text = "geometry_msgs/TransformStamped[] transforms\n"
    for name in ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"):
        if name not in store.fielddefs:
            store.register(get_types_from_msg(text, name))
    add_velodyne_types(store)


def normalize_msgtype(name: str) -> str:
    """``sensor_msgs/PointCloud2`` (ROS1) -> ``sensor_msgs/msg/PointCloud2``; ROS2 names kept."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name.strip()



@dataclass
class ChannelInfo:
    topic: str
    msgtype: str
    encoding: str
    decode: Callable[[bytes], Any] | None
    reason: str = ""


class TypeResolver:
    """Builds per-channel deserialisers from MCAP schemas and rosbags' default typestores."""

    def __init__(self) -> None:
        from rosbags.typesys import Stores, get_typestore

        self._stores = {
            "cdr": get_typestore(Stores.LATEST),
            "ros1": get_typestore(Stores.ROS1_NOETIC),
        }
        add_tf_types(self._stores["ros1"])
        add_tf_types(self._stores["cdr"])
        self._private: dict[tuple[str, str, bytes], Any] = {}

    def channel(self, topic: str, encoding: str, schema: Any | None) -> ChannelInfo:
        name = normalize_msgtype(schema.name) if schema is not None else "?"
        if encoding not in self._stores:
            return ChannelInfo(topic, name, encoding, None, f"message encoding {encoding!r}")
        if schema is None:
            return ChannelInfo(topic, name, encoding, None, "no schema")
        store = self._stores[encoding]
        data = bytes(schema.data)
        if data:
            try:
                types = _parse_schema(schema.encoding, data.decode(), name)
            except Exception as exc:
                return ChannelInfo(topic, name, encoding, None, f"bad schema: {exc}"[:120])
            if types is None:
                return ChannelInfo(topic, name, encoding, None, f"schema {schema.encoding!r}")
            store = self._register(encoding, name, data, types)
        elif name not in store.fielddefs:
            return ChannelInfo(topic, name, encoding, None, "unknown type, no message definition")
        if encoding == "cdr":
            return ChannelInfo(topic, name, encoding, lambda raw: store.deserialize_cdr(raw, name))
        return ChannelInfo(topic, name, encoding, lambda raw: store.deserialize_ros1(raw, name))

    def _register(self, encoding: str, name: str, data: bytes, types: dict) -> Any:
        from rosbags.typesys import Stores, TypesysError, get_typestore

        store = self._stores[encoding]
        try:
            store.register(types)
            return store
        except TypesysError:
            # The file's definition differs from the default store's: use it on its own.
            key = (encoding, name, data)
            if key not in self._private:
                private = get_typestore(Stores.EMPTY)
                private.register(types)
                self._private[key] = private
            return self._private[key]


def _parse_schema(encoding: str, text: str, name: str) -> dict | None:
    """Types defined by a schema text (ros1msg / ros2msg with ``===`` sections, or ros2idl)."""
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    if encoding in ("ros1msg", "ros2msg"):
        return dict(get_types_from_msg(text, name))
    if encoding == "ros2idl":
        types: dict = {}
        if text.startswith(_IDL_SEP + "IDL: "):
            for part in text.split(_IDL_SEP)[1:]:
                types.update(get_types_from_idl(part.split("\n", 1)[1]))
        else:
            types.update(get_types_from_idl(text))
        return types
    return None


@dataclass(frozen=True)
class Ros1Schema:
    name: str
    data: bytes
    encoding: str = "ros1msg"



def borrow_type(store: Any, default: Any, msgtype: str) -> None:
    """Register ``msgtype`` (and what it nests) from ``default`` into ``store`` if known there."""
    if msgtype not in default.fielddefs:
        return
    wanted: dict[str, Any] = {}
    todo = [msgtype]
    while todo:
        name = todo.pop()
        if name in wanted or name in store.fielddefs or name not in default.fielddefs:
            continue
        wanted[name] = default.fielddefs[name]
        todo.extend(_nested_types(default.fielddefs[name][1]))
    try:
        store.register(wanted)
    except Exception:
        return


def _nested_types(fields: Iterable[tuple[str, Any]]) -> list[str]:
    """Message type names a typestore field list nests (directly or as array elements)."""
    from rosbags.typesys.base import Nodetype

    out = []
    for _name, (node, arg) in fields:
        if node == Nodetype.NAME:
            out.append(arg)
        elif node in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            (sub_node, sub_arg), _n = arg
            if sub_node == Nodetype.NAME:
                out.append(sub_arg)
    return out
