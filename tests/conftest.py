from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from runtime.events import EVENT_DTYPE, Recording

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def random_recording(n: int = 5000, width: int = 64, height: int = 48, seed: int = 0,
                     t_span_us: int = 200_000) -> Recording:
    rng = np.random.default_rng(seed)
    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(0, t_span_us, n))
    ev["x"] = rng.integers(0, width, n)
    ev["y"] = rng.integers(0, height, n)
    ev["p"] = rng.choice(np.array([-1, 1], np.int8), n)
    return Recording(ev, width, height)


@pytest.fixture
def rec() -> Recording:
    return random_recording()
