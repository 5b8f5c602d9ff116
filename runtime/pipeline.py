"""Steps that chain the runtime modules: file -> windows -> voxels (-> filter)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.events import open_events
from runtime.progress import progress
from runtime.voxel import events_to_voxel
from runtime.windows import WindowSpec, iter_windows

_NPY_HEADER = 128  # bytes reserved for the .npy header, written once the count is known


def write_voxels(
    events_path: str | Path,
    out: str | Path,
    *,
    spec: WindowSpec | None = None,
    num_bins: int = 5,
    normalize: bool = True,
    width: int | None = None,
    height: int | None = None,
    format: str | None = None,
) -> tuple[int, tuple[int, ...]]:
    """Voxelise every complete window of a file into ``out`` (.npy, ``[N, B, H, W]`` float32).

    Streams: each window's grid goes straight to disk, so memory stays bounded by one chunk
    of events whatever the file's length. Returns the number of windows and the array shape.
    """
    src = open_events(events_path, width=width, height=height, format=format)
    spec = (spec or WindowSpec()).resolved(src.width, src.height)
    shape = (num_bins, src.height, src.width)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with open(out, "wb") as f, progress("voxel grids", unit="windows") as bar:
        f.write(b"\0" * _NPY_HEADER)
        for w in iter_windows(src.chunks(), spec):
            f.write(events_to_voxel(w, num_bins, src.width, src.height,
                                    normalize=normalize).tobytes())
            n += 1
            bar.advance(1)
        f.seek(0)
        header = {"descr": "<f4", "fortran_order": False, "shape": (n, *shape)}
        np.lib.format.write_array_header_1_0(f, header)
        assert f.tell() == _NPY_HEADER, "npy header size changed"
    return n, (n, *shape)
