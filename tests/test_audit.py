"""Privacy audits: the measures on inputs with known answers, and both audits end to end."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.device.filter import FilterConfig, default_filter
from runtime.errors import EvtoolError
from toolkit import image_metrics as im

torch = pytest.importorskip("torch")

BASE = Path(__file__).resolve().parents[1] / "models" / "base-small.safetensors"


def _texture(h: int = 48, w: int = 64, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.5)
    return (img - img.min()) / (img.max() - img.min())


def test_measures_have_the_known_answers() -> None:
    a = _texture()
    mask = np.zeros(a.shape, bool)
    mask[10:30, 20:40] = True
    # sharpness is linear in contrast: half the contrast, half the sharpness; blur lowers it
    assert im.sharpness(0.5 * a + 0.25, mask) == pytest.approx(0.5 * im.sharpness(a, mask), rel=1e-5)
    blurred = cv2.GaussianBlur(a, (0, 0), 2.0)
    assert im.sharpness(blurred, mask) < 0.6 * im.sharpness(a, mask)
    assert im.ssim(a, a) == pytest.approx(1.0) and im.ssim(a, a, mask) == pytest.approx(1.0)
    assert im.ssim(a, blurred, mask) < 0.9
    assert im.psnr(a, a) == float("inf") and im.mae(a, a) == 0.0
    assert im.psnr(a, a + 0.1) == pytest.approx(20.0)
    assert im.mae(a, a + 0.1, mask) == pytest.approx(0.1)
    assert im.correlation(a, 3 * a + 1) == pytest.approx(1.0)
    assert im.correlation(a, 1 - a) == pytest.approx(-1.0)
    assert im.correlation(a, np.full_like(a, 0.5)) == 0.0
    stack = np.stack([a, 1 - a, np.full_like(a, 0.3)])
    np.testing.assert_allclose(im.best_constant_image(stack), np.median(stack, axis=0))


def test_face_measures_and_summary() -> None:
    from toolkit.audit.sensor import face_measures, summarize_faces

    a = _texture()
    mask = np.zeros(a.shape, bool)
    mask[8:28, 10:34] = True
    b = a.copy()
    b[mask] = cv2.GaussianBlur(a, (0, 0), 3.0)[mask]  # blur only the "face"
    same = summarize_faces([face_measures(a, a, mask)])
    assert same["sharpness_ratio"] == pytest.approx(1.0) and same["ssim_face"] == pytest.approx(1.0)
    s = summarize_faces([face_measures(a, b, mask)])
    assert s["sharpness_ratio"] < 0.6
    assert s["ssim_bg"] > s["ssim_face"] + 0.2  # the face changed, the background did not
    assert s["mae_bg"] < 0.01 < s["mae_face"]
    assert summarize_faces([])["face_blocks"] == 0


def test_face_detector_finds_a_face_and_not_its_blur() -> None:
    pytest.importorskip("dlib")
    from runtime.geometry import intrinsics_matrix
    from toolkit.audit.sensor import detect_faces, detection_measures, face_detector
    from toolkit.simulator.people import Person, draw_faces

    det = face_detector()
    # a head 1 m in front of a camera at the origin looking along +z: 28 px radius at f = 200
    face = Person(anchor=(0.0, 0.0, 1.0), heading=(1.0, 0.0, 0.0), speed=0.0, span=0.5,
                  radius=0.14, skin=0.75, freq=0.5, phase=0.0)
    k = intrinsics_matrix(200.0, 200.0, 119.5, 89.5)
    img, mask = draw_faces(np.full((180, 240), 0.3, np.float32), [face], 0.0, np.eye(3),
                           np.zeros(3), k)
    boxes = detect_faces(det, img)
    assert len(boxes) == 1
    x0, y0, x1, y1 = boxes[0]
    assert mask[(y0 + y1) // 2, (x0 + x1) // 2]  # on the face
    blurred = cv2.GaussianBlur(img, (0, 0), 6.0)
    assert detect_faces(det, blurred) == []
    m = detection_measures(det, img, blurred, mask > 0)
    assert m["faces_detected"] == 0 and m["sharp_det_filtered"] < 0.5 * m["sharp_det_unfiltered"]
    assert detect_faces(det, np.full((180, 240), 0.3, np.float32)) == []


@pytest.fixture(scope="module")
def people(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from toolkit.simulator import preset_config, simulate_scene

    return simulate_scene(tmp_path_factory.mktemp("audit") / "people",
                          preset_config("people", duration_s=1.0, width=96, height=72, seed=5),
                          txt=False)


@pytest.mark.slow  # bench/sensor_privacy.py measures these rows on held-out people scenes
def test_sensor_audit_end_to_end(people: Path, tmp_path: Path) -> None:
    from toolkit.audit.results import SensorAuditResult
    from toolkit.audit.sensor import (
        DEFAULT_ROW,
        LEARNED_MASK_ROW,
        SensorAuditConfig,
        default_variants,
        run,
        true_mask_bound,
    )
    from toolkit.models.checkpoint import load_checkpoint

    model, _ = load_checkpoint(BASE)
    cfg = SensorAuditConfig(variants=(*default_variants(), true_mask_bound()), localize=False)
    res = run(people, model, cfg, work=tmp_path / "work", figures=tmp_path / "fig", show_progress=False)
    assert res.face_blocks >= 2
    plain = res.row("no filter")
    assert plain.sharpness_ratio == pytest.approx(1.0) and plain.ssim_face == pytest.approx(1.0)
    # the published filter scrambles the masked voxels: the faces lose sharpness (measured 0.34)
    published = res.row("reference-code (published)")
    assert published.sharpness_ratio < 0.95 and published.ssim_face < 0.95
    # on the learned face mask it changes the faces and leaves the room (measured at this small
    # size, faces of ~8 px radius: SSIM faces 0.73, background 0.98)
    on_faces = res.row("reference-code on the face mask")
    assert on_faces.ssim_bg > 0.95 and on_faces.ssim_bg - on_faces.ssim_face > 0.1
    # the old default's wider mean pre-filter blurs the same faces more, the room no more
    old = res.row(LEARNED_MASK_ROW)
    assert old.sharpness_ratio < on_faces.sharpness_ratio
    assert old.ssim_bg > 0.95
    # the default (a detector of real faces; the camera moves) leaves the room as it is
    assert res.row(DEFAULT_ROW).ssim_bg > 0.95 and res.row(DEFAULT_ROW).mask_cover < 0.1
    # the bound acts on every face pixel (the true masks, dilated) and on little of the room;
    # the published filter's own mask acts on the room about as much as on the faces
    bound = res.row("reference-code on the true face masks (bound)")
    assert bound.mask_face_cover == pytest.approx(1.0)
    assert bound.mask_bg_cover < 0.5 * published.mask_bg_cover
    assert bound.ssim_bg - bound.ssim_face > published.ssim_bg - published.ssim_face
    assert list((tmp_path / "fig").glob("faces_*.png"))
    # what it wrote reads back as the same result, and has no localization columns
    written = tmp_path / "work" / "audit_sensor.json"
    back = SensorAuditResult.read(written)  # the same values (NaN included: as text)
    assert json.dumps(back.to_json()) == json.dumps(res.to_json())
    assert back.row(DEFAULT_ROW).filter == default_filter()
    assert "accuracy" not in json.loads(written.read_text())["rows"][0]


@pytest.fixture(scope="module")
def rooms(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 64x48 room recorded for 3 s and two public scenes (other rooms) for the attacker."""
    from toolkit.simulator import preset_config, simulate_scene

    tmp = tmp_path_factory.mktemp("rooms")
    out = {"room": simulate_scene(tmp / "room", preset_config("room", duration_s=3.0, width=64,
                                                              height=48, seed=21), txt=False)}
    for i, seed in enumerate((22, 23)):
        out[f"public{i}"] = simulate_scene(tmp / f"public{i}", preset_config(
            "room", duration_s=1.5, width=64, height=48, seed=seed), txt=False)
    out["tmp"] = tmp
    return out


