"""Write the device and server bundles (DESIGN §4) and the Triton model repository.

The privacy invariant: the server bundle holds only the middle graph, its two Triton model
repositories (``triton/``: onnxruntime backend with implicit state, for NVIDIA's containers;
``triton-python/``: python backend running the same graph, for any ``tritonserver``) and the
manifest (plus the map later); nothing of the front or rear weights, nothing of the watermark.
``tests/test_export.py`` scans every server file for them.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from export.onnx_export import ExportedPart, TensorSpec, conv_macs, export_parts, save_onnx
from export.quantize import MIDDLE_PRECISIONS, calibration_blocks, middle_feeds, quantize_middle
from runtime.bundle import MANIFEST, MIDDLE_MODEL, WATERMARK_FILE, write_manifest
from runtime.choices import WireCodec
from runtime.device.blocks import BlockSpec, BlockStep
from runtime.device.denoise import AUTO, resolve_denoise
from runtime.device.face_detect import DETECTOR_DIR, graphs_dir
from runtime.device.face_detect import NETS as DETECTOR_NETS
from runtime.device.face_mask import FACE_MASK_FILE
from runtime.device.face_mask import model_path as face_mask_path
from runtime.device.localize_client import QUERY_UNROLL
from runtime.device.watermark import check_watermark, save_watermark
from runtime.errors import EvtoolError
from runtime.outputs import (
    check_replaceable,
    make_private,
    output_kind,
    read_yaml_mapping,
    replace_on_success,
)
from runtime.server.server_limits import DEFAULT_IDLE_TIMEOUT_S, DEFAULT_MAX_SEQUENCES
from toolkit.choices import DEFAULT_SPLIT
from toolkit.models.e2vid import E2VIDRecurrent, Padding
from toolkit.models.split import make_split

TRITON_MODEL = MIDDLE_MODEL
TRITON_BLOCK_MODEL = f"{MIDDLE_MODEL}_block"  # block mode on Triton (no sequence batcher)
TRITON_PYTHON_REPO = "triton-python"  # the python-backend model repository in the server bundle
KSERVE_MANIFEST = "kserve-inferenceservice.yaml"  # for Kubernetes
_TRITON_TYPES = {"float32": "TYPE_FP32", "float16": "TYPE_FP16", "int8": "TYPE_INT8",
                 "uint8": "TYPE_UINT8"}


@dataclass(frozen=True)
class ExportSettings:
    width: int
    height: int
    split: tuple[int, int] = DEFAULT_SPLIT
    codec: str = WireCodec.FP16.value
    blocks: BlockSpec = BlockSpec()  # windows, bins, unroll, sensor filter (the one block step)
    scene_id: str = "scene"
    sequence_idle_s: float = DEFAULT_IDLE_TIMEOUT_S
    triton_sequences: int = DEFAULT_MAX_SEQUENCES  # live sequences of the python-backend middle
    fold_decoders: bool = True  # the rear's upsample-conv decoders as one conv (models/fold.py)
    middle_precision: str = "fp32"  # int8: the middle in QDQ int8 (export/quantize.py)
    query_unroll: int = QUERY_UNROLL  # windows per localization query block
    # the camera's intrinsics and distortion (runtime.calibration.Calibration.to_dict()): the
    # device undistorts its images to the pinhole camera the map was built with
    camera: dict[str, Any] | None = None


def _wire_io(middle: ExportedPart, dims: Callable[[TensorSpec], list[int]]) -> list[str]:
    """The ``input [...]`` / ``output [...]`` blocks of the middle's wire tensors (states are
    not I/O) with the dims each backend's batching wants."""
    lines = []
    for key, specs, state in (("input", middle.inputs, "state_in."),
                              ("output", middle.outputs, "state_out.")):
        lines += [f"{key} [", ",\n".join(
            f'  {{\n    name: "{s.name}"\n    data_type: {_TRITON_TYPES[s.dtype]}\n'
            f"    dims: [ {', '.join(map(str, dims(s)))} ]\n  }}"
            for s in specs if not s.name.startswith(state)), "]"]
    return lines


