"""numpy ``.npz`` with arrays ``t x y p`` (or one structured ``events``) and optional
``width``/``height`` scalars."""

from __future__ import annotations

import math
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from runtime.errors import EventFileError
from runtime.io.core import TIME_SCALE, EventSource, EventValidator, check_sensor_size

# ---- npz -----------------------------------------------------------------------------------


def check_npz_members(path: Path) -> None:
    """Read every member's .npy header (not its data) and refuse, before anything is
    allocated, a member that is not an array, an array its member cannot hold (a header that
    claims 10^14 events), and arrays that together need more memory than this machine has."""
    total = 0
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                name = info.filename
                if not name.endswith(".npy"):
                    raise EventFileError(path, f"member {name[:64]!r} is not a numpy array (.npy)")
                with zf.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                            else np.lib.format.read_array_header_2_0)
                    shape, _, dtype = read(f)
                    data_bytes = info.file_size - f.tell()
                need = math.prod(shape) * dtype.itemsize
                if need > data_bytes:
                    raise EventFileError(path, f"member {name[:64]!r} claims shape {shape[:4]} "
                                         f"({need:,} bytes) but holds {max(data_bytes, 0):,}")
                total += need
    except EventFileError:
        raise
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile) as e:
        raise EventFileError(path, f"not a readable .npz file ({' '.join(str(e).split())[:200]})"
                             ) from None
    free = available_memory()
    if free is not None and total > free:
        raise EventFileError(path, f"its arrays need {total / 2 ** 30:.2f} GiB in memory, more than "
                             f"the {free / 2 ** 30:.2f} GiB this machine has free")


def available_memory() -> int | None:
    """Bytes of memory available now (Linux: MemAvailable), None where unknown."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def open_npz(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    check_npz_members(path)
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


