"""The three-part split of E2VID (DESIGN §3, paper §Split Inference).

The network is an ordered list of layers::

    head, enc0.conv, enc0.lstm, ..., res0, ..., dec0, ..., dec{n-1}, pred

front = the first ``k`` layers (device), rear = the last ``j`` (device), middle = the rest
(server; paper: k = j = 2). Rules:

- each part owns the recurrent states of its own layers;
- a skip connection from front to rear stays on the device and is never sent;
- the front sends one tensor (its last output, or the voxel when k = 0); the middle returns one
  tensor: the input of the first rear layer, with that layer's skip sum included when the skip
  comes from the middle (the image itself when j = 0);
- a split that would need more (a front skip consumed in the middle, a middle skip consumed by
  a rear layer other than the first) is refused with the reason.

:class:`PartModule` runs one part with every tensor explicit (states in and out), the form
the ONNX export needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from runtime.errors import EvtoolError
from toolkit.models.e2vid import E2VIDRecurrent, RecurrentConvLayer


@dataclass(frozen=True)
class Layer:
    name: str
    kind: str  # head | conv | lstm | res | dec | pred
    index: int
    skip_in: str | None = None  # skip tensor added to this layer's input
    skip_out: str | None = None  # skip tensor this layer's output also feeds

    @property
    def state_names(self) -> tuple[str, ...]:
        return (f"{self.name}.h", f"{self.name}.c") if self.kind == "lstm" else (
            (f"{self.name}.h",) if self.kind == "gru" else ())


def layers(model: E2VIDRecurrent) -> list[Layer]:
    cfg = model.cfg
    n = cfg.num_encoders
    rec = "lstm" if cfg.recurrent_block_type == "convlstm" else "gru"
    out = [Layer("head", "head", 0, skip_out="head")]
    for i in range(n):
        out.append(Layer(f"enc{i}.conv", "conv", i))
        out.append(Layer(f"enc{i}.lstm", rec, i, skip_out=f"block{i}"))
    out += [Layer(f"res{i}", "res", i) for i in range(cfg.num_residual_blocks)]
    out += [Layer(f"dec{i}", "dec", i, skip_in=f"block{n - 1 - i}") for i in range(n)]
    out.append(Layer("pred", "pred", 0, skip_in="head"))
    return out


@dataclass(frozen=True)
class Split:
    """A validated split: ``front``, ``middle``, ``rear`` layer lists and what crosses."""

    k: int
    j: int
    front: tuple[Layer, ...]
    middle: tuple[Layer, ...]
    rear: tuple[Layer, ...]
    device_skips: tuple[str, ...]  # produced in front, consumed in rear (stay on the device)
    middle_adds_skip: str | None  # the skip the middle sums into its output

    def part(self, name: str) -> tuple[Layer, ...]:
        return {"front": self.front, "middle": self.middle, "rear": self.rear}[name]

    def bounds(self, name: str) -> tuple[int, int]:
        """Layer index range ``[lo, hi)`` of a part."""
        n = len(self.front) + len(self.middle) + len(self.rear)
        return {"front": (0, self.k), "middle": (self.k, n - self.j), "rear": (n - self.j, n)}[name]

    def states(self, part: str) -> tuple[str, ...]:
        return tuple(s for layer in self.part(part) for s in layer.state_names)


def make_split(model: E2VIDRecurrent, k: int, j: int) -> Split:
    """Validate (k, j) for ``model`` and return the :class:`Split`; refuse with the reason."""
    ls = layers(model)
    n = len(ls)
    if k < 0 or j < 0:
        raise EvtoolError(f"split k={k}, j={j}: both must be >= 0")
    if k + j >= n:
        raise EvtoolError(f"split k={k}, j={j}: the network has {n} layers; the server's middle "
                          "part must keep at least one")
    part_of = {}
    for i, layer in enumerate(ls):
        part_of[layer.name] = "front" if i < k else ("rear" if i >= n - j else "middle")
    producer = {layer.skip_out: layer for layer in ls if layer.skip_out}
    device_skips, middle_adds = [], None
    first_rear = ls[n - j] if j else None
    for layer in ls:
        if not layer.skip_in:
            continue
        src = producer[layer.skip_in]
        a, b = part_of[src.name], part_of[layer.name]
        if a == b:
            continue
        if a == "front" and b == "rear":
            device_skips.append(layer.skip_in)
        elif a == "front" and b == "middle":
            raise EvtoolError(
                f"split k={k}, j={j}: skip '{layer.skip_in}' from {src.name} (device) feeds "
                f"{layer.name} (server), so the device would send two tensors; move the cut")
        elif a == "middle" and b == "rear":
            if layer is not first_rear:
                raise EvtoolError(
                    f"split k={k}, j={j}: skip '{layer.skip_in}' from {src.name} (server) feeds "
                    f"{layer.name}, which is not the first rear layer, so the server would "
                    "return two tensors; move the cut")
            middle_adds = layer.skip_in
    return Split(k, j, tuple(ls[:k]), tuple(ls[k:n - j]), tuple(ls[n - j:]),
                 tuple(device_skips), middle_adds)


def param_prefix(layer: Layer) -> str:
    """The state-dict prefix of ``layer``'s parameters in :class:`E2VIDRecurrent`."""
    if layer.kind == "head":
        return "unetrecurrent.head."
    if layer.kind == "conv":
        return f"unetrecurrent.encoders.{layer.index}.conv."
    if layer.kind in ("lstm", "gru"):
        return f"unetrecurrent.encoders.{layer.index}.recurrent_block."
    if layer.kind == "res":
        return f"unetrecurrent.resblocks.{layer.index}."
    if layer.kind == "dec":
        return f"unetrecurrent.decoders.{layer.index}."
    return "unetrecurrent.pred."