def _parameters(**values: object) -> list[str]:
    entries = [f'  {{ key: "{k}" value: {{ string_value: "{v}" }} }}' for k, v in values.items()]
    return ["parameters [", ",\n".join(entries), "]"]


def triton_config(middle: ExportedPart, idle_s: float, export_id: str = "") -> str:
    """``config.pbtxt`` for the middle: the wire tensors as I/O, the recurrent states as
    implicit sequence state initialised to zeros at each sequence start."""
    def dims(spec: TensorSpec) -> str:
        return ", ".join(str(d) for d in spec.shape)

    lines = [f'name: "{TRITON_MODEL}"', 'backend: "onnxruntime"', "max_batch_size: 0",
             *_wire_io(middle, lambda s: list(s.shape)),
             "sequence_batching {", f"  max_sequence_idle_microseconds: {int(idle_s * 1e6)}", "  state ["]
    entries = []
    for s in (s for s in middle.inputs if s.name.startswith("state_in.")):
        name = s.name[len("state_in."):]
        entries.append(
            f'    {{\n      input_name: "state_in.{name}"\n      output_name: "state_out.{name}"\n'
            f"      data_type: {_TRITON_TYPES[s.dtype]}\n      dims: [ {dims(s)} ]\n"
            f"      initial_state: {{\n        data_type: {_TRITON_TYPES[s.dtype]}\n"
            f"        dims: [ {dims(s)} ]\n        zero_data: true\n"
            f'        name: "zeros"\n      }}\n    }}')
    lines.append(",\n".join(entries))
    lines += ["  ]", "}", "instance_group [ { kind: KIND_CPU, count: 1 } ]",
              *_parameters(export_id=export_id), ""]
    return "\n".join(lines)


def triton_python_config(middle: ExportedPart, idle_s: float, max_sequences: int = DEFAULT_MAX_SEQUENCES,
                         threads: int = 1, export_id: str = "") -> str:
    """``config.pbtxt`` of the python-backend middle (``export/triton_python_model.py``): the
    wire tensors with the batch dimension as Triton's (``[1, ...]`` on the wire), the sequence
    batcher's START / END / CORRID control inputs, the ``oldest`` strategy so that
    ``max_sequences`` sequences are live at once (``direct`` would give one slot per instance
    and batch entry), and the model's own bounds as parameters."""
    lines = [f'name: "{TRITON_MODEL}"', 'backend: "python"', "max_batch_size: 1",
             *_wire_io(middle, lambda s: list(s.shape[1:])),
             "sequence_batching {", f"  max_sequence_idle_microseconds: {int(idle_s * 1e6)}",
             "  control_input [",
             '    { name: "START" control [ { kind: CONTROL_SEQUENCE_START int32_false_true: [ 0, 1 ] } ] },',
             '    { name: "END" control [ { kind: CONTROL_SEQUENCE_END int32_false_true: [ 0, 1 ] } ] },',
             '    { name: "CORRID" control [ { kind: CONTROL_SEQUENCE_CORRID data_type: TYPE_UINT64 } ] }',
             "  ]", f"  oldest {{ max_candidate_sequences: {max_sequences} }}", "}",
             "instance_group [ { kind: KIND_CPU, count: 1 } ]",
             *_parameters(max_sequences=max_sequences, idle_timeout_s=f"{idle_s:g}", threads=threads,
                          export_id=export_id), ""]
    return "\n".join(lines)


def triton_block_config(middle: ExportedPart, export_id: str = "", max_block: int = 64) -> str:
    """``config.pbtxt`` of ``middle_block``: the same python model without the sequence
    batcher, one block [T, C, h, w] per request (T variable)."""
    return "\n".join([f'name: "{TRITON_BLOCK_MODEL}"', 'backend: "python"', "max_batch_size: 0",
                      *_wire_io(middle, lambda s: [-1, *s.shape[1:]]),
                      "instance_group [ { kind: KIND_CPU, count: 1 } ]",
                      *_parameters(max_block=max_block, export_id=export_id), ""])


