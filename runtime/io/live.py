"""Event streams still being written: a file a camera's recorder is appending to (followed as
``tail -f`` follows it), a pipe or standard input, or a finished recording replayed at the
speed of its timestamps.

Streamable formats (their bytes decode in order, with no index at the end):

- Prophesee RAW, EVT 2.0 and 3.0 (``% key value`` header lines, then words): what the
  Metavision SDK's recorders write as they record, and what the ROS2 ``metavision_driver``
  publishes (``event_camera_msgs/EventPacket`` with ``evt3`` payloads: the payloads one after
  another, after a header, are an EVT 3.0 stream; docs/your-camera.md has a bridge);
- ECD text (``t x y p``, seconds).

``.npz`` (a zip: its index is written last) and the other container formats cannot be read
while written: :func:`replay_chunks` replays a finished one at recording speed instead (a
camera stand-in for tests and benches).
"""

from __future__ import annotations

import os
import stat
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import numpy as np

from runtime.errors import EventFileError, EvtoolError
from runtime.io.core import TIME_SCALE, EventSource, EventValidator, check_sensor_size, need_module

POLL_S = 0.01  # how often a followed file is checked for new bytes
READ_BYTES = 1 << 18  # at most this much is read at once
STREAM_FORMATS = ("raw", "text")


def stream_format(source: str, given: str | None) -> str:
    """``raw`` or ``text``: the given one, else from the name (``.raw``, ``.txt``)."""
    if given is not None:
        if given not in STREAM_FORMATS:
            raise EvtoolError(f"--format {given!r}: a live stream is one of {', '.join(STREAM_FORMATS)}")
        return given
    name = source.lower()
    if name.endswith(".raw"):
        return "raw"
    if name.endswith(".txt"):
        return "text"
    if name.endswith(".npz") or name.endswith((".h5", ".hdf5", ".aedat4", ".bag", ".mcap")):
        raise EvtoolError(f"{source}: this format cannot be read while it is written (its index "
                          "comes last); stream Prophesee RAW or ECD text, or pass --replay to play "
                          "a finished recording at its own speed")
    raise EvtoolError(f"{source}: say what the stream is with --format raw (Prophesee EVT 2.0 / 3.0) "
                      "or --format text (ECD 't x y p')")


def follow_bytes(source: str, stop: threading.Event, *, idle_exit_s: float | None = None,
                 poll_s: float = POLL_S) -> Iterator[bytes]:
    """The bytes of ``source`` as they arrive: ``-`` (standard input) or a pipe until its writer
    closes it; a regular file from its start, then what is appended to it (``tail -f``) until
    ``stop`` is set or, with ``idle_exit_s``, the file has not grown for that long."""
    f: IO[bytes]
    if source == "-":
        f, pipe = sys.stdin.buffer, True
    else:
        p = Path(source)
        try:
            mode = p.stat().st_mode
        except OSError as e:
            raise EvtoolError(f"{source}: cannot read it ({e.strerror})") from None
        pipe = stat.S_ISFIFO(mode) or stat.S_ISCHR(mode) or stat.S_ISSOCK(mode)
        f = open(p, "rb", buffering=0)  # noqa: SIM115 - closed below
    last = time.monotonic()
    try:
        while not stop.is_set():
            data = os.read(f.fileno(), READ_BYTES)  # a pipe: blocks until bytes or EOF
            if data:
                last = time.monotonic()
                yield data
                continue
            if pipe:
                return  # its writer closed it
            if idle_exit_s is not None and time.monotonic() - last > idle_exit_s:
                return
            stop.wait(poll_s)
    finally:
        if source != "-":
            f.close()


def _header_end(buf: bytes) -> int | None:
    """Where a Prophesee header (``% `` lines, optionally ending ``% end``) ends in ``buf``; None
    while it may go on past what has arrived."""
    pos = 0
    while True:
        if len(buf) - pos < 2:
            return None
        if buf[pos:pos + 2] != b"% ":
            return pos
        nl = buf.find(b"\n", pos)
        if nl < 0:
            if len(buf) - pos > 4096:
                raise EvtoolError("a Prophesee header line longer than 4096 bytes: not a RAW stream")
            return None
        line = buf[pos:nl]
        pos = nl + 1
        if line.strip() == b"% end":
            return pos


