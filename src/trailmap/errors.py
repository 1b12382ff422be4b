"""User-facing errors: the CLI prints these as one line and exits non-zero (no traceback)."""

from __future__ import annotations


class TrailmapError(Exception):
    """A problem with the user's input (file, topic, field, config) and what to do about it."""

    exit_code = 2


class InputError(TrailmapError):
    """A log, model, dataset or config file that cannot be used as given."""


class DamagedLogError(InputError):
    """A log whose records cannot be read as stored (a CRC mismatch, a cut or garbled record):
    what a run computed from it is discarded, and ``--recover`` reads what is left."""


class ConfigError(TrailmapError):
    """An invalid configuration value or file."""
