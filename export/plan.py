"""``evtool plan``: the cost of every candidate split, counted from ONNX graphs.

Each layer is exported on its own (its input shape from a dry run of the network) and its
Conv / ConvTranspose MACs are read off the graph (:func:`export.onnx_export.conv_macs`);
a part's cost is the sum over its layers. Wire sizes are the element counts of the tensors
that cross the cuts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from export.onnx_export import conv_macs, module_to_onnx
from runtime.device.windows import DEFAULT_UNROLL
from runtime.errors import EvtoolError
from toolkit.choices import DEFAULT_SPLIT
from toolkit.models.e2vid import E2VIDRecurrent, Padding
from toolkit.models.split import Layer, layers, make_split, run_layer

BYTES = {"fp32": 4, "fp16": 2, "int8": 1}


class _OneLayer(nn.Module):
    def __init__(self, model: E2VIDRecurrent, layer: Layer) -> None:
        super().__init__()
        self.model, self.layer = model, layer

    def forward(self, x: Tensor, *state: Tensor) -> tuple[Tensor, ...]:
        y, st = run_layer(self.model, self.layer, x, tuple(state))
        return (y, *st)


@dataclass(frozen=True)
class LayerCost:
    layer: Layer
    input_shape: tuple[int, ...]  # skip sum included
    output_shape: tuple[int, ...]
    macs: int


def layer_costs(model: E2VIDRecurrent, width: int, height: int) -> list[LayerCost]:
    pad = Padding.for_size(width, height, model.cfg.pad_multiple)
    x = torch.zeros(1, model.cfg.num_bins, pad.padded_height, pad.padded_width)
    skips: dict[str, Tensor] = {}
    out = []
    with torch.no_grad():
        for layer in layers(model):
            inp = x + skips[layer.skip_in] if layer.skip_in else x
            state = tuple(torch.zeros((1, inp.shape[1] if layer.kind in ("lstm", "gru") else 0,
                                       *inp.shape[2:])) for _ in layer.state_names)
            y, _ = run_layer(model, layer, inp, state)
            m = module_to_onnx(_OneLayer(model, layer), (inp, *state), ["x", *layer.state_names],
                         ["y", *[f"{s}.out" for s in layer.state_names]])
            out.append(LayerCost(layer, tuple(inp.shape), tuple(y.shape), conv_macs(m)))
            if layer.skip_out:
                skips[layer.skip_out] = y
            x = y
    return out


def plan(model: E2VIDRecurrent, width: int, height: int, unroll: int = DEFAULT_UNROLL,
         max_k: int = 6, max_j: int = 4, costs: list[LayerCost] | None = None) -> list[dict[str, Any]]:
    """One row per valid split with k <= max_k, j <= max_j (``costs``: :func:`layer_costs` of the
    model at this size, when already counted)."""
    costs = costs if costs is not None else layer_costs(model, width, height)
    n = len(costs)
    rows = []
    for k in range(0, max_k + 1):
        for j in range(0, max_j + 1):
            try:
                sp = make_split(model, k, j)
            except EvtoolError:
                continue
            front, middle, rear = costs[:k], costs[k:n - j], costs[n - j:]
            rear_every = any(c.layer.state_names for c in rear)
            up = int(np.prod(costs[k].input_shape)) if k else int(np.prod(costs[0].input_shape))
            down = (int(np.prod(costs[n - j].input_shape)) if j else
                    int(np.prod(costs[-1].output_shape)))
            f_macs = sum(c.macs for c in front)
            r_macs = sum(c.macs for c in rear)
            rows.append({
                "k": k, "j": j,
                "device_macs_window": f_macs + (r_macs if rear_every else 0),
                "device_macs_block": unroll * f_macs + (unroll if rear_every else 1) * r_macs,
                "server_macs_window": sum(c.macs for c in middle),
                "full_macs_window": sum(c.macs for c in costs),
                "up_elems": up, "down_elems": down,
                **{f"up_bytes_{c}": up * b for c, b in BYTES.items()},
                **{f"down_bytes_{c}": down * b for c, b in BYTES.items()},
                "device_states": [s for c in front + rear for s in c.layer.state_names],
                "server_states": [s for c in middle for s in c.layer.state_names],
                "device_skips": list(sp.device_skips),
                "server_sees": ("voxels (+ watermark)" if k == 0 else
                                f"{costs[k - 1].layer.name} activations"),
            })
    return rows


@dataclass(frozen=True)
class Configuration:
    """One way to run evtool, as the README's configuration table lists them: where the network
    runs (``split``: the device's front and rear layers; None: all of it on the device), what
    the device sends."""

    name: str
    how: str  # the commands that give it
    split: tuple[int, int] | None
    sensor_filter: bool
    query: str  # points | lines
    server_receives: str
    private: bool = False  # a private network (retrain): the server lacks its weights


CONFIGURATIONS = (
    Configuration("no protection", "export --split 0,0", (0, 0), False, "points",
                  "voxels (it runs the network: the view), SIFT points"),
    Configuration("sensor filter", "client --sensor-filter", DEFAULT_SPLIT, True, "points",
                  "the public middle's activations of filtered voxels, SIFT points"),
    Configuration("private split (the paper)", "retrain; export", DEFAULT_SPLIT, False, "points",
                  "the private middle's activations, SIFT points", private=True),
    Configuration("all on the device, lines", "client --transport local --query lines",
                  None, False, "lines", "the line query only"),
)


def configurations(model: E2VIDRecurrent, width: int, height: int, query_windows: int,
                   filter_windows: int = DEFAULT_UNROLL) -> list[dict[str, Any]]:
    """Per :data:`CONFIGURATIONS` entry, the device's network compute for one localization query
    (``query_windows`` windows from fresh state; with the sensor filter on, the filter sees
    ``filter_windows`` and the network still reconstructs the last ``query_windows``) and the
    bytes on the wire for the network (fp16), counted from the same graphs as :func:`plan`."""
    costs = layer_costs(model, width, height)
    out = []
    for c in CONFIGURATIONS:
        windows = query_windows
        k, j = c.split if c.split is not None else (0, 0)
        row = next(r for r in plan(model, width, height, windows, max_k=k, max_j=j, costs=costs)
                   if (r["k"], r["j"]) == (k, j))
        full = windows * row["full_macs_window"]
        if c.split is None:  # all on the device: nothing of the network on the wire
            device, up, down = full, 0, 0
        else:
            device = row["device_macs_block"]
            up, down = windows * row["up_bytes_fp16"], windows * row["down_bytes_fp16"]
        out.append({"configuration": c.name, "how": c.how, "windows": windows,
                    "filter_windows": filter_windows if c.sensor_filter else None, "query": c.query,
                    "sensor_filter": c.sensor_filter, "device_macs_query": int(device),
                    "device_share": float(device / full), "up_bytes_query": int(up),
                    "down_bytes_query": int(down), "server_receives": c.server_receives,
                    "split": None if c.split is None else list(c.split), "private": c.private})
    return out
