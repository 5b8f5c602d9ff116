from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from toolkit.eval_recon import affine_match, eval_recon  # noqa: E402
from toolkit.models.checkpoint import load_run  # noqa: E402
from toolkit.pretrain import _batch, _Pool, pretrain, pretrain_config, sequence_loss  # noqa: E402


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