def test_network_audit_attacks_work_on_the_unprotected_base(rooms: dict[str, Path]) -> None:
    from toolkit.audit.network import audit_network
    from toolkit.audit.network_config import attack_config
    from toolkit.audit.results import NetworkAuditResult
    from toolkit.train.config import retrain_config
    from toolkit.train.retrain import retrain

    run = rooms["tmp"] / "run"
    retrain(rooms["room"], BASE, run, retrain_config("tiny", seed=0, epochs=1, max_sequences=2),
            show_progress=False)
    res = audit_network([run], [rooms["public0"], rooms["public1"]],
                        cfg=attack_config("tiny"), work=rooms["tmp"] / "audit",
                        figures=rooms["tmp"] / "fig", show_progress=False)
    const = res.reference.constant
    vanilla, barely = res.rows
    assert vanilla.row.startswith("vanilla") and barely.row == "full"
    assert vanilla.swap is not None and vanilla.inversion is not None
    # Θ' = Θ: the legitimate output is F_Θ itself, and the server's swap (public rear on the
    # middle's output, without the device's head skip) recovers the view
    assert vanilla.legitimate.mae < 1e-6
    assert vanilla.swap.mae < 0.5 * const.mae and vanilla.swap.corr > 0.8
    assert vanilla.validated["swap"]
    # G_Φ inverts the public front: its voxels through F_Θ keep the view (an L1-trained G_Φ
    # output a flat zero grid at 240x180, scoring like the constant image)
    assert vanilla.inversion.mae < const.mae and vanilla.inversion.corr > 0.5
    assert vanilla.validated["inversion"]
    assert not vanilla.effective  # an unprotected network is not a protection
    # one epoch on two sequences: the private output is not useful, and the audit says so
    assert not barely.effective
    assert any("legitimate output is not useful" in w for w in barely.why_not)
    assert list((rooms["tmp"] / "fig").glob("attacks_*.png"))
    # the row's own network with a wrong key is scored (not an attack: not in the verdict)
    assert barely.wrong_key is not None and vanilla.wrong_key is None
    assert set(barely.wrong_key) == {"none", "fresh", "shifted"}
    # "needs its own watermark": no wrong watermark (fresh, shifted) recovers the view
    from toolkit.audit.network import recovers_view

    own = not any(recovers_view(barely.wrong_key[k], const) for k in ("fresh", "shifted"))
    assert barely.needs_own_watermark is own
    # what it wrote reads back as the same result; the vanilla row has no wrong-key keys
    written = NetworkAuditResult.read(rooms["tmp"] / "audit" / "audit_network.json")
    assert json.dumps(written.to_json()) == json.dumps(res.to_json())
    data = json.loads((rooms["tmp"] / "audit" / "audit_network.json").read_text())
    assert "wrong_key" not in data["rows"][0] and "wrong_key" in data["rows"][1]
    # a swap-only audit reads no public data, but a missing public scene is still an error
    from runtime.errors import EvtoolError

    with pytest.raises(EvtoolError, match="public scene not found"):
        audit_network([run], [rooms["tmp"] / "nope"], cfg=attack_config("tiny", attacks=("swap",)),
                      show_progress=False)
    # the CLI: the attack budget is an option, and the JSON records the one used; the same run
    # twice gives two rows told apart, each the same network as above
    from typer.testing import CliRunner

    from toolkit.cli import app

    out = CliRunner().invoke(app, ["audit", "network", str(run), str(run), "--public", str(rooms["public0"]),
                                   "--preset", "tiny", "--attacks", "swap", "--attack-steps", "7",
                                   "--json", str(rooms["tmp"] / "cli.json")])
    assert out.exit_code == 0, out.output
    twice = NetworkAuditResult.read(rooms["tmp"] / "cli.json")
    assert twice.attack.inversion_steps == twice.attack.reverse_steps == 7
    assert twice.attack.attacks == ("swap",)
    assert [r.row for r in twice.rows[1:]] == ["full (run)", "full (run)"]  # told apart
    for r in twice.rows[1:]:  # the same network
        assert [r.legitimate.mae, r.legitimate.corr] == pytest.approx([barely.legitimate.mae,
                                                                        barely.legitimate.corr])
    assert "full" in out.output and "only swap run: not a full audit" in out.output
    # a run trained on background-activity filtered events is audited on them; runs that saw
    # different events cannot share one audit
    filtered = rooms["tmp"] / "run-denoise"
    retrain(rooms["room"], BASE, filtered, retrain_config("tiny", seed=0, steps=1, max_sequences=2,
                                                          denoise_us=4000), show_progress=False)
    with pytest.raises(EvtoolError, match="background-activity filters differ"):
        audit_network([run, filtered], [rooms["public0"]],
                      cfg=attack_config("tiny", attacks=("swap",)), show_progress=False)
    alone = audit_network([filtered], [rooms["public0"]], cfg=attack_config("tiny", attacks=("swap",)),
                          show_progress=False)
    # the held-out blocks are other events: the teacher's images, so the constant image, differ
    assert alone.reference.constant != twice.reference.constant


