"""File-to-file steps: every window's voxel grid to .npy, and filtered block volumes to .npz
(through the one block step, :class:`runtime.device.blocks.BlockStep`)."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from runtime.device.blocks import BlockSpec, BlockStep, block_times
from runtime.device.filter import FilterConfig
from runtime.device.voxel import DEFAULT_BINS, events_to_voxel
from runtime.device.windows import DEFAULT_UNROLL, WindowSpec, iter_blocks, iter_windows
from runtime.errors import EvtoolError
from runtime.io import EventSource, open_events
from runtime.outputs import check_output_file, check_planned_bytes, written_on_success
from runtime.progress import progress

_NPY_HEADER = 128  # bytes reserved for the .npy header, written once the count is known
MAX_BINS = 256  # temporal bins per window (E2VID takes 5; the paper's filter 5 to 15)
DEFAULT_MAX_BYTES = 4 << 30  # the largest output written unless the caller raises the cap


def count_windows(src: EventSource, cut: Callable[[Iterator[np.ndarray]], Iterator[np.ndarray]]
                  ) -> tuple[int, int]:
    """(events, complete windows ``cut`` makes of them) of a source, in one pass that
    voxelises nothing."""
    sizes: list[int] = []

    def counted() -> Iterator[np.ndarray]:
        for c in src.chunks():
            sizes.append(len(c))
            yield c

    windows = sum(1 for _ in cut(counted()))
    return sum(sizes), windows


def _no_window(path: str | Path, events: int, spec: WindowSpec) -> EvtoolError:
    size = (f"{spec.num_events:,} events" if spec.num_events is not None
            else f"{(spec.duration_us or 0) / 1000:g} ms")
    return EvtoolError(f"{path}: {events:,} events make no complete window of {size}; give a "
                       "smaller --window-events (or --window-ms)")


def _check_bins(num_bins: int) -> None:
    if not 1 <= num_bins <= MAX_BINS:
        raise EvtoolError(f"--bins must be 1..{MAX_BINS}, got {num_bins}")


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
    overwrite: bool = False,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> tuple[int, tuple[int, ...]]:
    """Voxelise every complete window of a file into ``out`` (.npy, ``[N, B, H, W]`` float32).

    Streams: each window's grid goes straight to disk, so memory stays bounded by one chunk
    of events whatever the file's length. A first pass counts the windows, so an output above
    ``max_bytes``, or one with no window, is refused before anything is written; an existing
    ``out`` is replaced only with ``overwrite``. Returns the number of windows and the shape.
    """
    _check_bins(num_bins)
    out = check_output_file(out, overwrite=overwrite, what="voxel")
    src = open_events(events_path, width=width, height=height, format=format)
    spec = (spec or WindowSpec()).resolved(src.width, src.height)
    shape = (num_bins, src.height, src.width)
    events, planned = count_windows(src, lambda c: iter_windows(c, spec))
    if planned == 0:
        raise _no_window(events_path, events, spec)
    check_planned_bytes(planned * int(np.prod(shape)) * 4, max_bytes,
                        f"{planned:,} windows of {list(shape)} float32", "--max-gb")
    n = 0
    try:
        with written_on_success(out) as dest, open(dest, "wb") as f, \
                progress("voxel grids", total=planned, unit="windows") as bar:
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
    except OSError as e:
        raise EvtoolError(f"{out}: cannot write ({e.strerror or e})") from None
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
    overwrite: bool = False,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> int:
    """Block volumes before (``raw``) and after (``voxels``) the sensor filter, in one .npz
    ``[blocks, unroll·B, H, W]`` float32, with the block start/end times (µs). Returns the count.

    Both volumes are held in memory until the .npz is written: the block count is known first
    (one counting pass), and more than ``max_bytes`` of them, or no block, is refused."""
    _check_bins(num_bins)
    out = check_output_file(out, overwrite=overwrite, what="filtered-blocks")
    src = open_events(events_path, width=width, height=height, format=format)
    step = BlockStep(BlockSpec(window=spec or WindowSpec(), num_bins=num_bins, unroll=unroll,
                               sensor_filter=config), src.width, src.height)
    events, windows = count_windows(src, step.windows)
    planned = windows // unroll
    if planned == 0:
        if windows == 0:
            raise _no_window(events_path, events, step.spec.window)
        raise EvtoolError(f"{events_path}: {windows} windows, fewer than one block of {unroll}; "
                          f"give --unroll {windows}")
    check_planned_bytes(2 * planned * unroll * num_bins * src.width * src.height * 4, max_bytes,
                        f"{planned:,} blocks (raw and filtered)", "--max-gb")
    raw, filtered, t0, t1 = [], [], [], []
    with progress("sensor filter", total=planned, unit="blocks") as bar:
        for block in iter_blocks(step.windows(src.chunks()), unroll):
            vol = step.volume(block)
            raw.append(vol)
            filtered.append(step.from_volume(vol).reshape(vol.shape))
            times = block_times(block)
            t0.append(times[0])
            t1.append(times[1])
            bar.advance(1)
    try:  # a file object: np.savez would add .npz to a path without it
        with written_on_success(out) as dest, open(dest, "wb") as f:
            np.savez(f, voxels=np.stack(filtered), raw=np.stack(raw),
                     t_start_us=np.asarray(t0, np.int64), t_end_us=np.asarray(t1, np.int64),
                     variant=config.variant, median=config.median_window, reflect=config.reflect,
                     mask=config.mask, prefilter=config.prefilter, fill=config.fill,
                     config=json.dumps(dataclasses.asdict(config), sort_keys=True))
    except OSError as e:
        raise EvtoolError(f"{out}: cannot write ({e.strerror or e})") from None
    return len(filtered)
