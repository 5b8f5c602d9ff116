"""One place that opens ONNX graphs with onnxruntime (CPU, the threads asked for, its own log
quiet): a file that is not a graph onnxruntime can load, or whose inputs and outputs are not
the ones the caller runs, is one line naming the file, never onnxruntime's traceback."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from runtime.errors import EvtoolError


def open_session(path: str | Path, threads: int = 1, *, what: str = "graph",
                 inputs: Sequence[str] | None = None, outputs: Sequence[str] | None = None,
                 fix: str = "re-export the bundle") -> Any:
    """An ``onnxruntime.InferenceSession`` of ``path`` on ``threads`` intra-op threads.
    ``inputs`` / ``outputs``: the tensor names the graph must have (in any order)."""
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise EvtoolError(f"{what} {path} not found; {fix}")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime's InvalidProtobuf, Fail, ...: all plain Exceptions
        problem = " ".join(str(e).split())[:160]
        raise EvtoolError(f"{path}: not a {what} onnxruntime can load ({problem}); {fix}") from None
    for side, want in (("inputs", inputs), ("outputs", outputs)):
        if want is None:
            continue
        have = sorted(t.name for t in (sess.get_inputs() if side == "inputs" else sess.get_outputs()))
        if have != sorted(want):
            raise EvtoolError(f"{path}: a {what} with {side} {', '.join(sorted(want))} expected, the "
                              f"graph has {', '.join(have[:6]) or 'none'}; {fix}")
    return sess
