"""File-to-file steps: every window's voxel grid to .npy, and filtered block volumes to .npz
(through the one block step, :class:`runtime.device.blocks.BlockStep`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.device.blocks import BlockSpec, BlockStep, block_times
from runtime.device.sensor_filter import FilterConfig
from runtime.device.voxel import DEFAULT_BINS, events_to_voxel
from runtime.device.windows import DEFAULT_UNROLL, WindowSpec, iter_blocks, iter_windows
from runtime.io import open_events
from runtime.progress import progress

_NPY_HEADER = 128  # bytes reserved for the .npy header, written once the count is known


def write_voxels(
    events_path: str | Path,
    out: str | Path,
    *,
    spec: WindowSpec | None = None,
    num_bins: int = DEFAULT_BINS,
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
    num_bins: int = DEFAULT_BINS,
    unroll: int = DEFAULT_UNROLL,
    width: int | None = None,
    height: int | None = None,
    format: str | None = None,
) -> int:
    """Block volumes before (``raw``) and after (``voxels``) the sensor filter, in one .npz
    ``[blocks, unroll·B, H, W]`` float32, with the block start/end times (µs). Returns the count."""
    src = open_events(events_path, width=width, height=height, format=format)
    step = BlockStep(BlockSpec(window=spec or WindowSpec(), num_bins=num_bins, unroll=unroll,
                               sensor_filter=config), src.width, src.height)
    raw, filtered, t0, t1 = [], [], [], []
    with progress("sensor filter", unit="blocks") as bar:
        for block in iter_blocks(step.windows(src.chunks()), unroll):
            vol = step.volume(block)
            raw.append(vol)
            filtered.append(step.from_volume(vol).reshape(vol.shape))
            times = block_times(block)
            t0.append(times[0])
            t1.append(times[1])
            bar.advance(1)
    shape = (0, unroll * num_bins, src.height, src.width)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, voxels=np.stack(filtered) if filtered else np.zeros(shape, np.float32),
             raw=np.stack(raw) if raw else np.zeros(shape, np.float32),
             t_start_us=np.asarray(t0, np.int64), t_end_us=np.asarray(t1, np.int64),
             variant=config.variant, median=config.median_window, reflect=config.reflect)
    return len(filtered)
