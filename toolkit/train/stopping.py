"""Long training stops cleanly on SIGTERM as well as Ctrl-C.

A job scheduler, ``timeout`` or ``kill`` sends SIGTERM, and a command started in the background
by a non-interactive shell has SIGINT ignored, so Ctrl-C alone is not how long runs end. Inside
``terminate_as_interrupt()`` SIGTERM raises ``KeyboardInterrupt``, which the training loops
already answer by saving a resumable state (``--resume``) before they exit."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")


@contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """SIGTERM → KeyboardInterrupt while inside; the previous handler afterwards. A no-op off
    the main thread (Python only runs signal handlers there)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
