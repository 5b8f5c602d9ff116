"""Event I/O: one in-memory form, one validator, readers for every supported format.

The in-memory form (DESIGN §3) is a numpy structured array of :data:`EVENT_DTYPE`
(``t`` int64 microseconds, ``x``/``y`` uint16, ``p`` int8 in {+1, -1}), sorted by ``t``,
together with the sensor size ``(width, height)``; :class:`Recording` bundles both.

Every reader converts its format to that form through :class:`EventValidator`, which rejects
bad input with an :class:`~runtime.errors.EventFileError` naming the file, the row (1-based
event index; the line number for text files) and the problem. Readers stream in chunks so a
multi-GB file never needs to be in memory at once (:meth:`EventSource.chunks`). Limits:
:data:`MAX_SENSOR_SIDE` per sensor side, times in [0, :data:`MAX_TIME_US`) µs; a decoder's
own exception on a corrupt container becomes an :class:`EventFileError` too.

Formats (``format=`` name, detected from the extension or the file's magic bytes):

==========  ========================================================  =====================
name        layout                                                     time unit
==========  ========================================================  =====================
``ecd``     ECD / DAVIS240C text ``t x y p`` (``.txt``, ``.txt.gz``,   seconds
            ``.zip`` holding one ``.txt``); polarity 0/1 or ±1
``dat``     the paper's ``events.dat``: raw little-endian float64     seconds (``time_unit``)
            rows ``x y t p``; polarity 0/1 or ±1
``h5``      HDF5 ``events/{x,y,t,p}`` (DSEC: + ``t_offset``,           float: s, integer: µs
            ``ms_to_idx``, 640x480, filters via ``hdf5plugin``),
            ``xs/ys/ts/ps``, or MVSEC ``davis/left/events`` N x 4
            ``[x, y, t_s, p]`` (346x260)
``aedat4``  iniVation AEDAT4 container (first event stream)            µs
``npz``     numpy ``.npz`` with ``t x y p`` (+ ``width``, ``height``)  µs (int64)
``raw``     Prophesee RAW, EVT 3.0 (``% evt 3.0`` header; via          µs
            ``evt3``) or EVT 2.0 (ours, vectorised); sensor size from
            ``% geometry`` / ``% format``
``dat``     also Prophesee's older DAT (``% `` header, CD events)     µs
``bag``     ROS1 bag (via ``rosbags``): the first topic of             µs
            ``dvs_msgs/EventArray`` or ``event_camera_msgs/EventPacket``
            (``evt3`` payloads); sensor size from the messages
==========  ========================================================  =====================

``raw`` and ``bag`` need the ``io`` extra (``evt3``: MIT, Rust, a streaming decoder that
matches Prophesee's C++ reference; ``rosbags``: Apache-2.0, pure Python, ROS1 and ROS2, no ROS
install). Both are checked against :func:`toolkit.reference.evt3_reference` in the tests.

A directory is read as a scene: its ``events.npz``, else ``events.txt`` / ``events.zip``, with
the sensor size from its ``scene.yaml`` when present.
"""

from __future__ import annotations

import gzip
import io
import warnings
import zipfile
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from runtime.errors import EventFileError

EVENT_DTYPE = np.dtype([("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")])
"""Structured dtype of the one in-memory event form."""

DAVIS240C_SIZE = (240, 180)
"""(width, height) assumed for ECD text files when no sensor size is given."""

DEFAULT_CHUNK = 1 << 20  # events per chunk when streaming

FORMATS = ("ecd", "dat", "h5", "aedat4", "npz", "raw", "bag")

_TIME_SCALE = {"s": 1e6, "ms": 1e3, "us": 1.0}

MAX_SENSOR_SIDE = 8192
"""Largest sensor width or height accepted (today's largest event sensors are 1280x720; the
in-memory coordinates are uint16). Larger sizes are refused before anything is allocated."""

MAX_TIME_US = 1 << 62
"""Event times must lie in [0, 2^62) µs (about 146,000 years): negative times are refused
(shift the recording), larger ones would overflow the int64 microseconds."""

