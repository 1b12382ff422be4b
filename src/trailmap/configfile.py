"""Reading YAML config files (safe_load) with one-line errors.

A config file is a regular UTF-8 text file of at most :data:`MAX_CONFIG_BYTES`, a mapping at
the top level nested at most :data:`MAX_CONFIG_DEPTH` levels deep, with no key given twice in
one mapping; anything else is a :class:`~trailmap.errors.ConfigError` naming what is wrong.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import yaml
from pydantic import ValidationError

from trailmap.errors import ConfigError

__all__ = ["MAX_CONFIG_BYTES", "MAX_CONFIG_DEPTH", "load_yaml", "validation_message"]

MAX_CONFIG_BYTES = 4 * 1024 * 1024
"""Largest config file read (bytes); the shipped ones are a few kB."""
MAX_CONFIG_DEPTH = 64
"""Deepest nesting of mappings and sequences in a config file."""


class _TooDeep(Exception):
    def __init__(self, line: int) -> None:
        self.line = line


class _DuplicateKey(Exception):
    def __init__(self, key: object, line: int) -> None:
        self.key, self.line = key, line


class _Loader(yaml.SafeLoader):
    """``yaml.SafeLoader`` with a nesting limit and duplicate keys refused."""

    _depth = 0

    def compose_node(self, parent, index):
        self._depth += 1
        try:
            if self._depth > MAX_CONFIG_DEPTH:
                raise _TooDeep(self.peek_event().start_mark.line + 1)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen: set = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    fresh = key not in seen
                except TypeError:  # an unhashable key: the base class says so
                    break
                if not fresh:
                    raise _DuplicateKey(key, key_node.start_mark.line + 1)
                seen.add(key)
        return super().construct_mapping(node, deep=deep)



def _read_text(p: Path) -> str:
    """The text of a regular UTF-8 file of at most MAX_CONFIG_BYTES (ConfigError otherwise;
    a FIFO or device is never opened)."""
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the config file ({exc.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise ConfigError(f"{p}: is a folder, not a config file (give a YAML file)")
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"{p}: not a regular file (give a YAML file, not a pipe or device)")
    if st.st_size > MAX_CONFIG_BYTES:
        raise ConfigError(f"{p}: {st.st_size:,} bytes is too large for a config file (at most "
                          f"{MAX_CONFIG_BYTES:,}; give the YAML settings file)")
    try:
        with open(p, "rb") as f:
            data = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the config file ({exc.strerror})") from None
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{p}: too large for a config file (at most {MAX_CONFIG_BYTES:,} "
                          "bytes)")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not a text file (byte {exc.start} is not UTF-8; give a YAML "
                          "file)") from None
    if "\x00" in text:
        raise ConfigError(f"{p}: not a text file (it holds NUL bytes; give a YAML file)")
    return text


def load_yaml(path: str | Path) -> dict:
    """Read a YAML mapping with a safe loader; a one-line ConfigError on any problem (see the
    module docstring for the limits)."""
    p = Path(path)
    text = _read_text(p)
    try:
        data = yaml.load(text, Loader=_Loader)  # a SafeLoader subclass
    except _TooDeep as exc:
        raise ConfigError(f"{p}: nested more than {MAX_CONFIG_DEPTH} levels deep (line "
                          f"{exc.line}); a config is a mapping of a few levels") from None
    except _DuplicateKey as exc:
        raise ConfigError(f"{p}: key {exc.key!r} given twice in one mapping (line {exc.line}); "
                          "keep one") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark else ""
        raise ConfigError(f"{p}: not valid YAML{where}; fix the syntax") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a YAML mapping at the top level")
    return data


def validation_message(path: str | Path, exc: ValidationError) -> str:
    """One line naming the first invalid field of a config file (of a value that may take
    several forms, the form it came closest to: the deepest error)."""
    errors = exc.errors()
    err = max(errors, key=lambda e: (len(e["loc"]), -errors.index(e)))
    loc = ".".join(str(x) for x in err["loc"]) or "(top level)"
    return f"{path}: invalid value at {loc}: {err['msg']}"
