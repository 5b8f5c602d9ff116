"""The background-activity filter against its brute-force definition, its noise statistics and
its place in the one block step."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from runtime.device.blocks import BlockSpec, BlockStep
from runtime.device.denoise import (
    AUTO,
    AUTO_DT_US,
    AUTO_MIN_REMOVED_HZ,
    BackgroundActivityFilter,
    denoise_chunks,
    measure_background,
    resolve_denoise,
)
from runtime.device.windows import WindowSpec, iter_windows
from runtime.errors import EvtoolError
from runtime.io import EVENT_DTYPE, random_recording
from toolkit.reference import background_activity_brute


def _events(n: int, w: int, h: int, span_us: int, seed: int) -> np.ndarray:
    return random_recording(n, w, h, seed=seed, t_span_us=span_us).events


@pytest.mark.parametrize("dt_us", [1, 700, 5000])
def test_kernel_is_the_brute_force_definition(dt_us: int) -> None:
    # a small sensor and many ties in time, so neighbours, the pixel itself and equal
    # timestamps all occur; the border pixels have fewer neighbours
    ev = _events(3000, 9, 7, 40_000, seed=dt_us)
    ev["t"] //= 50
    ev["t"] *= 50
    keep = BackgroundActivityFilter(9, 7, dt_us).keep(ev)
    expect = background_activity_brute(ev["t"], ev["x"], ev["y"], dt_us)
    assert 0 < expect.sum() < len(ev)
    np.testing.assert_array_equal(keep, expect)


def test_streaming_is_independent_of_the_chunking() -> None:
    ev = _events(20_000, 32, 24, 2_000_000, seed=1)
    whole = BackgroundActivityFilter(32, 24, 3000)(ev)
    rng = np.random.default_rng(0)
    cuts = np.sort(rng.choice(len(ev), 7, replace=False))
    chunks = np.split(ev, cuts) + [ev[:0]]
    streamed = np.concatenate(list(denoise_chunks(chunks, 32, 24, 3000)))
    np.testing.assert_array_equal(streamed, whole)
    assert ev.dtype == EVENT_DTYPE and len(whole) < len(ev)


def test_iid_noise_passes_as_the_poisson_formula_says() -> None:
    """Uniform noise at r Hz/pixel: an event passes when one of 8 neighbours fired in the last
    dt, probability 1 - exp(-8 r dt) away from the border (independent reference)."""
    w, h, rate, span_s, dt_us = 80, 60, 5.0, 4.0, 5000
    n = int(rate * w * h * span_s)
    ev = _events(n, w, h, int(span_s * 1e6), seed=7)
    keep = BackgroundActivityFilter(w, h, dt_us).keep(ev)
    inner = (ev["x"] > 0) & (ev["x"] < w - 1) & (ev["y"] > 0) & (ev["y"] < h - 1) \
        & (ev["t"] > dt_us)
    expect = 1 - np.exp(-8 * rate * dt_us * 1e-6)
    share = keep[inner].mean()
    assert abs(share - expect) < 0.01, (share, expect)


def test_a_moving_edge_survives_and_noise_does_not() -> None:
    """A vertical edge sweeping one pixel per ms fires every pixel of its column together;
    with as many noise events the filter keeps the edge and drops the noise but for what the
    Poisson formula lets through, plus the few noise events the edge itself supports (the ~3
    columns around it within dt: 3 / 64 of them)."""
    w, h = 64, 48
    rows = []
    for k in range(w):  # column k fires at k ms, each row 10 µs after the last
        t = k * 1000 + np.arange(h) * 10
        rows.append(np.stack([t, np.full(h, k), np.arange(h)], 1))
    edge = np.concatenate(rows)
    noise_n = len(edge)
    rng = np.random.default_rng(3)
    noise = np.stack([rng.integers(0, w * 1000, noise_n), rng.integers(0, w, noise_n),
                      rng.integers(0, h, noise_n)], 1)
    both = np.concatenate([edge, noise])
    order = np.argsort(both[:, 0], kind="stable")
    ev = np.zeros(len(both), EVENT_DTYPE)
    ev["t"], ev["x"], ev["y"] = both[order, 0], both[order, 1], both[order, 2]
    ev["p"] = 1
    is_edge = order < len(edge)
    keep = BackgroundActivityFilter(w, h, 2000).keep(ev)
    assert keep[is_edge].mean() > 0.97
    rate = noise_n / (w * h * w * 1e-3)
    assert keep[~is_edge].mean() < 1 - np.exp(-8 * rate * 2000e-6) + 3 / w


def test_block_step_filters_before_the_windows() -> None:
    ev = _events(60_000, 32, 24, 3_000_000, seed=2)
    spec = BlockSpec(window=WindowSpec(num_events=2000), unroll=3, denoise_us=4000)
    step = BlockStep(spec, 32, 24)
    kept = BackgroundActivityFilter(32, 24, 4000)(ev)
    got = list(step.windows([ev[:25_000], ev[25_000:]]))
    expect = list(iter_windows([kept], spec.window))
    assert 0 < len(got) == len(expect) < len(list(iter_windows([ev], spec.window)))
    for a, b in zip(got, expect, strict=True):
        np.testing.assert_array_equal(a, b)
    # a spec without the filter keeps the manifest it had before the filter existed
    assert "denoise" not in BlockSpec().to_manifest()
    assert BlockSpec.from_manifest(spec.to_manifest()) == spec


def test_bad_settings_are_refused() -> None:
    with pytest.raises(EvtoolError, match="dt must be positive"):
        BlockSpec(denoise_us=0)
    with pytest.raises(EvtoolError, match="dt must be positive"):
        BackgroundActivityFilter(8, 8, -1)
    ev = _events(10, 8, 8, 1000, seed=0)
    with pytest.raises(EvtoolError, match="outside the 4x8 sensor"):
        BackgroundActivityFilter(4, 8, 100).keep(ev)
    with pytest.raises(EvtoolError, match="dtype"):
        BackgroundActivityFilter(8, 8, 100).keep(np.zeros(3, np.int64))


# ---- auto: the filter where the recording is noisy (issue 46) ---------------------------------


def _noise_at(rate_hz: float, w: int = 40, h: int = 30, span_s: float = 4.0, seed: int = 0
              ) -> np.ndarray:
    return _events(int(rate_hz * w * h * span_s), w, h, int(span_s * 1e6), seed=seed)


def test_measure_counts_what_the_brute_force_filter_removes_in_the_first_seconds() -> None:
    ev = _noise_at(6.0, seed=4)
    first = ev[ev["t"] < ev["t"][0] + 1_500_000]
    brute = background_activity_brute(first["t"], first["x"], first["y"], AUTO_DT_US)
    chunks = np.split(ev, [700, 3000, 9000, 20_000])  # a cut falls inside the 1.5 s too
    bg = measure_background(iter(chunks), 40, 30, seconds=1.5)
    assert bg.events == len(first) < len(ev)
    assert bg.removed == len(first) - int(brute.sum())
    assert bg.seconds == pytest.approx((first["t"][-1] - first["t"][0]) * 1e-6)
    whole = measure_background([ev], 40, 30, seconds=None)
    assert whole.events == len(ev)


@pytest.mark.parametrize(("rate", "on"), [(1.0, False), (2.0, False), (8.0, True), (20.0, True)])
def test_auto_turns_the_filter_on_by_the_removed_rate(rate: float, on: bool) -> None:
    """iid noise at r Hz/pixel loses r·exp(-8 r dt) Hz/pixel (independent formula, the border
    pixels lose a little more), and ``auto`` filters at 3.5 Hz/pixel removed or more."""
    bg = measure_background([_noise_at(rate, seed=int(rate))], 40, 30)
    expect = rate * np.exp(-8 * rate * AUTO_DT_US * 1e-6)
    assert expect * 0.95 < bg.hz_per_pixel < expect * 1.25, (bg.hz_per_pixel, expect)
    assert (bg.auto_dt_us() == AUTO_DT_US) is on
    assert (bg.to_dict()["chosen_us"] is not None) is on
    assert bool(expect >= AUTO_MIN_REMOVED_HZ) is on  # the cases straddle the threshold


def test_resolve_denoise_settings(tmp_path: Path) -> None:
    from runtime.io import Recording, write_events

    noisy = write_events(tmp_path / "noisy.npz", Recording(_noise_at(10.0), 40, 30))
    clean = write_events(tmp_path / "clean.npz", Recording(_noise_at(1.0), 40, 30))
    assert resolve_denoise(None) is None and resolve_denoise(0) is None
    assert resolve_denoise(3000) == 3000
    assert resolve_denoise(AUTO, noisy) == AUTO_DT_US
    assert resolve_denoise(AUTO, clean) is None
    with pytest.raises(EvtoolError, match="decided on a recording"):
        resolve_denoise(AUTO)
    with pytest.raises(EvtoolError, match="expected a dt, off or auto"):
        resolve_denoise("often")
    with pytest.raises(EvtoolError, match="must be positive"):
        resolve_denoise(-5)
    with pytest.raises(EvtoolError, match="no events"):
        measure_background([ev[:0] for ev in [_noise_at(1.0)]], 40, 30)
