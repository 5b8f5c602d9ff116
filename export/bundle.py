"""Write the device and server bundles (DESIGN §4) and the Triton model repository.

The privacy invariant: the server bundle holds only the middle graph, its Triton copy and the
manifest (plus the map later); nothing of the front or rear weights, nothing of the watermark.
``tests/test_export.py`` scans every server file for them.
"""

from __future__ import annotations

import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from export.onnx_export import ExportedPart, TensorSpec, conv_macs, export_parts, save_onnx
from runtime.bundle import write_manifest
from runtime.errors import EvtoolError
from toolkit.models.e2vid import E2VIDRecurrent, Padding
from toolkit.models.split import make_split

TRITON_MODEL = "middle"
_TRITON_TYPES = {"float32": "TYPE_FP32", "float16": "TYPE_FP16", "int8": "TYPE_INT8",
                 "uint8": "TYPE_UINT8"}


@dataclass(frozen=True)
class ExportSettings:
    width: int
    height: int
    split: tuple[int, int] = (2, 2)
    codec: str = "fp16"
    num_bins: int = 5
    unroll: int = 10
    window_events: int | None = None  # None: 0.35 W H (E2VID)
    window_ms: float | None = None
    sensor_filter: dict[str, Any] | None = None  # FilterConfig fields, or None for off
    scene_id: str = "scene"
    sequence_idle_s: float = 60.0


def triton_config(middle: ExportedPart, idle_s: float) -> str:
    """``config.pbtxt`` for the middle: the wire tensors as I/O, the recurrent states as
    implicit sequence state initialised to zeros at each sequence start."""
    def dims(spec: TensorSpec) -> str:
        return ", ".join(str(d) for d in spec.shape)

    lines = [f'name: "{TRITON_MODEL}"', 'backend: "onnxruntime"', "max_batch_size: 0"]
    ins = [s for s in middle.inputs if not s.name.startswith("state_in.")]
    outs = [s for s in middle.outputs if not s.name.startswith("state_out.")]
    for key, specs in (("input", ins), ("output", outs)):
        lines.append(f"{key} [")
        lines.append(",\n".join(
            f'  {{\n    name: "{s.name}"\n    data_type: {_TRITON_TYPES[s.dtype]}\n'
            f"    dims: [ {dims(s)} ]\n  }}" for s in specs))
        lines.append("]")
    lines += ["sequence_batching {", f"  max_sequence_idle_microseconds: {int(idle_s * 1e6)}",
              "  state ["]
    states = [s for s in middle.inputs if s.name.startswith("state_in.")]
    entries = []
    for s in states:
        name = s.name[len("state_in."):]
        entries.append(
            f'    {{\n      input_name: "state_in.{name}"\n      output_name: "state_out.{name}"\n'
            f"      data_type: {_TRITON_TYPES[s.dtype]}\n      dims: [ {dims(s)} ]\n"
            f"      initial_state: {{\n        data_type: {_TRITON_TYPES[s.dtype]}\n"
            f"        dims: [ {dims(s)} ]\n        zero_data: true\n"
            f'        name: "zeros"\n      }}\n    }}')
    lines.append(",\n".join(entries))
    lines += ["  ]", "}", "instance_group [ { kind: KIND_CPU, count: 1 } ]", ""]
    return "\n".join(lines)


def _private(path: Path) -> None:
    os.chmod(path, 0o600)


