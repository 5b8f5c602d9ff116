"""The grouped middle (toolkit/models/groups.py): equivariant to permutations of channel
groups, in torch and in the exported ONNX middle that onnxruntime runs; and a retrain that
keeps it so."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from runtime.errors import EvtoolError  # noqa: E402
from toolkit.models.e2vid import PRESETS, E2VIDConfig, E2VIDRecurrent  # noqa: E402
from toolkit.models.groups import (  # noqa: E402
    channel_order,
    equivariance_error,
    inverse,
    permute_groups,
    project,
    tie,
    tied_convs,
    wrong_keys,
)
from toolkit.models.split import make_split  # noqa: E402


def _net(seed: int = 0, preset: str = "tiny") -> E2VIDRecurrent:
    torch.manual_seed(seed)
    return E2VIDRecurrent(PRESETS[preset]).eval()


@pytest.mark.parametrize("groups,kj", [(4, (2, 2)), (2, (2, 2)), (4, (4, 3))])
def test_a_tied_middle_commutes_with_every_group_order_and_an_ordinary_one_does_not(
        groups: int, kj: tuple[int, int]) -> None:
    net = _net()
    sp = make_split(net, *kj)
    x = torch.randn(1, 16 if kj[0] == 2 else 32, 12, 16)
    perm = np.roll(np.arange(groups), 1)
    assert equivariance_error(net, sp, groups, x, perm) > 1e-3  # random weights: no symmetry
    convs = tied_convs(net, sp, groups)
    assert {c.name for c in convs} >= {"enc2.lstm.Gates", "res0.conv1", "dec0"} if kj == (2, 2) else True
    tie(convs, groups)
    for p in [perm, np.arange(groups)[::-1].copy()]:
        assert equivariance_error(net, sp, groups, x, p, windows=3) < 1e-5  # states carried too


def test_the_projection_is_orthogonal_and_keeps_the_init_scale() -> None:
    net = _net(1)
    sp = make_split(net, 2, 2)
    convs = tied_convs(net, sp, 4)
    before = {c.name: c.conv.weight.detach().clone() for c in convs}
    tie(convs, 4)
    for c in convs:  # one block each: the entries keep the framework's init spread
        assert float(c.conv.weight.detach().std()) == pytest.approx(float(before[c.name].std()), rel=0.35)
    w = {c.name: c.conv.weight.detach().clone() for c in convs}
    project(convs, 4)  # tied weights are a fixed point
    for c in convs:
        torch.testing.assert_close(c.conv.weight.detach(), w[c.name])
    # P(v) for random v: P(P v) = P v and <v - P v, P u> = 0 for a tied u
    for c in convs:
        with torch.no_grad():
            v = torch.randn_like(c.conv.weight)
            c.conv.weight.copy_(v)
        project(convs[convs.index(c):convs.index(c) + 1], 4)
        pv = c.conv.weight.detach().clone()
        dot = float(((v - pv) * w[c.name]).sum())
        assert dot == pytest.approx(0.0, abs=1e-3 * float(v.norm() * pv.norm()))
        assert float((v - pv).norm()) > 0.1 * float(v.norm())


def test_gradients_projected_keep_a_step_on_the_tied_subspace() -> None:
    net = _net(2)
    sp = make_split(net, 2, 2)
    convs = tied_convs(net, sp, 4)
    tie(convs, 4)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    x = torch.randn(1, 5, 16, 16)
    img, _ = net(x, None)
    (img - 0.3).square().mean().backward()
    project(convs, 4, grads=True)
    opt.step()  # plain SGD on projected gradients stays tied without projecting the weights
    assert equivariance_error(net, sp, 4, torch.randn(1, 16, 8, 8), [3, 1, 0, 2]) < 1e-5


def test_what_has_no_groups_is_refused() -> None:
    net = _net()
    with pytest.raises(EvtoolError, match="no groups"):
        tied_convs(net, make_split(net, 0, 0), 4)  # the head takes the voxel bins
    with pytest.raises(EvtoolError, match="do not split into 3 groups"):
        tied_convs(net, make_split(net, 2, 2), 3)
    with pytest.raises(EvtoolError, match="at least 2"):
        tied_convs(net, make_split(net, 2, 2), 1)
    bn = E2VIDRecurrent(E2VIDConfig(base_num_channels=8, norm="BN"))
    with pytest.raises(EvtoolError, match="normalisation"):
        tied_convs(bn, make_split(bn, 2, 2), 4)


def test_group_orders() -> None:
    x = torch.arange(8.0).view(1, 8, 1, 1)
    y = permute_groups(x, [2, 0, 3, 1])  # group g of y is group perm[g] of x (2 channels each)
    assert y.flatten().tolist() == [4, 5, 0, 1, 6, 7, 2, 3]
    assert permute_groups(y, inverse([2, 0, 3, 1])).flatten().tolist() == list(range(8))
    assert channel_order([1, 0], 4).tolist() == [2, 3, 0, 1]
    rng = np.random.default_rng(0)
    every = wrong_keys(4, 23, rng)  # 4! - 1: all of them, never the identity
    assert len({tuple(p) for p in every}) == 23 and all((p != np.arange(4)).any() for p in every)
    some = wrong_keys(8, 10, rng)
    assert len({tuple(p) for p in some}) == 10 and all((p != np.arange(8)).any() for p in some)


@pytest.fixture(scope="module")
def grouped_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from toolkit.models.checkpoint import save_checkpoint
    from toolkit.simulator import preset_config, simulate_scene
    from toolkit.train.config import retrain_config
    from toolkit.train.retrain import retrain

    tmp = tmp_path_factory.mktemp("groups")
    base = _net(0)
    scene = simulate_scene(tmp / "scene", preset_config("room", duration_s=2.0, width=64, height=48,
                                                        seed=3), txt=False)
    base_path = save_checkpoint(base, tmp / "base.safetensors")
    run = tmp / "run"
    retrain(scene, base_path, run, retrain_config("tiny", seed=0, steps=8, middle_groups=4,
                                                   adv_start=0.5, watermark=False),
            show_progress=False)
    return {"tmp": tmp, "scene": scene, "run": run, "base": base_path}


def test_a_grouped_retrain_stays_equivariant_through_export(grouped_run: dict[str, Path]) -> None:
    from export.bundle import ExportSettings, export_bundles
    from runtime.bundle import load_bundle
    from runtime.device.blocks import BlockSpec
    from runtime.split_runtime import DeviceRuntime, LocalMiddle
    from toolkit.models.checkpoint import load_run, load_run_config
    from toolkit.train.retrain import reference_voxels

    run = grouped_run["run"]
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert "group_key" in log[-1] and log[-1]["group_key"] > 0  # the term ran in the second half
    assert load_run_config(run)["retrain"]["middle_groups"] == 4
    model, _ = load_run(run)
    sp = make_split(model, 2, 2)
    assert equivariance_error(model, sp, 4, torch.randn(1, 16, 12, 16), [1, 3, 0, 2], windows=3) < 1e-5
    dev, srv = export_bundles(model, grouped_run["tmp"] / "dev", grouped_run["tmp"] / "srv",
                              ExportSettings(width=64, height=48, codec="fp32",
                                             blocks=BlockSpec(unroll=4)))
    seqs, _ = reference_voxels(grouped_run["scene"], BlockSpec(unroll=4), 1.0)
    device, middle = DeviceRuntime(load_bundle(dev)), LocalMiddle(load_bundle(srv))
    wires, skips = device.fronts(list(seqs[0]))
    perm = [2, 3, 1, 0]
    order = channel_order(perm, wires[0].shape[1]).numpy()
    plain = middle.run_block(wires, every_window=True)
    keyed = middle.run_block([w[:, order] for w in wires], every_window=True)
    for a, b in zip(plain, keyed, strict=True):  # onnxruntime's middle: M(P x) = P M(x)
        np.testing.assert_allclose(b, a[:, channel_order(perm, a.shape[1]).numpy()], atol=1e-4)
    # the device reading the returned groups in its own order gets the image the run gives
    img = device.rears([k[:, np.argsort(channel_order(perm, k.shape[1]).numpy())] for k in keyed], skips)
    ref = model.reconstruct_block(torch.from_numpy(seqs[0])).numpy()
    np.testing.assert_allclose(img, ref, atol=1e-4)
