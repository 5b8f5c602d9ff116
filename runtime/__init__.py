"""Device and server side of evtool: numpy, numba, onnxruntime and opencv (pycolmap and
fastapi on the server), never torch or onnx.

Device: :mod:`runtime.events` (event I/O), :mod:`runtime.windows` (windows and blocks),
:mod:`runtime.voxel` (E2VID voxel grids), :mod:`runtime.sensor_filter` (sensor-level
privacy filter), :mod:`runtime.split_runtime` / :mod:`runtime.device` (front and rear on
onnxruntime), :mod:`runtime.client` (KServe v2 client), :mod:`runtime.features` /
:mod:`runtime.localize_client` (SIFT and poses). Server: :mod:`runtime.server`,
:mod:`runtime.mapping`, :mod:`runtime.localizer`. Shared: :mod:`runtime.bundle`,
:mod:`runtime.kserve`, :mod:`runtime.geometry`.
"""

from runtime.errors import EventFileError, EvtoolError

__all__ = ["EventFileError", "EvtoolError"]