def export_bundles(model: E2VIDRecurrent, device_dir: str | Path, server_dir: str | Path,
                   settings: ExportSettings, *, watermark: np.ndarray | None = None,
                   calibration: np.ndarray | None = None, source: str = "") -> tuple[Path, Path]:
    """Export ``model`` split at ``settings.split`` into the two bundle directories."""
    device_dir, server_dir = Path(device_dir), Path(server_dir)
    if device_dir.resolve() == server_dir.resolve():
        raise EvtoolError("device and server bundles must be different directories")
    if model.cfg.num_bins != settings.num_bins:
        raise EvtoolError(f"the model takes {model.cfg.num_bins} bins, settings say {settings.num_bins}")
    if watermark is not None and watermark.shape != (settings.num_bins, settings.height, settings.width):
        raise EvtoolError(f"watermark shape {watermark.shape} does not match "
                          f"({settings.num_bins}, {settings.height}, {settings.width})")
    k, j = settings.split
    split = make_split(model, k, j)
    parts = export_parts(model, split, settings.width, settings.height, codec=settings.codec,
                         calibration=calibration)
    pad = Padding.for_size(settings.width, settings.height, model.cfg.pad_multiple)
    export_id = uuid.uuid4().hex
    common: dict[str, Any] = {
        "scene_id": settings.scene_id,
        "export_id": export_id,
        "source": source,
        "sensor": {"width": settings.width, "height": settings.height},
        "padding": {"left": pad.left, "right": pad.right, "top": pad.top, "bottom": pad.bottom,
                    "padded_width": pad.padded_width, "padded_height": pad.padded_height},
        "window": {"events": settings.window_events, "ms": settings.window_ms},
        "voxel": {"num_bins": settings.num_bins, "normalize": "e2vid"},
        "unroll": settings.unroll,
        "sensor_filter": settings.sensor_filter,
        "split": {"k": k, "j": j, "front": [x.name for x in split.front],
                  "middle": [x.name for x in split.middle], "rear": [x.name for x in split.rear]},
        "codec": settings.codec,
        "model": {"arch": "E2VIDRecurrent", **model.cfg.to_dict()},
    }
    for d in (device_dir, server_dir):
        if d.exists() and any(d.iterdir()):
            shutil.rmtree(d)
        d.mkdir(parents=True, exist_ok=True)
    # device
    device_files = ["front.onnx", "rear.onnx"]
    save_onnx(parts["front"].model, device_dir / "front.onnx")
    save_onnx(parts["rear"].model, device_dir / "rear.onnx")
    if watermark is not None:
        np.save(device_dir / "watermark.npy", watermark.astype(np.float32))
        device_files.append("watermark.npy")
    tensors = {p: {"inputs": [s.to_dict() for s in parts[p].inputs],
                   "outputs": [s.to_dict() for s in parts[p].outputs]} for p in parts}
    write_manifest(device_dir, {"kind": "device", **common, "files": device_files,
                                "tensors": {p: tensors[p] for p in ("front", "rear")},
                                "wire": {"up": tensors["front"]["outputs"][0],
                                         "down": tensors["middle"]["outputs"][0]},
                                "model_name": TRITON_MODEL})
    for f in [*device_files, "manifest.yaml"]:
        _private(device_dir / f)
    # server
    save_onnx(parts["middle"].model, server_dir / "middle.onnx")
    triton = server_dir / "triton" / TRITON_MODEL
    (triton / "1").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(server_dir / "middle.onnx", triton / "1" / "model.onnx")
    (triton / "config.pbtxt").write_text(triton_config(parts["middle"], settings.sequence_idle_s))
    write_manifest(server_dir, {
        "kind": "server", **common,
        "files": ["middle.onnx", f"triton/{TRITON_MODEL}/config.pbtxt",
                  f"triton/{TRITON_MODEL}/1/model.onnx"],
        "tensors": {"middle": tensors["middle"]},
        "model_name": TRITON_MODEL,
        "macs": {"middle": conv_macs(parts["middle"].model)}})
    return device_dir, server_dir


def weights_of(path: Path, min_bytes: int = 64) -> list[bytes]:
    """Raw bytes of every weight of an ONNX file at least ``min_bytes`` long.

    The int8 codec's per-channel scales of a wire tensor are shared by the sender and the
    receiver by design (they are statistics of the sent tensor, not weights) and are left out."""
    m = onnx.load(str(path))
    out = []
    for init in m.graph.initializer:
        if init.name.endswith((".scale", ".zero_point")):
            continue
        arr = onnx.numpy_helper.to_array(init)
        if arr.nbytes >= min_bytes:
            out.append(np.ascontiguousarray(arr).tobytes())
    return out
