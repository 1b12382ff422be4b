"""Progress reporting from the pipeline to whoever runs it (the CLI draws it with rich).

The pipeline calls one :class:`StageProgress` per run: ``start`` once per stage with its total,
``advance`` as items complete, ``cached`` when a stage's items come from the cache, ``note``
for one-line notices (e.g. a damaged cache entry), ``done`` at the end of a stage. The base
class ignores everything, so library callers pass nothing.
"""

from __future__ import annotations

__all__ = ["StageProgress"]


class StageProgress:
    """No-op progress sink; subclass and override what you display."""

    def start(self, stage: str, total: int | None, unit: str) -> None:
        """``stage`` begins; ``total`` items (None: unknown) counted in ``unit``."""

    def advance(self, stage: str, n: int = 1) -> None:
        """``n`` more items of ``stage`` are done."""

    def cached(self, stage: str, items: int, unit: str) -> None:
        """``items`` of ``stage`` were taken from the cache (the whole stage, or a resumed
        prefix)."""

    def note(self, text: str) -> None:
        """A one-line notice for the user."""

    def done(self, stage: str) -> None:
        """``stage`` has finished."""