def kserve_inference_service(scene_id: str, export_id: str) -> str:
    """A KServe ``InferenceService`` for the python-backend repository (Triton predictor).
    ``storageUri`` is a placeholder for where the provider uploads ``triton-python/``; the
    image must hold numpy < 2 and onnxruntime for the python backend (docs/serve.md).
    Not validated against KServe's CRD here (neither its package nor a cluster is available)."""
    name = "".join(ch if ch.isalnum() else "-" for ch in f"evtool-{scene_id}".lower()).strip("-")[:40]
    return "\n".join([
        "apiVersion: serving.kserve.io/v1beta1", "kind: InferenceService", "metadata:",
        f"  name: {name}", "  annotations:", f'    evtool/export-id: "{export_id}"', "spec:",
        "  predictor:", "    minReplicas: 1", "    triton:",
        '      storageUri: "s3://CHANGE-ME/triton-python"  # the uploaded repository',
        '      runtimeVersion: "24.10-py3"', "      args:",
        '        - "--strict-model-config=false"', "      resources:",
        '        requests: { cpu: "2", memory: 2Gi }', '        limits: { cpu: "4", memory: 4Gi }', ""])

log = logging.getLogger("evtool.export")


DEVICE_KIND, SERVER_KIND = "device bundle", "server bundle"  # kinds of their output markers


def _kept_map(server_dir: Path, scene_id: str, size: tuple[int, int], overwrite: bool
              ) -> Path | None:
    """The map (``evtool map`` wrote it) of the server bundle being replaced, to keep across a
    re-export of the same scene at the same sensor size; a map of another scene or size is
    refused (it would not fit this bundle) unless ``overwrite``, which deletes it."""
    old_map = server_dir / "map"
    if output_kind(server_dir) != SERVER_KIND or not old_map.is_dir():
        return None
    old_scene = read_yaml_mapping(server_dir / MANIFEST, "", "manifest").get("scene_id")
    problem = None
    if old_scene != scene_id:
        problem = f"its map/ is of scene {old_scene!r}, this export is of {scene_id!r}"
    else:
        try:
            meta = read_yaml_mapping(old_map / "map.yaml", "", "map description")
            old_size = (int(meta["width"]), int(meta["height"]))
        except (EvtoolError, KeyError, TypeError, ValueError):
            old_size = None
        if old_size != size:
            problem = (f"its map/ was built for {old_size[0]}x{old_size[1]} images, this export is "
                       f"for {size[0]}x{size[1]}" if old_size else "its map/ has no readable map.yaml")
    if problem is None:
        return old_map
    if not overwrite:
        raise EvtoolError(f"{server_dir}: {problem}; choose another directory or pass --overwrite "
                          "(which deletes the map)")
    return None


