from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from runtime.device.voxel import events_to_voxel, normalize_voxel
from runtime.io import EVENT_DTYPE, Recording, write_events
from tests.conftest import random_recording
from toolkit.reference import events_to_voxel_addat, events_to_voxel_loops


def _cols(ev: np.ndarray) -> tuple[np.ndarray, ...]:
    return ev["t"], ev["x"], ev["y"], ev["p"]


@pytest.mark.parametrize("bins", [1, 2, 5, 9])
@pytest.mark.parametrize("seed", [0, 1])
def test_matches_addat_reference(bins: int, seed: int) -> None:
    rec = random_recording(n=3000, seed=seed)
    ours = events_to_voxel(rec.events, bins, rec.width, rec.height)
    ref = events_to_voxel_addat(*_cols(rec.events), bins, rec.width, rec.height)
    np.testing.assert_allclose(ours, ref, atol=2e-5)


def test_unnormalized_matches_literal_formula() -> None:
    rec = random_recording(n=400, width=9, height=7)
    ours = events_to_voxel(rec.events, 5, 9, 7, normalize=False)
    ref = events_to_voxel_loops(*_cols(rec.events), 5, 9, 7)
    np.testing.assert_allclose(ours, ref, atol=1e-5)


def _events(ts: list[int], xs: list[int], ys: list[int], ps: list[int]) -> np.ndarray:
    ev = np.zeros(len(ts), EVENT_DTYPE)
    ev["t"], ev["x"], ev["y"], ev["p"] = ts, xs, ys, ps
    return ev


def test_edge_cases() -> None:
    # a single event: all weight in bin 0; normalisation leaves all zeros (std 0 -> no NaN)
    one = _events([7], [1], [2], [1])
    raw = events_to_voxel(one, 5, 4, 3, normalize=False)
    assert raw[0, 2, 1] == 1 and raw.sum() == 1
    assert np.all(events_to_voxel(one, 5, 4, 3) == 0)
    # all events at one timestamp: every weight in bin 0
    same = _events([5, 5, 5], [0, 1, 1], [0, 0, 0], [1, -1, -1])
    raw = events_to_voxel(same, 5, 2, 1, normalize=False)
    np.testing.assert_array_equal(raw[0, 0], [1, -2])
    assert np.all(raw[1:] == 0)
    # an event at t_last lands exactly in the last bin
    ends = _events([0, 10], [0, 1], [0, 0], [1, 1])
    raw = events_to_voxel(ends, 3, 2, 1, normalize=False)
    assert raw[0, 0, 0] == 1 and raw[2, 0, 1] == 1 and raw.sum() == 2
    # empty window
    assert not events_to_voxel(_events([], [], [], []), 5, 4, 3).any()
    for ev in (one, same, ends):
        np.testing.assert_allclose(
            events_to_voxel(ev, 5, 4, 3), events_to_voxel_addat(*_cols(ev), 5, 4, 3), atol=1e-6)


def test_normalisation_properties() -> None:
    rec = random_recording(n=5000)
    v = events_to_voxel(rec.events, 5, rec.width, rec.height)
    nz = v[v != 0]
    assert abs(nz.mean()) < 1e-4 and abs(nz.std() - 1) < 1e-3
    raw = events_to_voxel(rec.events, 5, rec.width, rec.height, normalize=False)
    before = raw.copy()
    np.testing.assert_allclose(normalize_voxel(raw), v, atol=1e-5)
    np.testing.assert_array_equal(raw, before)  # input untouched


def test_input_not_modified(rec: Recording) -> None:
    before = rec.events.copy()
    events_to_voxel(rec.events, 5, rec.width, rec.height)
    np.testing.assert_array_equal(rec.events, before)


def test_cli_voxel(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from toolkit.cli import app

    rec = random_recording(n=10_000, width=32, height=24)
    p = write_events(tmp_path / "e.npz", rec)
    out = tmp_path / "v.npy"
    r = CliRunner().invoke(app, ["voxel", str(p), "--out", str(out), "--window-events", "3000"])
    assert r.exit_code == 0, r.output
    v = np.load(out)
    assert v.shape == (3, 5, 24, 32) and v.dtype == np.float32
    ref = events_to_voxel_addat(*_cols(rec.events[3000:6000]), 5, 32, 24)
    np.testing.assert_allclose(v[1], ref, atol=2e-5)
    r = CliRunner().invoke(app, ["voxel", str(p), "--out", str(out), "--window-ms", "50", "--overwrite"])
    assert r.exit_code == 0, r.output
    assert np.load(out).shape[0] == 3  # 200 ms of events, last partial window dropped
