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


class TasksFailedError(TrailmapError):
    """Some tasks of a batch failed (each said with its reason); the others' outputs are
    written."""

    exit_code = 1


class ConfigError(TrailmapError):
    """An invalid configuration value or file."""


class ConfigKeyError(InputError):
    """A value a run cannot use, named by its config key: ``template`` writes each key as
    ``{section.key}`` (e.g. ``"{planner.max_iterations} 0: must be at least 1"``). ``str()``
    gives the keys as they are; a front end gives them its own names with :meth:`render`
    (the CLI: its flags)."""

    _KEY = r"\{([a-z_]+(?:\.[a-z_]+)*)\}"

    def __init__(self, template: str) -> None:
        import re

        self.template = template
        self.keys = tuple(re.findall(self._KEY, template))
        super().__init__(self.render({}))

    def render(self, names: dict[str, str]) -> str:
        """The message with each key replaced by ``names[key]`` (the key itself when absent)."""
        import re

        return re.sub(self._KEY, lambda m: names.get(m.group(1), m.group(1)), self.template)
