"""numpy ``.npz`` with arrays ``t x y p`` (or one structured ``events``) and optional
``width``/``height`` scalars."""

from __future__ import annotations

import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from runtime.errors import EventFileError
from runtime.io.core import TIME_SCALE, EventSource, EventValidator, check_sensor_size

# ---- npz -----------------------------------------------------------------------------------


def open_npz(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    try:
        z = np.load(path, allow_pickle=False)
    except (ValueError, OSError, zipfile.BadZipFile) as e:
        raise EventFileError(path, f"not a readable .npz file ({e})") from None
    with z:
        keys = set(z.files)
        if "events" in keys:
            arr = z["events"]
            if arr.dtype.names is None or not {"t", "x", "y", "p"} <= set(arr.dtype.names):
                raise EventFileError(path, "'events' must be a structured array with t, x, y, p")
            cols = {k: arr[k] for k in "txyp"}
        elif {"t", "x", "y", "p"} <= keys:
            cols = {k: z[k] for k in "txyp"}
        else:
            raise EventFileError(path, f".npz needs arrays t, x, y, p (or 'events'); has {sorted(keys)}")
        stored = None
        if {"width", "height"} <= keys:
            wh = [z["width"], z["height"]]
            if not all(a.shape == () and a.dtype.kind in "iu" for a in wh):
                raise EventFileError(path, ".npz width and height must be integer scalars")
            stored = (int(wh[0]), int(wh[1]))
    n = len(cols["t"])
    if any(len(c) != n for c in cols.values()):
        raise EventFileError(path, "truncated file: t, x, y, p differ in length",
                             row=min(len(c) for c in cols.values()) + 1)
    size = size or stored
    if size is None:
        raise EventFileError(path, ".npz stores no width/height; pass --width/--height")
    w, h = size
    check_sensor_size(path, w, h)
    scale = TIME_SCALE[time_unit or ("s" if np.issubdtype(cols["t"].dtype, np.floating) else "us")]

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        v = EventValidator(path, w, h, time_scale=scale)
        for i in range(0, n, chunk_size):
            s = slice(i, i + chunk_size)
            yield v(cols["t"][s], cols["x"][s], cols["y"][s], cols["p"][s])

    return EventSource(path, "npz", w, h, chunker)


