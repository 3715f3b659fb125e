"""What every importer's reader carries: the file, the limits and the notes it collects."""

from __future__ import annotations

from typing import Any

from worker.core.limits import Limits
from worker.issues import CapfitError, Issue, issue


class ReaderContext:
    """Base for importer readers: coded notes and errors that always name the file."""

    def __init__(self, file: str, limits: Limits) -> None:
        self.file = file
        self.limits = limits
        self.notes: list[Issue] = []

    def note(self, code: str, pointer: str = "", **args: Any) -> None:
        """Record a non-fatal finding (it ends up in ``Rig.notes``)."""
        self.notes.append(issue(code, pointer, self.file, **args))

    def fail(self, code: str, pointer: str = "", **args: Any) -> CapfitError:
        """The coded error to raise: ``raise self.fail("IMPORT_...", pointer, ...)``."""
        return CapfitError(code, pointer, self.file, **args)
