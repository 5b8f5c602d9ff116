from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from runtime.errors import EvtoolError  # noqa: E402
from toolkit.models.checkpoint import load_checkpoint, save_checkpoint, save_published_layout  # noqa: E402
from toolkit.models.e2vid import E2VIDConfig, E2VIDRecurrent, Padding  # noqa: E402
from toolkit.models.split import PartModule, layers, make_split  # noqa: E402

TINY = E2VIDConfig(base_num_channels=8)


def _model(cfg: E2VIDConfig = TINY, seed: int = 0) -> E2VIDRecurrent:
    torch.manual_seed(seed)
    m = E2VIDRecurrent(cfg).eval()
    if cfg.norm == "BN":  # non-trivial running statistics
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.uniform_(-0.1, 0.1)
                mod.running_var.uniform_(0.5, 1.5)
    return m


PUBLISHED_KEYS = [  # E2VID_lightweight.pth.tar (convlstm, 3 encoders, 2 res blocks, BN)
    "unetrecurrent.head.conv2d.weight", "unetrecurrent.head.conv2d.bias",
    "unetrecurrent.encoders.0.conv.conv2d.weight",
    "unetrecurrent.encoders.0.conv.norm_layer.running_mean",
    "unetrecurrent.encoders.0.recurrent_block.Gates.weight",
    "unetrecurrent.encoders.2.recurrent_block.Gates.bias",
    "unetrecurrent.resblocks.1.conv2.weight", "unetrecurrent.resblocks.0.bn1.running_var",
    "unetrecurrent.decoders.0.transposed_conv2d.weight", "unetrecurrent.pred.conv2d.weight",
    "unetrecurrent.pred.norm_layer.weight",
]


def test_published_layout_keys_and_shapes() -> None:
    cfg = E2VIDConfig(num_bins=5, recurrent_block_type="convlstm", num_encoders=3,
                      base_num_channels=32, num_residual_blocks=2, use_upsample_conv=False,
                      norm="BN")
    sd = E2VIDRecurrent(cfg).state_dict()
    for k in PUBLISHED_KEYS:
        assert k in sd, k
    assert tuple(sd["unetrecurrent.head.conv2d.weight"].shape) == (32, 5, 5, 5)
    assert tuple(sd["unetrecurrent.encoders.0.recurrent_block.Gates.weight"].shape) == (256, 128, 3, 3)
    assert tuple(sd["unetrecurrent.decoders.0.transposed_conv2d.weight"].shape) == (256, 128, 5, 5)
    n_params = sum(p.numel() for p in E2VIDRecurrent(cfg).parameters())
    assert 10e6 < n_params < 11e6  # E2VID: ~10.7 M parameters


def test_load_published_layout_and_refusals(tmp_path: Path) -> None:
    cfg = E2VIDConfig(base_num_channels=8, norm="BN", use_upsample_conv=False)
    m = _model(cfg)
    p = save_published_layout(m, tmp_path / "E2VID_like.pth.tar")
    loaded, meta = load_checkpoint(p)
    assert meta["arch"] == "E2VIDRecurrent" and meta["model"]["norm"] == "BN"
    x = torch.randn(1, 5, 16, 24)
    np.testing.assert_allclose(loaded(x)[0].detach().numpy(), m(x)[0].detach().numpy(), atol=1e-6)
    sd = m.state_dict()
    bad = dict(sd)
    del bad["unetrecurrent.pred.conv2d.weight"]
    torch.save({"arch": "E2VIDRecurrent", "model": cfg.to_dict(), "state_dict": bad}, tmp_path / "a.pth")
    with pytest.raises(EvtoolError, match="unetrecurrent.pred.conv2d.weight"):
        load_checkpoint(tmp_path / "a.pth")
    bad = dict(sd)
    bad["unetrecurrent.head.conv2d.weight"] = torch.zeros(8, 5, 3, 3)
    torch.save({"arch": "E2VIDRecurrent", "model": cfg.to_dict(), "state_dict": bad}, tmp_path / "b.pth")
    with pytest.raises(EvtoolError, match=r"head.conv2d.weight.*shape"):
        load_checkpoint(tmp_path / "b.pth")
    # a file that needs full unpickling is refused, with the opt-in named
    torch.save({"arch": "E2VIDRecurrent", "model": cfg.to_dict(), "state_dict": sd,
                "extra": Path("x")}, tmp_path / "c.pth")
    with pytest.raises(EvtoolError, match="unsafe-load"):
        load_checkpoint(tmp_path / "c.pth")
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        load_checkpoint(tmp_path / "c.pth", allow_unsafe=True)