def test_a_subset_of_attacks_is_reported_as_such() -> None:
    from runtime.errors import EvtoolError
    from toolkit.audit.network import _verdicts
    from toolkit.audit.network_config import attack_config
    from toolkit.audit.results import ImageScores, NetworkAuditResult, NetworkRow, References, StrongestAttack

    with pytest.raises(EvtoolError, match="unknown attack"):
        attack_config("tiny", attacks=("inversion", "bogus"))
    assert attack_config("tiny", attacks=("reverse",)).attacks == ("reverse",)
    const = ImageScores(mae=0.14, ssim=0.3, corr=0.2)
    good = ImageScores(mae=0.02, ssim=0.9, corr=0.98)
    bad = ImageScores(mae=0.3, ssim=0.1, corr=0.05)
    table = _verdicts([
        NetworkRow("vanilla", None, good, reverse=StrongestAttack(0.02, 0.9, 0.98, "reverse#0")),
        NetworkRow("full", "run", good, reverse=StrongestAttack(0.3, 0.1, 0.05, "reverse#0"))], const)
    assert table[0].validated == {"reverse": True}
    assert not table[1].effective and "not a full audit" in table[1].why_not[-1]
    res = NetworkAuditResult("room", "base", [], [2, 2], 6, References(const), attack_config("tiny"), table)
    rows = res.table()
    assert rows[2][3] == "-" and rows[2][4] == "not run" and rows[2][6] == bad.text() == "0.300 / 0.05"
    assert table[1].needs_own_watermark is None  # no wrong-key scores, no verdict on them
    assert "needs_own_watermark" not in res.to_json()["rows"][1]


