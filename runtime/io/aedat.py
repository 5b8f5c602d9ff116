"""iniVation AEDAT4 (via ``aedat``, a Rust decoder): the container's first event stream."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from runtime.errors import EventFileError
from runtime.io.core import EventSource, EventValidator, check_sensor_size


@contextmanager
def native_stderr_quiet() -> Iterator[None]:
    """Silence file descriptor 2 while a native decoder runs: a Rust panic prints its message
    (and, with RUST_BACKTRACE set, some 200 lines) there before Python sees the exception,
    which carries the same message into our one-line error."""
    try:
        saved = os.dup(2)
    except OSError:  # no stderr at all
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def decoder_failure(e: BaseException) -> bool:
    """What a native decoder raises on corrupt input: any exception, and a Rust panic (pyo3's
    ``PanicException`` derives from BaseException, so ``except Exception`` misses it); never
    an interrupt or an exit."""
    return not isinstance(e, (KeyboardInterrupt, SystemExit, GeneratorExit, MemoryError))


# ---- AEDAT4 --------------------------------------------------------------------------------


def open_aedat4(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
    try:
        import aedat
    except ImportError:  # pragma: no cover - depends on the install
        raise EventFileError(path, "reading AEDAT4 needs aedat: pip install 'evtool-privloc[io]'") from None
    try:
        with native_stderr_quiet():
            streams = aedat.Decoder(str(path)).id_to_stream()
    except BaseException as e:  # plain exceptions for bad headers, a Rust panic for worse
        if not decoder_failure(e):
            raise
        raise EventFileError(path, f"not a readable AEDAT4 file ({str(e)[:200]})") from None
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
            decoder = iter(aedat.Decoder(str(path)))
            while True:
                with native_stderr_quiet():
                    packet = next(decoder, None)
                if packet is None:
                    break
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
        except BaseException as e:
            if not decoder_failure(e):
                raise
            raise EventFileError(path, f"corrupt or truncated AEDAT4 file ({str(e)[:200]})",
                                 row=v.next_row) from None
        if pending:
            yield np.concatenate(pending)

    return EventSource(path, "aedat4", w, h, chunker)


