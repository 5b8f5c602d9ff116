"""HDF5 readers: ``events/{t,x,y,p}`` and ``xs/ys/ts/ps`` layouts, DSEC (its Blosc filters via
``hdf5plugin``, ``t_offset``, 640x480), MVSEC's ``davis/left/events`` N x 4 matrix (346x260)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import EventFileError
from runtime.io.core import TIME_SCALE, EventSource, EventValidator, check_sensor_size

# ---- HDF5 ----------------------------------------------------------------------------------


_H5_LAYOUTS = (("events/t", "events/x", "events/y", "events/p"), ("ts", "xs", "ys", "ps"),
               ("events/ts", "events/xs", "events/ys", "events/ps"))
_H5_MATRICES = ("davis/left/events", "davis/right/events")  # MVSEC: N x 4 float64 [x, y, t_s, p]
DSEC_SIZE = (640, 480)  # DSEC's event cameras (Prophesee Gen3.1); its files store no size
MVSEC_SIZE = (346, 260)  # MVSEC's DAVIS 346


def _h5_size(f: Any) -> tuple[int, int] | None:
    for holder in (f, f.get("events")):
        if holder is None:
            continue
        attrs = holder.attrs
        if "width" in attrs and "height" in attrs:
            return int(attrs["width"]), int(attrs["height"])
        if "sensor_resolution" in attrs:  # event_utils / E2VID h5: (height, width)
            hh, ww = (int(v) for v in attrs["sensor_resolution"][:2])
            return ww, hh
    return None


def open_h5(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    try:
        import h5py
    except ImportError:  # pragma: no cover - depends on the install
        raise EventFileError(path, "reading HDF5 needs h5py: pip install 'evtool-privloc[io]'") from None
    try:  # registers the compression filters DSEC's files use (Blosc, zstd, ...)
        import hdf5plugin  # noqa: F401
    except ImportError:  # pragma: no cover - depends on the install
        pass
    try:
        with h5py.File(path, "r") as f:
            matrix = next((k for k in _H5_MATRICES if k in f), None)
            if matrix is not None:
                return _open_h5_matrix(path, f, matrix, size, time_unit)
            layout = next((lay for lay in _H5_LAYOUTS if all(k in f for k in lay)), None)
            if layout is None:
                raise EventFileError(path, "HDF5 file has none of events/{t,x,y,p}, xs/ys/ts/ps "
                                     "or davis/left/events datasets")
            for k in layout:
                d = f[k]
                if not isinstance(d, h5py.Dataset) or d.ndim != 1 or d.dtype.kind not in "iufb":
                    raise EventFileError(path, f"HDF5 {k} must be a 1-D numeric dataset")
            n = f[layout[0]].shape[0]
            if any(f[k].shape[0] != n for k in layout):
                raise EventFileError(path, "truncated file: t, x, y, p datasets differ in length",
                                     row=min(f[k].shape[0] for k in layout) + 1)
            stored = _h5_size(f)
            if stored is None and "ms_to_idx" in f:  # the DSEC layout
                stored = DSEC_SIZE
            t_is_float = np.issubdtype(f[layout[0]].dtype, np.floating)
            t_offset = int(f["t_offset"][()]) if "t_offset" in f else 0  # DSEC
    except OSError as e:
        raise EventFileError(path, f"not a readable HDF5 file ({e})") from None
    size = size or stored
    if size is None:
        raise EventFileError(path, "HDF5 file stores no sensor size; pass --width/--height")
    w, h = size
    check_sensor_size(path, w, h)
    unit = time_unit or ("s" if t_is_float else "us")
    scale = TIME_SCALE[unit]

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        v = EventValidator(path, w, h, time_scale=scale)
        with h5py.File(path, "r") as f:
            ds = [f[k] for k in layout]
            for i in range(0, n, chunk_size):
                t, x, y, p = (d[i: i + chunk_size] for d in ds)
                if t_offset:
                    t = t.astype(np.int64) + t_offset
                yield v(t, x, y, p)

    return EventSource(path, "h5", w, h, chunker)


def _open_h5_matrix(path: Path, f: Any, key: str, size: tuple[int, int] | None,
                    time_unit: str | None) -> EventSource:
    """MVSEC's ``davis/{left,right}/events``: one N x 4 float64 dataset [x, y, t (s), p ±1]."""
    import h5py

    d = f[key]
    if not isinstance(d, h5py.Dataset) or d.ndim != 2 or d.shape[1] != 4 or d.dtype.kind not in "iuf":
        raise EventFileError(path, f"HDF5 {key} must be an N x 4 numeric dataset [x, y, t, p]")
    n = d.shape[0]
    w, h = size or _h5_size(f) or MVSEC_SIZE
    check_sensor_size(path, w, h)
    scale = TIME_SCALE[time_unit or "s"]

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        import h5py

        v = EventValidator(path, w, h, time_scale=scale)
        with h5py.File(path, "r") as g:
            ds = g[key]
            for i in range(0, n, chunk_size):
                block = ds[i: i + chunk_size]
                yield v(block[:, 2], block[:, 0], block[:, 1], block[:, 3])

    return EventSource(path, "h5", w, h, chunker)