def export_bundles(model: E2VIDRecurrent, device_dir: str | Path, server_dir: str | Path,
                   settings: ExportSettings, *, watermark: np.ndarray | None = None,
                   calibration: np.ndarray | None = None, source: str = "",
                   overwrite: bool = False, middle_calibration: list[np.ndarray] | None = None,
                   inputs: list[Path] | tuple[Path, ...] = ()) -> tuple[Path, Path]:
    """Export ``model`` split at ``settings.split`` into the two bundle directories.

    ``middle_calibration``: blocks of voxels ``[T, B, H, W]`` (the bundle's block step, watermark
    included: :func:`export.quantize.calibration_blocks`) on which an int8 middle's activation
    ranges are calibrated; required when ``settings.middle_precision`` is ``int8``.

    ``source`` (the checkpoint or run it came from) is recorded in the device manifest only:
    the server learns nothing of the user's paths. Both bundles are written beside their
    directories and swapped in when complete: a bundle of evtool's of the same kind is
    replaced (the server's ``map/`` kept when it fits), another non-empty directory is refused
    unless ``overwrite``, and one that is or holds one of ``inputs`` (the files the export
    reads) always."""
    device_dir, server_dir = Path(device_dir), Path(server_dir)
    if device_dir.resolve() == server_dir.resolve():
        raise EvtoolError("device and server bundles must be different directories")
    for d, kind in ((device_dir, DEVICE_KIND), (server_dir, SERVER_KIND)):
        check_replaceable(d, kind, what=kind, overwrite=overwrite, inputs=inputs)
    kept = _kept_map(server_dir, settings.scene_id, (settings.width, settings.height), overwrite)
    bins = settings.blocks.num_bins
    if model.cfg.num_bins != bins:
        raise EvtoolError(f"the model takes {model.cfg.num_bins} bins, settings say {bins}")
    if watermark is not None:
        check_watermark(watermark, (bins, settings.height, settings.width))
    k, j = settings.split
    split = make_split(model, k, j)
    parts = export_parts(model, split, settings.width, settings.height, codec=settings.codec,
                         calibration=calibration, fold=settings.fold_decoders)
    pad = Padding.for_size(settings.width, settings.height, model.cfg.pad_multiple)
    middle_macs = conv_macs(parts["middle"].model)
    if settings.middle_precision not in MIDDLE_PRECISIONS:
        raise EvtoolError(f"unknown middle precision {settings.middle_precision!r} (expected one of "
                          f"{', '.join(MIDDLE_PRECISIONS)})")
    if settings.middle_precision == "int8":
        if not middle_calibration:
            raise EvtoolError("an int8 middle needs calibration blocks (evtool export --calibration "
                              "EVENTS: a recording of the room)")
        padded = [np.pad(np.asarray(b, np.float32), ((0, 0), (0, 0), (pad.top, pad.bottom),
                                                     (pad.left, pad.right)))
                  for b in middle_calibration]
        mid = parts["middle"]
        q = quantize_middle(mid.model, middle_feeds(parts["front"].model, mid.model, padded))
        parts["middle"] = dataclasses.replace(mid, model=q)
    export_id = uuid.uuid4().hex
    blocks = settings.blocks.resolved(settings.width, settings.height)
    face_mask = None  # the learned face mask travels in the device bundle, by a relative name
    if blocks.sensor_filter is not None and blocks.sensor_filter.mask == "faces":
        face_mask = face_mask_path(blocks.sensor_filter.mask_model)
        if not face_mask.is_file():
            raise EvtoolError(f"face mask model {face_mask} not found")
        blocks = blocks.with_filter(dataclasses.replace(blocks.sensor_filter,
                                                        mask_model=FACE_MASK_FILE))
    detector = None  # the face detector's graphs likewise, in their folder
    if blocks.sensor_filter is not None and blocks.sensor_filter.mask in ("detector", "people"):
        detector = graphs_dir(blocks.sensor_filter.detect_model)
        missing = [n for n in DETECTOR_NETS if not (detector / f"{n}.onnx").is_file()]
        if missing:
            raise EvtoolError(f"face detector graphs {', '.join(missing)} not found in {detector}")
        blocks = blocks.with_filter(dataclasses.replace(blocks.sensor_filter, detect_model=DETECTOR_DIR))
    common: dict[str, Any] = {
        "scene_id": settings.scene_id,
        "export_id": export_id,
        "sensor": {"width": settings.width, "height": settings.height},
        "padding": {"left": pad.left, "right": pad.right, "top": pad.top, "bottom": pad.bottom,
                    "padded_width": pad.padded_width, "padded_height": pad.padded_height},
        **blocks.to_manifest(),
        "split": {"k": k, "j": j, "front": [x.name for x in split.front],
                  "middle": [x.name for x in split.middle], "rear": [x.name for x in split.rear]},
        "codec": settings.codec,
        "model": {"arch": "E2VIDRecurrent", **model.cfg.to_dict()},
    }
    with replace_on_success(device_dir, DEVICE_KIND, command="evtool export", what=DEVICE_KIND,
                            overwrite=overwrite, inputs=inputs) as dtmp, \
            replace_on_success(server_dir, SERVER_KIND, command="evtool export", what=SERVER_KIND,
                               overwrite=overwrite, inputs=inputs) as stmp:
        # device
        device_files = ["front.onnx", "rear.onnx"]
        save_onnx(parts["front"].model, dtmp / "front.onnx")
        save_onnx(parts["rear"].model, dtmp / "rear.onnx")
        if watermark is not None:
            save_watermark(dtmp / WATERMARK_FILE, watermark)
            device_files.append(WATERMARK_FILE)
        if face_mask is not None:
            shutil.copyfile(face_mask, dtmp / FACE_MASK_FILE)
            device_files.append(FACE_MASK_FILE)
        if detector is not None:
            (dtmp / DETECTOR_DIR).mkdir(exist_ok=True)
            for n in DETECTOR_NETS:
                shutil.copyfile(detector / f"{n}.onnx", dtmp / DETECTOR_DIR / f"{n}.onnx")
                device_files.append(f"{DETECTOR_DIR}/{n}.onnx")
        tensors = {p: {"inputs": [s.to_dict() for s in parts[p].inputs],
                       "outputs": [s.to_dict() for s in parts[p].outputs]} for p in parts}
        write_manifest(dtmp, {"kind": "device", **common, "source": source, "files": device_files,
                              "watermark": watermark is not None,
                              "query": {"unroll": settings.query_unroll},
                              **({"camera": settings.camera} if settings.camera else {}),
                              "tensors": {p: tensors[p] for p in ("front", "rear")},
                              "wire": {"up": tensors["front"]["outputs"][0],
                                       "down": tensors["middle"]["outputs"][0]},
                              "model_name": TRITON_MODEL})
        for f in [*device_files, MANIFEST]:
            make_private(dtmp / f)
        # server
        save_onnx(parts["middle"].model, stmp / "middle.onnx")
        triton = stmp / "triton" / TRITON_MODEL  # NVIDIA's containers: onnxruntime backend
        (triton / "1").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(stmp / "middle.onnx", triton / "1" / "model.onnx")
        (triton / "config.pbtxt").write_text(triton_config(parts["middle"], settings.sequence_idle_s,
                                                           export_id))
        tpy = stmp / TRITON_PYTHON_REPO / TRITON_MODEL  # any tritonserver with the python backend
        (tpy / "1").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(stmp / "middle.onnx", tpy / "1" / "middle.onnx")
        shutil.copyfile(Path(__file__).with_name("triton_python_model.py"), tpy / "1" / "model.py")
        (tpy / "config.pbtxt").write_text(triton_python_config(
            parts["middle"], settings.sequence_idle_s, settings.triton_sequences,
            export_id=export_id))
        (stmp / KSERVE_MANIFEST).write_text(kserve_inference_service(settings.scene_id, export_id))
        tbl = stmp / TRITON_PYTHON_REPO / TRITON_BLOCK_MODEL
        (tbl / "1").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(stmp / "middle.onnx", tbl / "1" / "middle.onnx")
        shutil.copyfile(Path(__file__).with_name("triton_python_model.py"), tbl / "1" / "model.py")
        (tbl / "config.pbtxt").write_text(triton_block_config(parts["middle"], export_id))
        write_manifest(stmp, {
            "kind": "server", **common,
            "files": ["middle.onnx", f"triton/{TRITON_MODEL}/config.pbtxt",
                      f"triton/{TRITON_MODEL}/1/model.onnx",
                      f"{TRITON_PYTHON_REPO}/{TRITON_MODEL}/config.pbtxt",
                      f"{TRITON_PYTHON_REPO}/{TRITON_MODEL}/1/middle.onnx",
                      f"{TRITON_PYTHON_REPO}/{TRITON_MODEL}/1/model.py",
                      f"{TRITON_PYTHON_REPO}/{TRITON_BLOCK_MODEL}/config.pbtxt",
                      f"{TRITON_PYTHON_REPO}/{TRITON_BLOCK_MODEL}/1/middle.onnx",
                      f"{TRITON_PYTHON_REPO}/{TRITON_BLOCK_MODEL}/1/model.py", KSERVE_MANIFEST],
            "tensors": {"middle": tensors["middle"]},
            "model_name": TRITON_MODEL,
            "macs": {"middle": middle_macs},
            "middle_precision": settings.middle_precision})
        if kept is not None:  # last: nothing can fail between this and the swap
            os.replace(kept, stmp / "map")
            log.info("kept the server bundle's map/ (scene %s)", settings.scene_id)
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


