"""Device and server side of evtool: numpy, onnxruntime and opencv only (never torch or onnx).

Modules: :mod:`runtime.events` (event I/O), :mod:`runtime.windows` (windows and blocks),
:mod:`runtime.voxel` (E2VID voxel grids).
"""

from runtime.errors import EventFileError, EvtoolError

__all__ = ["EventFileError", "EvtoolError"]
