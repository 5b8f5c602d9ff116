"""Text and flat binary readers: ECD / DAVIS240C text (``t x y p``, seconds; ``.txt``,
``.txt.gz``, a ``.zip`` holding one ``.txt``) and the paper's ``events.dat`` (little-endian
float64 rows ``x y t p``, seconds)."""

from __future__ import annotations

import gzip
import io
import re
import warnings
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import numpy as np

from runtime.errors import EventFileError
from runtime.io.core import DAVIS240C_SIZE, MAX_SENSOR_SIDE, TIME_SCALE, EventSource, EventValidator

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


_NUMBER = re.compile(rb"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:nan|inf|infinity)",
                     re.IGNORECASE)  # what numpy's text parser reads (non-finite: the validator)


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
            if any(not _NUMBER.fullmatch(v) for v in parts):  # float() takes "1_0" as 10
                raise ValueError
            values.append([float(v) for v in parts])
        except ValueError:
            raise EventFileError(path, f"not a number in {line[:80].decode(errors='replace')!r}",
                                 row=lineno) from None
        lines.append(lineno)
    return np.asarray(values, dtype=np.float64).reshape(-1, 4), np.asarray(lines, dtype=np.int64)


def _text_chunks(path: Path, validator: EventValidator, chunk_size: int,
                 columns: tuple[int, int, int, int]) -> Iterator[np.ndarray]:
    """Chunked text parsing: a fast C parse per block of lines, exact fallback on problems."""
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
            events, nlines = parse_text_block(path, validator, buf, line_no, columns)
            if events is not None:
                yield events
            line_no += nlines
            if last:
                return


def parse_text_block(path: Path | str, validator: EventValidator, buf: bytes, line_no: int,
                     columns: tuple[int, int, int, int] = (0, 1, 2, 3)
                     ) -> tuple[np.ndarray | None, int]:
    """Events of a block of whole text lines (``line_no``: the first one's number) and the
    lines it held; None for a block of blank lines and comments. A fast C parse, the exact one
    naming the bad line on a problem."""
    ti, xi, yi, pi = columns
    nlines = buf.count(b"\n") + (0 if buf.endswith(b"\n") or not buf else 1)
    if not buf.strip():
        return None, nlines
    try:  # numpy's C parser; the exact parser below names the bad line
        with warnings.catch_warnings():  # a block of comments only: "no data"
            warnings.simplefilter("ignore", UserWarning)
            vals = np.loadtxt(io.BytesIO(buf), dtype=np.float64, ndmin=2)
    except ValueError:
        vals = None
    if vals is not None and vals.shape[1] != 4:
        vals = None
    if vals is None or vals.shape[0] != nlines:
        vals, rows = _parse_text_lines(Path(path), buf, line_no)
    else:
        rows = np.arange(line_no, line_no + nlines, dtype=np.int64)
    if not len(vals):
        return None, nlines
    return validator(vals[:, ti], vals[:, xi], vals[:, yi], vals[:, pi], rows=rows), nlines


def open_ecd(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    w, h = size or DAVIS240C_SIZE
    if path.name.lower().endswith(".zip") or zipfile.is_zipfile(path):
        with _open_text_stream(path):  # a bad archive is refused on open, not mid-read
            pass
    scale = TIME_SCALE[time_unit or "s"]

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        v = EventValidator(path, w, h, time_scale=scale)
        yield from _text_chunks(path, v, chunk_size, (0, 1, 2, 3))

    return EventSource(path, "ecd", w, h, chunker, size_known=size is not None)


# ---- events.dat (float64 rows x y t p) -----------------------------------------------------


def open_dat(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    with open(path, "rb") as f:
        if f.read(2) == b"% ":  # Prophesee's DAT (a text header), not the paper's float64 rows
            from runtime.io.prophesee import open_prophesee_dat

            return open_prophesee_dat(path, size, time_unit)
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
    scale = TIME_SCALE[time_unit or "s"]

    def chunker(chunk_size: int) -> Iterator[np.ndarray]:
        v = EventValidator(path, w, h, time_scale=scale)
        for i in range(0, rows.shape[0], chunk_size):
            block = np.asarray(rows[i: i + chunk_size])
            yield v(block[:, 2], block[:, 0], block[:, 1], block[:, 3])

    return EventSource(path, "dat", w, h, chunker, size_known=size_known)


