"""Steps that chain the runtime modules: file -> windows -> voxels (-> filter)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.events import open_events
from runtime.progress import progress
from runtime.sensor_filter import FilterConfig, sensor_filter
from runtime.voxel import block_volume, events_to_voxel
from runtime.windows import WindowSpec, iter_blocks, iter_windows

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


def write_filtered_blocks(
    events_path: str | Path,
    out: str | Path,
    config: FilterConfig,
    *,
    spec: WindowSpec | None = None,
    num_bins: int = 5,
    unroll: int = 10,
    width: int | None = None,
    height: int | None = None,
    format: str | None = None,
) -> int:
    """Block volumes before (``raw``) and after (``voxels``) the sensor filter, in one .npz
    ``[blocks, unroll·B, H, W]`` float32, with the block start/end times (µs). Returns the count."""
    src = open_events(events_path, width=width, height=height, format=format)
    spec = (spec or WindowSpec()).resolved(src.width, src.height)
    raw, filtered, t0, t1 = [], [], [], []
    with progress("sensor filter", unit="blocks") as bar:
        for block in iter_blocks(iter_windows(src.chunks(), spec), unroll):
            vol = block_volume([events_to_voxel(w, num_bins, src.width, src.height) for w in block])
            raw.append(vol)
            filtered.append(sensor_filter(vol, config))
            t0.append(int(block[0]["t"][0]) if len(block[0]) else 0)
            t1.append(int(block[-1]["t"][-1]) if len(block[-1]) else 0)
            bar.advance(1)
    shape = (0, unroll * num_bins, src.height, src.width)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, voxels=np.stack(filtered) if filtered else np.zeros(shape, np.float32),
             raw=np.stack(raw) if raw else np.zeros(shape, np.float32),
             t_start_us=np.asarray(t0, np.int64), t_end_us=np.asarray(t1, np.int64),
             variant=config.variant, median=config.median, reflect=config.reflect)
    return len(filtered)
