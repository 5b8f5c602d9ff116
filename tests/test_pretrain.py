from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from toolkit.eval.recon import affine_match, eval_recon  # noqa: E402
from toolkit.models.checkpoint import load_run  # noqa: E402
from toolkit.train.pretrain import _batch, _Pool, pretrain, pretrain_config, sequence_loss  # noqa: E402


def test_tiny_pretrain_lowers_loss_and_resumes(tmp_path: Path) -> None:
    cfg = pretrain_config("tiny", steps=16)
    # the run's own pool (no refresh in the tiny preset): the loss on it must fall
    seeds = [int(s) for s in np.random.default_rng(cfg.seed).integers(0, 2 ** 31, cfg.pool)]
    vox, target = _batch(_Pool(cfg, seeds), np.random.default_rng(9), cfg)
    torch.manual_seed(cfg.seed)
    from toolkit.models.e2vid import PRESETS, E2VIDRecurrent

    init = E2VIDRecurrent(PRESETS[cfg.model]).eval()
    with torch.no_grad():
        before = float(sequence_loss(init, vox, target))
    path = pretrain(tmp_path / "run", cfg, show_progress=False)
    model, meta = load_run(tmp_path / "run")
    assert meta["extra"]["trained_steps"] == 16
    with torch.no_grad():
        after = float(sequence_loss(model, vox, target))
    assert after < before - 0.02, (before, after)
    logs = [json.loads(x) for x in (tmp_path / "run/log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in logs] == [4, 8, 12, 16]
    # resume extends the run
    pretrain(tmp_path / "run", pretrain_config("tiny", steps=20), resume=True, show_progress=False)
    assert load_run(tmp_path / "run")[1]["extra"]["trained_steps"] == 20
    assert path.exists()


def test_affine_match_and_eval_recon_runs(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    gt = rng.random((20, 30)).astype(np.float32)
    np.testing.assert_allclose(affine_match(3 * gt - 1, gt), gt, atol=1e-5)
    from toolkit.simulator import preset_config, simulate_scene

    scene = simulate_scene(tmp_path / "s", preset_config("room", duration_s=0.6, width=64, height=48),
                           txt=False)
    res = eval_recon(scene, None)
    assert res["blocks"] >= 1
    for k in ("direct_integration", "leaky_integration"):
        assert 0 < res[k]["ssim"] <= 1 and 0 <= res[k]["mae"] < 0.5


def test_low_light_share_draws_the_low_light_dvs_from_its_own_stream() -> None:
    from runtime.errors import EvtoolError
    from toolkit.simulator.simulate import LOW_LIGHT_DVS
    from toolkit.simulator.training import LOW_LIGHT_RANGE, training_sensor

    low = 0
    for seed in range(200):
        plain, plain_illum = training_sensor(np.random.default_rng(seed), seed, 0.0)
        mixed, mixed_illum = training_sensor(np.random.default_rng(seed), seed, 0.5)
        assert plain.bandwidth_hz == 0 and plain.shot_noise_hz == 0 and 0.3 <= plain_illum <= 1
        # the recipe's own draws do not move when low-light sequences are mixed in
        assert (mixed.contrast, mixed.noise_rate_hz, mixed.hot_pixels) == (
            plain.contrast, plain.noise_rate_hz, plain.hot_pixels)
        if mixed.bandwidth_hz > 0:
            low += 1
            assert LOW_LIGHT_RANGE[0] <= mixed_illum <= LOW_LIGHT_RANGE[1]
            assert 0.5 <= mixed.bandwidth_hz / LOW_LIGHT_DVS.bandwidth_hz <= 2.0
            assert 0 <= mixed.shot_noise_hz <= 2 * LOW_LIGHT_DVS.shot_noise_hz
            assert 3e-4 <= mixed.log_eps <= 1e-2
        else:
            assert (mixed, mixed_illum) == (plain, plain_illum)
    assert 80 <= low <= 120, low  # binomial(200, 0.5): 4 sigma
    assert all(training_sensor(np.random.default_rng(s), s, 1.0)[0].shot_noise_hz > 0
               for s in range(20))
    with pytest.raises(EvtoolError, match="low_light_share"):
        training_sensor(np.random.default_rng(0), 0, 1.5)


def test_pretrain_init_starts_from_the_given_weights(tmp_path: Path) -> None:
    from runtime.errors import EvtoolError
    from toolkit.models.checkpoint import save_checkpoint
    from toolkit.models.e2vid import PRESETS, E2VIDRecurrent

    first = pretrain(tmp_path / "a", pretrain_config("tiny", steps=4), show_progress=False)
    # a zero learning rate leaves the initial weights as they are: they must be first's
    pretrain(tmp_path / "b", pretrain_config("tiny", steps=1, init=str(first), lr=0.0, lr_min=0.0,
                                             low_light_share=1.0), show_progress=False)
    a, b = load_run(tmp_path / "a")[0].state_dict(), load_run(tmp_path / "b")[0].state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert load_run(tmp_path / "b")[1]["extra"]["pretrain"]["low_light_share"] == 1.0
    fresh = E2VIDRecurrent(PRESETS["tiny"]).state_dict()
    assert not all(torch.equal(a[k], fresh[k]) for k in a)
    other = tmp_path / "small.safetensors"
    save_checkpoint(E2VIDRecurrent(PRESETS["small"]), other)
    with pytest.raises(EvtoolError, match="architecture"):
        pretrain(tmp_path / "c", pretrain_config("tiny", steps=1, init=str(other)),
                 show_progress=False)


def test_publish_base_stores_the_run_in_float16_with_its_provenance(tmp_path: Path) -> None:
    from toolkit.models.checkpoint import load_checkpoint
    from toolkit.train.pretrain import publish_base

    pretrain(tmp_path / "run", pretrain_config("tiny", steps=2), show_progress=False)
    path = publish_base(tmp_path / "run", tmp_path / "base.safetensors", name="b", produced_by="x",
                        hardware="cpu", wall_time_min=1.5)
    shipped, meta = load_checkpoint(path)
    run, run_meta = load_run(tmp_path / "run")
    assert meta["extra"] == {**run_meta["extra"], "name": "b", "produced_by": "x",
                             "hardware": "cpu", "wall_time_min": 1.5}
    got, want = shipped.state_dict(), run.state_dict()
    assert all(torch.equal(got[k], want[k].half().float()) for k in want)
    assert path.stat().st_size < 0.6 * (tmp_path / "run/model.safetensors").stat().st_size
