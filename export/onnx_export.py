"""torch -> ONNX for the three parts, with fixed tensor names and the wire codec.

Tensor names (fixed, recorded in the manifests):

=========  ==========================================  ==========================================
part       inputs                                      outputs
=========  ==========================================  ==========================================
front      ``voxel`` [1,B,Hp,Wp], ``state_in.<s>``     ``front_out`` (wire), ``skip.<name>``
                                                       (device-local), ``state_out.<s>``
middle     ``front_out`` (wire), ``state_in.<s>``      ``middle_out`` (wire), ``state_out.<s>``
rear       ``middle_out`` (wire), ``skip.<name>``,     ``image`` [1,1,Hp,Wp], ``state_out.<s>``
           ``state_in.<s>``
=========  ==========================================  ==========================================

``<s>`` is a layer's state (``enc0.lstm.h``, ``enc0.lstm.c``). Hp, Wp: the sensor size padded
to a multiple of 2^num_encoders (E2VID's centred zero padding happens on the device).

Wire codecs, done inside the graphs so that Triton serves the same files:
``fp32`` (none), ``fp16`` (Cast at the sender, Cast back at the receiver), ``int8``
(per-channel QuantizeLinear at the sender, DequantizeLinear at the receiver, with scales
calibrated at export on sample voxels: uint8 for non-negative tensors, symmetric int8 else).
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper

from runtime.errors import EvtoolError
from toolkit.models.e2vid import E2VIDRecurrent, Padding
from toolkit.models.fold import fold_decoders
from toolkit.models.split import PartModule, Split, state_shapes

OPSET = 17
CODECS = ("fp32", "fp16", "int8")
WIRE = {"front": "front_out", "middle": "middle_out"}


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[int, ...]
    dtype: str  # numpy dtype name

    def to_dict(self) -> dict[str, object]:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}


@dataclass
class ExportedPart:
    part: str
    model: onnx.ModelProto
    inputs: list[TensorSpec]
    outputs: list[TensorSpec]


def _part_io(model: E2VIDRecurrent, split: Split, part: str, pad: Padding,
             wire_shapes: dict[str, tuple[int, ...]], skip_shapes: dict[str, tuple[int, ...]]
             ) -> tuple[list[tuple[str, tuple[int, ...]]], list[str]]:
    sts = state_shapes(model, split, part, pad.padded_width, pad.padded_height)
    first = {"front": ("voxel", (1, model.cfg.num_bins, pad.padded_height, pad.padded_width)),
             "middle": ("front_out", wire_shapes["front_out"]),
             "rear": ("middle_out", wire_shapes["middle_out"])}[part]
    ins = [first]
    if part == "rear":
        ins += [(f"skip.{s}", skip_shapes[s]) for s in split.device_skips]
    ins += [(f"state_in.{s}", shp) for s, shp in sts.items()]
    outs = [{"front": "front_out", "middle": "middle_out", "rear": "image"}[part]]
    if part == "front":
        outs += [f"skip.{s}" for s in split.device_skips]
    outs += [f"state_out.{s}" for s in sts]
    return ins, outs


def _trace_shapes(model: E2VIDRecurrent, split: Split, pad: Padding
                  ) -> tuple[dict[str, tuple[int, ...]], dict[str, tuple[int, ...]]]:
    """Shapes of the wire tensors and device-local skips, from one dry run."""
    w, h = pad.padded_width, pad.padded_height
    parts = {p: PartModule(model, split, p) for p in ("front", "middle")}
    with torch.no_grad():
        st = [torch.zeros(s) for s in state_shapes(model, split, "front", w, h).values()]
        fo = parts["front"](torch.zeros(1, model.cfg.num_bins, h, w), *st)
        st = [torch.zeros(s) for s in state_shapes(model, split, "middle", w, h).values()]
        mo = parts["middle"](fo[0], *st)
    skips = {s: tuple(fo[1 + i].shape) for i, s in enumerate(split.device_skips)}
    return {"front_out": tuple(fo[0].shape), "middle_out": tuple(mo[0].shape)}, skips


def module_to_onnx(module: torch.nn.Module, args: tuple[torch.Tensor, ...], in_names: list[str],
             out_names: list[str]) -> onnx.ModelProto:
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # the TorchScript exporter is deprecated in torch 2.9+ but exact and dependency-free
        # (the dynamo exporter needs onnxscript); its deprecation notices are not ours
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, buf, input_names=in_names,  # type: ignore[arg-type]
                          output_names=out_names,
                          opset_version=OPSET, dynamo=False, do_constant_folding=True)
    return onnx.load_from_string(buf.getvalue())


def _identity_graph(name_in: str, name_out: str, shape: tuple[int, ...]) -> onnx.ModelProto:
    """A part with no layers (k = 0 or j = 0): passes the tensor through."""
    g = helper.make_graph([helper.make_node("Identity", [name_in], [name_out])], "identity",
                          [helper.make_tensor_value_info(name_in, TensorProto.FLOAT, list(shape))],
                          [helper.make_tensor_value_info(name_out, TensorProto.FLOAT, list(shape))])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)])


def calibrate_scales(model: E2VIDRecurrent, split: Split, pad: Padding, voxels: np.ndarray
                     ) -> dict[str, np.ndarray]:
    """Per-channel (min, max) of the wire tensors over calibration ``voxels`` [T, B, H, W]
    (already padded), run as one block. Returns {name: [C, 2]}."""
    w, h = pad.padded_width, pad.padded_height
    parts = {p: PartModule(model, split, p) for p in ("front", "middle")}
    st = {p: [torch.zeros(s) for s in state_shapes(model, split, p, w, h).values()] for p in parts}
    lo: dict[str, torch.Tensor] = {}
    hi: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        for t in range(voxels.shape[0]):
            fo = parts["front"](torch.from_numpy(voxels[t:t + 1]), *st["front"])
            st["front"] = list(fo[1 + len(split.device_skips):])
            mo = parts["middle"](fo[0], *st["middle"])
            st["middle"] = list(mo[1:])
            for name, x in (("front_out", fo[0]), ("middle_out", mo[0])):
                mn, mx = x.amin(dim=(0, 2, 3)), x.amax(dim=(0, 2, 3))
                lo[name] = torch.minimum(lo[name], mn) if name in lo else mn
                hi[name] = torch.maximum(hi[name], mx) if name in hi else mx
    return {k: torch.stack([lo[k], hi[k]], 1).numpy() for k in lo}


def _rename_output(m: onnx.ModelProto, old: str, new: str) -> None:
    """Rename a graph output where it is produced and wherever it is read inside the graph
    (at split 1,1 the head's output is both the wire and, through an Identity, the skip)."""
    for node in m.graph.node:
        node.output[:] = [new if o == old else o for o in node.output]
        node.input[:] = [new if i == old else i for i in node.input]
    for o in m.graph.output:
        if o.name == old:
            o.name = new


def _rename_input(m: onnx.ModelProto, old: str, new: str) -> None:
    for node in m.graph.node:
        node.input[:] = [new if i == old else i for i in node.input]
    for i in m.graph.input:
        if i.name == old:
            i.name = new


def _qparams(minmax: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Per-channel scale, zero point and ONNX element type for the int8 codec."""
    lo, hi = minmax[:, 0], minmax[:, 1]
    if float(lo.min()) >= 0:  # after ReLU: uint8, zero point 0
        scale = np.maximum(hi, 1e-8) / 255.0
        return scale.astype(np.float32), np.zeros(len(scale), np.uint8), TensorProto.UINT8
    scale = np.maximum(np.maximum(np.abs(lo), np.abs(hi)), 1e-8) / 127.0
    return scale.astype(np.float32), np.zeros(len(scale), np.int8), TensorProto.INT8


def apply_sender_codec(m: onnx.ModelProto, wire: str, codec: str,
                       minmax: np.ndarray | None = None) -> None:
    """Encode output ``wire`` of graph ``m`` for the network."""
    if codec == "fp32":
        return
    raw = f"{wire}.raw"
    _rename_output(m, wire, raw)
    out = next(o for o in m.graph.output if o.name == raw)
    shape = [d.dim_value for d in out.type.tensor_type.shape.dim]
    if codec == "fp16":
        m.graph.node.append(helper.make_node("Cast", [raw], [wire], to=TensorProto.FLOAT16))
        elem = int(TensorProto.FLOAT16)
    else:
        assert minmax is not None
        scale, zp, elem = _qparams(minmax)
        m.graph.initializer.extend([numpy_helper.from_array(scale, f"{wire}.scale"),
                                    numpy_helper.from_array(zp, f"{wire}.zero_point")])
        m.graph.node.append(helper.make_node("QuantizeLinear", [raw, f"{wire}.scale",
                                                                f"{wire}.zero_point"], [wire],
                                             axis=1))
    m.graph.output.remove(out)
    m.graph.output.insert(0, helper.make_tensor_value_info(wire, elem, shape))


def apply_receiver_codec(m: onnx.ModelProto, wire: str, codec: str,
                         minmax: np.ndarray | None = None) -> None:
    """Decode input ``wire`` of graph ``m``."""
    if codec == "fp32":
        return
    raw = f"{wire}.decoded"
    _rename_input(m, wire, raw)
    inp = next(i for i in m.graph.input if i.name == raw)
    shape = [d.dim_value for d in inp.type.tensor_type.shape.dim]
    if codec == "fp16":
        node = helper.make_node("Cast", [wire], [raw], to=TensorProto.FLOAT)
        elem = int(TensorProto.FLOAT16)
    else:
        assert minmax is not None
        scale, zp, elem = _qparams(minmax)
        m.graph.initializer.extend([numpy_helper.from_array(scale, f"{wire}.scale"),
                                    numpy_helper.from_array(zp, f"{wire}.zero_point")])
        node = helper.make_node("DequantizeLinear", [wire, f"{wire}.scale", f"{wire}.zero_point"],
                                [raw], axis=1)
    m.graph.node.insert(0, node)
    m.graph.input.remove(inp)
    m.graph.input.insert(0, helper.make_tensor_value_info(wire, elem, shape))


def dynamic_batch(m: onnx.ModelProto, name: str = "batch") -> None:
    """Make axis 0 of every graph input and output symbolic, so that a server can stack the
    windows of several sequences into one call (:mod:`runtime.server.batcher`). The manifests still
    record the per-request shape, batch 1. Intermediate shapes are left to onnxruntime."""
    for v in list(m.graph.input) + list(m.graph.output):
        d = v.type.tensor_type.shape.dim[0]
        d.ClearField("dim_value")
        d.dim_param = name
    del m.graph.value_info[:]


def _specs(vis: list[onnx.ValueInfoProto]) -> list[TensorSpec]:
    """Tensor specs as a manifest records them: a symbolic (batch) axis is one request's, 1."""
    out = []
    for v in vis:
        t = v.type.tensor_type
        dtype = np.dtype(helper.tensor_dtype_to_np_dtype(t.elem_type)).name
        out.append(TensorSpec(v.name, tuple(d.dim_value if d.HasField("dim_value") else 1
                                            for d in t.shape.dim), dtype))
    return out


def export_parts(model: E2VIDRecurrent, split: Split, width: int, height: int, *,
                 codec: str = "fp16", calibration: np.ndarray | None = None,
                 fold: bool = True) -> dict[str, ExportedPart]:
    """Export front, middle and rear of ``model`` for a ``width`` x ``height`` sensor.

    ``calibration`` [T, B, H, W] voxels (sensor size) set the int8 scales; without them, a
    block of random sparse normalised voxels is used. ``fold``: the rear's upsample-conv
    decoders are exported folded (:mod:`toolkit.models.fold`: the same function in 69% of the
    rear's MACs at 240x180, 1.2x faster on one core: bench/device.py). The middle keeps them as
    they are: its graph has a dynamic batch axis, which the folded layer's static reshape would
    pin to 1 (and folding gained the middle 3% in a hand measurement)."""
    if codec not in CODECS:
        raise EvtoolError(f"unknown codec {codec!r} (expected one of {', '.join(CODECS)})")
    model = model.eval()
    pad = Padding.for_size(width, height, model.cfg.pad_multiple)
    wire_shapes, skip_shapes = _trace_shapes(model, split, pad)
    minmax: dict[str, np.ndarray] = {}
    if codec == "int8":
        if calibration is None:
            rng = np.random.default_rng(0)
            calibration = rng.normal(0, 1, (10, model.cfg.num_bins, height, width)).astype(np.float32)
            calibration[rng.random(calibration.shape) > 0.15] = 0
        vox = pad.pad(torch.from_numpy(np.ascontiguousarray(calibration, np.float32))).numpy()
        minmax = calibrate_scales(model, split, pad, vox)
    rear_model = fold_decoders(model) if fold else model
    parts: dict[str, ExportedPart] = {}
    for part in ("front", "middle", "rear"):
        ins, outs = _part_io(model, split, part, pad, wire_shapes, skip_shapes)
        if not split.part(part):
            m = _identity_graph(ins[0][0], outs[0], ins[0][1])
        else:
            args = tuple(torch.zeros(s) for _, s in ins)
            m = module_to_onnx(PartModule(rear_model if part == "rear" else model, split, part), args,
                         [n for n, _ in ins], outs)
        if part in WIRE:
            apply_sender_codec(m, WIRE[part], codec, minmax.get(WIRE[part]))
        if part == "middle":
            apply_receiver_codec(m, "front_out", codec, minmax.get("front_out"))
            dynamic_batch(m)
        if part == "rear":
            apply_receiver_codec(m, "middle_out", codec, minmax.get("middle_out"))
        m.producer_name = "evtool"
        m.doc_string = (f"evtool {part} part, split k={split.k} j={split.j}, codec {codec}"
                        + (", decoders folded" if fold and part == "rear" else ""))
        onnx.checker.check_model(m, full_check=True)
        parts[part] = ExportedPart(part, m, _specs(list(m.graph.input)), _specs(list(m.graph.output)))
    return parts


def conv_macs(m: onnx.ModelProto) -> int:
    """Multiply-accumulates of every Conv / ConvTranspose node, from the graph's shapes."""
    inferred = onnx.shape_inference.infer_shapes(m)
    shapes: dict[str, list[int]] = {}
    for v in list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output):
        shapes[v.name] = [d.dim_value for d in v.type.tensor_type.shape.dim]
    inits = {i.name: list(i.dims) for i in inferred.graph.initializer}
    total = 0
    for node in inferred.graph.node:
        if node.op_type not in ("Conv", "ConvTranspose"):
            continue
        # Conv weight [Cout, Cin/g, kh, kw]; ConvTranspose weight [Cin, Cout/g, kh, kw]
        wshape = inits.get(node.input[1]) or shapes.get(node.input[1])
        if node.op_type == "Conv":
            out = shapes[node.output[0]]
            total += int(np.prod(out)) * int(np.prod(wshape[1:]))  # type: ignore[index]
        else:
            inp = shapes[node.input[0]]
            total += int(np.prod(inp)) * int(np.prod(wshape[1:]))  # type: ignore[index]
    return total


def save_onnx(m: onnx.ModelProto, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(m, str(path))
    return path
