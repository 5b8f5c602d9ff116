from __future__ import annotations

import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from export.bundle import ExportSettings, export_bundles, weights_of  # noqa: E402
from runtime.bundle import check_pair, load_bundle  # noqa: E402
from runtime.device.watermark import apply_watermark  # noqa: E402
from runtime.errors import EvtoolError  # noqa: E402
from runtime.split_runtime import DeviceRuntime, LocalMiddle  # noqa: E402
from toolkit.models.e2vid import E2VIDConfig, E2VIDRecurrent  # noqa: E402

W, H = 61, 45  # odd sizes: exercises E2VID's centred padding (to 64 x 48)


def _model(cfg: E2VIDConfig | None = None, seed: int = 0) -> E2VIDRecurrent:
    torch.manual_seed(seed)
    m = E2VIDRecurrent(cfg or E2VIDConfig(base_num_channels=8)).eval()
    with torch.no_grad():  # livelier weights than the default init, so errors show
        for p in m.parameters():
            p.mul_(1.5)
    return m


def _voxels(n: int = 6, seed: int = 1, w: int = W, h: int = H) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = rng.normal(0, 1, (n, 5, h, w)).astype(np.float32)
    v[rng.random(v.shape) > 0.2] = 0
    return v


def _export(tmp: Path, model: E2VIDRecurrent, split: tuple[int, int] = (2, 2),
            codec: str = "fp32", watermark: np.ndarray | None = None) -> tuple[Path, Path]:
    return export_bundles(model, tmp / "device", tmp / "server",
                          ExportSettings(width=W, height=H, split=split, codec=codec),
                          watermark=watermark)


def _onnx_image(dev: Path, srv: Path, vox: np.ndarray) -> np.ndarray:
    d, s = load_bundle(dev, kind="device"), load_bundle(srv, kind="server")
    check_pair(d, s)
    # the device's block step adds the bundle's watermark (if any) before the front
    return DeviceRuntime(d).reconstruct_block(apply_watermark(vox, d.watermark()), LocalMiddle(s))


@pytest.mark.parametrize("split", [(2, 2), (0, 0), (1, 1), (3, 2), (4, 3), (0, 1)])
def test_onnx_split_equals_torch_fp32(tmp_path: Path, split: tuple[int, int]) -> None:
    m = _model()
    vox = _voxels()
    ref = m.reconstruct_block(torch.from_numpy(vox)).numpy()
    img = _onnx_image(*_export(tmp_path, m, split), vox)
    assert img.shape == (H, W)
    np.testing.assert_allclose(img, ref, atol=1e-4)


def test_convgru_bn_transposed_model_exports(tmp_path: Path) -> None:
    m = _model(E2VIDConfig(base_num_channels=8, recurrent_block_type="convgru", norm="BN",
                           use_upsample_conv=False))
    vox = _voxels()
    ref = m.reconstruct_block(torch.from_numpy(vox)).numpy()
    np.testing.assert_allclose(_onnx_image(*_export(tmp_path, m), vox), ref, atol=1e-4)


@pytest.mark.parametrize("split", [(2, 2), (1, 1)])  # at 1,1 the wire is also the head's skip
@pytest.mark.parametrize(("codec", "max_err", "mean_err"), [("fp16", 5e-3, 5e-4), ("int8", 0.08, 0.01)])
def test_codecs_within_tolerance(tmp_path: Path, codec: str, max_err: float, mean_err: float,
                                 split: tuple[int, int]) -> None:
    m = _model()
    vox = _voxels()
    ref = m.reconstruct_block(torch.from_numpy(vox)).numpy()
    dev, srv = _export(tmp_path, m, split, codec=codec)
    man = load_bundle(dev).manifest
    up = man["wire"]["up"]
    assert up["dtype"] == {"fp16": "float16", "int8": "uint8"}[codec]
    err = np.abs(_onnx_image(dev, srv, vox) - ref)
    assert err.max() < max_err and err.mean() < mean_err, (err.max(), err.mean())


def test_watermark_is_added_on_the_device(tmp_path: Path) -> None:
    m = _model()
    vox = _voxels()
    wm = np.random.default_rng(5).normal(0, 1, (5, H, W)).astype(np.float32)
    dev, srv = _export(tmp_path, m, watermark=wm)
    ref = m.reconstruct_block(torch.from_numpy(vox + wm)).numpy()
    np.testing.assert_allclose(_onnx_image(dev, srv, vox), ref, atol=1e-4)


