from __future__ import annotations

import os

# `make test` runs one pytest-xdist worker per core: one thread each (two workers with two
# OpenMP threads apiece on two cores ran the suite slower than one alone)
if os.environ.get("PYTEST_XDIST_WORKER"):
    for _var in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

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


def lose_answer(monkeypatch: pytest.MonkeyPatch, nth: int) -> list[int]:
    """A lossy link: the ``nth`` HTTP answer the client gets is read off the wire (the server
    has applied its request) and replaced by a connection reset, as a proxy dropping it would.
    Returns the running count of answers (``monkeypatch.undo()`` restores the link)."""
    import http.client

    real = http.client.HTTPConnection.getresponse
    calls = [0]

    def lossy(conn: http.client.HTTPConnection) -> http.client.HTTPResponse:
        resp = real(conn)
        calls[0] += 1
        if calls[0] == nth:
            resp.read()
            raise ConnectionResetError("answer lost in transit")
        return resp

    monkeypatch.setattr(http.client.HTTPConnection, "getresponse", lossy)
    return calls