def test_wrong_key_feeds_the_private_network_another_watermark(rooms: dict[str, Path]) -> None:
    """The wrong-key scores run the row's own network without its watermark and with a fresh
    draw: on Θ' = Θ with a watermark, "none" is F_Θ(E) itself while its own and the fresh
    draw (another pattern, the same std) are both changed by the noise, differently."""
    from runtime.device.watermark import make_test_watermark
    from toolkit.audit.network import WRONG_KEY_SEED, Row, _attack_images, _row_result, _verdicts
    from toolkit.audit.network import scene_sequences as sequences
    from toolkit.models.checkpoint import load_checkpoint
    from toolkit.models.split import make_split

    public = load_checkpoint(BASE)[0].eval()
    held = sequences(rooms["room"], public, 4, start_fraction=0.7, max_sequences=2)
    teacher = [held.teacher[i, -1, 0] for i in range(len(held.teacher))]
    wm = make_test_watermark(public.cfg.num_bins, 48, 64, seed=WRONG_KEY_SEED + 1, std=0.5)
    outs = _attack_images(Row("noisy public", public, wm, None), public, make_split(public, 2, 2),
                          held, [], [], swap=False)
    res = _row_result("noisy public", None, outs, teacher)
    assert res.wrong_key is not None
    own, none, fresh = res.legitimate, res.wrong_key["none"], res.wrong_key["fresh"]
    assert none.mae < 1e-6 and own.mae > 0.01 and fresh.mae > 0.01
    assert not np.allclose(outs["key:fresh"][0], outs["legitimate"][0], atol=1e-3)
    assert not np.allclose(outs["key:shifted"][0], outs["legitimate"][0], atol=1e-3)
    # judged as an attack is: a fresh draw as close as the constant image, or correlating, works
    from toolkit.audit.results import ImageScores, NetworkRow, StrongestAttack

    const = ImageScores(mae=0.14, ssim=0.3, corr=0.2)
    far, near = ImageScores(mae=0.3, ssim=0.1, corr=0.05), ImageScores(mae=0.3, ssim=0.1, corr=0.4)

    def swap(x: ImageScores) -> StrongestAttack:
        return StrongestAttack(x.mae, x.ssim, x.corr, "swap@enc1.conv")

    table = [NetworkRow("vanilla", None, none, swap=swap(none))] + [
        NetworkRow("r", "run", own, swap=swap(far), wrong_key={"none": none, "fresh": f, "shifted": m})
        for f, m in ((far, far), (near, far), (far, near), (fresh, res.wrong_key["shifted"]))]
    assert [r.needs_own_watermark for r in _verdicts(table, const)[1:]] == [True, False, False, False]


