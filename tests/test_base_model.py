"""The shipped public base network (models/base-small.safetensors) is good enough to use."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

torch = pytest.importorskip("torch")

from tests.conftest import REPO  # noqa: E402

BASE = REPO / "models" / "base-small.safetensors"
LOWLIGHT = REPO / "models" / "base-small-lowlight.safetensors"


@pytest.fixture(scope="module")
def short_scenes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """1.6 s held-out scenes at 240x180 (seeds pre-training never used), shared by the tests."""
    from toolkit.simulator import preset_config, simulate_scene

    tmp = tmp_path_factory.mktemp("short")
    return {p: simulate_scene(tmp / p, preset_config(p, duration_s=1.6, seed=seed), txt=False)
            for p, seed in (("room", 4321), ("dark", 4322))}


_RECON: dict[tuple[str, str], dict[str, Any]] = {}  # (scene, model file) -> eval_recon's result


def recon(scene: Path, model_file: Path) -> dict[str, Any]:
    """eval_recon of the first 3 blocks, computed once per scene and model in this module."""
    from toolkit.eval.recon import eval_recon
    from toolkit.models.checkpoint import load_checkpoint

    key = (str(scene), str(model_file))
    if key not in _RECON:
        _RECON[key] = eval_recon(scene, load_checkpoint(model_file)[0], max_blocks=3)
    return _RECON[key]


@pytest.mark.skipif(not BASE.exists(), reason="no shipped base yet")
def test_shipped_base_beats_classical_baselines(short_scenes: dict[str, Path]) -> None:
    from toolkit.eval.recon import eval_recon
    from toolkit.models.checkpoint import load_checkpoint

    model, meta = load_checkpoint(BASE)
    assert meta["extra"]["trained_steps"] > 500
    scene = short_scenes["room"]
    res = recon(scene, BASE)
    net = res["network"]["ssim"]
    assert net > res["direct_integration"]["ssim"] + 0.05
    assert net > res["leaky_integration"]["ssim"] + 0.05
    # an untrained network of the same size does not
    from toolkit.models.e2vid import E2VIDRecurrent

    torch.manual_seed(0)
    untrained = eval_recon(scene, E2VIDRecurrent(model.cfg).eval(), max_blocks=3)["network"]["ssim"]
    assert net > untrained + 0.1


@pytest.mark.skipif(not BASE.exists(), reason="no shipped base yet")
@pytest.mark.slow  # 4-8 min: bench/event_maps.py measures this room (seed 9001); in CI `make demo`
# maps and localizes the base's reconstructions (the default run maps only integrated events)
def test_event_pipeline_with_the_base_maps_and_localizes(tmp_path: Path) -> None:
    """Reconstructions of a held-out room map in COLMAP and localize most queries."""
    from toolkit.eval.localize import evaluate
    from toolkit.models.checkpoint import load_checkpoint
    from toolkit.simulator import preset_config, simulate_scene

    model, _ = load_checkpoint(BASE)
    scene = simulate_scene(tmp_path / "room", preset_config("room", duration_s=8.0, seed=9001),
                           txt=False)
    res = evaluate(scene, model=model, mode="none", out=tmp_path / "eval")
    summary = {k: v for k, v in res.to_json().items() if k != "queries"}
    assert res.num_registered >= 0.8 * res.num_reference, summary
    assert res.num_queries >= 6
    assert res.num_localized >= 0.6 * res.num_queries, summary  # most queries localize
    # guided matching keeps these maps straight (bench/event_maps.py on this room: reference
    # cameras 1.6 cm from the ground truth and accuracy 0.875 in two runs; without it 6-16 cm
    # and 0.0-0.125). COLMAP's multithreaded mapping varies between runs, hence the margins.
    assert res.map_t_err_median_m < 0.05, summary
    assert res.accuracy >= 0.5, summary


@pytest.mark.skipif(not LOWLIGHT.exists(), reason="no shipped low-light base")
@pytest.mark.slow  # bench/base_quality.py --model models/base-small-lowlight.safetensors scores it per preset
def test_low_light_base_reconstructs_the_dark_preset_better(short_scenes: dict[str, Path]) -> None:
    """models/README.md: fine-tuned from the shipped base on half low-light-DVS sequences, it
    beats the shipped base in `dark` (the low-light DVS) and stays as good in `room`."""
    from toolkit.models.checkpoint import load_checkpoint

    _, meta = load_checkpoint(LOWLIGHT)
    assert meta["extra"]["pretrain"]["init"] == "models/base-small.safetensors"
    assert meta["extra"]["pretrain"]["low_light_share"] == 0.5
    ssim = {p: [recon(short_scenes[p], m)["network"]["ssim"] for m in (BASE, LOWLIGHT)]
            for p in ("dark", "room")}
    assert ssim["dark"][1] > ssim["dark"][0] + 0.03, ssim
    assert ssim["room"][1] > ssim["room"][0] - 0.02, ssim
