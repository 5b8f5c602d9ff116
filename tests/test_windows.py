from __future__ import annotations

import numpy as np
import pytest

from runtime.device.windows import WindowSpec, default_window_events, iter_blocks, iter_windows
from runtime.errors import EvtoolError
from tests.conftest import random_recording


def _chunks(ev: np.ndarray, size: int) -> list[np.ndarray]:
    return [ev[i: i + size] for i in range(0, len(ev), size)]


@pytest.mark.parametrize("chunk", [1, 7, 100, 999, 5000, 10**6])
def test_count_windows_independent_of_chunking(chunk: int) -> None:
    ev = random_recording(n=5000).events
    wins = list(iter_windows(_chunks(ev, chunk), WindowSpec(num_events=333)))
    assert len(wins) == 5000 // 333
    for k, w in enumerate(wins):
        np.testing.assert_array_equal(w, ev[k * 333:(k + 1) * 333])
    last = list(iter_windows(_chunks(ev, chunk), WindowSpec(num_events=333), keep_partial=True))
    np.testing.assert_array_equal(last[-1], ev[len(wins) * 333:])


@pytest.mark.parametrize("chunk", [3, 50, 999, 10**6])
def test_time_windows_match_brute_force(chunk: int) -> None:
    ev = random_recording(n=3000, t_span_us=100_000).events
    # punch a hole so some windows are empty
    ev = ev[(ev["t"] < 30_000) | (ev["t"] >= 52_000)]
    dt = 7_000
    wins = list(iter_windows(_chunks(ev, chunk), WindowSpec(duration_us=dt)))
    t0 = int(ev["t"][0])
    n_full = (int(ev["t"][-1]) - t0) // dt
    assert len(wins) == n_full
    for k, w in enumerate(wins):
        m = (ev["t"] >= t0 + k * dt) & (ev["t"] < t0 + (k + 1) * dt)
        np.testing.assert_array_equal(w, ev[m])
    assert any(len(w) == 0 for w in wins)


def test_default_window_and_blocks() -> None:
    assert default_window_events(240, 180) == 15120
    wins = list(range(25))
    blocks = list(iter_blocks(iter(wins), unroll=10))  # type: ignore[arg-type]
    assert [len(b) for b in blocks] == [10, 10]
    assert len(list(iter_blocks(iter(wins), 10, keep_partial=True))) == 3  # type: ignore[arg-type]
    with pytest.raises(EvtoolError):
        WindowSpec(num_events=10, duration_us=10)
    with pytest.raises(EvtoolError):
        WindowSpec(num_events=0)
