"""iniVation AEDAT4 (via ``aedat``, a Rust decoder): the container's first event stream."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from runtime.errors import EventFileError
from runtime.io.core import EventSource, EventValidator, check_sensor_size

# ---- AEDAT4 --------------------------------------------------------------------------------


def open_aedat4(path: Path, size: tuple[int, int] | None, time_unit: str | None) -> EventSource:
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


