"""Errors about input files: always name the file and the field, in one line."""

from __future__ import annotations


class FormatError(ValueError):
    """A file that nsr cannot read or does not understand.

    ``str(err)`` is the one-line message the CLIs print, e.g.
    ``manifest.json: grid.state_step must be > 0, got -0.1``.
    """

    def __init__(self, file: str, field: str | None, message: str) -> None:
        self.file = file
        self.field = field
        self.message = message
        super().__init__(str(self))

    def __str__(self) -> str:
        where = f"{self.field} " if self.field else ""
        return f"{self.file}: {where}{self.message}"
