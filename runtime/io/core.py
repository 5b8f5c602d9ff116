"""The one in-memory event form, its validator and the opened-file handle every reader returns.

The form (DESIGN §3) is a numpy structured array of :data:`EVENT_DTYPE` (``t`` int64
microseconds, ``x``/``y`` uint16, ``p`` int8 in {+1, -1}), sorted by ``t``, together with the
sensor size ``(width, height)``; :class:`Recording` bundles both. Every reader converts its
format to that form through :class:`EventValidator`, which rejects bad input with an
:class:`~runtime.errors.EventFileError` naming the file, the row (1-based event index; the line
number for text files) and the problem. Limits: :data:`MAX_SENSOR_SIDE` per sensor side, times
in [0, :data:`MAX_TIME_US`) µs.
"""

from __future__ import annotations

import zipfile
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import EventFileError

EVENT_DTYPE = np.dtype([("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")])
"""Structured dtype of the one in-memory event form."""

DAVIS240C_SIZE = (240, 180)
"""(width, height) assumed for ECD text files when no sensor size is given."""

DEFAULT_CHUNK = 1 << 20  # events per chunk when streaming

TIME_SCALE = {"s": 1e6, "ms": 1e3, "us": 1.0}

MAX_SENSOR_SIDE = 8192
"""Largest sensor width or height accepted (today's largest event sensors are 1280x720; the
in-memory coordinates are uint16). Larger sizes are refused before anything is allocated."""

MAX_TIME_US = 1 << 62
"""Event times must lie in [0, 2^62) µs (about 146,000 years): negative times are refused
(shift the recording), larger ones would overflow the int64 microseconds."""

UNREADABLE = (OSError, EOFError, ValueError, TypeError, IndexError, KeyError, zlib.error,
              zipfile.BadZipFile)  # what decoders raise on corrupt input


def check_sensor_size(source: str | Path, width: int, height: int) -> None:
    if not (0 < width <= MAX_SENSOR_SIDE and 0 < height <= MAX_SENSOR_SIDE):
        raise EventFileError(source, f"invalid sensor size {width}x{height} (each side must be "
                             f"1..{MAX_SENSOR_SIDE})")


@dataclass(frozen=True)
class Recording:
    """Events with their sensor size. ``events`` is :data:`EVENT_DTYPE`, sorted by ``t``."""

    events: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        if self.events.dtype != EVENT_DTYPE:
            raise TypeError(f"events must have dtype {EVENT_DTYPE}, got {self.events.dtype}")

    def __len__(self) -> int:
        return int(self.events.shape[0])

    @property
    def sensor_size(self) -> tuple[int, int]:
        """``(width, height)``."""
        return (self.width, self.height)

    @property
    def t_start_us(self) -> int:
        return int(self.events["t"][0]) if len(self) else 0

    @property
    def t_end_us(self) -> int:
        return int(self.events["t"][-1]) if len(self) else 0

    @property
    def duration_s(self) -> float:
        return (self.t_end_us - self.t_start_us) * 1e-6



class EventValidator:
    """The one validator every reader uses; it carries state across the chunks of one file.

    Call it with raw columns (any numeric dtype) and get a structured :data:`EVENT_DTYPE`
    array back, or an :class:`EventFileError` naming file, row and problem. Checks: NaN or
    infinite time, time outside [0, :data:`MAX_TIME_US`), time going backwards (also across
    chunks), non-numeric columns, non-integral or out-of-sensor
    coordinates, polarity not in {+1, -1} (with ``zero_is_negative``, 0/1 encodings map 0 to
    -1, and a file that mixes 0 and -1 is refused).
    """

    def __init__(
        self,
        source: str | Path,
        width: int,
        height: int,
        *,
        time_scale: float = 1.0,
        zero_is_negative: bool = True,
        first_row: int = 1,
    ) -> None:
        check_sensor_size(source, width, height)
        self.source = str(source)
        self.width = int(width)
        self.height = int(height)
        self.time_scale = float(time_scale)
        self.zero_is_negative = zero_is_negative
        self.next_row = first_row
        self.last_t: int | None = None
        self._seen_zero = False
        self._seen_minus = False

    def _fail(self, index: int, problem: str, rows: np.ndarray | None = None) -> EventFileError:
        row = int(rows[index]) if rows is not None else self.next_row + int(index)
        return EventFileError(self.source, problem, row=row)

    def __call__(
        self,
        t: np.ndarray,
        x: np.ndarray,
        y: np.ndarray,
        p: np.ndarray,
        rows: np.ndarray | None = None,
    ) -> np.ndarray:
        """Validate one chunk. ``rows`` optionally gives each event's row (e.g. text lines)."""
        n = len(t)
        if not (len(x) == len(y) == len(p) == n):
            raise EventFileError(self.source, "columns t, x, y, p have different lengths")
        for name, col in (("t", t), ("x", x), ("y", y), ("p", p)):
            if col.ndim != 1 or col.dtype.kind not in "iufb":
                raise EventFileError(self.source, f"column {name} must be a 1-D array of numbers, "
                                     f"got {col.dtype} {list(col.shape)}")
        out = np.empty(n, dtype=EVENT_DTYPE)
        if n == 0:
            return out
        # time (checked in float64 before the int64 cast, so nothing wraps)
        scaled = t.astype(np.float64) * self.time_scale
        bad = ~np.isfinite(scaled)
        if bad.any():
            raise self._fail(int(np.argmax(bad)), "time is NaN or infinite", rows)
        bad = (scaled < 0) | (scaled >= MAX_TIME_US)
        if bad.any():
            i = int(np.argmax(bad))
            raise self._fail(i, f"time {t[i]} is outside [0, {MAX_TIME_US}) us (negative times "
                             "are refused: shift the recording to start at 0)", rows)
        if t.dtype.kind in "iu" and self.time_scale == 1.0:
            t_us = t.astype(np.int64)  # exact
        else:
            t_us = np.rint(scaled).astype(np.int64)
        if self.last_t is not None and t_us[0] < self.last_t:
            raise self._fail(0, f"time goes backwards ({t_us[0]} us after {self.last_t} us)",
                             rows)
        if n > 1:
            back = np.diff(t_us) < 0
            if back.any():
                i = int(np.argmax(back)) + 1
                raise self._fail(i, f"time goes backwards ({t_us[i]} us after {t_us[i - 1]} us)",
                                 rows)
        out["t"] = t_us
        # coordinates
        for name, col, limit in (("x", x, self.width), ("y", y, self.height)):
            if np.issubdtype(col.dtype, np.floating):
                bad = ~np.isfinite(col) | (col != np.floor(col))
                if bad.any():
                    i = int(np.argmax(bad))
                    raise self._fail(i, f"{name}={col[i]} is not an integer pixel coordinate",
                                     rows)
            bad = (col < 0) | (col >= limit)
            if bad.any():
                i = int(np.argmax(bad))
                raise self._fail(
                    i, f"{name}={col[i]} outside the sensor ({self.width}x{self.height}); "
                    "pass the right sensor size (--width/--height)", rows)
            out[name] = col
        # polarity
        if p.dtype == np.bool_:
            out["p"] = np.where(p, 1, -1)
        else:
            is_one = p == 1
            is_minus = p == -1
            is_zero = p == 0 if self.zero_is_negative else np.zeros(n, dtype=bool)
            bad = ~(is_one | is_minus | is_zero)
            if bad.any():
                i = int(np.argmax(bad))
                raise self._fail(i, f"bad polarity {p[i]} (expected +1/-1 or 1/0)", rows)
            # first index of each encoding (-1: seen in an earlier chunk); the later one is bad
            first_zero = -1 if self._seen_zero else (int(np.argmax(is_zero)) if is_zero.any()
                                                     else None)
            first_minus = -1 if self._seen_minus else (int(np.argmax(is_minus)) if is_minus.any()
                                                       else None)
            if first_zero is not None and first_minus is not None:
                raise self._fail(max(first_zero, first_minus),
                                 "polarity mixes 0 and -1 encodings", rows)
            self._seen_zero = first_zero is not None
            self._seen_minus = first_minus is not None
            out["p"] = np.where(is_one, 1, -1)
        self.last_t = int(t_us[-1])
        self.next_row += n
        return out




