"""E2VID's recurrent UNet (Rebecq et al., TPAMI 2019), with the published parameter names.

Module and attribute names follow the published code (``unetrecurrent.head.conv2d``,
``unetrecurrent.encoders.{i}.conv.conv2d``, ``...recurrent_block.Gates``, ``resblocks.{i}.conv1``,
``decoders.{i}.conv2d`` / ``transposed_conv2d``, ``pred.conv2d``, ``norm_layer``, ``bn1``/``bn2``),
so a published ``E2VID_lightweight.pth.tar`` state dict loads unchanged; its ``model`` config
decides the shape (:class:`E2VIDConfig`).

Besides ``forward`` the network is exposed as an ordered list of layers (DESIGN §3)::

    head, enc0.conv, enc0.lstm, ..., enc{n-1}.conv, enc{n-1}.lstm, res0, ..., dec0, ..., dec{n-1}, pred

which :mod:`toolkit.models.split` cuts into front / middle / rear parts.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

State = tuple[Tensor, Tensor] | Tensor  # ConvLSTM: (hidden, cell); ConvGRU: hidden


@dataclass(frozen=True)
class E2VIDConfig:
    """The ``model`` dict of an E2VID checkpoint (same keys, same defaults)."""

    num_bins: int = 5
    skip_type: str = "sum"
    recurrent_block_type: str = "convlstm"
    num_encoders: int = 3
    base_num_channels: int = 32
    num_residual_blocks: int = 2
    use_upsample_conv: bool = True
    norm: str | None = None

    def __post_init__(self) -> None:
        if self.skip_type != "sum":
            raise ValueError("only skip_type='sum' is supported (the published E2VID models)")
        if self.recurrent_block_type not in ("convlstm", "convgru"):
            raise ValueError(f"recurrent_block_type must be convlstm or convgru, "
                             f"got {self.recurrent_block_type!r}")
        if self.norm not in (None, "BN", "IN"):
            raise ValueError(f"norm must be None, 'BN' or 'IN', got {self.norm!r}")
        if self.num_encoders < 1 or self.base_num_channels < 1 or self.num_bins < 1:
            raise ValueError("num_encoders, base_num_channels and num_bins must be >= 1")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> E2VIDConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown E2VID config keys: {', '.join(sorted(unknown))}")
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def pad_multiple(self) -> int:
        return 2 ** self.num_encoders


PRESETS: dict[str, E2VIDConfig] = {
    "tiny": E2VIDConfig(base_num_channels=8),
    "small": E2VIDConfig(base_num_channels=16),
    "e2vid": E2VIDConfig(base_num_channels=32),  # E2VID (lightweight) size
}


# ---- E2VID's submodules (names as published) ------------------------------------------------


def _norm_layer(norm: str, channels: int) -> nn.Module:
    """E2VID's normalisation layers ('BN' / 'IN', the latter with running statistics)."""
    if norm == "BN":
        return nn.BatchNorm2d(channels)
    return nn.InstanceNorm2d(channels, track_running_stats=True)


class ConvLayer(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 padding: int = 0, activation: str | None = "relu", norm: str | None = None
                 ) -> None:
        super().__init__()
        self.conv2d = nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding,
                                bias=norm != "BN")
        self.activation = activation
        self.norm = norm
        if norm in ("BN", "IN"):
            self.norm_layer = _norm_layer(norm, out_channels)

    def forward(self, x: Tensor) -> Tensor:
        out = self.conv2d(x)
        if self.norm in ("BN", "IN"):
            out = self.norm_layer(out)
        return torch.relu(out) if self.activation == "relu" else out


class TransposedConvLayer(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, padding: int = 0,
                 norm: str | None = None) -> None:
        super().__init__()
        self.transposed_conv2d = nn.ConvTranspose2d(in_channels, out_channels, kernel_size,
                                                    stride=2, padding=padding, output_padding=1,
                                                    bias=norm != "BN")
        self.norm = norm
        if norm in ("BN", "IN"):
            self.norm_layer = _norm_layer(norm, out_channels)

    def forward(self, x: Tensor) -> Tensor:
        out = self.transposed_conv2d(x)
        if self.norm in ("BN", "IN"):
            out = self.norm_layer(out)
        return torch.relu(out)


