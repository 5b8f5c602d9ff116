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

# the files that take minutes, longest first: `make test` hands whole files to its workers in
# collection order (--dist loadfile), so a long file collected last (alphabetically) leaves one
# worker running it alone at the end; started first, the short files fill in around it
LONG_FILES = ("test_your_camera.py", "test_live.py", "test_metric_map.py", "test_retrain.py", "test_audit.py",
              "test_outputs.py", "test_localize.py", "test_serve.py", "test_simulator.py", "test_events.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.pluginmanager.hasplugin("randomly"):  # a shuffled run keeps its own order
        return
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: same order within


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