def export_source(source: str | Path, device_dir: str | Path, server_dir: str | Path, *,
                  codec: str | None = None, split: tuple[int, int] | None = None,
                  size: tuple[int, int] | None = None, unroll: int | None = None,
                  scene_id: str | None = None, overwrite: bool = False,
                  allow_unsafe: bool = False, triton_sequences: int | None = None,
                  denoise: int | str | None = None, middle_precision: str | None = None,
                  calibration_events: str | Path | None = None,
                  camera: str | Path | None = None) -> tuple[Path, Path, bool]:
    """``evtool export``: a checkpoint or a retrain run -> device and server bundles.

    A run exports at its own sensor size, split, block settings and with its watermark; a
    checkpoint at the sensor size it records (else DAVIS240C's 240x180) and the paper's
    split. Options given here override; a size that contradicts the run's watermark is refused.
    ``middle_precision`` ``int8`` quantizes the server's middle, calibrated on blocks of
    ``calibration_events`` (a recording of the room, cut as the device cuts it). ``camera``:
    a calibration file (``evtool calibrate``) the device undistorts its images with. ``denoise``:
    the device's background-activity filter dt in µs, 0 for none (None: the run's own).
    Returns the two directories and whether a watermark went into the device bundle."""
    from toolkit.models.checkpoint import load_checkpoint, load_run, load_run_config, load_run_watermark

    source = Path(source)
    is_run = source.is_dir()
    model, meta = (load_run(source, allow_unsafe=allow_unsafe) if is_run
                   else load_checkpoint(source, allow_unsafe=allow_unsafe))
    extra = meta.get("extra") or {}
    run_cfg = load_run_config(source) if is_run and (source / "config.yaml").is_file() else {}
    run_size = run_cfg.get("sensor") or extra.get("sensor")
    w, h = size or (tuple(run_size) if run_size else (240, 180))
    if run_cfg.get("blocks"):
        blocks = BlockSpec.from_manifest(run_cfg["blocks"])
    else:
        blocks = BlockSpec(num_bins=model.cfg.num_bins)
    if unroll is not None:
        blocks = dataclasses.replace(blocks, unroll=unroll)
    if denoise == AUTO:
        raise EvtoolError("--denoise-ms auto is decided on the room's events: `evtool retrain "
                          "--denoise-ms auto` records its choice in the run, which export keeps; "
                          "for a checkpoint give a dt in ms or off")
    if denoise is not None:  # the device's background-activity filter (else the run's own; 0: off)
        blocks = blocks.with_denoise(resolve_denoise(denoise))
    run_split = (run_cfg.get("retrain") or {}).get("split") or extra.get("split")
    k_j = split or (tuple(run_split) if run_split else DEFAULT_SPLIT)
    watermark = load_run_watermark(source) if is_run else None
    if watermark is not None and watermark.shape[1:] != (h, w):
        raise EvtoolError(f"{source} was trained at {watermark.shape[2]}x{watermark.shape[1]}; its "
                          f"watermark cannot serve a {w}x{h} sensor (leave --size out)")
    cam = None
    if camera is not None:
        from runtime.calibration import load_calibration

        calib = load_calibration(camera, w, h)
        calib.check_size(w, h, "the bundle (--size)")
        cam = {k: v for k, v in calib.to_dict().items() if k != "info"}
    settings = ExportSettings(width=w, height=h, split=(int(k_j[0]), int(k_j[1])),
                              codec=codec or WireCodec.FP16.value, blocks=blocks,
                              scene_id=scene_id or "scene",
                              triton_sequences=triton_sequences or DEFAULT_MAX_SEQUENCES,
                              middle_precision=middle_precision or "fp32", camera=cam)
    blocks_for_int8 = None
    if settings.middle_precision == "int8":
        if calibration_events is None:
            raise EvtoolError("--middle-precision int8 needs --calibration EVENTS (a recording of "
                              "the room: the int8 ranges are calibrated on what the middle sees)")
        blocks_for_int8 = calibration_blocks(calibration_events, BlockStep(blocks, w, h, watermark))
    elif calibration_events is not None:
        raise EvtoolError("--calibration is for --middle-precision int8")
    dev, srv = export_bundles(model, device_dir, server_dir, settings, watermark=watermark,
                              source=str(source), overwrite=overwrite,
                              middle_calibration=blocks_for_int8,
                              inputs=[Path(p) for p in (source, calibration_events, camera)
                                      if p is not None])
    return dev, srv, watermark is not None