class UpsampleConvLayer(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, padding: int = 0,
                 norm: str | None = None) -> None:
        super().__init__()
        self.conv2d = nn.Conv2d(in_channels, out_channels, kernel_size, 1, padding,
                                bias=norm != "BN")
        self.norm = norm
        if norm in ("BN", "IN"):
            self.norm_layer = _norm_layer(norm, out_channels)

    def forward(self, x: Tensor) -> Tensor:
        up = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
        out = self.conv2d(up)
        if self.norm in ("BN", "IN"):
            out = self.norm_layer(out)
        return torch.relu(out)


class ResidualBlock(nn.Module):
    def __init__(self, channels: int, norm: str | None = None) -> None:
        super().__init__()
        bias = norm != "BN"
        self.conv1 = nn.Conv2d(channels, channels, 3, 1, 1, bias=bias)
        self.norm = norm
        if norm == "BN":
            self.bn1: nn.Module = nn.BatchNorm2d(channels)
            self.bn2: nn.Module = nn.BatchNorm2d(channels)
        elif norm == "IN":
            self.bn1 = nn.InstanceNorm2d(channels)
            self.bn2 = nn.InstanceNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, 1, 1, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        out = self.conv1(x)
        if self.norm in ("BN", "IN"):
            out = self.bn1(out)
        out = torch.relu(out)
        out = self.conv2(out)
        if self.norm in ("BN", "IN"):
            out = self.bn2(out)
        return torch.relu(out + x)


