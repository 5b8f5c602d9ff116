from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from runtime.device.filter import (
    VARIANTS,
    FilterConfig,
    blend_mask,
    default_filter,
    filter_block,
    max_reflection,
    selection_network,
    sensor_filter,
    temporal_median,
)
from runtime.errors import EvtoolError
from toolkit.reference import blend_mask_loops, max_reflection_loops, median_filter_loops, sensor_filter_loops


def _sparse_volume(shape: tuple[int, int, int], seed: int, density: float = 0.3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = rng.normal(0, 1, shape).astype(np.float32)
    v[rng.random(shape) > density] = 0
    return v


SHAPES = [(12, 9, 11), (7, 5, 4), (3, 1, 1), (20, 6, 30), (1, 4, 4)]


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("window", [1, 3, 5, 13])
def test_median_matches_loops(shape: tuple[int, int, int], window: int) -> None:
    v = _sparse_volume(shape, 0)
    ours = temporal_median(v, window).reshape(shape)
    np.testing.assert_allclose(ours, median_filter_loops(v, window), atol=1e-6)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("window", [1, 3, 7, 23, 61])  # 61: larger than the sensor
def test_max_reflection_matches_loops(shape: tuple[int, int, int], window: int) -> None:
    v = _sparse_volume(shape, 1)
    v[:, 0, 0] = 5.0  # ties and borders: identical maxima along the first row
    if shape[2] > 2:
        v[:, 0, 2] = 5.0
    ours = max_reflection(v, window).reshape(shape)
    np.testing.assert_array_equal(ours, max_reflection_loops(v, window).astype(np.float32))


def _apply_network(net: np.ndarray, x: np.ndarray) -> np.ndarray:
    x = x.copy()
    for i, j in net:
        lo, hi = np.minimum(x[i], x[j]), np.maximum(x[i], x[j])
        x[i], x[j] = lo, hi
    return x


@pytest.mark.parametrize("n", range(1, 17))
def test_selection_networks_by_the_zero_one_principle(n: int) -> None:
    # a comparator network puts rank r in place for every input iff it does for all 0/1 inputs
    codes = np.arange(2 ** n, dtype=np.uint32)
    x = ((codes[None, :] >> np.arange(n, dtype=np.uint32)[:, None]) & 1).astype(np.uint8)
    want = np.sort(x, axis=0)
    for ranks in {(n // 2,), (max(n // 2 - 1, 0), n // 2), (0, n - 1)}:
        got = _apply_network(selection_network(n, ranks), x)
        for r in ranks:
            np.testing.assert_array_equal(got[r], want[r])
    assert len(selection_network(13, (6,))) < 63  # pruned from Batcher's 16-input network


def _tied_volume(shape: tuple[int, int, int], seed: int) -> np.ndarray:
    """Few distinct values (many exact ties, signed zeros), like sparse voxel grids."""
    rng = np.random.default_rng(seed)
    v = (rng.integers(-3, 4, shape) * 0.5).astype(np.float32)
    v[rng.random(shape) < 0.5] = 0.0
    v[rng.random(shape) < 0.1] = -0.0
    return v


@pytest.mark.parametrize("window", [11, 13])
def test_median_long_block_matches_loops(window: int) -> None:
    # 50 bins: neighbouring full windows go through the shared-samples (pair) path
    v = _tied_volume((50, 3, 5), 7)
    ref = median_filter_loops(v, window)
    np.testing.assert_array_equal(temporal_median(v, window).reshape(v.shape), ref)
    pix = np.array([14, 0, 7, 3])  # any order
    np.testing.assert_array_equal(temporal_median(v, window, pix), ref.reshape(50, -1)[:, pix])


def test_max_reflection_larger_volume_with_ties_matches_loops() -> None:
    v = _tied_volume((3, 30, 41), 8)
    ref = max_reflection_loops(v, 23).astype(np.float32)
    np.testing.assert_array_equal(max_reflection(v, 23).reshape(v.shape), ref)
    pix = np.array([1229, 5, 600, 41, 40])  # unsorted subset: results in the order given
    np.testing.assert_array_equal(max_reflection(v, 23, pix), ref.reshape(3, -1)[:, pix])
    with pytest.raises(EvtoolError):
        max_reflection(v, 23, np.array([30 * 41]))


def test_bad_values_and_sizes_are_refused() -> None:
    v = _sparse_volume((10, 4, 5), 9)
    v[3, 1, 1] = np.nan
    for variant in ("paper", "no-blend"):
        with pytest.raises(EvtoolError, match="NaN"):
            sensor_filter(v, FilterConfig.for_variant(variant))
    with pytest.raises(EvtoolError, match="too large"):
        max_reflection(np.zeros((1, 1, 65535), np.float32), 3)


def test_blend_mask_matches_loops() -> None:
    v = _sparse_volume((10, 8, 9), 2)
    np.testing.assert_array_equal(blend_mask(v), blend_mask_loops(v))


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("shape", [(12, 9, 11), (6, 1, 1), (10, 4, 3)])
def test_every_variant_matches_brute_force(variant: str, shape: tuple[int, int, int]) -> None:
    v = _sparse_volume(shape, 3)
    cfg = FilterConfig.for_variant(variant, median=5, reflect=7)
    ours = sensor_filter(v, cfg)
    ref = sensor_filter_loops(v, variant, median=cfg.median, reflect=cfg.reflect,
                              smooth=cfg.smooth, prefilter=cfg.prefilter, mad_k=cfg.mad_k,
                              dilate=cfg.dilate)
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    # sparse and dense evaluation agree (the paper's acceleration is exact)
    dense = sensor_filter(v, FilterConfig.for_variant(variant, median=5, reflect=7, sparse=False))
    np.testing.assert_allclose(ours, dense, atol=1e-6)


def test_odd_inputs() -> None:
    zero = np.zeros((50, 6, 7), np.float32)
    np.testing.assert_array_equal(sensor_filter(zero), zero)
    one = np.zeros((50, 6, 7), np.float32)
    one[20, 3, 4] = 1.0  # a single event
    ours = sensor_filter(one)
    np.testing.assert_allclose(ours, sensor_filter_loops(one), atol=1e-6)
    tiny = np.ones((5, 1, 1), np.float32)
    np.testing.assert_allclose(sensor_filter(tiny), sensor_filter_loops(tiny), atol=1e-6)
    with pytest.raises(EvtoolError):
        sensor_filter(np.zeros((4, 4), np.float32))
    with pytest.raises(EvtoolError):
        FilterConfig(median=4)
    with pytest.raises(EvtoolError):
        FilterConfig(variant="blur")


def test_input_never_modified() -> None:
    v = _sparse_volume((20, 16, 16), 4)
    before = v.copy()
    for variant in VARIANTS:
        sensor_filter(v, FilterConfig.for_variant(variant))
    np.testing.assert_array_equal(v, before)


def _edge_volume(t: int, h: int, w: int, speed: float) -> np.ndarray:
    """Events of a vertical step edge moving right at constant speed (px per bin): a narrow
    ridge of accumulation, symmetric about its maximum and monotone in time at each pixel."""
    bins = np.arange(t)[:, None, None]
    x = np.arange(w)[None, None, :]
    pos = 5 + speed * bins
    v = np.exp(-0.5 * ((x - pos) / 1.0) ** 2) * np.ones((1, h, 1))
    return v.astype(np.float32)


def test_straight_moving_edge_is_preserved() -> None:
    v = _edge_volume(50, 24, 40, 0.1)
    out = sensor_filter(v)
    u = blend_mask(v)
    assert 0 < u.sum() < u.size
    # outside the blend mask nothing changes
    np.testing.assert_array_equal(out[:, ~u], v[:, ~u])
    # the events of a straight edge form a ridge symmetric about its maximum: reflecting about
    # the maximum gives the same value back (rows away from the top/bottom border)
    t, h, w = 50, 24, 40
    pos = 8 + np.arange(t) // 5  # integer ridge centre, one pixel every 5 bins
    x = np.arange(w)
    ridge = np.exp(-0.5 * ((x[None, :] - pos[:, None]) / 1.5) ** 2)
    edge = np.repeat(ridge[:, None, :], h, axis=1).astype(np.float32)
    ref = max_reflection(edge, 23).reshape(edge.shape)
    near = (np.abs(x[None, :] - pos[:, None]) <= 11) & (2 * pos[:, None] - x[None, :] >= 0)
    checked = np.broadcast_to(near[:, None, :], edge.shape)
    assert checked.sum() > 10_000
    np.testing.assert_array_equal(ref[checked], edge[checked])
    # a pixel whose accumulation is monotone in time keeps its value under the median
    ramp = np.cumsum(np.abs(_sparse_volume((50, 6, 7), 5, 0.9)), axis=0)
    med = temporal_median(ramp, 13).reshape(ramp.shape)
    np.testing.assert_array_equal(med[6:-6], ramp[6:-6])


def test_curved_deforming_blob_is_changed() -> None:
    t, h, w = 50, 40, 40
    yy, xx = np.mgrid[0:h, 0:w]
    vols = []
    for l in range(t):
        r = 8 + 3 * np.sin(l / 3.0)  # breathing circle with a wobbling centre
        cx, cy = 20 + 2 * np.cos(l / 2.0), 20 + 2 * np.sin(l / 5.0)
        ring = np.exp(-0.5 * ((np.hypot(xx - cx, yy - cy) - r) / 1.2) ** 2)
        vols.append(ring * np.sign(np.sin(l / 2.5 + xx / 7.0)))
    v = np.stack(vols).astype(np.float32)
    out = sensor_filter(v)
    u = blend_mask(v)
    change = np.abs(out - v)[:, u].mean() / np.abs(v[:, u]).mean()
    edge = _edge_volume(t, h, w, 0.1)
    ue = blend_mask(edge)
    edge_change = np.abs(sensor_filter(edge) - edge)[:, ue].mean() / np.abs(edge[:, ue]).mean()
    assert change > 0.3
    assert change > 3 * edge_change


def test_cli_filter(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from runtime.io import write_events
    from tests.conftest import random_recording
    from toolkit.cli import app

    rec = random_recording(n=20_000, width=32, height=24)
    p = write_events(tmp_path / "e.npz", rec)
    out = tmp_path / "f.npz"
    r = CliRunner().invoke(app, ["filter", str(p), "--out", str(out), "--window-events", "1000",
                                 "--unroll", "4", "--median", "5", "--reflect", "7",
                                 "--variant", "paper"])
    assert r.exit_code == 0, r.output
    with np.load(out) as z:
        voxels, raw = z["voxels"], z["raw"]
    assert voxels.shape == raw.shape == (5, 20, 24, 32)  # 20 windows -> 5 blocks of 4 x 5 bins
    assert voxels.dtype == np.float32
    np.testing.assert_allclose(voxels[2], sensor_filter(raw[2], FilterConfig(median=5, reflect=7)))
    assert not np.array_equal(voxels, raw)
    # without --variant: the default filter (the published one on the people mask); the
    # existing output is replaced only when asked
    r = CliRunner().invoke(app, ["filter", str(p), "--out", str(out), "--window-events", "1000",
                                 "--unroll", "4", "--reflect", "7", "--overwrite"])
    assert r.exit_code == 0, r.output
    with np.load(out) as z:
        voxels, raw = z["voxels"], z["raw"]
        recorded = (str(z["variant"]), str(z["mask"]), int(z["prefilter"]), json.loads(str(z["config"])))
    want = dataclasses.replace(default_filter(), reflect=7)
    np.testing.assert_array_equal(voxels[2], sensor_filter(raw[2], want))
    # the .npz says which filter ran: the mask and pre-filter too, and the whole config
    assert recorded[:3] == ("reference-code", "people", 9) and str(np.load(out)["fill"]) == "mean"
    assert FilterConfig(**recorded[3]) == want
    helped = CliRunner().invoke(app, ["filter", "--help"], terminal_width=200).output
    assert "people" in helped and "default 9" in helped
    r = CliRunner().invoke(app, ["filter", str(p), "--out", str(out), "--window-events", "1000",
                                 "--unroll", "4", "--fill", "drop", "--overwrite"])
    assert r.exit_code == 0, r.output
    with np.load(out) as z:
        assert json.loads(str(z["config"]))["fill"] == "drop"
        mask = filter_block(z["raw"][2], dataclasses.replace(default_filter(), fill="drop")).mask
        assert (z["voxels"][2][:, mask] == 0).all()
        np.testing.assert_array_equal(z["voxels"][2][:, ~mask], z["raw"][2][:, ~mask])
    # the detector's memory travels in the recorded config (its effect: test_face_detect.py)
    r = CliRunner().invoke(app, ["filter", str(p), "--out", str(out), "--window-events", "1000",
                                 "--unroll", "4", "--detect-memory", "2", "--detect-mirror", "0",
                                 "--overwrite"])
    assert r.exit_code == 0, r.output
    with np.load(out) as z:
        assert FilterConfig(**json.loads(str(z["config"]))) == dataclasses.replace(
            default_filter(), detect_memory=2, detect_mirror=0)


def test_reference_code_variant_follows_the_published_algorithm() -> None:
    """Default sizes (median 5, patches 23, mean 5, MAD mask dilated 3) on a block big enough
    for whole 23x23 patches, against the step-by-step loop oracle of DESIGN §3."""
    rng = np.random.default_rng(11)
    v = _sparse_volume((10, 40, 52), 12)
    v[:, 10:30, 12:40] += rng.normal(0, 1.5, (10, 20, 28)).astype(np.float32)  # a busy region
    cfg = FilterConfig.for_variant("reference-code")
    assert (cfg.median, cfg.reflect, cfg.prefilter, cfg.mad_k, cfg.dilate) == (5, 23, 5, 1.0, 3)
    ours = sensor_filter(v, cfg)
    ref = sensor_filter_loops(v, "reference-code")
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    changed = np.abs(ours - v).sum(0) > 1e-6
    assert changed.any() and not changed.all()  # it filters the mask, keeps the rest


@pytest.mark.parametrize("where", ["centre", "corner"])
def test_reference_code_on_a_small_mask_computes_only_around_it(where: str) -> None:
    """The cropped computation (the mask's box grown by the patches' and pre-filter's reach)
    equals the whole-frame one, also where the box meets the sensor's edge."""
    from runtime.device.filter import reference_code_filter

    rng = np.random.default_rng(3)
    v = rng.normal(0, 1, (10, 90, 120)).astype(np.float32)
    mask = np.zeros((90, 120), bool)
    if where == "centre":
        mask[40:52, 50:66] = True
    else:
        mask[2:14, 100:118] = True
    cfg = FilterConfig.for_variant("reference-code")
    whole = reference_code_filter(v, cfg, mask, v.copy(), crop=False)
    cropped = reference_code_filter(v, cfg, mask, v.copy())
    np.testing.assert_array_equal(cropped, whole)
    assert not np.array_equal(whole, v)


@pytest.mark.parametrize("fill", ["mean", "drop"])
def test_a_fill_replaces_each_region_by_what_holds_no_face(fill: str) -> None:
    """fill mean: every pixel of a connected region gets the region's own mean per bin
    (two regions, two means; a brute-force loop as the reference); drop: zero; the room
    outside the mask is untouched either way."""
    rng = np.random.default_rng(3)
    v = rng.normal(0, 1, (6, 20, 30)).astype(np.float32)
    mask = np.zeros((20, 30), bool)
    mask[2:6, 3:9] = True
    mask[12:18, 20:27] = True
    cfg = FilterConfig.for_variant("reference-code", fill=fill)
    out = filter_block(v, cfg, mask=mask).voxels
    np.testing.assert_array_equal(out[:, ~mask], v[:, ~mask])
    for ys, xs in ((slice(2, 6), slice(3, 9)), (slice(12, 18), slice(20, 27))):
        region = out[:, ys, xs]
        want = np.zeros(6) if fill == "drop" else [float(v[b, ys, xs].mean()) for b in range(6)]
        for b in range(6):
            np.testing.assert_allclose(region[b], want[b], atol=1e-5)
    assert not np.shares_memory(out, v)


def test_a_fill_is_refused_where_it_would_erase_the_room() -> None:
    with pytest.raises(EvtoolError, match="erase the room"):
        FilterConfig.for_variant("no-blend", fill="mean")
    with pytest.raises(EvtoolError, match="unknown filter fill"):
        FilterConfig.for_variant("reference-code", fill="blur")
