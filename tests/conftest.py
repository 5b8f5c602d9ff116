from __future__ import annotations

from pathlib import Path

import pytest

from runtime.events import Recording, random_recording

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


@pytest.fixture
def rec() -> Recording:
    return random_recording()