@dataclass(frozen=True)
class EventSource:
    """An opened event file: sensor size, format and a chunk iterator. Nothing is read yet."""

    path: Path
    format: str
    width: int
    height: int
    _chunker: Callable[[int], Iterator[np.ndarray]]
    size_known: bool = True  # False: the file stores no size (ECD default, or scanned .dat)

    @property
    def sensor_size(self) -> tuple[int, int]:
        return (self.width, self.height)

    def chunks(self, chunk_size: int = DEFAULT_CHUNK) -> Iterator[np.ndarray]:
        """Yield validated :data:`EVENT_DTYPE` chunks of about ``chunk_size`` events.

        A decoder's own exception on corrupt input (truncated gzip, bad zip, HDF5 read error)
        becomes an :class:`EventFileError` naming the file."""
        yielded = False
        it = self._chunker(chunk_size)
        while True:
            try:
                chunk = next(it)
            except StopIteration:
                break
            except EventFileError:
                raise
            except UNREADABLE as e:
                raise EventFileError(self.path, f"corrupt or truncated {self.format} file "
                                     f"({type(e).__name__}: {str(e)[:200]})") from None
            if len(chunk):
                yielded = True
                yield chunk
        if not yielded:
            raise EventFileError(self.path, "file holds no events")

    def read(self) -> Recording:
        """Read the whole file into one :class:`Recording`."""
        parts = list(self.chunks())
        events = parts[0] if len(parts) == 1 else np.concatenate(parts)
        return Recording(events, self.width, self.height)


def need_module(module: str, path: Path, what: str) -> Any:
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:  # pragma: no cover - depends on the install
        raise EventFileError(path, f"reading {what} needs {module}: pip install "
                             "'evtool-privloc[io]'") from None


def random_recording(n: int = 5000, width: int = 64, height: int = 48, seed: int = 0,
                     t_span_us: int = 200_000) -> Recording:
    """Uniformly random events (sorted times, ±1 polarity): tests, benchmarks, kernel warm-up."""
    rng = np.random.default_rng(seed)
    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(0, t_span_us, n))
    ev["x"] = rng.integers(0, width, n)
    ev["y"] = rng.integers(0, height, n)
    ev["p"] = rng.choice(np.array([-1, 1], np.int8), n)
    return Recording(ev, width, height)



def summarize(source: EventSource) -> dict[str, Any]:
    """Streaming statistics for ``evtool info``."""
    count = pos = 0
    t_start = t_end = None
    for chunk in source.chunks():
        count += len(chunk)
        pos += int((chunk["p"] > 0).sum())
        if t_start is None:
            t_start = int(chunk["t"][0])
        t_end = int(chunk["t"][-1])
    assert t_start is not None and t_end is not None
    duration = (t_end - t_start) * 1e-6
    return {
        "path": str(source.path),
        "format": source.format,
        "count": count,
        "t_start_us": t_start,
        "t_end_us": t_end,
        "duration_s": duration,
        "rate_ev_per_s": count / duration if duration > 0 else None,  # None: one instant (JSON null)
        "width": source.width,
        "height": source.height,
        "positive": pos,
        "negative": count - pos,
        "positive_ratio": pos / count,
    }