def test_privacy_invariant_server_bundle_holds_no_device_secrets(tmp_path: Path) -> None:
    m = _model()
    wm = np.random.default_rng(7).normal(0, 1, (5, H, W)).astype(np.float32)
    dev, srv = _export(tmp_path, m, watermark=wm, codec="int8")
    secrets = weights_of(dev / "front.onnx") + weights_of(dev / "rear.onnx")
    assert len(secrets) >= 4
    wm_bytes = wm.tobytes()
    pieces = [wm_bytes[i:i + 256] for i in range(0, len(wm_bytes), 4096)]  # any fragment
    server_files = [p for p in srv.rglob("*") if p.is_file()]
    assert {p.name for p in server_files} == {"manifest.yaml", "middle.onnx", "config.pbtxt", "model.onnx",
                                              "model.py", "kserve-inferenceservice.yaml",
                                              ".evtool-output.yaml"}
    marker = yaml.safe_load((srv / ".evtool-output.yaml").read_text())
    assert set(marker) == {"kind", "written_by", "evtool_version"}  # no path, nothing of the device
    for p in server_files:
        blob = p.read_bytes()
        for s in secrets:
            assert s not in blob, f"{p} holds a front/rear weight"
        for piece in pieces:
            assert piece not in blob, f"{p} holds part of the watermark"
        assert b"watermark" not in blob
    # the check can fail: the device bundle does hold them
    assert secrets[0] in (dev / "front.onnx").read_bytes()
    # device files are private
    for f in ("front.onnx", "rear.onnx", "watermark.npy", "manifest.yaml"):
        assert stat.S_IMODE((dev / f).stat().st_mode) == 0o600


