from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export.bundle import ExportSettings, export_bundles, weights_of  # noqa: E402
from runtime.bundle import load_bundle  # noqa: E402
from runtime.device.blocks import BlockSpec  # noqa: E402
from runtime.errors import EvtoolError  # noqa: E402
from runtime.split_runtime import DeviceRuntime, LocalMiddle  # noqa: E402
from toolkit.models.checkpoint import (  # noqa: E402
    load_checkpoint,
    load_run,
    load_run_config,
    load_run_watermark,
    save_checkpoint,
)
from toolkit.models.e2vid import PRESETS, E2VIDRecurrent  # noqa: E402
from toolkit.models.split import make_split  # noqa: E402
from toolkit.train.config import retrain_config  # noqa: E402
from toolkit.train.retrain import reference_voxels, retrain  # noqa: E402


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("retrain")
    torch.manual_seed(0)
    base = E2VIDRecurrent(PRESETS["tiny"])
    with torch.no_grad():  # a public network with structured (non-constant) output
        for p in base.parameters():
            p.mul_(1.5)
    from toolkit.simulator import preset_config, simulate_scene

    scene = simulate_scene(tmp / "scene", preset_config("room", duration_s=2.0, width=64, height=48,
                                                        seed=1), txt=False)
    return {"tmp": tmp, "base": save_checkpoint(base, tmp / "base.safetensors"), "scene": scene}


