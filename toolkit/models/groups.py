"""A middle the server cannot read without the device: equivariant to permutations of channel
groups (docs/privacy.md "A middle with no order of its own").

Why: reverse engineering wins against the paper's recipe because the server holds the middle
F²_Θ', and a front and a rear trained around it on public data learn *its* language: the
middle's weights fix what each channel of its output means, so any rear trained on them reads
the device's view too. The watermark cannot change that (a convolutional network sees a fixed
iid pattern only through its statistics, docs/privacy.md).

Here every channel tensor inside the middle is cut into ``G`` groups of equal size (channel
``c`` of a tensor of ``C`` channels is in group ``c // (C / G)``) and every convolution of the
middle has the DeepSets form (Zaheer et al. 2017), per pair of segments::

    y_g = A x_g + B sum_{h != g} x_h        (A, B shared by every group g)

so permuting the groups of the middle's input permutes the groups of its output the same way,
recurrent states included (``M(P x) = P M(x)``). The middle's weights are the same for every
order: they cannot hold which group carries what. That order is the device's secret: its front
writes the groups and its rear reads them, both trained from random init with the room's
private network (any group order is as likely as any other given what the server holds). A rear
that reads the groups in another order is what an attacker gets; the retrain's group-key term
(:mod:`toolkit.train.retrain`, ``group_key_weight``) teaches Θ' to make that useless.

A *segment* is a run of channels the permutation acts on as a whole: the ConvLSTM's gate
convolution takes ``[x, h]`` (two segments) and returns ``[i, f, o, g]`` (four), each of them
cut into the same ``G`` groups. The tying is kept by projection: :func:`tie` sets the weights on
the tied subspace (at init, from one block each, so the init scale is the framework's), and
:func:`project` is the orthogonal projection (the mean of the blocks that must be equal),
applied to the gradients before and to the weights after each optimizer step.

The exported middle is an ordinary E2VID middle (the ONNX graph does not change); the tying is a
property of its weights, which :func:`equivariance_error` checks.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from runtime.errors import EvtoolError
from toolkit.models.e2vid import E2VIDRecurrent, RecurrentConvLayer, UpsampleConvLayer
from toolkit.models.split import Layer, Split


@dataclass(frozen=True)
class TiedConv:
    """One convolution of the middle and how its channels are cut (segment sizes)."""

    name: str
    conv: nn.Conv2d | nn.ConvTranspose2d
    out_segments: tuple[int, ...]
    in_segments: tuple[int, ...]


def _conv(module: nn.Module, name: str) -> nn.Conv2d | nn.ConvTranspose2d:
    c = getattr(module, name)
    assert isinstance(c, nn.Conv2d | nn.ConvTranspose2d)
    return c


def _layer_convs(model: E2VIDRecurrent, layer: Layer
                 ) -> list[tuple[str, nn.Conv2d | nn.ConvTranspose2d, tuple[int, ...], tuple[int, ...]]]:
    u = model.unetrecurrent
    if layer.kind in ("conv", "lstm", "gru"):
        enc = u.encoders[layer.index]
        assert isinstance(enc, RecurrentConvLayer)
        if layer.kind == "conv":
            c = enc.conv.conv2d
            return [(layer.name, c, (c.out_channels,), (c.in_channels,))]
        rb = enc.recurrent_block
        hid = int(rb.hidden_size)
        names = ("Gates",) if layer.kind == "lstm" else ("reset_gate", "update_gate", "out_gate")
        outs = (hid,) * 4 if layer.kind == "lstm" else (hid,)
        return [(f"{layer.name}.{n}", _conv(rb, n), outs, (_conv(rb, n).in_channels - hid, hid))
                for n in names]
    if layer.kind == "res":
        res = u.resblocks[layer.index]
        return [(f"{layer.name}.{n}", _conv(res, n), (_conv(res, n).out_channels,),
                 (_conv(res, n).in_channels,)) for n in ("conv1", "conv2")]
    if layer.kind == "dec":
        d = u.decoders[layer.index]
        dc = _conv(d, "conv2d" if isinstance(d, UpsampleConvLayer) else "transposed_conv2d")
        return [(layer.name, dc, (dc.out_channels,), (dc.in_channels,))]
    raise EvtoolError(f"layer {layer.name} cannot be in a grouped middle: its channels are the "
                      "voxel bins or the image, which have no groups (move the cut)")


def tied_convs(model: E2VIDRecurrent, split: Split, groups: int) -> list[TiedConv]:
    """Every convolution of ``split``'s middle, checked for ``groups`` (refused with the reason)."""
    if groups < 2:
        raise EvtoolError(f"a grouped middle needs at least 2 groups, got {groups}")
    if model.cfg.norm is not None:
        raise EvtoolError(f"a grouped middle needs a network without normalisation layers "
                          f"(this one has {model.cfg.norm})")
    out: list[TiedConv] = []
    for layer in split.middle:
        for name, conv, outs, ins in _layer_convs(model, layer):
            bad = [s for s in outs + ins if s % groups]
            if bad:
                raise EvtoolError(f"{name}: {bad[0]} channels do not split into {groups} groups")
            out.append(TiedConv(name, conv, outs, ins))
    return out