class ConvLSTM(nn.Module):
    def __init__(self, input_size: int, hidden_size: int, kernel_size: int) -> None:
        super().__init__()
        self.hidden_size = hidden_size
        self.Gates = nn.Conv2d(input_size + hidden_size, 4 * hidden_size, kernel_size,
                               padding=kernel_size // 2)

    def zero_state(self, x: Tensor) -> tuple[Tensor, Tensor]:
        z = x.new_zeros((x.shape[0], self.hidden_size, x.shape[2], x.shape[3]))
        return z, z

    def forward(self, x: Tensor, prev_state: tuple[Tensor, Tensor] | None
                ) -> tuple[Tensor, Tensor]:
        hidden, cell = prev_state if prev_state is not None else self.zero_state(x)
        gates = self.Gates(torch.cat((x, hidden), 1))
        in_gate, remember_gate, out_gate, cell_gate = gates.chunk(4, 1)
        cell = torch.sigmoid(remember_gate) * cell + torch.sigmoid(in_gate) * torch.tanh(cell_gate)
        hidden = torch.sigmoid(out_gate) * torch.tanh(cell)
        return hidden, cell


class ConvGRU(nn.Module):
    def __init__(self, input_size: int, hidden_size: int, kernel_size: int) -> None:
        super().__init__()
        self.hidden_size = hidden_size
        pad = kernel_size // 2
        self.reset_gate = nn.Conv2d(input_size + hidden_size, hidden_size, kernel_size, padding=pad)
        self.update_gate = nn.Conv2d(input_size + hidden_size, hidden_size, kernel_size, padding=pad)
        self.out_gate = nn.Conv2d(input_size + hidden_size, hidden_size, kernel_size, padding=pad)
        for conv in (self.reset_gate, self.update_gate, self.out_gate):
            nn.init.orthogonal_(conv.weight)
            assert conv.bias is not None
            nn.init.constant_(conv.bias, 0.0)

    def zero_state(self, x: Tensor) -> Tensor:
        return x.new_zeros((x.shape[0], self.hidden_size, x.shape[2], x.shape[3]))

    def forward(self, x: Tensor, prev_state: Tensor | None) -> Tensor:
        h = prev_state if prev_state is not None else self.zero_state(x)
        stacked = torch.cat([x, h], 1)
        update = torch.sigmoid(self.update_gate(stacked))
        reset = torch.sigmoid(self.reset_gate(stacked))
        out = torch.tanh(self.out_gate(torch.cat([x, h * reset], 1)))
        return h * (1 - update) + out * update


class RecurrentConvLayer(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int,
                 padding: int, recurrent_block_type: str, norm: str | None) -> None:
        super().__init__()
        self.recurrent_block_type = recurrent_block_type
        self.conv = ConvLayer(in_channels, out_channels, kernel_size, stride, padding, "relu", norm)
        block = ConvLSTM if recurrent_block_type == "convlstm" else ConvGRU
        self.recurrent_block = block(out_channels, out_channels, 3)

    def step(self, x: Tensor, prev_state: State | None) -> tuple[Tensor, State]:
        """The recurrent half alone (layer ``enc{i}.lstm``): conv output -> hidden, state."""
        state = self.recurrent_block(x, prev_state)
        return (state[0] if isinstance(state, tuple) else state), state

    def forward(self, x: Tensor, prev_state: State | None) -> tuple[Tensor, State]:
        return self.step(self.conv(x), prev_state)


class UNetRecurrent(nn.Module):
    def __init__(self, cfg: E2VIDConfig) -> None:
        super().__init__()
        self.cfg = cfg
        base, n = cfg.base_num_channels, cfg.num_encoders
        self.head = ConvLayer(cfg.num_bins, base, kernel_size=5, stride=1, padding=2)
        self.encoders = nn.ModuleList([
            RecurrentConvLayer(base * 2 ** i, base * 2 ** (i + 1), 5, 2, 2,
                               cfg.recurrent_block_type, cfg.norm) for i in range(n)])
        top = base * 2 ** n
        self.resblocks = nn.ModuleList([ResidualBlock(top, cfg.norm)
                                        for _ in range(cfg.num_residual_blocks)])
        dec_in = [base * 2 ** (i + 1) for i in reversed(range(n))]
        if cfg.use_upsample_conv:
            self.decoders = nn.ModuleList([UpsampleConvLayer(c, c // 2, 5, padding=2, norm=cfg.norm)
                                           for c in dec_in])
        else:
            self.decoders = nn.ModuleList([TransposedConvLayer(c, c // 2, 5, padding=2, norm=cfg.norm)
                                           for c in dec_in])
        self.pred = ConvLayer(base, 1, 1, activation=None, norm=cfg.norm)

    def forward(self, x: Tensor, prev_states: list[State | None] | None = None
                ) -> tuple[Tensor, list[State]]:
        x = self.head(x)
        head = x
        prev = prev_states if prev_states is not None else [None] * len(self.encoders)
        blocks, states = [], []
        for enc, st in zip(self.encoders, prev, strict=True):
            x, s = enc(x, st)
            blocks.append(x)
            states.append(s)
        for res in self.resblocks:
            x = res(x)
        for i, dec in enumerate(self.decoders):
            x = dec(x + blocks[len(self.encoders) - i - 1])
        return torch.sigmoid(self.pred(x + head)), states


class E2VIDRecurrent(nn.Module):
    """The published top-level module: ``state_dict`` keys start with ``unetrecurrent.``."""

    def __init__(self, cfg: E2VIDConfig | dict[str, Any]) -> None:
        super().__init__()
        self.cfg = cfg if isinstance(cfg, E2VIDConfig) else E2VIDConfig.from_dict(cfg)
        self.unetrecurrent = UNetRecurrent(self.cfg)

    def forward(self, voxel: Tensor, prev_states: list[State | None] | None = None
                ) -> tuple[Tensor, list[State]]:
        """``voxel`` [N, B, H, W] with H, W multiples of 2^num_encoders -> image [N, 1, H, W]."""
        return self.unetrecurrent(voxel, prev_states)

    @torch.no_grad()
    def reconstruct_block(self, voxels: Tensor) -> Tensor:
        """E2VID's inference conventions for one block: ``voxels`` [T, B, H, W] (any H, W) ->
        image [H, W] in [0, 1] after the last window; state starts at zero (block reset);
        input zero-padded to a multiple of 2^num_encoders and the output cropped back."""
        t, _, h, w = voxels.shape
        pad = Padding.for_size(w, h, self.cfg.pad_multiple)
        padded = pad.pad(voxels)
        states: list[State | None] | None = None
        img = padded.new_zeros((1, 1) + padded.shape[2:])
        for i in range(t):
            img, st = self(padded[i:i + 1], states)
            states = list(st)
        return pad.crop(img)[0, 0]


@dataclass(frozen=True)
class Padding:
    """E2VID's centred zero padding to multiples of 2^num_encoders, and the crop back."""

    width: int
    height: int
    left: int
    right: int
    top: int
    bottom: int

    @classmethod
    def for_size(cls, width: int, height: int, multiple: int) -> Padding:
        pw, ph = (-width) % multiple, (-height) % multiple
        return cls(width, height, (pw + 1) // 2, pw // 2, (ph + 1) // 2, ph // 2)

    @property
    def padded_width(self) -> int:
        return self.width + self.left + self.right

    @property
    def padded_height(self) -> int:
        return self.height + self.top + self.bottom

    def pad(self, x: Tensor) -> Tensor:
        if not (self.left or self.right or self.top or self.bottom):
            return x
        return F.pad(x, (self.left, self.right, self.top, self.bottom))

    def crop(self, x: Tensor) -> Tensor:
        return x[..., self.top:self.top + self.height, self.left:self.left + self.width]
