"""The demo's check that the room it simulated is the one its shipped private run was trained
on (``make demo`` itself runs in CI)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from toolkit.demo import GRID_TOLERANCE, SHIPPED_RUN, events_grid
from toolkit.simulator import preset_config, simulate, write_scene


def _moved(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).sum() / b.sum())


def test_the_room_grid_tells_a_rounding_change_from_another_room(tmp_path: Path) -> None:
    cfg = preset_config("room", duration_s=0.4, width=80, height=60, seed=7)
    a = events_grid(write_scene(simulate(cfg), tmp_path / "a", txt=False))
    again = events_grid(write_scene(simulate(cfg), tmp_path / "b", txt=False))
    other = events_grid(write_scene(simulate(preset_config("room", duration_s=0.4, width=80,
                                                           height=60, seed=8)), tmp_path / "c",
                                    txt=False))
    assert a.shape == (128,) and a.sum() > 0
    assert _moved(again, a) == 0.0
    assert _moved(other, a) > 100 * GRID_TOLERANCE  # another trajectory: far outside
    # the shipped run's grid is a fingerprint of the room its md5 names
    prov = yaml.safe_load((SHIPPED_RUN / "provenance.yaml").read_text())
    assert len(prov["scene_events_grid"]) == 128 and sum(prov["scene_events_grid"]) > 8e6