_UNREADABLE = (OSError, EOFError, ValueError, TypeError, IndexError, KeyError, zlib.error,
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


# --------------------------------------------------------------------------------------------
# sources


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
            except _UNREADABLE as e:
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


def detect_format(path: Path) -> str:
    """Format name from the extension, else from the file's first bytes."""
    name = path.name.lower()
    if name.endswith((".txt", ".txt.gz", ".csv")):
        return "ecd"
    by_ext = {".dat": "dat", ".h5": "h5", ".hdf5": "h5", ".hdf": "h5", ".aedat4": "aedat4",
              ".raw": "raw", ".bag": "bag",
              ".npz": "npz", ".zip": "ecd"}
    for ext, fmt in by_ext.items():
        if name.endswith(ext):
            if fmt == "ecd" and ext == ".zip" and _is_npz(path):
                return "npz"
            return fmt
    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith(b"#ROSBAG"):
        return "bag"
    if head.startswith(b"% "):
        return "raw"
    if head.startswith(b"#!AER-DAT4"):
        return "aedat4"
    if head.startswith(b"\x89HDF"):
        return "h5"
    if head.startswith(b"PK"):
        return "npz" if _is_npz(path) else "ecd"
    raise EventFileError(path, f"unknown event file format (expected one of {', '.join(FORMATS)}"
                         " by extension)")


def _is_npz(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as z:
            return any(n.endswith(".npy") for n in z.namelist())
    except zipfile.BadZipFile:
        return False


def _scene_file(directory: Path) -> tuple[Path, tuple[int, int] | None]:
    size = None
    meta = directory / "scene.yaml"
    if meta.is_file():
        import yaml

        try:
            info = yaml.safe_load(meta.read_text()) or {}
            if not isinstance(info, dict):
                raise ValueError("not a mapping")
            if "width" in info and "height" in info:
                if not all(type(info[k]) is int for k in ("width", "height")):
                    raise ValueError("width and height must be integers")
                size = (info["width"], info["height"])
        except (yaml.YAMLError, ValueError, UnicodeDecodeError) as e:
            raise EventFileError(meta, f"unreadable scene.yaml ({str(e)[:200]})") from None
    for candidate in ("events.npz", "events.txt", "events.zip", "events.txt.gz", "events.h5",
                      "events.aedat4", "events.dat"):
        if (directory / candidate).is_file():
            return directory / candidate, size
    mvsec = sorted(directory.glob("*_data.hdf5"))  # an MVSEC sequence (runtime.scene.load_mvsec)
    if mvsec:
        return mvsec[0], size
    raise EventFileError(directory, "directory holds no events file (events.npz, events.txt, "
                         "events.zip, events.h5, events.aedat4 or events.dat)")


def open_events(
    path: str | Path,
    *,
    width: int | None = None,
    height: int | None = None,
    format: str | None = None,
    time_unit: str | None = None,
) -> EventSource:
    """Open an event file (or scene directory) for streaming.

    ``width``/``height`` override the sensor size stored in the file; formats that store none
    (ECD text: DAVIS240C 240x180; ``events.dat``: scanned from the file) fall back as noted.
    ``time_unit`` ("s", "ms", "us") overrides the format's time unit where it is a float.
    """
    path = Path(path)
    if not path.exists():
        raise EventFileError(path, "no such file")
    if path.is_dir():
        path, scene_size = _scene_file(path)
        if scene_size is not None and width is None and height is None:
            width, height = scene_size
    if (width is None) != (height is None):
        raise EventFileError(path, "give both width and height, or neither")
    if width is not None and height is not None:
        check_sensor_size(path, width, height)
    fmt = format or detect_format(path)
    if fmt not in FORMATS:
        raise EventFileError(path, f"unknown format {fmt!r} (expected one of {', '.join(FORMATS)})")
    if time_unit is not None and time_unit not in _TIME_SCALE:
        raise EventFileError(path, f"unknown time unit {time_unit!r} (s, ms or us)")
    size = (width, height) if width is not None and height is not None else None
    opener = {"ecd": _open_ecd, "dat": _open_dat, "h5": _open_h5, "aedat4": _open_aedat4,
              "npz": _open_npz, "raw": _open_raw, "bag": _open_bag}[fmt]
    try:
        return opener(path, size, time_unit)
    except EventFileError:
        raise
    except _UNREADABLE as e:
        raise EventFileError(path, f"not a readable {fmt} file ({type(e).__name__}: "
                             f"{str(e)[:200]})") from None


def read_events(path: str | Path, **kwargs: Any) -> Recording:
    """Read a whole event file: ``open_events(path, **kwargs).read()``."""
    return open_events(path, **kwargs).read()


# ---- ECD text ------------------------------------------------------------------------------


def _open_text_stream(path: Path) -> IO[bytes]:
    name = path.name.lower()
    if name.endswith(".gz"):
        return gzip.open(path, "rb")  # type: ignore[return-value]  # a GzipFile is a binary IO
    if name.endswith(".zip") or zipfile.is_zipfile(path):
        z = zipfile.ZipFile(path)
        members = [n for n in z.namelist() if n.lower().endswith(".txt")]
        if len(members) != 1:
            raise EventFileError(path, f"zip must hold exactly one .txt file, found {members}")
        return z.open(members[0])
    return open(path, "rb")


def _parse_text_lines(path: Path, data: bytes, first_line: int) -> tuple[np.ndarray, np.ndarray]:
    """Slow, exact parser of text lines: returns values [N x 4] and their line numbers."""
    values: list[list[float]] = []
    lines: list[int] = []
    for k, raw in enumerate(data.split(b"\n")):
        line = raw.strip()
        if not line or line.startswith(b"#"):
            continue
        parts = line.replace(b",", b" ").split()
        lineno = first_line + k
        if len(parts) != 4:
            raise EventFileError(path, f"expected 4 columns 't x y p', found {len(parts)}",
                                 row=lineno)
        try:
            values.append([float(v) for v in parts])
        except ValueError:
            raise EventFileError(path, f"not a number in {line.decode(errors='replace')!r}",
                                 row=lineno) from None
        lines.append(lineno)
    return np.asarray(values, dtype=np.float64).reshape(-1, 4), np.asarray(lines, dtype=np.int64)


def _text_chunks(path: Path, validator: EventValidator, chunk_size: int,
                 columns: tuple[int, int, int, int]) -> Iterator[np.ndarray]:
    """Chunked text parsing: a fast C parse per block of lines, exact fallback on problems."""
    ti, xi, yi, pi = columns
    block_bytes = max(1 << 16, chunk_size * 32)  # ~32 bytes per ECD line
    line_no = 1
    with _open_text_stream(path) as f:
        tail = b""
        while True:
            data = f.read(block_bytes)
            last = not data
            buf = tail + data
            if not last:
                cut = buf.rfind(b"\n")
                if cut < 0:
                    tail = buf
                    continue
                buf, tail = buf[: cut + 1], buf[cut + 1:]
            else:
                tail = b""
            nlines = buf.count(b"\n") + (0 if buf.endswith(b"\n") or not buf else 1)
            if buf.strip():
                try:  # numpy's C parser; the exact parser below names the bad line
                    with warnings.catch_warnings():  # a block of comments only: "no data"
                        warnings.simplefilter("ignore", UserWarning)
                        vals = np.loadtxt(io.BytesIO(buf), dtype=np.float64, ndmin=2)
                except ValueError:
                    vals = None
                if vals is not None and vals.shape[1] != 4:
                    vals = None
                if vals is None or vals.shape[0] != nlines:
                    vals, rows = _parse_text_lines(path, buf, line_no)
                else:
                    rows = np.arange(line_no, line_no + nlines, dtype=np.int64)
                yield validator(vals[:, ti], vals[:, xi], vals[:, yi], vals[:, pi], rows=rows)
            line_no += nlines
            if last:
                return


def _open_ecd(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    w, h = size or DAVIS240C_SIZE
    if path.name.lower().endswith(".zip") or zipfile.is_zipfile(path):
        with _open_text_stream(path):  # a bad archive is refused on open, not mid-read
            pass
    scale = _TIME_SCALE[time_unit or "s"]

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        v = EventValidator(path, w, h, time_scale=scale)
        yield from _text_chunks(path, v, chunk_size, (0, 1, 2, 3))

    return EventSource(path, "ecd", w, h, chunker, size_known=size is not None)


# ---- events.dat (float64 rows x y t p) -----------------------------------------------------


def _open_dat(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    with open(path, "rb") as f:
        if f.read(2) == b"% ":  # Prophesee's DAT (a text header), not the paper's float64 rows
            return _open_prophesee_dat(path, size, time_unit)
    nbytes = path.stat().st_size
    if nbytes == 0:
        raise EventFileError(path, "file holds no events")
    if nbytes % 32:
        raise EventFileError(path, f"truncated file: {nbytes % 32} trailing bytes after the last "
                             "complete 4 x float64 row", row=nbytes // 32 + 1)
    rows = np.memmap(path, dtype="<f8", mode="r", shape=(nbytes // 32, 4))
    size_known = size is not None
    if size is None:
        # no size stored: scan the coordinates once (cheap on a memmap)
        xs, ys = rows[:, 0], rows[:, 1]
        if not (np.isfinite(xs).all() and np.isfinite(ys).all()):
            raise EventFileError(path, "non-finite coordinates; cannot infer the sensor size")
        if xs.min() < 0 or ys.min() < 0:
            raise EventFileError(path, "negative coordinates; cannot infer the sensor size")
        mx, my = float(xs.max()) + 1, float(ys.max()) + 1
        if mx > MAX_SENSOR_SIDE or my > MAX_SENSOR_SIDE:
            raise EventFileError(path, f"coordinates up to x={mx - 1:g}, y={my - 1:g}: beyond the "
                                 f"largest sensor ({MAX_SENSOR_SIDE}); pass --width/--height")
        size = (int(mx), int(my))
    w, h = size
    scale = _TIME_SCALE[time_unit or "s"]

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        v = EventValidator(path, w, h, time_scale=scale)
        for i in range(0, rows.shape[0], chunk_size):
            block = np.asarray(rows[i: i + chunk_size])
            yield v(block[:, 2], block[:, 0], block[:, 1], block[:, 3])

    return EventSource(path, "dat", w, h, chunker, size_known=size_known)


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


def _open_h5(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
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
    scale = _TIME_SCALE[unit]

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
    scale = _TIME_SCALE[time_unit or "s"]

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        import h5py

        v = EventValidator(path, w, h, time_scale=scale)
        with h5py.File(path, "r") as g:
            ds = g[key]
            for i in range(0, n, chunk_size):
                block = ds[i: i + chunk_size]
                yield v(block[:, 2], block[:, 0], block[:, 1], block[:, 3])

    return EventSource(path, "h5", w, h, chunker)


# ---- AEDAT4 --------------------------------------------------------------------------------


def _open_aedat4(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    try:
        import aedat
    except ImportError:  # pragma: no cover - depends on the install
        raise EventFileError(path, "reading AEDAT4 needs aedat: pip install 'evtool-privloc[io]'") from None
    try:
        streams = aedat.Decoder(str(path)).id_to_stream()
    except Exception as e:  # the decoder raises plain exceptions for bad headers
        raise EventFileError(path, f"not a readable AEDAT4 file ({e})") from None
    ev_ids = sorted(i for i, s in streams.items() if s.get("type") == "events")
    if not ev_ids:
        raise EventFileError(path, "AEDAT4 file has no event stream")
    sid = ev_ids[0]
    w, h = size or (int(streams[sid]["width"]), int(streams[sid]["height"]))
    check_sensor_size(path, w, h)

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        v = EventValidator(path, w, h, time_scale=1.0)
        pending: list[np.ndarray] = []
        count = 0
        try:
            for packet in aedat.Decoder(str(path)):
                if packet["stream_id"] != sid or "events" not in packet:
                    continue
                pk = packet["events"]
                pending.append(v(pk["t"].astype(np.int64), pk["x"], pk["y"], pk["on"]))
                count += len(pk)
                if count >= chunk_size:
                    yield np.concatenate(pending)
                    pending, count = [], 0
        except EventFileError:
            raise
        except Exception as e:
            raise EventFileError(path, f"corrupt or truncated AEDAT4 file ({e})",
                                 row=v.next_row) from None
        if pending:
            yield np.concatenate(pending)

    return EventSource(path, "aedat4", w, h, chunker)


# ---- npz -----------------------------------------------------------------------------------


def _open_npz(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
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
    scale = _TIME_SCALE[time_unit or ("s" if np.issubdtype(cols["t"].dtype, np.floating) else "us")]

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        v = EventValidator(path, w, h, time_scale=scale)
        for i in range(0, n, chunk_size):
            s = slice(i, i + chunk_size)
            yield v(cols["t"][s], cols["x"][s], cols["y"][s], cols["p"][s])

    return EventSource(path, "npz", w, h, chunker)


# ---- Prophesee RAW (EVT 3.0) ---------------------------------------------------------------


def _need(module: str, path: Path, what: str) -> Any:
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:  # pragma: no cover - depends on the install
        raise EventFileError(path, f"reading {what} needs {module}: pip install "
                             "'evtool-privloc[io]'") from None


def _prophesee_header(path: Path) -> tuple[dict[str, str], int]:
    """The header's ``key value`` pairs and the byte offset where the payload starts."""
    out: dict[str, str] = {}
    with open(path, "rb") as f:
        while True:
            pos = f.tell()
            line = f.readline()
            if not line.startswith(b"% "):
                return out, pos
            text = line[2:].decode("ascii", errors="replace").strip()
            if text == "end":
                return out, f.tell()
            key, _, value = text.partition(" ")
            out[key] = value.strip()


def _raw_geometry(header: dict[str, str]) -> tuple[int, int] | None:
    if "geometry" in header:  # "1280x720"
        w, _, h = header["geometry"].partition("x")
        return int(w), int(h)
    fmt = dict(kv.partition("=")[::2] for kv in header.get("format", "").split(";")[1:])
    if "width" in fmt and "height" in fmt:
        return int(fmt["width"]), int(fmt["height"])
    return None


def _open_raw(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    header, offset = _prophesee_header(path)
    version = header.get("evt") or header.get("format", "").split(";")[0].replace("EVT", "").strip()
    if not version:
        raise EventFileError(path, "not a Prophesee RAW file (no '% evt' or '% format' header line)")
    if version in ("2.0", "2"):
        return _open_evt2(path, header, offset, size)
    if version not in ("3.0", "3"):
        raise EventFileError(path, f"Prophesee RAW EVT {version} is not supported (EVT 2.0 and 3.0 are)")
    evt3 = _need("evt3", path, "Prophesee RAW")
    stored = _raw_geometry(header)
    if stored is None:  # the decoder knows the sensor from the plugin name (Gen4.1: 1280x720)
        stored = tuple(evt3.decode_file_batches(str(path)).sensor_size)
    w, h = size or stored
    check_sensor_size(path, w, h)

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        v = EventValidator(path, w, h, time_scale=1.0)
        for b in evt3.decode_file_batches(str(path), batch_bytes=max(1 << 16, chunk_size * 2)):
            yield v(b.t.astype(np.int64), b.x, b.y, b.p)

    return EventSource(path, "raw", w, h, chunker)


def evt2_words(words: np.ndarray, time_high: int) -> tuple[tuple[np.ndarray, ...], int]:
    """Prophesee EVT 2.0, vectorised: 32-bit words, type in the top 4 bits (0x0 CD_OFF, 0x1 CD_ON:
    6 bits of time low, x 11 bits, y 11 bits; 0x8 EVT_TIME_HIGH: 28 bits of time above the 6
    low ones; triggers and others carry no CD event). ``time_high`` carries across chunks."""
    words = words.astype(np.uint32)
    kind = words >> 28
    is_high = kind == 0x8
    n = len(words)
    last = np.where(is_high, np.arange(n), -1)
    np.maximum.accumulate(last, out=last)
    highs = (words & 0x0FFFFFFF).astype(np.int64)
    high = np.where(last >= 0, highs[np.maximum(last, 0)], time_high)
    cd = kind <= 0x1
    w = words[cd]
    t = (high[cd] << 6) | ((w >> 22) & 0x3F).astype(np.int64)
    cols = (t, ((w >> 11) & 0x7FF).astype(np.int64), (w & 0x7FF).astype(np.int64), kind[cd].astype(np.int64))
    return cols, int(highs[last[-1]]) if n and last[-1] >= 0 else time_high


def _open_evt2(path: Path, header: dict[str, str], offset: int, size: tuple[int, int] | None
               ) -> EventSource:
    stored = _raw_geometry(header)
    if size is None and stored is None:
        raise EventFileError(path, "EVT 2.0 RAW file without a '% geometry' line; pass --width/--height")
    w, h = size or stored  # type: ignore[misc]
    check_sensor_size(path, w, h)
    payload = path.stat().st_size - offset
    if payload % 4:
        raise EventFileError(path, f"truncated EVT 2.0 file: {payload % 4} bytes after the last word")

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        v = EventValidator(path, w, h, time_scale=1.0)
        words = np.memmap(path, dtype="<u4", mode="r", offset=offset, shape=(payload // 4,))
        high = 0
        for i in range(0, len(words), chunk_size):
            (t, x, y, p), high = evt2_words(np.asarray(words[i:i + chunk_size]), high)
            yield v(t, x, y, p)

    return EventSource(path, "raw", w, h, chunker)


# ---- Prophesee DAT (older Metavision recordings) -------------------------------------------


def _open_prophesee_dat(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    """``% key value`` header, then one byte of event type and one of event size, then 8-byte
    records: uint32 µs time, uint32 data with x in bits 0-13, y in 14-27, polarity in 28-31.
    Only CD events (type 0x0C, or 0x00 for the oldest Event2D) are read."""
    header, offset = _prophesee_header(path)
    with open(path, "rb") as f:
        f.seek(offset)
        ev_type, ev_size = f.read(2) if path.stat().st_size >= offset + 2 else (None, None)
    if ev_type not in (0x00, 0x0C) or ev_size != 8:
        raise EventFileError(path, f"Prophesee DAT with event type {ev_type} / size {ev_size} is not "
                             "supported (CD events, 8 bytes)")
    stored = None
    if "Width" in header and "Height" in header:
        stored = (int(header["Width"]), int(header["Height"]))
    elif "geometry" in header:
        stored = _raw_geometry(header)
    if size is None and stored is None:
        raise EventFileError(path, "Prophesee DAT without Width/Height in its header; pass --width/--height")
    w, h = size or stored  # type: ignore[misc]
    check_sensor_size(path, w, h)
    payload = path.stat().st_size - offset - 2
    if payload % 8:
        raise EventFileError(path, f"truncated Prophesee DAT: {payload % 8} bytes after the last event")
    rec = np.dtype([("t", "<u4"), ("data", "<u4")])

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        v = EventValidator(path, w, h, time_scale=1.0)
        rows = np.memmap(path, dtype=rec, mode="r", offset=offset + 2, shape=(payload // 8,))
        for i in range(0, len(rows), chunk_size):
            b = np.asarray(rows[i:i + chunk_size])
            d = b["data"]
            yield v(b["t"].astype(np.int64), d & 0x3FFF, (d >> 14) & 0x3FFF, (d >> 28).astype(np.int64))

    return EventSource(path, "dat", w, h, chunker)


# ---- ROS1 bags -----------------------------------------------------------------------------

BAG_EVENT_TYPES = ("dvs_msgs/msg/EventArray", "event_camera_msgs/msg/EventPacket")


def _bag_columns(msg: Any, decoder: Any, msgtype: str, path: Path) -> tuple[np.ndarray, ...]:
    """t (µs), x, y, p of one message."""
    if msgtype == "dvs_msgs/msg/EventArray":
        ev = msg.events
        t = np.fromiter((e.ts.sec * 1_000_000 + e.ts.nanosec // 1000 for e in ev), np.int64, len(ev))
        x = np.fromiter((e.x for e in ev), np.int64, len(ev))
        y = np.fromiter((e.y for e in ev), np.int64, len(ev))
        p = np.fromiter((bool(e.polarity) for e in ev), np.bool_, len(ev))
        return t, x, y, p
    if msg.encoding != "evt3":
        raise EventFileError(path, f"EventPacket encoding {msg.encoding!r} is not supported (evt3 is)")
    out = decoder.feed(np.asarray(msg.events, np.uint8).tobytes())
    if out is None or not len(out):
        return (np.zeros(0, np.int64),) * 4
    return out.t.astype(np.int64), out.x, out.y, out.p


def _open_bag(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    highlevel = _need("rosbags.highlevel", path, "ROS bags")

    def events_topic(reader: Any) -> list[Any]:
        conns = [c for c in reader.connections if c.msgtype in BAG_EVENT_TYPES]
        if not conns:
            types = sorted({c.msgtype for c in reader.connections})
            raise EventFileError(path, f"bag has no events topic ({' or '.join(BAG_EVENT_TYPES)}); "
                                 f"it has {', '.join(types) or 'no topics'}")
        return [c for c in conns if c.topic == conns[0].topic]

    bad_bag = highlevel.AnyReaderError
    try:
        with highlevel.AnyReader([path]) as reader:
            conns = events_topic(reader)
            topic, msgtype = conns[0].topic, conns[0].msgtype
            first = next(reader.messages(connections=conns), None)
            if first is None:
                raise EventFileError(path, f"topic {topic} holds no messages")
            msg = reader.deserialize(first[2], msgtype)
            stored = (int(msg.width), int(msg.height))
    except bad_bag as e:
        raise EventFileError(path, f"not a readable ROS bag ({e})") from None
    w, h = size or stored
    check_sensor_size(path, w, h)

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        v = EventValidator(path, w, h, time_scale=1.0)
        decoder = _need("evt3", path, "EVT3 event packets").Decoder() if "EventPacket" in msgtype else None
        pending: list[np.ndarray] = []
        count = 0
        try:
            with highlevel.AnyReader([path]) as reader:
                for conn, _, raw in reader.messages(connections=events_topic(reader)):
                    cols = _bag_columns(reader.deserialize(raw, conn.msgtype), decoder, msgtype, path)
                    if len(cols[0]):
                        pending.append(v(*cols))
                        count += len(cols[0])
                    if count >= chunk_size:
                        yield np.concatenate(pending)
                        pending, count = [], 0
        except bad_bag as e:
            raise EventFileError(path, f"corrupt or truncated ROS bag ({e})", row=v.next_row) from None
        if pending:
            yield np.concatenate(pending)

    return EventSource(path, "bag", w, h, chunker)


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


# --------------------------------------------------------------------------------------------
# writers


def write_events(path: str | Path, recording: Recording) -> Path:
    """Write ``recording`` as ECD text (``.txt``: ``t x y p``, seconds, polarity 0/1) or ``.npz``.

    Returns the path written.
    """
    path = Path(path)
    ev = recording.events
    if path.suffix == ".npz":
        np.savez(path, t=ev["t"], x=ev["x"], y=ev["y"], p=ev["p"],
                 width=np.int64(recording.width), height=np.int64(recording.height))
        return path
    if path.suffix != ".txt":
        raise EventFileError(path, "can write only .txt (ECD text) or .npz")
    with open(path, "w") as f:
        for i in range(0, len(ev), DEFAULT_CHUNK):
            c = ev[i: i + DEFAULT_CHUNK]
            sec, us = np.divmod(c["t"], 1_000_000)
            pol = (c["p"] > 0).astype(np.int64)
            table = np.stack([sec, us, c["x"].astype(np.int64), c["y"].astype(np.int64), pol], 1)
            buf = io.StringIO()
            # exact decimal seconds: integer part and 6-digit microseconds, no float rounding
            np.savetxt(buf, table, fmt="%d.%06d %d %d %d")
            f.write(buf.getvalue())
    return path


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
