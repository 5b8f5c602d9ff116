"""The sensor filter's learned face mask: the shipped model against the simulator's true face
masks, torch against onnxruntime, the filter acting only inside the mask, and the device
bundle that carries it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export.bundle import ExportSettings, export_bundles  # noqa: E402
from runtime.bundle import load_bundle  # noqa: E402
from runtime.device.blocks import BlockSpec, BlockStep  # noqa: E402
from runtime.device.face_mask import DEFAULT_MODEL, FACE_MASK_FILE, FaceMasker, mask_features  # noqa: E402
from runtime.device.filter import FilterConfig, filter_block  # noqa: E402
from runtime.device.reconstructor import Reconstructor  # noqa: E402
from runtime.errors import EvtoolError  # noqa: E402
from runtime.io import read_events  # noqa: E402
from runtime.split_runtime import LocalMiddle  # noqa: E402
from toolkit.models.e2vid import PRESETS, E2VIDRecurrent  # noqa: E402
from toolkit.train.face_mask import FaceMaskNet, export_face_mask, mask_scores, scene_samples  # noqa: E402


@pytest.fixture(scope="module")
def people(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from toolkit.simulator import preset_config, simulate_scene

    return simulate_scene(tmp_path_factory.mktemp("facemask") / "people",
                          preset_config("people", duration_s=1.2, seed=9401), txt=False)


def test_shipped_mask_finds_the_faces_and_little_else(people: Path) -> None:
    """Held-out seed, 240x180: most face pixels inside the mask, little of the room (measured:
    0.94 of the faces and 1.3% of the room on an 8 s scene; an event-density mask that covers
    0.63 of the faces covers 0.38 of the room)."""
    x, y = scene_samples(people)
    masker = FaceMasker(DEFAULT_MODEL)
    logits = np.stack([masker.sess.run(None, {masker.input: f[None]})[0][0, 0] for f in x])
    s = mask_scores(logits, y)
    assert y.mean() > 0.02  # the scene has faces
    assert s["face_cover"] > 0.7 and s["bg_cover"] < 0.05, s


def test_features_and_masker_checks(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    v = rng.normal(size=(50, 12, 16)).astype(np.float32)
    f = mask_features(v, 5)
    assert f.shape == (4, 12, 16) and f.dtype == np.float32
    per_window = np.abs(v.reshape(10, 5, 12, 16)).sum(1)
    np.testing.assert_allclose(f[0], per_window.mean(0), rtol=1e-5)
    with pytest.raises(EvtoolError, match="whole number"):
        mask_features(v[:48], 5)
    with pytest.raises(EvtoolError, match="not found"):
        FaceMasker(tmp_path / "missing.onnx")
    with pytest.raises(EvtoolError, match="threshold"):
        FaceMasker(DEFAULT_MODEL, threshold=1.5)
    with pytest.raises(EvtoolError, match="unknown filter mask"):
        FilterConfig(mask="everywhere")
    with pytest.raises(EvtoolError, match="no-blend"):
        FilterConfig(variant="no-blend", mask="faces")


def test_exported_mask_matches_torch(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = FaceMaskNet().eval()
    path = export_face_mask(net, tmp_path / "m.onnx")
    x = np.random.default_rng(1).normal(size=(1, 4, 45, 61)).astype(np.float32)  # odd sizes
    with torch.no_grad():
        want = net(torch.from_numpy(x)).numpy()
    masker = FaceMasker(path)
    got = masker.sess.run(None, {masker.input: x})[0]
    assert got.shape == (1, 1, 45, 61)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_filter_acts_only_where_told(people: Path) -> None:
    """An explicit mask (the audit's true-mask bound) replaces the configured one; a block's face
    mask is the union of the masks inside it."""
    from runtime.io.scene import load_scene

    sc = load_scene(people)
    t0, t1 = int(sc.mask_times_us[2]), int(sc.mask_times_us[6])
    during = sc.mask_during(t0, t1)
    assert (during >= sc.mask_at(t0)).all() and (during >= sc.mask_at(t1)).all()
    vol = np.random.default_rng(4).normal(0, 1, (50, 180, 240)).astype(np.float32)
    res = filter_block(vol, FilterConfig(variant="reference-code", mask="faces"), mask=during)
    np.testing.assert_array_equal(res.mask, during)
    changed = np.any(res.voxels != vol, axis=0)
    assert changed[during].mean() > 0.9 and not changed[~during].any()
    with pytest.raises(EvtoolError, match="shape"):
        filter_block(vol, FilterConfig(), mask=during[:10])


def test_filter_acts_only_inside_the_face_mask(people: Path) -> None:
    ev = read_events(people).events
    step = BlockStep(BlockSpec(), 240, 180)
    vol = step.volume(list(step.windows([ev]))[:10])
    for variant in ("reference-code", "paper"):
        res = filter_block(vol, FilterConfig(variant=variant, mask="faces"))
        want = FaceMasker(DEFAULT_MODEL)(vol, 5)
        np.testing.assert_array_equal(res.mask, want)
        assert 0 < res.mask.mean() < 0.3
        changed = np.any(res.voxels != vol, axis=0)
        assert changed.any() and not changed[~res.mask].any()


def test_device_bundle_carries_the_face_mask(people: Path, tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = E2VIDRecurrent(PRESETS["tiny"]).eval()
    spec = BlockSpec(unroll=4, sensor_filter=FilterConfig(variant="reference-code", mask="faces"))
    dev, srv = export_bundles(model, tmp_path / "dev", tmp_path / "srv",
                              ExportSettings(width=240, height=180, codec="fp32", blocks=spec),
                              source="/home/someone/private/run")
    assert (dev / FACE_MASK_FILE).read_bytes() == DEFAULT_MODEL.read_bytes()
    manifest = load_bundle(dev).manifest
    assert manifest["sensor_filter"]["mask_model"] == FACE_MASK_FILE
    assert FACE_MASK_FILE in manifest["files"]
    server_text = "".join(p.read_text(errors="ignore") for p in srv.rglob("*") if p.is_file()
                          and p.suffix in (".json", ".yaml", ".pbtxt", ".txt"))
    assert "/home/" not in server_text and str(DEFAULT_MODEL.parent) not in server_text
    bundle = load_bundle(dev)
    rec = Reconstructor(bundle, LocalMiddle(load_bundle(srv)))
    assert rec.step.spec.sensor_filter is not None
    assert rec.step.spec.sensor_filter.mask_model == str(dev / FACE_MASK_FILE)
    ev = read_events(people).events
    ours = BlockStep(spec.resolved(240, 180), 240, 180)  # the shipped model by its own path
    a = [b.voxels for b in rec.step.blocks([ev])][:2]
    b = [blk.voxels for blk in ours.blocks([ev])][:2]
    assert len(a) == 2
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_device_bundle_carries_the_face_detector(people: Path, tmp_path: Path) -> None:
    """The detector mask's three graphs travel in the device bundle, by a relative folder,
    and the device then filters exactly as the shipped graphs do."""
    from runtime.device.face_detect import DEFAULT_DIR, DETECTOR_DIR, NETS

    torch.manual_seed(0)
    model = E2VIDRecurrent(PRESETS["tiny"]).eval()
    spec = BlockSpec(unroll=4, sensor_filter=FilterConfig(variant="reference-code", mask="detector"))
    dev, srv = export_bundles(model, tmp_path / "dev", tmp_path / "srv",
                              ExportSettings(width=240, height=180, codec="fp32", blocks=spec),
                              source="/home/someone/private/run")
    manifest = load_bundle(dev).manifest
    assert manifest["sensor_filter"]["detect_model"] == DETECTOR_DIR
    for n in NETS:
        assert (dev / DETECTOR_DIR / f"{n}.onnx").read_bytes() == (DEFAULT_DIR / f"{n}.onnx").read_bytes()
        assert f"{DETECTOR_DIR}/{n}.onnx" in manifest["files"]
        assert not list(srv.rglob(f"{n}.onnx"))  # the server gets none of it
    rec = Reconstructor(load_bundle(dev), LocalMiddle(load_bundle(srv)))
    assert rec.step.spec.sensor_filter is not None
    assert rec.step.spec.sensor_filter.detect_model == str(dev / DETECTOR_DIR)
    ev = read_events(people).events
    ours = BlockStep(spec.resolved(240, 180), 240, 180)
    a = [b.voxels for b in rec.step.blocks([ev])][:2]
    b = [blk.voxels for blk in ours.blocks([ev])][:2]
    assert len(a) == 2
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    (dev / DETECTOR_DIR / "rnet.onnx").unlink()
    with pytest.raises(EvtoolError):
        load_bundle(dev)
