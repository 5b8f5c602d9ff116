"""The server's middle in int8: static QDQ quantization calibrated on the middle's own inputs.

The middle is most of a query's compute (bench/query.py: 80 ms a window on one core, fp32, at
240x180). onnxruntime runs a QDQ graph's convolutions as integer kernels (VNNI's u8 x s8
dot products where the CPU has them): the same middle in 24 ms a window on an AVX512-VNNI
EPYC. Activations are uint8 and weights int8 per output channel (onnxruntime's
recommendation for CNNs on x86), with the activations' ranges calibrated (min/max) on what the
middle really sees: its wire input and its recurrent states, window after window, over blocks
of real voxels run through the exported fp32 front and middle (the wire codec included). The
graph keeps its inputs and outputs (names, dtypes, shapes): a server bundle with an int8
middle is served, and checked by the device, like any other.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from runtime.choices import MiddlePrecision
from runtime.device.blocks import BlockStep
from runtime.errors import EvtoolError

MIDDLE_PRECISIONS = tuple(p.value for p in MiddlePrecision)
_NP = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(uint8)": np.uint8,
       "tensor(int8)": np.int8}


def _session(m: onnx.ModelProto) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    return ort.InferenceSession(m.SerializeToString(), opts, providers=["CPUExecutionProvider"])


def _zeros(sess: ort.InferenceSession, prefix: str) -> dict[str, np.ndarray]:
    return {i.name: np.zeros(tuple(d if isinstance(d, int) else 1 for d in i.shape), _NP[i.type])
            for i in sess.get_inputs() if i.name.startswith(prefix)}


def middle_feeds(front: onnx.ModelProto, middle: onnx.ModelProto, blocks: Iterable[np.ndarray]
                 ) -> list[dict[str, np.ndarray]]:
    """The middle's inputs (wire tensor and states) at every window of ``blocks`` (each
    ``[T, B, Hp, Wp]`` padded voxels, states from zero at each block start, as served)."""
    fs, ms = _session(front), _session(middle)
    out_names = [o.name for o in ms.get_outputs()]
    f_out = [o.name for o in fs.get_outputs()]
    feeds = []
    for block in blocks:
        f_state, m_state = _zeros(fs, "state_in."), _zeros(ms, "state_in.")
        for v in block:
            fo = dict(zip(f_out, fs.run(None, {"voxel": v[None].astype(np.float32), **f_state}),
                          strict=True))
            f_state = {f"state_in.{k[len('state_out.'):]}": x for k, x in fo.items()
                       if k.startswith("state_out.")}
            feed = {"front_out": fo["front_out"], **m_state}
            feeds.append(feed)
            mo = dict(zip(out_names, ms.run(None, feed), strict=True))
            m_state = {f"state_in.{k[len('state_out.'):]}": x for k, x in mo.items()
                       if k.startswith("state_out.")}
    if not feeds:
        raise EvtoolError("no calibration windows for the int8 middle")
    return feeds


def quantize_middle(middle: onnx.ModelProto, feeds: list[dict[str, np.ndarray]]) -> onnx.ModelProto:
    """``middle`` with its convolutions (and the ops onnxruntime quantizes with them) in QDQ
    int8, activations calibrated on ``feeds`` (:func:`middle_feeds`)."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter(feeds)

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self.it, None)

    level = logging.getLogger().level
    logging.getLogger().setLevel(logging.ERROR)  # onnxruntime.quantization's advice lines
    try:
        with tempfile.TemporaryDirectory() as d:
            src, dst = Path(d) / "middle.onnx", Path(d) / "middle-int8.onnx"
            onnx.save(middle, str(src))
            quantize_static(str(src), str(dst), Reader(), quant_format=QuantFormat.QDQ,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            per_channel=True)
            return onnx.load(str(dst))
    finally:
        logging.getLogger().setLevel(level)


CALIBRATION_BLOCKS = 8


def calibration_blocks(path: str | Path, step: BlockStep, count: int = CALIBRATION_BLOCKS
                       ) -> list[np.ndarray]:
    """Up to ``count`` blocks of voxels ``[T, B, H, W]``, evenly spaced over the recording at
    ``path``, cut by ``step`` (the bundle's block step: windows, filter, watermark), i.e. what the
    served middle will see. Two passes over the file (count, then cut the chosen blocks): a long
    recording is never held in memory."""
    from runtime.device.pipeline import count_windows
    from runtime.device.windows import iter_blocks
    from runtime.io import open_events

    src = open_events(path, width=step.width, height=step.height)
    if src.sensor_size != (step.width, step.height):
        raise EvtoolError(f"{path}: sensor {src.width}x{src.height}, the bundle is "
                          f"{step.width}x{step.height}")
    _, windows = count_windows(src, step.windows)
    pick = _spaced(windows // step.spec.unroll, count, windows, step.spec.unroll, str(path))
    return [step(b) for i, b in enumerate(iter_blocks(step.windows(src.chunks()), step.spec.unroll))
            if i in pick]


def spaced_blocks(windows: list[np.ndarray], step: BlockStep, count: int = CALIBRATION_BLOCKS,
                  where: str = "the recording") -> list[np.ndarray]:
    """Up to ``count`` non-overlapping blocks of ``windows``, evenly spaced, as ``step``'s voxels."""
    u = step.spec.unroll
    pick = _spaced(len(windows) // u, count, len(windows), u, where)
    return [step(windows[i * u:(i + 1) * u]) for i in sorted(pick)]


def _spaced(blocks: int, count: int, windows: int, unroll: int, where: str) -> set[int]:
    """Indices of up to ``count`` of ``blocks`` consecutive blocks, evenly spaced."""
    if blocks < 1:
        raise EvtoolError(f"{where}: {windows} windows, fewer than one block ({unroll}) to "
                          "calibrate the int8 middle on")
    return {int(i) for i in np.linspace(0, blocks - 1, min(count, blocks))}
