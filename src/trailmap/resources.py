"""Files shipped with trailmap, read through :mod:`importlib.resources`.

The package holds the pipeline configs (``configs/``: ``default``, ``sparse_lidar``), the robot
profiles (``configs/robots/``), the simulator's worlds (``configs/worlds/``), sim and training
settings (``configs/sim/``, ``configs/train/``), the JSON schemas (``data/``) and the shipped
segmentation model with its card (``models/``). In a source checkout ``trailmap/configs`` and
``trailmap/models`` are links to the repository's ``configs/`` and ``data/samples/models/``, so
one file serves the checkout, an editable install and a wheel alike.

An option that takes such a file (``--config``, ``--robot``, ``--world``, ``--sim-config``)
accepts a user's file or a shipped name (:func:`resolve`).
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path
from typing import Literal

from trailmap.errors import ConfigError

Kind = Literal["config", "robot", "world", "sim", "train"]

_FOLDERS: dict[str, tuple[str, ...]] = {
    "config": ("configs",),
    "robot": ("configs", "robots"),
    "world": ("configs", "worlds"),
    "sim": ("configs", "sim"),
    "train": ("configs", "train"),
}
_WHAT = {
    "config": "pipeline config",
    "robot": "robot profile",
    "world": "world",
    "sim": "sim config",
    "train": "training config",
}
_SUFFIXES = (".yaml", ".yml")


def package_file(*parts: str) -> Path:
    """A file or folder inside the installed package, as a path on disk (pip, pipx and uv
    install packages as plain files)."""
    return Path(str(files("trailmap").joinpath(*parts)))


def shipped_dir(kind: Kind) -> Path:
    """The folder of the shipped files of ``kind``."""
    return package_file(*_FOLDERS[kind])


def shipped_names(kind: Kind) -> list[str]:
    """Names (file stems) of the shipped YAML files of ``kind``, sorted."""
    folder = shipped_dir(kind)
    return sorted(p.stem for p in folder.iterdir() if p.suffix in _SUFFIXES and p.is_file())


def shipped(kind: Kind, name: str) -> Path:
    """The shipped file ``name`` (``sparse_lidar`` or ``sparse_lidar.yaml``) of ``kind``; a
    ConfigError listing the shipped names when there is none."""
    stem = name[: -len(Path(name).suffix)] if Path(name).suffix in _SUFFIXES else name
    for suffix in _SUFFIXES:
        path = shipped_dir(kind) / f"{stem}{suffix}"
        if path.is_file():
            return path
    known = ", ".join(shipped_names(kind)) or "none"
    raise ConfigError(f"{name}: no such {_WHAT[kind]} file, and no shipped {_WHAT[kind]} of "
                      f"that name (give a YAML file, or one of: {known})")


def resolve(kind: Kind, name_or_path: str | Path) -> Path:
    """A user's file when ``name_or_path`` names something that exists (a folder or a FIFO is
    the loader's to refuse, naming what it is), else the shipped file of that name; a path that
    exists nowhere is a ConfigError saying both."""
    path = Path(name_or_path)
    text = str(name_or_path)
    if path.is_file() or (path.exists() and text not in shipped_names(kind)):
        return path
    if "/" in text or "\\" in text or (path.suffix and path.suffix not in _SUFFIXES):
        known = ", ".join(shipped_names(kind)) or "none"
        raise ConfigError(f"{path}: {_WHAT[kind]} file not found (check the path, or name a "
                          f"shipped one: {known})")
    return shipped(kind, text)


def shipped_model() -> Path:
    """The shipped trailnet checkpoint (its card: ``models/README.md`` beside it)."""
    return package_file("models", "trailnet.pt")