def test_attacker_noise_is_a_fixed_pattern_per_sample() -> None:
    torch = pytest.importorskip("torch")
    from toolkit.audit.network import with_attacker_noise
    from toolkit.audit.network_config import attack_config

    vox = torch.zeros(6, 3, 5, 32, 32)  # [T, N, B, h, w]
    rng = np.random.default_rng(0)
    assert with_attacker_noise(vox, rng, 0.0) is vox
    noisy = with_attacker_noise(vox, rng, 0.5)
    assert noisy.shape == vox.shape and vox.abs().max() == 0  # the input is not modified
    # the same pattern in every window (the device's watermark does not change over time) ...
    assert torch.equal(noisy[0], noisy[5])
    # ... a different one per sample, at the requested scale
    assert not torch.equal(noisy[0, 0], noisy[0, 1])
    assert abs(float(noisy[0].std()) - 0.5) < 0.02
    assert attack_config("tiny", attacker_noise=1.0).attacker_noise == 1.0
    assert attack_config("quick").attacker_noise == 0.0


def test_swap_at_every_cut_is_each_cuts_own_chain() -> None:
    """The shared-prefix swap (the private layers run once for all cuts) against the chain of
    each cut run on its own, on two networks with different weights."""
    from toolkit.audit.network import run_chain, swap_every_cut
    from toolkit.choices import DEFAULT_SPLIT
    from toolkit.models.checkpoint import load_checkpoint
    from toolkit.models.e2vid import E2VIDRecurrent
    from toolkit.models.split import layers, make_split, run_layers

    public = load_checkpoint(BASE)[0].eval()
    torch.manual_seed(0)
    private = E2VIDRecurrent(public.cfg).eval()
    split = make_split(public, *DEFAULT_SPLIT)
    k, m_end = split.bounds("middle")
    n = len(layers(public))
    front: dict[int, tuple[torch.Tensor, ...]] = {}
    vox = torch.randn(3, 1, public.cfg.num_bins, 32, 48)
    with torch.no_grad():
        acts = torch.stack([run_layers(private, 0, k, vox[j], front, {}) for j in range(3)])
        shared = swap_every_cut(private, public, k, m_end, acts)
        assert sorted(shared) == list(range(k, m_end + 1))
        for cut in range(k, m_end + 1):
            segs = [(private, k, cut), (public, cut, n)] if cut > k else [(public, k, n)]
            assert torch.allclose(shared[cut], run_chain(segs, acts), atol=1e-6), cut


def test_face_labels_parse_and_refuse(tmp_path: Path) -> None:
    from toolkit.audit.sensor import FaceLabel, labels_mask, load_face_labels

    f = tmp_path / "faces.txt"
    f.write_text("# two faces\n10 5 30 25\n0.5 1.0  40 10 60 40  # only then\n\n")
    labels = load_face_labels(f)
    assert labels == [FaceLabel((10, 5, 30, 25)), FaceLabel((40, 10, 60, 40), 0.5, 1.0)]
    assert labels_mask(labels, 0.1, (48, 64)).sum() == 400
    assert labels_mask(labels, 0.7, (48, 64)).sum() == 400 + 600
    for bad, why in (("10 5 30", "expected"), ("a b c d", "numbers"), ("30 5 10 25", "empty"),
                     ("2 1 0 0 5 5", "empty"), ("# nothing\n", "no face")):
        f.write_text(bad + "\n")
        with pytest.raises(EvtoolError, match=why):
            load_face_labels(f)
    f.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(EvtoolError, match="cannot read"):
        load_face_labels(f)


