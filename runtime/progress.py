"""Progress for long work: a rich bar on a terminal; off a terminal (a log file, ``nohup``) a
log line about once a minute with the count and the time left; silent when disabled (tests)."""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

log = logging.getLogger("evtool.progress")
LOG_EVERY_S = 60.0


class _Bar:
    def __init__(self, progress: Any = None, task: Any = None, *, log_as: str | None = None,
                 total: float | None = None, unit: str = "", completed: float = 0.0) -> None:
        self._progress = progress
        self._task = task
        self._log_as, self._total, self._unit = log_as, total, unit
        self._done = float(completed)  # work done before (a resumed run): not in the rate
        self._start = self._done
        self._last = time.monotonic()
        self._t0: float | None = None  # the rate's clock starts at the first advance (after setup)

    def advance(self, n: float = 1) -> None:
        if self._progress is not None:
            self._progress.advance(self._task, n)
        if self._log_as is None:
            return
        if self._t0 is None:
            self._t0 = time.monotonic()
        self._done += n
        now = time.monotonic()
        if now - self._last >= LOG_EVERY_S:
            self._last = now
            rate = (self._done - self._start) / max(now - self._t0, 1e-9)
            left = ""
            if self._total and rate > 0:
                left = f", about {(self._total - self._done) / rate / 60:.0f} min left"
            of = f"/{self._total:g}" if self._total else ""
            log.info("%s: %g%s %s%s", self._log_as, self._done, of, self._unit, left)

    def update(self, **fields: Any) -> None:
        """Set ``total`` or ``description`` (or the info text with ``info=...``)."""
        if self._progress is not None:
            self._progress.update(self._task, **fields)


@contextmanager
def progress(description: str, total: float | None = None, unit: str = "",
             enabled: bool | None = None, completed: float = 0.0) -> Iterator[_Bar]:
    """``with progress("training", total=n) as bar: bar.advance()``. ``enabled`` None: a bar on
    a terminal, log lines elsewhere; False: silent. ``completed``: work a resumed run did before,
    shown in the count but not in the rate the time left comes from."""
    if enabled is None and not sys.stderr.isatty():
        yield _Bar(log_as=description, total=total, unit=unit, completed=completed)
        return
    if not enabled and enabled is not None:
        yield _Bar()
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn(unit), TimeElapsedColumn(), TimeRemainingColumn(),
               TextColumn("{task.fields[info]}")]
    with Progress(*columns, console=Console(stderr=True), transient=False) as p:
        task = p.add_task(description, total=total, completed=int(completed), info="")
        yield _Bar(p, task)