def test_manifest_verification(tmp_path: Path) -> None:
    m = _model()
    dev, srv = _export(tmp_path, m)
    man = load_bundle(dev).manifest
    assert man["split"]["front"] == ["head", "enc0.conv"] and man["split"]["rear"] == ["dec2", "pred"]
    assert man["padding"]["padded_width"] == 64 and man["padding"]["padded_height"] == 48
    names = [t["name"] for t in man["tensors"]["front"]["inputs"]]
    assert names[0] == "voxel"
    with pytest.raises(EvtoolError, match="expected 'server'"):
        load_bundle(dev, kind="server")
    blob = bytearray((dev / "rear.onnx").read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    (dev / "rear.onnx").write_bytes(bytes(blob))
    with pytest.raises(EvtoolError, match="sha256"):
        load_bundle(dev)
    other_dev, other_srv = export_bundles(m, tmp_path / "d2", tmp_path / "s2",
                                          ExportSettings(width=W, height=H))
    with pytest.raises(EvtoolError, match="not exported together"):
        check_pair(load_bundle(other_dev), load_bundle(srv))
    (other_dev / "front.onnx").unlink()
    with pytest.raises(EvtoolError, match="missing"):
        load_bundle(other_dev)


def test_onnx_checker_and_triton_config(tmp_path: Path) -> None:
    m = _model()
    dev, srv = _export(tmp_path, m, codec="fp16")
    for p in (dev / "front.onnx", dev / "rear.onnx", srv / "middle.onnx"):
        onnx.checker.check_model(onnx.load(str(p)), full_check=True)
    mc = pytest.importorskip("tritonclient.grpc.model_config_pb2")
    from google.protobuf import text_format

    cfg = text_format.Parse((srv / "triton/middle/config.pbtxt").read_text(), mc.ModelConfig())
    assert cfg.name == "middle" and cfg.backend == "onnxruntime"
    assert [i.name for i in cfg.input] == ["front_out"] and [o.name for o in cfg.output] == ["middle_out"]
    assert cfg.input[0].data_type == mc.TYPE_FP16
    states = {s.input_name for s in cfg.sequence_batching.state}
    assert states == {f"state_in.enc{i}.lstm.{x}" for i in range(3) for x in "hc"}
    assert all(s.initial_state[0].zero_data for s in cfg.sequence_batching.state)
    assert (srv / "triton/middle/1/model.onnx").read_bytes() == (srv / "middle.onnx").read_bytes()
    py = text_format.Parse((srv / "triton-python/middle/config.pbtxt").read_text(), mc.ModelConfig())
    assert py.backend == "python" and py.max_batch_size == 1
    shape = load_bundle(srv).tensors("middle")["inputs"][0]["shape"]
    assert list(py.input[0].dims) == shape[1:]  # [1, ...] on the wire: the batch of one
    assert [c.name for c in py.sequence_batching.control_input] == ["START", "END", "CORRID"]
    assert py.sequence_batching.oldest.max_candidate_sequences == 64
    assert (srv / "triton-python/middle/1/middle.onnx").read_bytes() == (srv / "middle.onnx").read_bytes()


def test_full_e2vid_size_at_240x180(tmp_path: Path) -> None:
    """One export of the E2VID (lightweight) size at the DAVIS240C resolution."""
    m = _model(E2VIDConfig(base_num_channels=32), seed=3)
    vox = _voxels(n=2, w=240, h=180)
    ref = m.reconstruct_block(torch.from_numpy(vox)).numpy()
    dev, srv = export_bundles(m, tmp_path / "device", tmp_path / "server",
                              ExportSettings(width=240, height=180, codec="fp32"))
    img = DeviceRuntime(load_bundle(dev)).reconstruct_block(list(vox), LocalMiddle(load_bundle(srv)))
    assert img.shape == (180, 240)
    np.testing.assert_allclose(img, ref, atol=1e-4)


def _rewrite_manifest(root: Path, edit: Callable[[dict[str, Any]], None]) -> None:
    """Edit a manifest as an attacker or a careless hand would (the digest left as it was)."""
    path = root / "manifest.yaml"
    man = yaml.safe_load(path.read_text())
    edit(man)
    path.write_text(yaml.safe_dump(man, sort_keys=False))


@pytest.mark.parametrize("tamper", ["extra file", "tensor shape", "unroll", "watermark line",
                                    "watermark flag", "unlisted watermark"])
def test_a_bundle_is_used_only_as_exported(tmp_path: Path, tamper: str) -> None:
    wm = np.random.default_rng(7).normal(0, 1, (5, H, W)).astype(np.float32)
    dev, srv = _export(tmp_path, _model(), watermark=wm)
    load_bundle(dev), load_bundle(srv)  # as exported: fine
    target = srv if tamper in ("extra file", "tensor shape") else dev
    if tamper == "extra file":
        (srv / "notes.txt").write_text("hello")
        want = "not listed"
    elif tamper == "tensor shape":
        def grow(m: dict[str, Any]) -> None:
            m["tensors"]["middle"]["inputs"][0]["shape"][1] += 1

        _rewrite_manifest(srv, grow)
        want = "modified"
    elif tamper == "unroll":
        _rewrite_manifest(dev, lambda m: m.__setitem__("unroll", 3))
        want = "modified"
    elif tamper == "watermark line":  # the device would silently run without its watermark
        _rewrite_manifest(dev, lambda m: m["files"].pop("watermark.npy"))
        want = "modified"
    elif tamper == "watermark flag":
        _rewrite_manifest(dev, lambda m: m.__setitem__("watermark", False))
        want = "modified"
    else:  # a manifest without its watermark line, re-digested: the file itself is then extra
        from runtime.bundle import DIGEST, manifest_digest

        def drop(m: dict[str, Any]) -> None:
            m["files"].pop("watermark.npy")
            m["watermark"] = False
            m[DIGEST] = manifest_digest(m)

        _rewrite_manifest(dev, drop)
        want = "not listed"
    with pytest.raises(EvtoolError, match=want):
        load_bundle(target)


@pytest.mark.parametrize("tamper", ["path outside", "absolute path", "symlink out", "stray pycache",
                                    "tensors disagree with the graph"])
def test_a_redigested_manifest_still_cannot_point_outside_or_lie(tmp_path: Path, tamper: str) -> None:
    """Issue 42: the digest is unkeyed, so these manifests are re-digested (as a forger would);
    what they claim is refused all the same."""
    from runtime.bundle import DIGEST, manifest_digest, sha256_file

    _, srv = _export(tmp_path, _model())
    outside = tmp_path / "secret.txt"
    outside.write_text("not the bundle's\n")

    def redigest(edit: Callable[[dict[str, Any]], None]) -> None:
        def both(m: dict[str, Any]) -> None:
            edit(m)
            m[DIGEST] = manifest_digest(m)

        _rewrite_manifest(srv, both)

    if tamper == "path outside":
        redigest(lambda m: m["files"].__setitem__("../secret.txt", sha256_file(outside)))
        want = "inside the bundle"
    elif tamper == "absolute path":
        redigest(lambda m: m["files"].__setitem__(str(outside), sha256_file(outside)))
        want = "inside the bundle"
    elif tamper == "symlink out":
        (srv / "link.txt").symlink_to(outside)
        redigest(lambda m: m["files"].__setitem__("link.txt", sha256_file(outside)))
        want = "inside the bundle"
    elif tamper == "stray pycache":  # only next to a listed model.py (Triton's stub) is one exempt
        (srv / "__pycache__").mkdir()
        (srv / "__pycache__" / "evil.cpython-311.pyc").write_bytes(b"x")
        want = "not listed"
    else:
        def grow(m: dict[str, Any]) -> None:
            m["tensors"]["middle"]["inputs"][0]["shape"][1] += 1

        redigest(grow)
        load_bundle(srv)  # the manifest is self-consistent; the graph is not what it says
        with pytest.raises(EvtoolError, match="in the graph"):
            LocalMiddle(load_bundle(srv))
        return
    with pytest.raises(EvtoolError, match=want):
        load_bundle(srv)


@pytest.mark.parametrize("tamper", ["non-text key", "garbage front", "another graph as pnet",
                                    "unknown filter setting", "detector outside"])
def test_forged_device_bundles_are_one_line_errors(tmp_path: Path, tamper: str) -> None:
    """Issue 57: forged and re-digested device bundles are refused with a line naming the
    problem, never an onnxruntime or TypeError traceback, and never read a file outside."""
    from runtime.bundle import DIGEST, manifest_digest, sha256_file
    from runtime.device.blocks import BlockSpec
    from runtime.device.face_detect import FaceDetector
    from runtime.device.filter import default_filter

    dev, _ = export_bundles(_model(), tmp_path / "device", tmp_path / "server",
                            ExportSettings(width=W, height=H,
                                           blocks=BlockSpec(sensor_filter=default_filter())))

    def redigest(edit: Callable[[dict[str, Any]], None]) -> None:
        def both(m: dict[str, Any]) -> None:
            edit(m)
            m[DIGEST] = manifest_digest(m)

        _rewrite_manifest(dev, both)

    def rehash(name: str) -> None:
        redigest(lambda m: m["files"].__setitem__(name, sha256_file(dev / name)))

    if tamper == "non-text key":
        _rewrite_manifest(dev, lambda m: m["files"].__setitem__(1, "abc"))
        with pytest.raises(EvtoolError, match="key that is not text"):
            load_bundle(dev)
        return
    if tamper == "garbage front":
        (dev / "front.onnx").write_bytes(b"\x08\x07 not a graph")
        rehash("front.onnx")
        with pytest.raises(EvtoolError, match="front.onnx: not a split-network graph"):
            DeviceRuntime(load_bundle(dev))
        return
    if tamper == "another graph as pnet":
        import shutil

        shutil.copyfile(dev / "rear.onnx", dev / "face_detector" / "pnet.onnx")
        rehash("face_detector/pnet.onnx")
        spec = BlockSpec.from_manifest(load_bundle(dev).manifest, root=dev)
        with pytest.raises(EvtoolError, match="pnet.onnx: a face detector graph with inputs image"):
            FaceDetector(spec.sensor_filter.detect_model)  # type: ignore[union-attr]
        return
    if tamper == "unknown filter setting":
        redigest(lambda m: m["sensor_filter"].__setitem__("bogus", 1))
        want = "unknown settings bogus"
    else:
        redigest(lambda m: m["sensor_filter"].__setitem__("detect_model", str(tmp_path / "elsewhere")))
        want = "not inside the bundle"
    with pytest.raises(EvtoolError, match=want):
        BlockSpec.from_manifest(load_bundle(dev).manifest, root=dev)


def test_a_triton_pycache_next_to_model_py_is_allowed(tmp_path: Path) -> None:
    _, srv = _export(tmp_path, _model())
    cache = srv / "triton-python" / "middle" / "1" / "__pycache__"
    cache.mkdir()
    (cache / "model.cpython-311.pyc").write_bytes(b"x")
    assert load_bundle(srv).kind == "server"


def test_re_export_keeps_the_map_and_never_replaces_the_other_kind(tmp_path: Path) -> None:
    _, srv = _export(tmp_path, _model())
    (srv / "map").mkdir()
    (srv / "map" / "localizer.npz").write_bytes(b"the map")
    (srv / "map" / "map.yaml").write_text(f"width: {W}\nheight: {H}\n")
    first = load_bundle(srv).manifest["export_id"]
    _export(tmp_path, _model(seed=1))  # the same room again, a new export
    assert (srv / "map" / "localizer.npz").read_bytes() == b"the map"
    assert load_bundle(srv).manifest["export_id"] != first
    with pytest.raises(EvtoolError, match="holds an evtool server bundle"):  # the device's over it
        export_bundles(_model(), srv, tmp_path / "other-srv", ExportSettings(width=W, height=H))
    assert (srv / "map" / "localizer.npz").is_file() and load_bundle(srv).kind == "server"
    with pytest.raises(EvtoolError, match="map/ is of scene"):  # another room's export
        export_bundles(_model(), tmp_path / "dev3", srv, ExportSettings(width=W, height=H,
                                                                        scene_id="another-room"))
    assert (srv / "map" / "localizer.npz").is_file()
    with pytest.raises(EvtoolError, match=f"map/ was built for {W}x{H} images"):  # another size
        export_bundles(_model(), tmp_path / "dev3", srv, ExportSettings(width=W + 8, height=H))
    assert (srv / "map" / "localizer.npz").is_file() and load_bundle(srv).sensor_size == (W, H)
    export_bundles(_model(), tmp_path / "dev3", srv, ExportSettings(width=W + 8, height=H),
                   overwrite=True)  # the user said so: the map of the old size goes
    assert not (srv / "map").exists() and load_bundle(srv).sensor_size == (W + 8, H)


def test_export_replaces_only_bundles_it_wrote_and_never_its_input(tmp_path: Path) -> None:
    forged = tmp_path / "forged"  # a folder whose manifest just says so is not a bundle of ours
    forged.mkdir()
    (forged / "manifest.yaml").write_text("kind: server\n")
    (forged / "notes.txt").write_text("theirs")
    with pytest.raises(EvtoolError, match="not an evtool server bundle"):
        export_bundles(_model(), tmp_path / "dev", forged, ExportSettings(width=W, height=H))
    assert (forged / "notes.txt").read_text() == "theirs" and not (tmp_path / "dev").exists()
    run = tmp_path / "run"
    run.mkdir()
    (run / "model.safetensors").write_bytes(b"weights")
    for over in (False, True):  # even --overwrite never deletes what the export reads
        with pytest.raises(EvtoolError, match="holds the input"):
            export_bundles(_model(), run, tmp_path / "srv", ExportSettings(width=W, height=H),
                           inputs=[run / "model.safetensors"], overwrite=over)
    assert (run / "model.safetensors").read_bytes() == b"weights"


def test_a_failed_export_leaves_the_old_bundles(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import export.bundle as eb

    dev, srv = _export(tmp_path, _model())
    before = load_bundle(srv).manifest["export_id"], load_bundle(dev).manifest["export_id"]

    def full_disk(*a: object, **k: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(eb, "kserve_inference_service", full_disk)  # late in the server's files
    with pytest.raises(OSError, match="No space"):
        _export(tmp_path, _model(seed=1))
    after = load_bundle(srv).manifest["export_id"], load_bundle(dev).manifest["export_id"]
    assert after == before and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_a_server_bundle_may_gain_a_map(tmp_path: Path) -> None:
    _, srv = _export(tmp_path, _model())
    (srv / "map").mkdir()
    (srv / "map" / "map.yaml").write_text("images: 0\n")
    assert load_bundle(srv).kind == "server"


def test_kserve_manifest_is_an_inference_service(tmp_path: Path) -> None:
    _, srv = _export(tmp_path, _model())
    doc = yaml.safe_load((srv / "kserve-inferenceservice.yaml").read_text())
    assert doc["apiVersion"] == "serving.kserve.io/v1beta1" and doc["kind"] == "InferenceService"
    assert doc["metadata"]["annotations"]["evtool/export-id"] == load_bundle(srv).manifest["export_id"]
    assert "storageUri" in doc["spec"]["predictor"]["triton"]


@pytest.mark.parametrize("kernel", [3, 5])
@pytest.mark.parametrize("size", [(3, 4), (4, 3), (7, 6), (23, 30)])
def test_folded_decoder_equals_upsample_then_conv(kernel: int, size: tuple[int, int]) -> None:
    from toolkit.models.e2vid import UpsampleConvLayer
    from toolkit.models.fold import FoldedUpsampleConvLayer

    torch.manual_seed(kernel)
    layer = UpsampleConvLayer(6, 4, kernel, kernel // 2).eval()
    x = torch.randn(2, 6, *size)
    with torch.no_grad():
        want, got = layer(x), FoldedUpsampleConvLayer(layer)(x)
    assert got.shape == want.shape == (2, 4, 2 * size[0], 2 * size[1])
    # the same function; only the rounding differs (borders included: they are recomputed)
    np.testing.assert_allclose(got.numpy(), want.numpy(), atol=2e-6 * float(want.abs().max()))


def test_folded_rear_has_fewer_macs_and_the_same_image(tmp_path: Path) -> None:
    from export.onnx_export import conv_macs

    m = _model()
    vox = _voxels()
    imgs, macs = {}, {}
    for fold in (False, True):
        dev, srv = export_bundles(m, tmp_path / f"d{fold}", tmp_path / f"s{fold}",
                                  ExportSettings(width=W, height=H, codec="fp32", fold_decoders=fold))
        imgs[fold] = _onnx_image(dev, srv, vox)
        macs[fold] = conv_macs(onnx.load(str(dev / "rear.onnx")))
    np.testing.assert_allclose(imgs[True], imgs[False], atol=1e-5)
    assert macs[True] < 0.9 * macs[False]  # 0.83 here, 0.69 at 240x180: the border strips weigh less


def test_int8_middle_is_quantized_calibrated_and_close_to_fp32(tmp_path: Path) -> None:
    """The int8 middle (export/quantize.py) keeps the graph's interface, runs integer
    convolutions, and gives nearly the fp32 image on voxels it was not calibrated on: much
    closer than a constant image at the fp32 image's mean, the reference any error is judged by."""
    import onnx

    m = _model()
    held_out = _voxels(seed=1)
    calib = [_voxels(seed=s) for s in (2, 3, 4, 5)]
    settings = ExportSettings(width=W, height=H, codec="fp16", middle_precision="int8")
    with pytest.raises(EvtoolError, match="calibration"):
        export_bundles(m, tmp_path / "d0", tmp_path / "s0", settings)
    dev, srv = export_bundles(m, tmp_path / "device", tmp_path / "server", settings,
                              middle_calibration=calib)
    s = load_bundle(srv, kind="server")
    assert s.manifest["middle_precision"] == "int8"
    ops = {n.op_type for n in onnx.load(str(srv / "middle.onnx")).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    ref = m.reconstruct_block(torch.from_numpy(held_out)).numpy()
    img = _onnx_image(dev, srv, held_out)  # PartSession.of: the graph matches the manifest
    err = np.abs(img - ref).mean()
    constant = np.abs(ref - ref.mean()).mean()
    assert err < 0.25 * constant, (err, constant)
    fp32_dev, fp32_srv = _export(tmp_path / "fp32", m, codec="fp16")
    assert load_bundle(fp32_srv, kind="server").manifest["middle_precision"] == "fp32"
    assert np.abs(_onnx_image(fp32_dev, fp32_srv, held_out) - ref).mean() < err  # int8 costs something


def test_the_device_bundle_records_the_query_block(tmp_path: Path) -> None:
    """A localization query runs 2 windows from fresh state (bench/query.py), not the
    reconstruction block's 10; with the sensor filter the filter sees the block's 10 and the
    network reconstructs the last 2; a bundle exported before the field existed keeps its block;
    the user's --unroll is the block, whole."""
    from runtime.device.localize_client import QUERY_UNROLL, query_windows

    dev, _ = _export(tmp_path, _model())
    man = load_bundle(dev).manifest
    assert man["unroll"] == 10 and man["query"] == {"unroll": QUERY_UNROLL} and QUERY_UNROLL == 2
    assert query_windows(man) == (2, None)
    assert query_windows(man, filtered=True) == (10, 2)  # the filter's median needs the block
    assert query_windows({k: v for k, v in man.items() if k != "query"}) == (10, None)
    assert query_windows(man, filtered=True, unroll=4) == (4, None)
