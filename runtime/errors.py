"""Errors a user can cause. The CLI prints them as one line and exits non-zero."""

from __future__ import annotations

from pathlib import Path


class EvtoolError(Exception):
    """Base class of every error caused by user input (bad file, bad option, mismatch)."""


class EventFileError(EvtoolError, ValueError):
    """An event file that cannot be read: names the file, the row (1-based) and the problem."""

    def __init__(self, path: str | Path, problem: str, row: int | None = None) -> None:
        self.path = str(path)
        self.row = row
        self.problem = problem = " ".join(problem.split())  # one line, whatever a decoder said
        where = f"{self.path}: row {row}" if row is not None else self.path
        super().__init__(f"{where}: {problem}")
