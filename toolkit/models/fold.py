"""E2VID's decoder step (×2 bilinear upsample, then a k×k convolution) folded into one
convolution at the input's resolution, for export.

Bilinear upsampling with ``align_corners=False`` is linear with fixed weights (0.75 / 0.25, the
edge replicated), so each of the four output phases (even/odd row × even/odd column) is a
convolution of the *input* with an S×S kernel (S = 4 for k = 5) made of the conv's weights and
the bilinear weights: one convolution with 4·C_out channels over the replicate-padded input,
then the phases interleaved. That is the same function with 4·S² / (4·k²) = 64 / 100 of the
multiply-accumulates for k = 5, and no full-resolution upsampled tensor in memory.

Exact except in floating-point rounding: at the outer h = k // 2 output rows and columns the
original convolution pads the *upsampled* image with zeros, which the folded form cannot see;
those strips are recomputed the original way from the h + 1 input rows (columns) they depend
on, at a cost of about 4·h / (2·N) of the layer. ``tests/test_export.py`` checks the folded layer
against the original on odd and even sizes.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from toolkit.models.e2vid import E2VIDRecurrent, UpsampleConvLayer


def phase_weights(k: int) -> tuple[list[np.ndarray], list[int], int]:
    """For output phase r (0: even, 1: odd) of a ×2 bilinear upsample followed by a k-tap
    convolution (padding k // 2): ``W[r]`` [k, S] maps the conv taps onto the S input samples
    starting at offset ``lo[r]`` from the output's source index p (output 2p + r)."""
    h = k // 2
    taps: list[dict[int, np.ndarray]] = []
    for r in (0, 1):
        d: dict[int, np.ndarray] = {}
        for a in range(k):
            n, odd = divmod(r + a - h, 2)  # the tap reads U[2p + r + a - h]
            for off, wgt in (((n, 0.75), (n + 1, 0.25)) if odd else ((n, 0.75), (n - 1, 0.25))):
                d.setdefault(off, np.zeros(k))[a] += wgt
        taps.append(d)
    lo = [min(d) for d in taps]
    size = max(max(d) - min(d) + 1 for d in taps)
    mats = []
    for r, d in enumerate(taps):
        m = np.zeros((k, size))
        for off, v in d.items():
            m[:, off - lo[r]] = v
        mats.append(m)
    return mats, lo, size


def _edge_pad(x: Tensor, dim: int, lo: int, hi: int) -> Tensor:
    """Replicate padding along ``dim`` by concatenation (F.pad's replicate mode exports its
    pads as computed tensors, which hides every later shape from the ONNX exporter)."""
    first, last = x.narrow(dim, 0, 1), x.narrow(dim, x.shape[dim] - 1, 1)
    return torch.cat([first] * lo + [x] + [last] * hi, dim)


def _zero_pad(x: Tensor, pads: tuple[int, int, int, int]) -> Tensor:
    """Zero padding (left, right, top, bottom) by concatenation, for the same reason."""
    left, right, top, bottom = pads
    b, c, n, m = (int(v) for v in x.shape)
    z = x.new_zeros
    x = torch.cat([t for t in (z(b, c, n, left), x, z(b, c, n, right)) if t.shape[3]], 3)
    m = m + left + right
    return torch.cat([t for t in (z(b, c, top, m), x, z(b, c, bottom, m)) if t.shape[2]], 2)


class FoldedUpsampleConvLayer(nn.Module):
    """:class:`~toolkit.models.e2vid.UpsampleConvLayer` computed without the upsampled tensor."""

    folded: Tensor  # [4 C_out, C_in, S, S]: the four phases' kernels (a buffer)

    def __init__(self, layer: UpsampleConvLayer) -> None:
        super().__init__()
        conv = layer.conv2d
        k = conv.kernel_size[0]
        if conv.kernel_size != (k, k) or conv.padding != (k // 2, k // 2) or conv.stride != (1, 1) \
                or conv.dilation != (1, 1) or conv.groups != 1:
            raise ValueError("only square, 'same'-padded, stride-1 convolutions fold")
        self.k, self.h = k, k // 2
        self.conv2d = conv  # the original, for the border strips
        self.norm = layer.norm
        if layer.norm in ("BN", "IN"):
            self.norm_layer = layer.norm_layer
        mats, lo, size = phase_weights(k)
        w = conv.weight.detach().double().numpy()
        kernels = [np.einsum("oiab,as,bt->oist", w, mats[ry], mats[rx])
                   for ry in (0, 1) for rx in (0, 1)]
        self.register_buffer("folded", torch.from_numpy(np.concatenate(kernels)).float())
        self.lo, self.size = lo, size
        self.pad_lo = max(0, -min(lo))
        self.pad_hi = max(0, max(lo[r] + size - 1 for r in (0, 1)))

    def _strip(self, x: Tensor, rows: bool, first: bool) -> Tensor:
        """The exact outputs of the h outer rows (or columns) on one side, the original way."""
        h = self.h
        n = int(x.shape[2] if rows else x.shape[3])
        idx = slice(0, h + 1) if first else slice(n - h - 1, n)
        part = x[:, :, idx, :] if rows else x[:, :, :, idx]
        up = F.interpolate(part, scale_factor=2, mode="bilinear", align_corners=False)
        keep = slice(0, 2 * h) if first else slice(2, 2 * h + 2)  # the rows the strip gets right
        up = up[:, :, keep, :] if rows else up[:, :, :, keep]
        pads = ((h, h, h, 0) if first else (h, h, 0, h)) if rows else \
            ((h, 0, h, h) if first else (0, h, h, h))
        return F.conv2d(_zero_pad(up, pads), self.conv2d.weight)

    def forward(self, x: Tensor) -> Tensor:
        # constants in the exported graph: its sizes are fixed, and a static reshape keeps every
        # shape known to the exporter (the device's rear runs one window at a time)
        b, n, m = int(x.shape[0]), int(x.shape[2]), int(x.shape[3])
        h, c = self.h, self.conv2d.out_channels
        if n <= h or m <= h:
            raise ValueError(f"input {n}x{m} too small to fold a {self.k}x{self.k} decoder")
        xp = _edge_pad(_edge_pad(x, 2, self.pad_lo, self.pad_hi), 3, self.pad_lo, self.pad_hi)
        z = F.conv2d(xp, self.folded)
        phases = []
        for i, (ry, rx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
            y0, x0 = self.lo[ry] + self.pad_lo, self.lo[rx] + self.pad_lo
            phases.append(z[:, i * c:(i + 1) * c, y0:y0 + n, x0:x0 + m])
        # channel c·4 + ry·2 + rx -> pixel (2p + ry, 2q + rx): DepthToSpace in ONNX
        y = F.pixel_shuffle(torch.stack(phases, 2).reshape(b, 4 * c, n, m), 2)
        top, bottom = self._strip(x, True, True), self._strip(x, True, False)
        left, right = self._strip(x, False, True), self._strip(x, False, False)
        centre = torch.cat([top[..., h:2 * m - h], y[:, :, h:2 * n - h, h:2 * m - h],
                            bottom[..., h:2 * m - h]], 2)
        out = torch.cat([left, centre, right], 3)
        if self.conv2d.bias is not None:
            out = out + self.conv2d.bias.view(1, -1, 1, 1)
        if self.norm in ("BN", "IN"):
            out = self.norm_layer(out)
        return torch.relu(out)


def fold_decoders(model: E2VIDRecurrent) -> E2VIDRecurrent:
    """A copy of ``model`` whose upsample-conv decoders are folded (same function, fewer MACs)."""
    out = copy.deepcopy(model).eval()
    for name, mod in list(out.named_modules()):
        if isinstance(mod, UpsampleConvLayer):
            parent = out.get_submodule(name.rsplit(".", 1)[0]) if "." in name else out
            child = name.rsplit(".", 1)[-1]
            folded = FoldedUpsampleConvLayer(mod)
            if isinstance(parent, nn.ModuleList):
                parent[int(child)] = folded
            else:
                setattr(parent, child, folded)
    return out
