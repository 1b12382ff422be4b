"""User-facing errors: the CLI prints these as one line and exits non-zero (no traceback)."""

from __future__ import annotations


class TrailmapError(Exception):
    """A problem with the user's input (file, topic, field, config) and what to do about it."""

    exit_code = 2


class InputError(TrailmapError):
    """A log, model, dataset or config file that cannot be used as given."""


class ConfigError(TrailmapError):
    """An invalid configuration value or file."""