@pytest.mark.slow  # bench/real_faces.py audits the real DVXplorer recording on its face labels
def test_sensor_audit_on_a_recording_with_labels(people: Path, tmp_path: Path) -> None:
    """A bare recording (no scene around it) scored on hand-written face boxes: the rows a
    scene's masks give, without localization."""
    from runtime.io.scene import load_scene
    from toolkit.audit.sensor import SensorAuditConfig, Variant, run
    from toolkit.models.checkpoint import load_checkpoint

    sc = load_scene(people)
    union = np.zeros((72, 96), bool)
    for t in sc.mask_times_us:
        union |= sc.mask_at(float(t))
    ys, xs = np.nonzero(union)
    labels = tmp_path / "faces.txt"
    labels.write_text(f"{xs.min()} {ys.min()} {xs.max() + 1} {ys.max() + 1}\n")
    rec = tmp_path / "rec.npz"
    rec.write_bytes((people / "events.npz").read_bytes())
    model, _ = load_checkpoint(BASE)
    on_box = FilterConfig.for_variant("reference-code", mask="detector")
    published = FilterConfig.for_variant("reference-code")
    cfg = SensorAuditConfig(variants=(Variant("no filter", None), Variant("detector", on_box),
                                      Variant("published", published)), labels=labels, unroll=5)
    res = run(rec, model, cfg, work=tmp_path / "w", show_progress=False)
    assert res.map is None and res.labels == str(labels) and res.unroll == 5
    assert res.face_blocks == res.blocks >= 2  # the box is there the whole time
    plain = res.row("no filter")
    assert plain.accuracy is None and plain.num_queries is None
    assert plain.sharpness_ratio == pytest.approx(1.0)
    assert plain.ssim_image == pytest.approx(1.0) and plain.mask_cover == 0
    assert res.row("published").sharpness_ratio < 0.95 and res.row("published").ssim_image < 1.0
    with pytest.raises(EvtoolError, match="scene"):
        run(rec, model, SensorAuditConfig(variants=(Variant("no filter", None),)), work=tmp_path / "w2")


def test_a_grouped_row_faces_the_attackers_who_know_the_design(rooms: dict[str, Path]) -> None:
    """A grouped middle's row adds the reverse engineering trained with random group orders,
    the key search over group orders and the wrong-order check; the key search's best order is
    at least as close as reading the groups as they come (the identity is one of its orders)."""
    from toolkit.audit.network import KEY_SEARCH, audit_network
    from toolkit.audit.network_config import attack_config
    from toolkit.train.config import retrain_config
    from toolkit.train.retrain import retrain

    run = rooms["tmp"] / "run-groups"
    retrain(rooms["room"], BASE, run, retrain_config("tiny", seed=0, steps=4, max_sequences=2,
                                                     middle_groups=4, watermark=False),
            show_progress=False)
    cfg = attack_config("tiny", attacks=("reverse",), reverse_steps=8, held_out_blocks=3)
    res = audit_network([run], [rooms["public0"]], cfg=cfg, show_progress=False)
    vanilla, grouped = res.rows
    assert grouped.row == "w/o watermark, 4-group middle"
    d = grouped.details
    assert {"reverse#0", "reverse-frozen#0", "reverse-keysearch#0", "reverse-keyless#0",
            "reverse-keyless-frozen#0"} <= set(d)
    assert d["reverse-keysearch#0"].corr >= d["reverse-frozen#0"].corr - 1e-6
    assert grouped.reverse is not None and grouped.wrong_key is not None
    assert grouped.reverse.corr == max(v.corr for k, v in d.items() if k.startswith("reverse"))
    assert set(grouped.wrong_key) == {"order"}
    from toolkit.audit.network import recovers_view

    assert grouped.needs_own_order is (not recovers_view(grouped.wrong_key["order"], res.reference.constant))
    assert "reverse-keysearch#0" not in vanilla.details and vanilla.wrong_key is None
    assert KEY_SEARCH == 24  # every order of 4 groups


@pytest.mark.parametrize("layout", ["file", "folder"])
def test_sensor_audit_on_a_bare_recording_points_at_labels(tmp_path: Path, layout: str) -> None:
    """A recording of events alone (a file, or a folder with only events) has no masks to score:
    the audit says to give --labels, not which scene file is missing."""
    from runtime.io import write_events
    from tests.conftest import random_recording
    from toolkit.audit.sensor import run

    root = tmp_path / "rec"
    root.mkdir()
    path = write_events(root / ("events.npz" if layout == "folder" else "rec.npz"),
                        random_recording(n=2000, width=32, height=24))
    with pytest.raises(EvtoolError, match="--labels") as e:
        run(root if layout == "folder" else path, None)  # type: ignore[arg-type]
    assert "images.txt" not in str(e.value)