def test_safetensors_roundtrip(tmp_path: Path) -> None:
    m = _model()
    p = save_checkpoint(m, tmp_path / "m.safetensors", extra={"steps": 3})
    loaded, meta = load_checkpoint(p)
    assert meta["extra"] == {"steps": 3}
    for (k, a), b in zip(m.state_dict().items(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b), k


def test_inference_conventions() -> None:
    m = _model()
    vox = torch.randn(4, 5, 45, 61)
    img = m.reconstruct_block(vox)
    assert img.shape == (45, 61) and 0 <= float(img.min()) and float(img.max()) <= 1
    pad = Padding.for_size(61, 45, 8)
    assert (pad.padded_width, pad.padded_height) == (64, 48)
    # the state resets at each block: the same block gives the same image
    assert torch.equal(m.reconstruct_block(vox), img)


def test_layer_list() -> None:
    names = [layer.name for layer in layers(_model())]
    assert names == ["head", "enc0.conv", "enc0.lstm", "enc1.conv", "enc1.lstm", "enc2.conv",
                     "enc2.lstm", "res0", "res1", "dec0", "dec1", "dec2", "pred"]


@pytest.mark.parametrize("cfg", [TINY, E2VIDConfig(base_num_channels=8, recurrent_block_type="convgru",
                                                   norm="BN", use_upsample_conv=False)])
@pytest.mark.parametrize(("k", "j"), [(2, 2), (0, 0), (1, 1), (3, 2), (4, 3), (0, 1), (1, 2), (3, 3)])
def test_split_parts_equal_full_network(cfg: E2VIDConfig, k: int, j: int) -> None:
    m = _model(cfg)
    sp = make_split(m, k, j)
    parts = {p: PartModule(m, sp, p) for p in ("front", "middle", "rear")}
    vox = torch.randn(5, 5, 16, 24)
    with torch.no_grad():
        states = None
        st = {p: [torch.zeros(s) for s in _shapes(m, sp, p, 24, 16)] for p in parts}
        for t in range(5):
            ref, states = m(vox[t:t + 1], states)
            fo = parts["front"](vox[t:t + 1], *st["front"])
            n_skip = len(sp.device_skips)
            wire, skips, st["front"] = fo[0], fo[1:1 + n_skip], list(fo[1 + n_skip:])
            mo = parts["middle"](wire, *st["middle"])
            st["middle"] = list(mo[1:])
            ro = parts["rear"](mo[0], *skips, *st["rear"])
            st["rear"] = list(ro[1:])
            torch.testing.assert_close(ro[0], ref, atol=1e-6, rtol=0)


def _shapes(m: E2VIDRecurrent, sp, part: str, w: int, h: int) -> list[tuple[int, ...]]:  # type: ignore[no-untyped-def]
    from toolkit.models.split import state_shapes

    return list(state_shapes(m, sp, part, w, h).values())


@pytest.mark.parametrize(("k", "j", "why"), [
    (13, 0, "at least one"), (7, 6, "at least one"), (12, 0, "two tensors"), (0, 2, "not the first"),
    (5, 1, "two tensors"), (2, 0, "two tensors"),
    (2, 4, "not the first rear layer"), (-1, 2, ">= 0")])
def test_invalid_splits_refused(k: int, j: int, why: str) -> None:
    with pytest.raises(EvtoolError, match=why):
        make_split(_model(), k, j)