def part_prefixes(model: E2VIDRecurrent, split: Split, part: str) -> tuple[str, ...]:
    """The state-dict prefixes of one part's parameters (``front``, ``middle`` or ``rear``)."""
    lo, hi = split.bounds(part)
    ls = layers(model)
    return tuple(param_prefix(ls[i]) for i in range(lo, hi))


def run_layer(model: E2VIDRecurrent, layer: Layer, x: Tensor, state: tuple[Tensor, ...]
              ) -> tuple[Tensor, tuple[Tensor, ...]]:
    """One layer on its (skip-summed) input; ``state`` is () or the layer's state tensors."""
    u = model.unetrecurrent
    if layer.kind == "head":
        return u.head(x), ()
    if layer.kind in ("conv", "lstm", "gru"):
        enc: RecurrentConvLayer = u.encoders[layer.index]  # type: ignore[assignment]
    if layer.kind == "conv":
        return enc.conv(x), ()
    if layer.kind in ("lstm", "gru"):
        prev = (state[0], state[1]) if layer.kind == "lstm" else state[0]
        h, st = enc.step(x, prev)
        return h, (tuple(st) if isinstance(st, tuple) else (st,))
    if layer.kind == "res":
        return u.resblocks[layer.index](x), ()
    if layer.kind == "dec":
        return u.decoders[layer.index](x), ()
    if layer.kind == "pred":
        return torch.sigmoid(u.pred(x)), ()
    raise AssertionError(layer.kind)


class PartModule(nn.Module):
    """One part with explicit tensors, for export and for the equivalence tests.

    forward(x, *device_skips_in, *states_in) -> (out, *device_skips_out, *states_out)

    front: x = voxel; outputs the wire tensor, the device-local skips for the rear, states.
    middle: x = wire tensor from the front; output = input of the first rear layer.
    rear: x = wire tensor from the middle, plus the device-local skips; output = image.
    """

    def __init__(self, model: E2VIDRecurrent, split: Split, part: str) -> None:
        super().__init__()
        self.model = model
        self.split = split
        self.part = part
        self.layers = split.part(part)
        self.skips_in = split.device_skips if part == "rear" else ()
        self.skips_out = split.device_skips if part == "front" else ()
        self.state_names = split.states(part)

    def forward(self, x: Tensor, *extra: Tensor) -> tuple[Tensor, ...]:
        skips = dict(zip(self.skips_in, extra[:len(self.skips_in)], strict=True))
        states_in = list(extra[len(self.skips_in):])
        states_out: list[Tensor] = []
        local: dict[str, Tensor] = {}
        for i, layer in enumerate(self.layers):
            if layer.skip_in and not (self.part == "rear" and i == 0
                                      and layer.skip_in == self.split.middle_adds_skip):
                x = x + (local[layer.skip_in] if layer.skip_in in local else skips[layer.skip_in])
            n_st = len(layer.state_names)
            st = tuple(states_in[:n_st])
            states_in = states_in[n_st:]
            x, new_st = run_layer(self.model, layer, x, st)
            states_out += list(new_st)
            if layer.skip_out:
                local[layer.skip_out] = x
        if self.part == "middle" and self.split.middle_adds_skip:
            x = x + local[self.split.middle_adds_skip]
        outs = [x] + [local[s] for s in self.skips_out] + states_out
        return tuple(outs)


def state_shapes(model: E2VIDRecurrent, split: Split, part: str, width: int, height: int
                 ) -> dict[str, tuple[int, ...]]:
    """Shapes of a part's state tensors for a (padded) ``width`` x ``height`` input."""
    base = model.cfg.base_num_channels
    out: dict[str, tuple[int, ...]] = {}
    for layer in split.part(part):
        for name in layer.state_names:
            i = layer.index
            out[name] = (1, base * 2 ** (i + 1), height // 2 ** (i + 1), width // 2 ** (i + 1))
    return out


def run_layers(model: E2VIDRecurrent, lo: int, hi: int, x: Tensor,
               states: dict[int, tuple[Tensor, ...]], skips: dict[str, Tensor]) -> Tensor:
    """One window through layers ``lo .. hi-1`` of ``model`` (indices into :func:`layers`).

    Parts of different networks chain by calling this once per part, as the swapping attacks
    and the adversarial loss do. ``states`` maps a layer index to its state tensors and is
    updated in place (a missing entry starts at zero, as at a block start); ``skips`` holds
    the skip tensors produced so far and gets the ones these layers produce (a skip a layer
    needs but nobody produced, e.g. the device's head skip on the server side, counts as
    zero)."""
    ls = layers(model)
    for i in range(lo, hi):
        layer = ls[i]
        if layer.skip_in:
            skip = skips.get(layer.skip_in)
            if skip is not None:
                x = x + skip
        st = states.get(i, ())
        if layer.state_names and not st:
            enc: RecurrentConvLayer = model.unetrecurrent.encoders[layer.index]  # type: ignore[assignment]
            z = enc.recurrent_block.zero_state(x)
            st = tuple(z) if isinstance(z, tuple) else (z,)
        x, st = run_layer(model, layer, x, st)
        if st:
            states[i] = st
        if layer.skip_out:
            skips[layer.skip_out] = x
    return x
