from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import pytest

from runtime.io import Recording, random_recording

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

T = TypeVar("T")


@pytest.fixture
def rec() -> Recording:
    return random_recording()


def run_concurrently(fn: Callable[[int], T], n: int, timeout_s: float = 300) -> list[T]:
    """``fn(0) .. fn(n-1)`` on n threads at once; their results in order, the first error raised."""
    import threading

    results: dict[int, T] = {}
    errors: list[BaseException] = []

    def work(i: int) -> None:
        try:
            results[i] = fn(i)
        except BaseException as e:  # noqa: BLE001 - re-raised below, in the test's thread
            errors.append(e)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout_s)
    if errors:
        raise errors[0]
    return [results[i] for i in range(n)]