def _weight_view(conv: nn.Conv2d | nn.ConvTranspose2d, w: Tensor) -> Tensor:
    """The weight as [out, in, kh, kw] (a transposed convolution stores [in, out, ...])."""
    return w.transpose(0, 1) if isinstance(conv, nn.ConvTranspose2d) else w


def _tied_block(blk: Tensor, groups: int, from_first: bool) -> Tensor:
    """``blk`` [G, co, G, ci, kh, kw] -> the tied block: diagonal A, off-diagonal B."""
    if from_first:
        a, b = blk[0, :, 0], blk[0, :, 1]
    else:
        d = torch.diagonal(blk, dim1=0, dim2=2)  # [co, ci, kh, kw, G]
        a = d.mean(-1)
        b = (blk.sum((0, 2)) - d.sum(-1)) / (groups * (groups - 1))
    eye = torch.eye(groups, dtype=blk.dtype).view(groups, 1, groups, 1, 1, 1)
    return eye * a[None, :, None] + (1 - eye) * b[None, :, None]


def _tie_tensor(tc: TiedConv, w: Tensor, groups: int, from_first: bool) -> None:
    wv = _weight_view(tc.conv, w)
    kh, kw = wv.shape[2:]
    o0 = 0
    for so in tc.out_segments:
        i0 = 0
        for si in tc.in_segments:
            blk = wv[o0:o0 + so, i0:i0 + si].reshape(groups, so // groups, groups, si // groups, kh, kw)
            wv[o0:o0 + so, i0:i0 + si] = _tied_block(blk, groups, from_first).reshape(so, si, kh, kw)
            i0 += si
        o0 += so


def _tie_bias(tc: TiedConv, b: Tensor, groups: int, from_first: bool) -> None:
    o0 = 0
    for so in tc.out_segments:
        seg = b[o0:o0 + so].view(groups, so // groups)
        rep = seg[0].clone() if from_first else seg.mean(0)
        b[o0:o0 + so] = rep.repeat(groups)
        o0 += so


@torch.no_grad()
def tie(convs: list[TiedConv], groups: int) -> None:
    """Put freshly initialised weights on the tied subspace, one block each (the init's scale)."""
    for tc in convs:
        _tie_tensor(tc, tc.conv.weight.data, groups, from_first=True)
        if tc.conv.bias is not None:
            _tie_bias(tc, tc.conv.bias.data, groups, from_first=True)


@torch.no_grad()
def project(convs: list[TiedConv], groups: int, grads: bool = False) -> None:
    """The orthogonal projection onto the tied subspace of the weights (or their gradients)."""
    for tc in convs:
        w = tc.conv.weight.grad if grads else tc.conv.weight.data
        if w is not None:
            _tie_tensor(tc, w, groups, from_first=False)
        b = tc.conv.bias
        if b is not None:
            bb = b.grad if grads else b.data
            if bb is not None:
                _tie_bias(tc, bb, groups, from_first=False)


def channel_order(perm: np.ndarray | list[int], channels: int) -> Tensor:
    """Channel indices that put group ``perm[g]`` of a ``channels``-channel tensor at group g."""
    groups = len(perm)
    size = channels // groups
    return torch.as_tensor((np.asarray(perm)[:, None] * size + np.arange(size)).reshape(-1))


def permute_groups(x: Tensor, perm: np.ndarray | list[int]) -> Tensor:
    """``x`` [N, C, ...] with its channel groups reordered: group g of the result is group
    ``perm[g]`` of ``x``."""
    return x.index_select(1, channel_order(perm, x.shape[1]).to(x.device))


def inverse(perm: np.ndarray | list[int]) -> np.ndarray:
    return np.argsort(np.asarray(perm))


def wrong_keys(groups: int, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """``n`` group orders other than the identity: every one when there are few (G! - 1 <= n),
    else distinct random draws."""
    ident = np.arange(groups)
    total = int(np.prod(np.arange(1, groups + 1)))
    if total - 1 <= n:
        return [np.array(p) for p in itertools.permutations(range(groups)) if list(p) != list(ident)]
    seen: set[tuple[int, ...]] = {tuple(ident)}
    out: list[np.ndarray] = []
    while len(out) < n:
        p = rng.permutation(groups)
        if tuple(p) not in seen:
            seen.add(tuple(p))
            out.append(p)
    return out


def random_wrong_key(groups: int, rng: np.random.Generator) -> np.ndarray:
    """One random group order other than the identity."""
    while True:
        p = rng.permutation(groups)
        if (p != np.arange(groups)).any():
            return p


def equivariance_error(model: E2VIDRecurrent, split: Split, groups: int, x: Tensor,
                       perm: np.ndarray | list[int], windows: int = 2) -> float:
    """max |M(P x) - P M(x)| over ``windows`` windows of the middle (states carried): 0 up to
    float rounding for a grouped middle, O(1) for an ordinary one."""
    from toolkit.models.split import run_layers

    lo, hi = split.bounds("middle")
    sa: dict[int, tuple[Tensor, ...]] = {}
    sb: dict[int, tuple[Tensor, ...]] = {}
    err = 0.0
    with torch.no_grad():
        for _ in range(windows):
            a = run_layers(model, lo, hi, permute_groups(x, perm), sa, {})
            b = permute_groups(run_layers(model, lo, hi, x, sb, {}), perm)
            err = max(err, float((a - b).abs().max()))
    return err
