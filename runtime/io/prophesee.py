"""Prophesee recordings: RAW EVT 3.0 (via ``evt3``, MIT, a streaming Rust decoder checked against
:func:`toolkit.reference.evt3_reference`), RAW EVT 2.0 (ours, vectorised) and the older DAT
(CD events). Sensor size from the header's ``% geometry`` / ``% format`` line."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from runtime.errors import EventFileError
from runtime.io.core import EventSource, EventValidator, check_sensor_size, need_module

MAX_HEADER_LINE = 4096  # bytes; OpenEB's header lines are under 200


def _prophesee_header(path: Path) -> tuple[dict[str, str], int]:
    """The header's ``key value`` pairs and the byte offset where the payload starts."""
    out: dict[str, str] = {}
    with open(path, "rb") as f:
        while True:
            pos = f.tell()
            line = f.readline(MAX_HEADER_LINE + 1)
            if not line.startswith(b"% "):
                return out, pos
            if len(line) > MAX_HEADER_LINE:
                raise EventFileError(path, f"header line at byte {pos} is longer than "
                                     f"{MAX_HEADER_LINE} bytes: not a Prophesee header")
            text = line[2:].decode("ascii", errors="replace").strip()
            if text == "end":
                return out, f.tell()
            key, _, value = text.partition(" ")
            out[key] = value.strip()


# OpenEB's HAL plugins and the sensors they drive (raw_constants.h of its hal_psee_plugins):
# what a RAW file without a geometry line was recorded on, as OpenEB reads it
PLUGIN_SENSORS = {
    "hal_plugin_gen3_fx3": (640, 480), "hal_plugin_gen31_fx3": (640, 480),
    "hal_plugin_gen31_evk2": (640, 480), "hal_plugin_gen31_evk3": (640, 480),
    "hal_plugin_gen4_fx3": (1280, 720), "hal_plugin_gen4_evk2": (1280, 720),
    "hal_plugin_gen41_evk2": (1280, 720), "hal_plugin_gen41_evk3": (1280, 720),
}


def raw_geometry(header: dict[str, str]) -> tuple[int, int] | None:
    """The sensor size a Prophesee header states: ``% geometry WxH``, else the ``% format``
    line's ``width``/``height``, else the sensor of its ``% plugin_name`` (OpenEB's table)."""
    if "geometry" in header:  # "1280x720"
        w, _, h = header["geometry"].partition("x")
        return int(w), int(h)
    fmt = dict(kv.partition("=")[::2] for kv in header.get("format", "").split(";")[1:])
    if "width" in fmt and "height" in fmt:
        return int(fmt["width"]), int(fmt["height"])
    return PLUGIN_SENSORS.get(header.get("plugin_name", "").removesuffix("_raw"))


def unknown_size_message(header: dict[str, str]) -> str:
    plugin = header.get("plugin_name")
    named = (f"names plugin {plugin[:80]!r}, whose sensor evtool does not know" if plugin
             else "names no plugin")
    return f"no '% geometry' line and it {named}; pass --width/--height"


def open_raw(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    header, offset = _prophesee_header(path)
    version = header.get("evt") or header.get("format", "").split(";")[0].replace("EVT", "").strip()
    if not version:
        raise EventFileError(path, "not a Prophesee RAW file (no '% evt' or '% format' header line)")
    if version in ("2.0", "2"):
        return _open_evt2(path, header, offset, size)
    if version not in ("3.0", "3"):
        raise EventFileError(path, f"Prophesee RAW EVT {version[:40]} is not supported (EVT 2.0 and 3.0 are)")
    evt3 = need_module("evt3", path, "Prophesee RAW")
    stored = raw_geometry(header)
    if stored is None and size is None:  # as EVT 2.0: never a made-up size (the decoder's 1280x720)
        raise EventFileError(path, f"EVT 3.0 RAW file with {unknown_size_message(header)}")
    w, h = size or stored  # type: ignore[misc]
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
    stored = raw_geometry(header)
    if size is None and stored is None:
        raise EventFileError(path, f"EVT 2.0 RAW file with {unknown_size_message(header)}")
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


def open_prophesee_dat(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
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
        stored = raw_geometry(header)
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


