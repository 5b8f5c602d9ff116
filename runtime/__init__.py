"""Device and server side of evtool: numpy, numba, onnxruntime and opencv (pycolmap and the HTTP
stack on the server), never torch or onnx. One package per side, plus what both use:

- :mod:`runtime.io`: event files (every format) and scenes; both sides read files;
- :mod:`runtime.device`: the device chain (windows, voxel grids, filters, watermark, the front
  and rear) and its client; light by rule;
- :mod:`runtime.server`: ``evtool serve``, the map and the localizer; imports no device code;
- shared modules here: :mod:`runtime.bundle` (manifests), :mod:`runtime.split_runtime` (any part
  on onnxruntime), :mod:`runtime.kserve` (the wire format), :mod:`runtime.localize_protocol`,
  :mod:`runtime.features` (SIFT, for queries and for the map), :mod:`runtime.geometry`,
  :mod:`runtime.choices`, :mod:`runtime.progress`, :mod:`runtime.outputs`, :mod:`runtime.errors`.

The rules between them are tests (tests/test_dependency_rule.py).
"""

from runtime.errors import EventFileError, EvtoolError

__all__ = ["EventFileError", "EvtoolError"]