class StreamDecoder:
    """Bytes of one stream in, validated events out, in arrival order; ``width`` / ``height``
    known once the header is (a RAW stream's ``% geometry``, else the ones given)."""

    def __init__(self, name: str, fmt: str, width: int | None, height: int | None,
                 time_unit: str | None = None, expect: tuple[int, int] | None = None) -> None:
        self.name, self.fmt, self.expect = name, fmt, expect
        self.size = (width, height) if width is not None and height is not None else None
        self.validator: EventValidator | None = None
        self.buf = b""
        self.header_done = fmt != "raw"
        self.version = ""
        self.evt3 = None
        self.time_high = 0
        self.line_no = 1
        self.scale = TIME_SCALE[time_unit or ("s" if fmt == "text" else "us")]
        if fmt == "text":
            if self.size is None:
                raise EvtoolError(f"{name}: a text stream states no sensor size; pass --width/--height")
            self._start(*self.size)

    def _start(self, w: int, h: int) -> None:
        check_sensor_size(self.name, w, h)
        if self.expect is not None and (w, h) != self.expect:
            raise EventFileError(self.name, f"sensor {w}x{h}, the bundle was exported for "
                                 f"{self.expect[0]}x{self.expect[1]}")
        self.size = (w, h)
        self.validator = EventValidator(self.name, w, h, time_scale=self.scale)

    def _read_header(self) -> None:
        from runtime.io.prophesee import raw_geometry, unknown_size_message

        end = _header_end(self.buf)
        if end is None:
            return
        header: dict[str, str] = {}
        for line in self.buf[:end].decode("ascii", errors="replace").splitlines():
            key, _, value = line[2:].strip().partition(" ")
            if key and key != "end":
                header[key] = value.strip()
        self.buf = self.buf[end:]
        self.header_done = True
        self.version = header.get("evt") or header.get("format", "").split(";")[0].replace("EVT", "").strip()
        if self.version not in ("2.0", "2", "3.0", "3"):
            raise EventFileError(self.name, f"a RAW stream of EVT {self.version or '(none stated)'}; "
                                 "EVT 2.0 and 3.0 are read")
        stored = raw_geometry(header)
        if self.size is None and stored is None:
            raise EventFileError(self.name, f"RAW stream with {unknown_size_message(header)}")
        self._start(*(self.size or stored))  # type: ignore[misc]
        if self.version.startswith("3"):
            self.evt3 = need_module("evt3", Path(self.name), "Prophesee RAW").Decoder()

    def feed(self, data: bytes) -> np.ndarray | None:
        """The events the new bytes complete (None: none yet)."""
        self.buf += data
        if not self.header_done:
            self._read_header()
            if not self.header_done:
                return None
        assert self.validator is not None
        if self.fmt == "text":
            from runtime.io.text import parse_text_block

            cut = self.buf.rfind(b"\n")
            if cut < 0:
                return None
            block, self.buf = self.buf[:cut + 1], self.buf[cut + 1:]
            events, lines = parse_text_block(self.name, self.validator, block, self.line_no)
            self.line_no += lines
            return events
        if self.evt3 is not None:
            out = self.evt3.feed(self.buf)
            self.buf = b""
            if out is None or not len(out):
                return None
            return self.validator(out.t.astype(np.int64), out.x, out.y, out.p)
        from runtime.io.prophesee import evt2_words

        n = len(self.buf) // 4 * 4
        words, self.buf = np.frombuffer(self.buf[:n], "<u4"), self.buf[n:]
        if not len(words):
            return None
        (t, x, y, p), self.time_high = evt2_words(words, self.time_high)
        return self.validator(t, x, y, p) if len(t) else None


def live_chunks(source: str, stop: threading.Event, *, fmt: str | None = None,
                width: int | None = None, height: int | None = None,
                idle_exit_s: float | None = None, expect: tuple[int, int] | None = None
                ) -> tuple[StreamDecoder, Iterator[np.ndarray]]:
    """The decoder (its ``size`` known once the stream's header is read; ``expect``: the size
    it must be) and the event chunks of a live ``source`` (see :func:`follow_bytes`)."""
    f = stream_format(source, fmt)
    if f == "text" and width is None and expect is not None:  # ECD text states no size
        width, height = expect
    dec = StreamDecoder(source, f, width, height, expect=expect)

    def chunks() -> Iterator[np.ndarray]:
        for data in follow_bytes(source, stop, idle_exit_s=idle_exit_s):
            ev = dec.feed(data)
            if ev is not None and len(ev):
                yield ev

    return dec, chunks()


def replay_chunks(src: EventSource, stop: threading.Event, *, chunk_us: int = 5_000
                  ) -> Iterator[np.ndarray]:
    """A finished recording's events delivered as a camera would: each ``chunk_us`` of them
    once the wall clock has reached its time."""

    def chunks() -> Iterator[np.ndarray]:
        start_wall, start_t = time.monotonic(), None
        for c in src.chunks():
            if not len(c):
                continue
            if start_t is None:
                start_t = int(c["t"][0])
            edges = np.arange(int(c["t"][0]) - (int(c["t"][0]) - start_t) % chunk_us,
                              int(c["t"][-1]) + chunk_us, chunk_us)
            cuts = np.searchsorted(c["t"], edges[1:])
            lo = 0
            for edge, hi in zip(edges[1:], cuts, strict=True):
                if hi > lo:
                    due = start_wall + (int(edge) - start_t) / 1e6
                    if stop.wait(max(0.0, due - time.monotonic())):
                        return
                    yield c[lo:hi]
                    lo = int(hi)

    return chunks()
