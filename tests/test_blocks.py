"""The one block step: every consumer sees the same voxels; its settings travel in manifests."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export.bundle import ExportSettings, export_bundles  # noqa: E402
from runtime.bundle import load_bundle  # noqa: E402
from runtime.device.blocks import BlockSpec, BlockStep  # noqa: E402
from runtime.device.filter import FilterConfig, default_filter, sensor_filter  # noqa: E402
from runtime.device.reconstructor import Reconstructor  # noqa: E402
from runtime.device.voxel import events_to_voxel  # noqa: E402
from runtime.device.watermark import apply_watermark, make_test_watermark  # noqa: E402
from runtime.device.windows import WindowSpec, iter_blocks, iter_windows  # noqa: E402
from runtime.errors import EvtoolError  # noqa: E402
from runtime.io import read_events  # noqa: E402
from runtime.outputs import write_private  # noqa: E402
from runtime.split_runtime import LocalMiddle  # noqa: E402
from toolkit.eval.reference_map import EventImages  # noqa: E402
from toolkit.models.e2vid import PRESETS, E2VIDRecurrent  # noqa: E402
from toolkit.train.retrain import reference_voxels  # noqa: E402

W, H = 64, 48


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from toolkit.simulator import preset_config, simulate_scene

    return simulate_scene(tmp_path_factory.mktemp("blocks") / "s",
                          preset_config("people", duration_s=0.6, width=W, height=H, seed=3), txt=False)


def _bundle(tmp: Path, spec: BlockSpec) -> tuple[E2VIDRecurrent, Path, Path, np.ndarray]:
    torch.manual_seed(0)
    model = E2VIDRecurrent(PRESETS["tiny"]).eval()
    wm = make_test_watermark(5, H, W, seed=1)
    dev, srv = export_bundles(model, tmp / "dev", tmp / "srv",
                              ExportSettings(width=W, height=H, codec="fp32", blocks=spec), watermark=wm)
    return model, dev, srv, wm


def test_block_step_is_the_composition_of_its_parts(scene: Path) -> None:
    ev = read_events(scene).events
    cfg = FilterConfig(median=5, reflect=7)
    wm = make_test_watermark(5, H, W, seed=2)
    step = BlockStep(BlockSpec(unroll=4, sensor_filter=cfg), W, H, wm)
    wins = list(iter_windows([ev], WindowSpec().resolved(W, H)))[:4]
    vol = np.concatenate([events_to_voxel(x, 5, W, H) for x in wins])
    expect = sensor_filter(vol, cfg).reshape(4, 5, H, W) + wm
    np.testing.assert_array_equal(step(wins), expect)
    blocks = list(step.blocks([ev]))
    assert len(blocks) == len(list(iter_blocks(iter_windows([ev], step.window), 4)))
    np.testing.assert_array_equal(blocks[0].voxels, expect)
    assert blocks[0].t_start_us == int(wins[0]["t"][0]) and blocks[0].t_end_us == int(wins[-1]["t"][-1])


def test_manifest_round_trip() -> None:
    for spec in (BlockSpec(), BlockSpec(window=WindowSpec(num_events=900), num_bins=3, unroll=4,
                                        sensor_filter=FilterConfig.for_variant("reference-code")),
                 BlockSpec(window=WindowSpec(duration_us=25_000))):
        assert BlockSpec.from_manifest(spec.to_manifest()) == spec
    on = BlockSpec.from_manifest(BlockSpec().to_manifest(), sensor_filter_on=True)
    assert on.sensor_filter == default_filter()
    off = BlockSpec.from_manifest(BlockSpec(sensor_filter=FilterConfig()).to_manifest(), False)
    assert off.sensor_filter is None


@pytest.mark.parametrize(("filtered", "denoise_us"), [(False, None), (True, None), (False, 3000)])
def test_device_map_eval_and_retrain_see_identical_voxels(scene: Path, tmp_path: Path,
                                                         filtered: bool, denoise_us: int | None) -> None:
    """For one bundle the device, the map / localization evaluation and the retrain data go
    through the same block step: bit-identical voxels (with the background-activity filter
    too, which the bundle's manifest carries to the device)."""
    spec = BlockSpec(unroll=4, sensor_filter=FilterConfig(median=5, reflect=7) if filtered else None,
                     denoise_us=denoise_us)
    model, dev, srv, wm = _bundle(tmp_path, spec)
    bundle = load_bundle(dev)
    device = Reconstructor(bundle, LocalMiddle(load_bundle(srv))).step
    saved = BlockSpec.from_manifest(bundle.manifest)
    assert saved == spec.resolved(W, H)
    mode = "joint" if filtered else "network"
    ref_step, query_step = EventImages(model, mode, bundle.watermark(), saved).steps(W, H)
    ev = read_events(scene).events
    device_blocks = [b.voxels for b in device.blocks([ev])]
    wins = list(query_step.windows([ev]))
    eval_blocks = [query_step(wins[i:i + 4]) for i in range(0, len(wins) - 3, 4)]
    assert len(device_blocks) == len(eval_blocks) >= 2
    for a, b in zip(device_blocks, eval_blocks, strict=True):
        np.testing.assert_array_equal(a, b)
    if denoise_us is not None:  # the filter ran: other windows than the raw stream's
        raw = list(BlockStep(saved.with_denoise(None), W, H, wm).windows([ev]))
        assert len(raw) > len(wins)
    if not filtered:  # the retrain data: unfiltered voxels, the watermark added per crop
        seqs, _ = reference_voxels(scene, saved, 1.0)
        for a, b in zip(device_blocks, seqs, strict=False):
            np.testing.assert_array_equal(a, apply_watermark(b, wm))
        np.testing.assert_array_equal(ref_step(wins[:4]), eval_blocks[0])  # map = queries
    else:  # the map is built from unfiltered reference blocks (the paper's protocol)
        unfiltered = BlockStep(saved.with_filter(None), W, H, wm)
        np.testing.assert_array_equal(ref_step(wins[:4]), unfiltered(wins[:4]))


def test_private_files_are_0600_from_creation(tmp_path: Path) -> None:
    old = os.umask(0)
    try:
        p = write_private(tmp_path / "secret.bin", b"abc")
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600 and p.read_bytes() == b"abc"
    p.chmod(0o644)
    write_private(p, b"new")  # rewriting narrows it again
    assert stat.S_IMODE(p.stat().st_mode) == 0o600 and p.read_bytes() == b"new"


def test_choices_match_the_tables_they_name() -> None:
    from runtime.choices import FilterFill, FilterMask, FilterVariant, ProtectionMode
    from runtime.device.filter import FILLS, MASK_MAKERS, MASKS, VARIANTS
    from toolkit.choices import ModelPreset, RetrainPreset, SimPreset
    from toolkit.eval.reference_map import MODES
    from toolkit.models.e2vid import PRESETS as MODELS
    from toolkit.simulator import PRESETS as SIMS
    from toolkit.train.config import RETRAIN_PRESETS
    from toolkit.train.pretrain import PRETRAIN_PRESETS

    assert tuple(v.value for v in FilterVariant) == VARIANTS
    assert tuple(m.value for m in FilterMask) == MASKS and set(MASK_MAKERS) == set(FilterMask)
    assert tuple(f.value for f in FilterFill) == FILLS
    assert tuple(m.value for m in ProtectionMode) == MODES
    assert {p.value for p in SimPreset} == set(SIMS)
    assert {p.value for p in ModelPreset} == set(MODELS) == set(PRETRAIN_PRESETS)
    assert {p.value for p in RetrainPreset} == set(RETRAIN_PRESETS)


def test_images_of_a_failed_run_never_replace_the_old_ones(tmp_path: Path) -> None:
    from runtime.device.reconstructor import BlockImage, write_images

    def blocks(fail_at: int | None) -> Iterator[BlockImage]:
        for i in range(4):
            if i == fail_at:
                raise EvtoolError("server gone")
            yield BlockImage(index=i, t_start_us=i * 50_000, t_end_us=(i + 1) * 50_000,
                             image=np.full((6, 8), i / 4, np.float32))

    out = tmp_path / "images-out"
    assert write_images(blocks(None), out) == 4
    before = sorted((p.relative_to(out), p.read_bytes()) for p in out.rglob("*") if p.is_file())
    with pytest.raises(EvtoolError, match="server gone"):
        write_images(blocks(2), out)
    after = sorted((p.relative_to(out), p.read_bytes()) for p in out.rglob("*") if p.is_file())
    assert after == before  # untouched, not a mix
    assert sorted(p.name for p in tmp_path.iterdir()) == ["images-out"]  # no temporary left
    with pytest.raises(EvtoolError):  # a first run that fails leaves nothing either
        write_images(blocks(0), tmp_path / "fresh")
    assert not (tmp_path / "fresh").exists()
    (tmp_path / "theirs").mkdir()
    (tmp_path / "theirs" / "keep.txt").write_text("x")
    with pytest.raises(EvtoolError, match="not an evtool"):
        write_images(blocks(None), tmp_path / "theirs")


def test_a_filtered_query_filters_the_whole_block_and_reconstructs_its_last_windows(
        scene: Path, tmp_path: Path) -> None:
    """network_windows: the sensor filter sees the block's 4 windows, the network only the last
    2 of them (torch on the same voxels is the reference); a block of those 2 windows alone is
    filtered differently; more network windows than the block has is refused."""
    spec = BlockSpec(unroll=4, sensor_filter=FilterConfig(median=5, reflect=7))
    model, dev, srv, _ = _bundle(tmp_path, spec)
    bundle, middle = load_bundle(dev), LocalMiddle(load_bundle(srv))
    rec = Reconstructor(bundle, middle, network_windows=2)
    ev = read_events(scene).events
    blk = next(rec.step.blocks([ev]))
    img = rec.image_of(blk).image
    with torch.no_grad():
        ref = model.reconstruct_block(torch.from_numpy(np.ascontiguousarray(blk.voxels[-2:]))).numpy()
    np.testing.assert_allclose(img, ref, atol=1e-4)
    alone = Reconstructor(bundle, middle, unroll=2)
    wins = list(alone.step.windows([ev]))[2:4]  # the same two windows, filtered on their own
    assert not np.allclose(alone.image_of(alone.block_of(0, wins)).image, img, atol=1e-3)
    assert Reconstructor(bundle, middle, network_windows=4).network_windows is None  # the whole block
    with pytest.raises(EvtoolError, match="must be 1..4"):
        Reconstructor(bundle, middle, network_windows=5)