def _log(run: Path) -> list[dict[str, float]]:
    return [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def runs(data: dict[str, Path]) -> dict[str, Path]:
    out = {}
    for name, kw in (("full", {}), ("no_adv", {"adv": False}), ("no_wm", {"watermark": False})):
        out[name] = data["tmp"] / name
        retrain(data["scene"], data["base"], out[name],
                retrain_config("tiny", seed=0, test_watermark_seed=0, **kw), show_progress=False)
    return out


def test_tiny_run_learns_and_the_adversarial_loss_blurs_swaps(runs: dict[str, Path]) -> None:
    log = _log(runs["full"])
    assert len(log) == 10
    first, last = log[0], log[-1]
    assert last["recon"] < first["recon"] - 0.1  # the loss decreases
    # the reconstructions approach the public network's: steadily without the adversarial
    # term; with it the whole-frame MAE swings while the swaps collapse (40 steps is short)
    plain_log = _log(runs["no_adv"])
    assert plain_log[-1]["mae_private"] < 0.8 * plain_log[0]["mae_private"]
    assert all(b["recon"] <= a["recon"] + 1e-6 for a, b in zip(plain_log, plain_log[1:], strict=False))
    # both swapped combinations lose sharpness; the rear swap falls far below the private output
    assert last["sharp_swap_front"] < 0.6 * first["sharp_swap_front"]
    assert last["sharp_swap_rear"] < 0.3 * last["sharp_private"]
    # without the adversarial loss the swaps stay sharp (paper: "w/o adversarial loss")
    plain = _log(runs["no_adv"])[-1]
    assert plain["adv_front"] == plain["adv_rear"] == 0
    assert plain["sharp_swap_rear"] > 5 * last["sharp_swap_rear"]
    assert plain["sharp_swap_front"] > last["sharp_swap_front"]
    assert plain["sharp_swap_rear"] > plain["sharp_private"]


def test_watermark_secret_and_ablation(runs: dict[str, Path], data: dict[str, Path]) -> None:
    import stat

    wm = load_run_watermark(runs["full"])
    assert wm is not None and wm.shape == (5, 48, 64) and wm.dtype == np.float32
    assert abs(wm.mean()) < 0.05 and abs(wm.std() - 1) < 0.05  # N(0, 1)
    # every file that holds the private network or the watermark is 0600
    for name in ("watermark.npy", "model.safetensors", "train_state.pt", "checkpoints/epoch_001.safetensors"):
        assert stat.S_IMODE((runs["full"] / name).stat().st_mode) == 0o600, name
    assert load_run_watermark(runs["no_wm"]) is None  # nothing secret to export
    # ... yet it is a private run: the network modes take it (a zero watermark), not a checkpoint
    from runtime.device.blocks import BlockSpec
    from toolkit.eval.reference_map import load_mode_model, mode_settings

    _, zero, _ = load_mode_model(runs["no_wm"])
    assert zero is not None and zero.shape == wm.shape and not zero.any()
    assert mode_settings("network", BlockSpec(), zero)[1] is zero
    _, none, _ = load_mode_model(data["base"])
    with pytest.raises(EvtoolError, match="needs a retrain run"):
        mode_settings("network", BlockSpec(), none)
    # the watermark comes from os.urandom: two draws differ; only the test helper is reproducible
    from runtime.device.watermark import make_test_watermark, make_watermark

    assert not np.array_equal(make_watermark(5, 4, 4), make_watermark(5, 4, 4))
    np.testing.assert_array_equal(make_test_watermark(5, 4, 4, 3), make_test_watermark(5, 4, 4, 3))
    # --watermark-std scales the same draw; a non-positive scale is refused
    np.testing.assert_allclose(make_test_watermark(5, 4, 4, 3, std=0.3),
                               0.3 * make_test_watermark(5, 4, 4, 3), rtol=1e-6)
    assert abs(make_watermark(5, 64, 64, std=0.3).std() - 0.3) < 0.01
    with pytest.raises(EvtoolError, match="standard deviation"):
        make_watermark(5, 4, 4, std=0.0)


def test_training_seed_does_not_fix_the_watermark(data: dict[str, Path]) -> None:
    cfg = retrain_config("tiny", seed=0, epochs=1, max_sequences=2)
    a, b = data["tmp"] / "seed-a", data["tmp"] / "seed-b"
    for run in (a, b):
        retrain(data["scene"], data["base"], run, cfg, show_progress=False)
    wa, wb = load_run_watermark(a), load_run_watermark(b)
    assert wa is not None and wb is not None and not np.array_equal(wa, wb)


@pytest.mark.parametrize(("rev_weight", "rev_loss", "key_weight", "adv_cuts"),
                         [(0.0, "sharpness", 0.0, "ends"), (1.0, "sharpness", 0.0, "ends"),
                          (1.0, "corr", 1.0, "every")])
def test_resume_after_interruption_gives_the_same_weights(data: dict[str, Path], rev_weight: float,
                                                          rev_loss: str, key_weight: float,
                                                          adv_cuts: str) -> None:
    import stat

    cfg = retrain_config("tiny", seed=1, test_watermark_seed=1, epochs=2, rev_weight=rev_weight,
                         rev_loss=rev_loss, key_weight=key_weight, adv_cuts=adv_cuts)
    a, b = data["tmp"] / f"resume-a{rev_weight}{rev_loss}", data["tmp"] / f"resume-b{rev_weight}{rev_loss}"
    retrain(data["scene"], data["base"], a, cfg, show_progress=False)
    retrain(data["scene"], data["base"], b, cfg, show_progress=False, stop_after_steps=5)  # mid-epoch 2
    assert len(_log(b)) == 1
    retrain(data["scene"], data["base"], b, cfg, resume=True, show_progress=False)
    ma, mb = load_run(a)[0], load_run(b)[0]
    for (k, x), y in zip(ma.state_dict().items(), mb.state_dict().values(), strict=True):
        assert torch.equal(x, y), k
    assert len(_log(b)) == 2
    state = torch.load(b / "train_state.pt", weights_only=True)
    if rev_weight:  # the learned rear R_ψ resumes too (bit-exact weights above need it), kept 0600
        assert "rear" in state and stat.S_IMODE((b / "train_state.pt").stat().st_mode) == 0o600
        assert all(e["rev"] > 0 and e["rear_fit"] > 0 for e in _log(a))  # both terms logged
        if rev_loss == "corr":  # a squared correlation, resumed with its setting
            assert all(e["rev"] <= 1 for e in _log(a))
            assert "rev_loss: corr" in (b / "config.yaml").read_text()
    else:
        assert "rear" not in state
    # the wrong-key term (a squared correlation, its draws from the step's seed) resumes too
    assert all(0 < e["key"] <= 1 for e in _log(a)) if key_weight else all("key" not in e for e in _log(a))
    assert all("mae_private_fresh_wm" in e for e in _log(a))  # the log asks whether Θ' needs its own key
    # the interior cut (drawn from the step's seed) resumes too, and its term is logged
    assert all(e["adv_cut"] > 0 for e in _log(a)) if adv_cuts == "every" else all(
        "adv_cut" not in e for e in _log(a))
    with pytest.raises(EvtoolError, match="already holds a run"):
        retrain(data["scene"], data["base"], a, cfg, show_progress=False)


def test_exported_retrained_run_is_exact_and_private(runs: dict[str, Path], data: dict[str, Path]) -> None:
    model, _ = load_run(runs["full"])
    wm = load_run_watermark(runs["full"])
    dev, srv = export_bundles(model, data["tmp"] / "dev", data["tmp"] / "srv",
                              ExportSettings(width=64, height=48, codec="fp32",
                                             blocks=BlockSpec(unroll=4)), watermark=wm)
    seqs, _ = reference_voxels(data["scene"], BlockSpec(unroll=4), 1.0)
    ref = model.reconstruct_block(torch.from_numpy(seqs[0] + wm)).numpy()
    img = DeviceRuntime(load_bundle(dev)).reconstruct_block(seqs[0] + wm, LocalMiddle(load_bundle(srv)))
    np.testing.assert_allclose(img, ref, atol=1e-4)
    secrets = weights_of(dev / "front.onnx") + weights_of(dev / "rear.onnx")
    for p in (x for x in srv.rglob("*") if x.is_file()):
        blob = p.read_bytes()
        assert not any(s in blob for s in secrets)
        assert wm.tobytes()[:256] not in blob


def test_bad_inputs_fail_up_front(data: dict[str, Path]) -> None:
    with pytest.raises(EvtoolError, match="multiple of"):
        retrain(data["scene"], data["base"], data["tmp"] / "bad1", retrain_config("tiny", crop=30))
    from toolkit.simulator import preset_config, simulate_scene

    short = simulate_scene(data["tmp"] / "short", preset_config("room", duration_s=0.05, width=64,
                                                               height=48), txt=False)
    with pytest.raises(EvtoolError, match="fewer than"):
        retrain(short, data["base"], data["tmp"] / "bad2", retrain_config("tiny"))
    with pytest.raises(EvtoolError, match="unknown preset"):
        retrain_config("huge")
    with pytest.raises(EvtoolError, match="--rev-loss"):
        retrain_config("tiny", rev_loss="blur")
    with pytest.raises(EvtoolError, match="--key-weight"):
        retrain_config("tiny", key_weight=1.0, watermark=False)
    with pytest.raises(EvtoolError, match="--adv-cuts"):
        retrain_config("tiny", adv_cuts="middle")


def _loss_inputs(data: dict[str, Path], seed: int) -> tuple[E2VIDRecurrent, E2VIDRecurrent, Any, torch.Tensor,
                                                            torch.Tensor]:
    """The frozen public base, a fresh private net (``seed``), the default split, 2 sequences of
    3 windows of 32 px voxels [T, N, B, h, w] and random targets: inputs to ``_Trainer.losses``."""
    public = load_checkpoint(data["base"])[0].eval()
    for p in public.parameters():
        p.requires_grad_(False)
    torch.manual_seed(seed)
    private = type(public)(public.cfg).eval()
    seqs, _ = reference_voxels(data["scene"], BlockSpec(unroll=3), 1.0)
    vox = torch.from_numpy(seqs[:2, :, :, :32, :32]).transpose(0, 1).contiguous()
    teacher = torch.rand(vox.shape[0], 2, 1, 32, 32, generator=torch.Generator().manual_seed(1))
    return public, private, make_split(public, 2, 2), vox, teacher


def test_wrong_key_term_is_the_squared_correlation_under_a_fresh_draw(data: dict[str, Path]) -> None:
    """``key`` is corr(F_Θ'(E + W'), F_Θ(E))² averaged over windows, computed independently here
    with the whole network and the audit's correlation; the reconstruction term is untouched."""
    from toolkit.image_metrics import correlation as audit_corr
    from toolkit.train.config import RetrainConfig
    from toolkit.train.retrain import _Trainer

    public, private, split, vox, teacher = _loss_inputs(data, seed=3)
    g = torch.Generator().manual_seed(2)
    wm, wrong = torch.randn(2, 5, 32, 32, generator=g), torch.randn(2, 5, 32, 32, generator=g)
    on = _Trainer(public, private, split, RetrainConfig(key_weight=2.0, adv=False))
    off = _Trainer(public, private, split, RetrainConfig(adv=False))
    with torch.no_grad():
        a, b = on.losses(vox, teacher, wm, wrong_wm=wrong), off.losses(vox, teacher, wm)
        states = None
        ref = []
        for t in range(vox.shape[0]):
            img, states = private(vox[t] + wrong, states)
            ref += [audit_corr(img[i, 0].numpy(), teacher[t, i, 0].numpy()) ** 2 for i in range(2)]
    assert float(a["key"]) == pytest.approx(float(np.mean(ref)), abs=1e-4)
    assert float(a["recon"]) == pytest.approx(float(b["recon"]), abs=1e-6) and "key" not in b
    assert float(a["total"]) == pytest.approx(float(b["total"]) + 2.0 * float(a["key"]), abs=1e-5)
    with pytest.raises(ValueError, match="wrong_wm"):
        on.losses(vox, teacher, wm)


def test_training_correlation_is_the_audits_measure() -> None:
    """The learned rear's ``corr`` term penalises what the audit scores: the Pearson correlation
    of toolkit.image_metrics, per sample, 0 for a flat image, with a finite gradient."""
    from toolkit.image_metrics import correlation as audit_corr
    from toolkit.train.losses import correlation

    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(3, 1, 16, 20, generator=g), torch.rand(3, 1, 16, 20, generator=g)
    a[1] = 0.7 * b[1] + 0.3 * a[1]  # strongly correlated
    a[2] = 0.5  # flat
    a.requires_grad_(True)
    r = correlation(a, b)
    want = [audit_corr(x[0].detach().numpy(), y[0].numpy()) for x, y in zip(a, b, strict=True)]
    assert r.shape == (3,) and np.allclose(r.detach().numpy(), want, atol=1e-4)
    v = r.detach()
    assert float(v[1]) > 0.8 and abs(float(v[0])) < 0.2 and float(v[2]) == 0.0
    (r ** 2).sum().backward()
    assert a.grad is not None and torch.isfinite(a.grad).all()


def test_cli_exports_a_run_at_its_own_size_and_the_client_takes_the_bundles(
        runs: dict[str, Path], data: dict[str, Path]) -> None:
    """A 64x48 run exports without --size; an ECD text file (which stores no sensor size)
    reconstructs at the bundle's size."""
    from typer.testing import CliRunner

    from runtime.io import read_events, write_events
    from toolkit.cli import app

    tmp = data["tmp"] / "cli"
    r = CliRunner().invoke(app, ["export", str(runs["full"]), "--device-bundle", str(tmp / "dev"),
                                 "--server-bundle", str(tmp / "srv"), "--codec", "fp32"])
    assert r.exit_code == 0, r.output
    dev = load_bundle(tmp / "dev")
    assert dev.sensor_size == (64, 48) and dev.unroll == 4 and dev.watermark() is not None
    assert "source" not in load_bundle(tmp / "srv").manifest  # the server learns no local path
    bare = write_events(tmp / "bare.txt", read_events(data["scene"]))
    out = tmp / "images"
    r = CliRunner().invoke(app, ["client", "reconstruct", "--bundle", str(tmp / "dev"), "--events",
                                 str(bare), "--out", str(out), "--transport", "local",
                                 "--server-bundle", str(tmp / "srv")])
    assert r.exit_code == 0, r.output
    assert len(list((out / "images").glob("*.png"))) >= 2
    # a size the run's watermark cannot serve is refused, and so is a foreign directory
    (tmp / "notes").mkdir()
    (tmp / "notes" / "a.txt").write_text("keep")
    r = CliRunner().invoke(app, ["export", str(runs["full"]), "--device-bundle", str(tmp / "d2"),
                                 "--server-bundle", str(tmp / "s2"), "--size", "240x180"])
    assert r.exit_code != 0 and "watermark" in str(r.exception)
    r = CliRunner().invoke(app, ["export", str(runs["full"]), "--device-bundle", str(tmp / "notes"),
                                 "--server-bundle", str(tmp / "s3")])
    assert r.exit_code != 0 and "--overwrite" in str(r.exception)
    assert (tmp / "notes" / "a.txt").read_text() == "keep"


def test_learned_rear_sees_no_head_skip_and_trains_apart(data: dict[str, Path]) -> None:
    """R_ψ decodes the middle's output alone (the server's view: no device skip); its
    adversarial term trains Θ' only, its fit trains ψ only."""
    from toolkit.models.split import make_split, part_prefixes, run_layers
    from toolkit.train.retrain import LearnedRear

    torch.manual_seed(3)
    public, private = E2VIDRecurrent(PRESETS["tiny"]), E2VIDRecurrent(PRESETS["tiny"])
    split = make_split(public, 2, 2)
    rear = LearnedRear(public, split, lr=1e-2)
    x = torch.randn(2, 5, 32, 32)
    f = run_layers(private, *split.bounds("front"), x, {}, skips := {})
    m = run_layers(private, *split.bounds("middle"), f, {}, skips)
    assert "head" in skips  # the device's skip exists, and R_ψ does not use it
    img = rear.image(m)
    assert torch.equal(img, run_layers(rear.net, *split.bounds("rear"), m, {}, {}))
    before = {n: p.detach().clone() for n, p in rear.net.named_parameters()}
    img.mean().backward()
    grads = [p.grad for p in private.parameters() if p.grad is not None]
    assert grads and any(float(g.abs().sum()) > 0 for g in grads)  # the adversarial term reaches Θ'
    for p in private.parameters():
        p.grad = None
    rear.fit((rear.fit_image(m) - 0.5).abs().mean())
    assert all(p.grad is None for p in private.parameters())  # ψ's fit never reaches Θ'
    changed = [n for n, p in rear.net.named_parameters() if not torch.equal(p, before[n])]
    rear_layers = part_prefixes(public, split, "rear")
    assert rear_layers == ("unetrecurrent.decoders.2.", "unetrecurrent.pred.")
    assert changed and all(n.startswith(rear_layers) for n in changed)


def test_every_cut_term_is_the_audits_swap_at_that_cut(data: dict[str, Path]) -> None:
    """With ``adv_cuts`` "every" the extra swap is, at each interior cut, the image the audit
    scores there (its own chain: private middle up to the cut, public layers after, no head
    skip); ``adv_cut`` is its mean sharpness over the windows and adds to the total; the other
    terms are those of the paper's two ends, whether the middle runs split or whole."""
    from toolkit.audit.network import run_chain
    from toolkit.models.split import layers, run_layers
    from toolkit.train.config import RetrainConfig
    from toolkit.train.losses import sobel_sharpness
    from toolkit.train.retrain import _Trainer

    public, private, split, vox, teacher = _loss_inputs(data, seed=4)
    n, (k, m_end) = len(layers(public)), split.bounds("middle")
    wm = torch.randn(2, 5, 32, 32, generator=torch.Generator().manual_seed(2))
    every = _Trainer(public, private, split, RetrainConfig(adv_cuts="every"))
    ends = _Trainer(public, private, split, RetrainConfig())
    assert list(every.paths.interior_cuts()) == list(range(k + 1, m_end))
    with torch.no_grad():
        b = ends.losses(vox, teacher, wm)
        front: dict[int, tuple[torch.Tensor, ...]] = {}
        acts = torch.stack([run_layers(private, 0, k, vox[t] + wm, front, {}) for t in range(vox.shape[0])])
        for cut in every.paths.interior_cuts():
            a = every.losses(vox, teacher, wm, cut=cut)
            ref = [float(sobel_sharpness(run_chain([(private, k, cut), (public, cut, n)], acts[:t + 1])))
                   for t in range(vox.shape[0])]
            assert float(a["adv_cut"]) == pytest.approx(float(np.mean(ref)), rel=1e-5), cut
            for term in ("recon", "adv_front", "adv_rear"):
                assert float(a[term]) == pytest.approx(float(b[term]), rel=1e-5), (cut, term)
            assert float(a["total"]) == pytest.approx(float(b["total"]) + float(a["adv_cut"]), rel=1e-5)
        assert "adv_cut" not in b
        off = every.losses(vox, teacher, wm, adv=False, cut=k + 1)  # the reconstruction-only phase
        assert float(off["adv_cut"]) == 0 and float(off["total"]) == pytest.approx(float(b["recon"]))
        with pytest.raises(ValueError, match="not inside the middle"):
            every.paths.step(vox[0] + wm, cut=k)


def test_run_check_scores_every_cut_as_the_audit_does(data: dict[str, Path], runs: dict[str, Path]) -> None:
    """The last epoch's check reports the swap at the interior cut that correlates most with
    F_Θ(E); recomputed here with the audit's chain and its numpy correlation, cut by cut."""
    from toolkit.audit.network import run_chain
    from toolkit.image_metrics import correlation as audit_corr
    from toolkit.models.e2vid import Padding
    from toolkit.models.split import layers, run_layers
    from toolkit.train.retrain import privacy_measures, teacher_outputs

    log = _log(runs["full"])
    assert all("corr_swap_cut" not in e for e in log[:-1])  # only the last epoch pays for it
    assert {"corr_swap_cut", "mae_swap_cut", "swap_cut_layer", "corr_swap_rear"} <= set(log[-1])
    public = load_checkpoint(data["base"])[0].eval()
    private, _ = load_run(runs["full"])
    wm = load_run_watermark(runs["full"])
    split = make_split(public, 2, 2)
    n, (k, m_end) = len(layers(public)), split.bounds("middle")
    seqs, _ = reference_voxels(data["scene"], BlockSpec(unroll=4), 1.0)
    seqs = seqs[:2]
    teacher = teacher_outputs(public, seqs)
    got = privacy_measures(public, private.eval(), split, seqs, teacher, wm, every_cut=True)
    s, t, _, h, w = seqs.shape
    pad = Padding.for_size(w, h, public.cfg.pad_multiple)
    ref = {}
    with torch.no_grad():
        for cut in range(k + 1, m_end):
            vals = []
            for i in range(s):
                x = pad.pad(torch.from_numpy(seqs[i] + wm))[:, None]
                front: dict[int, tuple[torch.Tensor, ...]] = {}
                acts = torch.stack([run_layers(private, 0, k, x[j], front, {}) for j in range(t)])
                img = pad.crop(run_chain([(private, k, cut), (public, cut, n)], acts))[0, 0].numpy()
                vals.append(audit_corr(img, teacher[i, -1, 0]))
            ref[layers(public)[cut].name] = float(np.mean(vals))
    best = max(ref, key=lambda c: ref[c])
    assert got["swap_cut_layer"] == best
    assert got["corr_swap_cut"] == pytest.approx(ref[best], abs=1e-4)


def test_a_run_records_its_background_activity_filter(data: dict[str, Path]) -> None:
    """``--denoise-ms``: the run's block settings (the ones its training data went through)
    carry the filter, so the eval rows and the exported device run it too."""
    from toolkit.eval.reference_map import load_mode_model

    out = data["tmp"] / "denoise"
    retrain(data["scene"], data["base"], out,
            retrain_config("tiny", seed=0, test_watermark_seed=0, steps=1, denoise_us=4000),
            show_progress=False)
    _, _, spec = load_mode_model(out)
    assert spec is not None and spec.denoise_us == 4000
    raw, _ = reference_voxels(data["scene"], spec.with_denoise(None), 0.7)
    filtered, _ = reference_voxels(data["scene"], spec, 0.7)
    assert len(filtered) < len(raw)  # fewer events: fewer windows of E2VID's size


def test_auto_decides_the_filter_on_the_room_and_the_run_records_it(data: dict[str, Path]) -> None:
    """``--denoise-ms auto``: measured once on the room's events; the run's config holds the
    choice (so a resume and the export keep it) and the measure."""
    from runtime.device.denoise import AUTO_DT_US, background_of
    from toolkit.eval.reference_map import load_mode_model

    out = data["tmp"] / "denoise-auto"
    retrain(data["scene"], data["base"], out,
            retrain_config("tiny", seed=0, test_watermark_seed=0, steps=1, denoise_us="auto"),
            show_progress=False)
    conf = load_run_config(out)
    bg = background_of(data["scene"])
    want = AUTO_DT_US if bg.hz_per_pixel >= 3.5 else None
    assert conf["denoise_auto"]["chosen_us"] == want
    assert conf["denoise_auto"]["removed_hz_per_pixel"] == pytest.approx(bg.hz_per_pixel, abs=1e-3)
    assert conf["retrain"]["denoise_us"] == want
    _, _, spec = load_mode_model(out)
    assert spec is not None and spec.denoise_us == want


def test_a_crop_larger_than_the_sensor_is_clamped_and_said(data: dict[str, Path],
                                                             caplog: pytest.LogCaptureFixture) -> None:
    """The default recipe's 64 px crops on a 64x48 sensor: trained on 48 px crops (the largest
    multiple of the network's padding that fits), said in the log and kept in config.yaml."""
    import logging

    import yaml

    out = data["tmp"] / "clamped"
    with caplog.at_level(logging.WARNING, logger="evtool"):
        retrain(data["scene"], data["base"], out, retrain_config("quick", seed=0, test_watermark_seed=0,
                                                                 steps=2), show_progress=False)
    assert any("crop 64" in r.getMessage() and "48" in r.getMessage() for r in caplog.records)
    assert yaml.safe_load((out / "config.yaml").read_text())["retrain"]["crop"] == 48
    assert len(_log(out)) >= 1


def test_client_reconstructs_a_short_clip_with_fewer_windows_per_block(data: dict[str, Path]) -> None:
    """A recording shorter than one block (here 4 windows): with --unroll 2 it reconstructs
    without re-exporting, and equals the network run on the same 2-window block; without it the
    client chooses that itself and says so (issue 61); a given --unroll that does not fit is
    refused saying how many events it held, how many a block needs and which option helps."""
    from typer.testing import CliRunner

    from runtime.device.blocks import BlockStep
    from runtime.io import read_events, write_events
    from toolkit.cli import app

    tmp = data["tmp"] / "short-clip"
    model, _ = load_checkpoint(data["base"])
    dev, srv = export_bundles(model, tmp / "dev", tmp / "srv",
                              ExportSettings(width=64, height=48, codec="fp32", blocks=BlockSpec(unroll=4)))
    rec = read_events(data["scene"])
    per_window = BlockStep(BlockSpec(), 64, 48).window.num_events
    assert per_window == round(0.35 * 64 * 48)
    clip = write_events(tmp / "clip.npz", type(rec)(rec.events[:int(2.5 * per_window)], 64, 48))
    argv = ["client", "reconstruct", "--bundle", str(dev), "--events", str(clip), "--out", str(tmp / "img"),
            "--transport", "local", "--server-bundle", str(srv)]
    r = CliRunner().invoke(app, argv + ["--unroll", "4"])
    assert r.exit_code != 0 and not (tmp / "img").exists()
    msg = str(r.exception)
    assert f"{int(2.5 * per_window):,} events" in msg and f"{4 * per_window:,}" in msg and "--unroll 2" in msg
    r = CliRunner().invoke(app, argv)  # no --unroll: the clip's 2 windows make its one block
    assert r.exit_code == 0 and "short clip of 2 windows" in r.output and "--unroll 2" in r.output, r.output
    auto = (tmp / "img" / "images.txt").read_text()
    r = CliRunner().invoke(app, argv + ["--unroll", "2"])
    assert r.exit_code == 0, r.output
    assert (tmp / "img" / "images.txt").read_text() == auto
    lines = (tmp / "img" / "images.txt").read_text().splitlines()
    assert len(lines) == 1
    import cv2

    got = cv2.imread(str(tmp / "img" / lines[0].split()[1]), 0).astype(np.float32) / 255
    step = BlockStep(BlockSpec(unroll=2), 64, 48, load_bundle(dev).watermark())
    blk = next(step.blocks([read_events(clip).events]))
    with torch.no_grad():
        want = model.reconstruct_block(torch.from_numpy(blk.voxels)).numpy()
    np.testing.assert_allclose(got, want, atol=1.5 / 255)


def test_sigterm_saves_a_state_that_resumes_to_the_same_weights(data: dict[str, Path],
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """``kill``, ``timeout`` and schedulers send SIGTERM (and a background job ignores Ctrl-C):
    the retrain saves its state as on Ctrl-C, and the resumed run is the uninterrupted one."""
    import os
    import signal

    import toolkit.train.retrain as rt
    from toolkit.train.losses import l1_ssim

    cfg = retrain_config("tiny", seed=2, test_watermark_seed=2, epochs=2, adv=False)
    a, b = data["tmp"] / "term-a", data["tmp"] / "term-b"
    retrain(data["scene"], data["base"], a, cfg, show_progress=False)
    calls = {"n": 0}

    def killed_at_the_7th_loss(x: Any, y: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 7:  # inside a step's forward pass, before its optimizer step
            os.kill(os.getpid(), signal.SIGTERM)
        return l1_ssim(x, y)

    monkeypatch.setattr(rt, "l1_ssim", killed_at_the_7th_loss)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        retrain(data["scene"], data["base"], b, cfg, show_progress=False)
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is the caller's again
    assert (b / "train_state.pt").is_file()
    monkeypatch.undo()
    retrain(data["scene"], data["base"], b, cfg, resume=True, show_progress=False)
    for (k, x), y in zip(load_run(a)[0].state_dict().items(), load_run(b)[0].state_dict().values(),
                         strict=True):
        assert torch.equal(x, y), k


# a value other than the "tiny" preset's for every retrain setting the command line takes
CLI_VALUES = {"epochs": "3", "steps": "2", "lr": "0.002", "batch_size": "1", "adv_weight": "0.5",
              "adv_start": "0.25", "adv_cuts": "every", "rev_weight": "0.3", "rev_loss": "corr",
              "key_weight": "0.2", "middle_groups": "2", "group_key_weight": "0.5",
              "distance": "lpips", "watermark_std": "0.5", "reference_fraction": "0.6",
              "stride": "2", "crop": "16", "max_sequences": "3", "init": "public", "seed": "7",
              "device": "cuda"}


def test_every_retrain_setting_is_one_field_and_an_option() -> None:
    """``evtool retrain``'s settings come from RetrainConfig's fields: each field with an
    option parses, from its flag, into the field's type; nothing else is derived."""
    import dataclasses
    import typing

    import typer

    from toolkit.cli import app
    from toolkit.config import CLI_KEY
    from toolkit.train.config import RetrainConfig

    fields = {f.name: f for f in dataclasses.fields(RetrainConfig) if CLI_KEY in f.metadata}
    assert set(fields) == set(CLI_VALUES)  # a new option needs a value above: the test can fail
    cmd = typer.main.get_command(app).commands["retrain"]  # type: ignore[attr-defined]
    args = ["--scene", "s", "--out", "o"]
    for name, value in CLI_VALUES.items():
        args += ["--" + name.replace("_", "-"), value]
    params = cmd.make_context("retrain", args).params
    tiny = retrain_config("tiny")
    hints = typing.get_type_hints(RetrainConfig)
    for name, value in CLI_VALUES.items():
        kind = next(t for t in (int, float, str) if t is hints[name] or t in typing.get_args(hints[name]))
        assert params[name] == kind(value) and type(params[name]) is kind, name
        assert params[name] != getattr(tiny, name), name  # each value shows it arrived
    for bad in (["--steps", "0"], ["--crop", "4"], ["--watermark-std", "0"]):  # the fields' bounds
        with pytest.raises(Exception, match="greater than or equal"):
            cmd.make_context("retrain", ["--scene", "s", "--out", "o", *bad])


def test_retrain_options_reach_the_run(data: dict[str, Path]) -> None:
    """Options given on the command line are the run's recipe (config.yaml), on a real run."""
    import yaml
    from typer.testing import CliRunner

    from toolkit.cli import app

    out = data["tmp"] / "cli-run"
    given = {"steps": 1, "lr": 0.002, "adv_start": 0.25, "adv_cuts": "every", "crop": 16,
             "max_sequences": 3, "seed": 7, "watermark_std": 0.5}
    args = ["retrain", "--scene", str(data["scene"]), "--out", str(out), "--base", str(data["base"]),
            "--preset", "tiny"]
    for k, v in given.items():
        args += ["--" + k.replace("_", "-"), str(v)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    conf = yaml.safe_load((out / "config.yaml").read_text())["retrain"]
    assert {k: conf[k] for k in given} == given
    # --config: another run's config.yaml is its whole recipe, the options given override it
    again = data["tmp"] / "cli-again"
    res = CliRunner().invoke(app, ["retrain", "--scene", str(data["scene"]), "--out", str(again), "--base",
                                   str(data["base"]), "--config", str(out / "config.yaml"), "--seed", "8"])
    assert res.exit_code == 0, res.output
    assert yaml.safe_load((again / "config.yaml").read_text())["retrain"] == {**conf, "seed": 8}
    settings = data["tmp"] / "settings.yaml"
    for text, said in [("lr: 0.002\nsteps: 1\nlearning_rate: 1\n", "unknown retrain settings learning_rate"),
                       ("steps: many\n", "steps: expected int")]:
        settings.write_text(text)
        res = CliRunner().invoke(app, ["retrain", "--scene", str(data["scene"]), "--out",
                                       str(data["tmp"] / "cli-bad-file"), "--config", str(settings)])
        assert res.exit_code != 0 and said in str(res.exception), (text, res.exception)
    bad = CliRunner().invoke(app, ["retrain", "--scene", str(data["scene"]), "--out",
                                   str(data["tmp"] / "cli-bad"), "--adv-cuts", "some"])
    assert bad.exit_code != 0 and "--adv-cuts must be one of" in str(bad.exception)
