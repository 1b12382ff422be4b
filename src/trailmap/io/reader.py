"""Open robot logs and stream their messages, deserialised with rosbags' typestores.

Formats (guessed from the path, one reader per family):

- standalone MCAP (``.mcap``, ``ros2`` or ``ros1`` profile): the ``mcap`` library reads records,
  rosbags' typestore decodes CDR / ROS1 payloads from the schema text stored in the file;
- ROS1 ``.bag`` (one file, split files, or a folder of them) and ROS2 bag folders
  (``metadata.yaml``, sqlite3 or mcap storage): :class:`rosbags.highlevel.AnyReader`.

Several paths are merged by log time. Times are integer nanoseconds; ``log_time_ns`` is the
recorder's receive time, geometry uses the header stamp carried inside each message.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from trailmap.errors import InputError
from trailmap.io.bags import BagLogReader
from trailmap.io.logbase import LogReader, MergedLogReader, Message, ReadReport, TopicInfo
from trailmap.io.mcap_reader import MCAP_MAGIC, McapLogReader
from trailmap.io.recovery import (
    ROSBAG_MAGIC,
    SQLITE_MAGIC,
    Ros1RecoveryReader,
    Ros2SqliteRecoveryReader,
)
from trailmap.io.typestore import LogFormat, add_tf_types, normalize_msgtype

__all__ = [
    "BagLogReader",
    "LogFormat",
    "LogReader",
    "McapLogReader",
    "MergedLogReader",
    "Message",
    "ReadReport",
    "TopicInfo",
    "add_tf_types",
    "check_one_recording",
    "detect_format",
    "normalize_msgtype",
    "open_log",
]


def _magic(path: Path, n: int = 16) -> bytes:
    with path.open("rb") as f:
        return f.read(n)


def _regular(path: Path) -> Path:
    """``path`` when it is a regular file; a FIFO, socket or device (whose open() could wait
    forever) is an :class:`InputError`."""
    import stat

    mode = path.stat().st_mode
    if not stat.S_ISREG(mode):
        kind = ("a FIFO (named pipe)" if stat.S_ISFIFO(mode) else "a socket"
                if stat.S_ISSOCK(mode) else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
                else "not a regular file")
        raise InputError(f"{path} is {kind}, not a log file: pass a recorded log file (copy "
                         "the stream to a file first)")
    return path


def detect_format(path: Path | str) -> tuple[LogFormat, list[Path]]:
    """Guess a log's format from its path; returns the format and the files/folders to open.

    A folder is a ROS2 bag when it holds ``metadata.yaml``, else a set of ``.bag`` files, else a
    set of ``.mcap`` files (e.g. a ROS2 recording that never wrote its metadata).
    """
    p = Path(path).expanduser()
    if not p.exists():
        raise InputError(f"log not found: {p} (check the path)")
    if p.is_dir():
        for f in sorted(p.glob("*.bag")) + sorted(p.glob("*.mcap")) + sorted(p.glob("*.db3")):
            _regular(f)
        if (p / "metadata.yaml").exists():
            _regular(p / "metadata.yaml")
            return "ros2", [p]
        bags = sorted(p.glob("*.bag"))
        if bags:
            return "ros1", bags
        mcaps = sorted(p.glob("*.mcap"))
        if mcaps:
            return "mcap", mcaps
        if any(p.glob("*.db3")):  # rosbag2 sqlite storage without its metadata.yaml
            return "ros2", [p]
        raise InputError(
            f"{p} is a folder without metadata.yaml, .bag, .mcap or .db3 files: pass a log file "
            "or a ROS2 bag folder"
        )
    _regular(p)
    if p.name == "metadata.yaml":
        return "ros2", [p.parent]
    head = _magic(p)
    if head.startswith(MCAP_MAGIC):
        return "mcap", [p]
    if head.startswith(ROSBAG_MAGIC):
        if p.suffix != ".bag":
            raise InputError(f"{p} is a ROS1 bag without the .bag suffix: rename it to *.bag")
        return "ros1", [p]
    if head.startswith(SQLITE_MAGIC) or p.suffix == ".db3":
        raise InputError(f"{p} is one file of a ROS2 bag: pass its folder {p.parent} instead")
    if p.suffix in (".mcap", ".bag"):
        kind = "an MCAP" if p.suffix == ".mcap" else "a ROS1 bag"
        raise InputError(f"{p} is not {kind} file (bad magic bytes): is it damaged or renamed?")
    raise InputError(
        f"{p} is not a robot log: expected an .mcap file, a ROS1 .bag or a ROS2 bag folder"
    )



def _ros2_recovering(folders: Sequence[Path]) -> list[LogReader]:
    """rosbag2 folders for ``recover=True``: their storage files read directly (MCAP with
    :class:`McapLogReader`'s recovery, sqlite3 with :class:`Ros2SqliteRecoveryReader`), so a
    missing or damaged metadata.yaml or a cut storage file loses only what is unreadable."""
    out: list[LogReader] = []
    for folder in folders:
        files = sorted(folder.glob("*.mcap")) + sorted(folder.glob("*.db3"))
        if not files:
            raise InputError(f"{folder}: no .mcap or .db3 storage file in this rosbag2 folder")
        for f in files:
            out.append(McapLogReader(f, recover=True) if f.suffix == ".mcap"
                       else Ros2SqliteRecoveryReader(f))
    return out


def _ros1_recovering(paths: Sequence[Path]) -> list[LogReader]:
    """ROS1 bags for ``recover=True``: indexed ones through rosbags, the others linearly."""
    out: list[LogReader] = []
    indexed: list[Path] = []
    for p in paths:
        try:
            BagLogReader([p], "ros1").close()
            indexed.append(p)
        except InputError:
            out.append(Ros1RecoveryReader(p))
    if indexed:
        out.insert(0, BagLogReader(indexed, "ros1"))
    return out


def open_log(paths: Path | str | Sequence[Path | str], *, recover: bool = False) -> LogReader:
    """Open one log, or several merged by log time (e.g. split bags, several MCAP files).

    ``recover=True`` reads what is readable of a truncated or damaged MCAP (damaged chunks
    dropped whole, the whole messages of a chunk cut by the end of the file kept), of a ROS1
    bag whose index is missing or cut and of a rosbag2 folder (its MCAP or sqlite3 storage
    read directly), and reports the loss in ``reader.report``. Several logs must be parts of
    one recording (:func:`check_one_recording`). Raises :class:`InputError` for missing,
    unreadable or non-regular inputs.
    """
    items = [paths] if isinstance(paths, str | Path) else list(paths)
    if not items:
        raise InputError("no log given: pass an .mcap file, a .bag file or a ROS2 bag folder")
    groups: dict[LogFormat, list[Path]] = {}
    for item in items:
        fmt, found = detect_format(item)
        groups.setdefault(fmt, []).extend(found)
    readers: list[LogReader] = []
    try:
        for fmt, found in groups.items():
            if fmt == "mcap":
                for p in found:
                    readers.append(McapLogReader(p, recover=recover))
            elif fmt == "ros1" and recover:
                readers.extend(_ros1_recovering(found))
            elif fmt == "ros2" and recover:
                readers.extend(_ros2_recovering(found))
            else:
                readers.append(BagLogReader(found, fmt))
        reader = readers[0] if len(readers) == 1 else MergedLogReader(readers)
        check_one_recording(reader)
    except BaseException:
        for r in readers:
            r.close()
        raise
    return reader


#: Overlap in log time (ns) tolerated between consecutive parts of one recording.
PART_OVERLAP_NS = 1_000_000_000


def check_one_recording(reader: LogReader) -> None:
    """Logs opened together must be parts of one recording: one after the other in log time
    (overlapping by at most :data:`PART_OVERLAP_NS`) and a topic of the same name always of
    the same type; else an :class:`InputError` naming the overlap or the topic."""
    parts = sorted((p for p in reader.parts() if p[1] is not None and p[2] is not None),
                   key=lambda p: (p[1], p[2]))
    for i, (b, b0, b1, bt) in enumerate(parts[1:]):
        a, _a0, a1, at = max(parts[:i + 1], key=lambda p: p[2])  # the latest end before b
        if b0 < a1 - PART_OVERLAP_NS:
            both = (min(a1, b1) - b0) * 1e-9
            raise InputError(
                f"{a} and {b} overlap in time ({both:.1f} s of {b} lie within {a}'s span): logs "
                "given together must be parts of one recording, one after the other; give "
                "each drive on its own (one map per drive)")
        for topic in sorted(set(at) & set(bt)):
            if at[topic] != bt[topic]:
                raise InputError(
                    f"{a} and {b} are not parts of one recording: topic {topic} is "
                    f"{at[topic]} in one and {bt[topic]} in the other; give each log on its own")
