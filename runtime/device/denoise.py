"""Background-activity filter: drop the events no neighbour supports (DESIGN §3, before windows).

A DVS in the dark fires shot-noise and leak events at random pixels and times; the scene's
edges fire events in clusters, because a moving edge crosses neighbouring pixels within a few
milliseconds. The classic filter (Delbruck, "Frame-free dynamic digital vision", 2008; jAER's
``BackgroundActivityFilter``, iniVation's ``dv::noise::BackgroundActivityNoiseFilter``) keeps
an event only when one of its 8 neighbours (not the pixel itself, so a hot pixel alone is
dropped too) fired within ``dt`` before it::

    keep(i) = exists j < i:  |x_j - x_i| <= 1, |y_j - y_i| <= 1, (x_j, y_j) != (x_i, y_i),
                             t_i - t_j <= dt

One timestamp map ``[H, W]`` holds each pixel's latest event (the latest is the nearest in
time, so checking it is checking every earlier event), and every event, kept or not, updates
it. For iid noise at ``r`` Hz/pixel a noise event passes with probability about
``1 - exp(-8 r dt)`` (5 Hz/pixel, dt = 5 ms: 0.18).

``auto`` (``--denoise-ms auto``) turns the filter on for a recording whose sensor is
noisy: :func:`measure_background` runs the filter at 5 ms over the recording's first 3 s and
counts what it removes per pixel and second; at :data:`AUTO_MIN_REMOVED_HZ` (3.5 Hz/pixel) or
more the filter is on (dt 5 ms), else off. The threshold separates the simulator's presets
where the filter helped localization (``dark`` 4.5-4.7 Hz/pixel removed, +0.11; ``hdr`` 5.3-5.5,
+0.05) from those where it was neutral or cost (``room`` 1.9-2.0, ``fast`` 1.5-1.6, ``people``
2.1-2.3, -0.04); docs/localization.md, ``bench/denoise_share.py``. The rate per pixel, not the
share of events removed, is the measure because it is what a sensor's background-activity
specification is written in and it does not depend on how much the scene moves: the real
recordings' sparse events lose 24-67% but only the Prophesee clip's rate (6.5 Hz/pixel)
crosses the threshold.

The filter streams: :class:`BackgroundActivityFilter` keeps the map between chunks, so a
stream cut into chunks anywhere gives the same events as the whole array (tested).
:func:`toolkit.reference.background_activity_brute` is the brute-force definition above.
"""

from __future__ import annotations

import functools
import logging
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numba
import numpy as np

from runtime.errors import EvtoolError
from runtime.io import EVENT_DTYPE

AUTO = "auto"  # the setting that decides per recording (:func:`resolve_denoise`)
# what a network without block settings of its own (a checkpoint: the public base) gets when no
# setting is given (auto meets the held-out localization goals, docs/localization.md); a retrain run
# keeps the filter it was trained with
DEFAULT_DENOISE = AUTO
AUTO_DT_US = 5_000  # the dt ``auto`` measures with and turns on
AUTO_MIN_REMOVED_HZ = 3.5  # removed events per pixel and second at which ``auto`` filters
AUTO_SECONDS = 3.0  # of the recording's start that ``auto`` measures

logger = logging.getLogger(__name__)
_NEVER = np.iinfo(np.int64).min // 2  # a pixel that has not fired: no dt reaches back to it


@numba.njit(cache=True, nogil=True)
def _support(t: np.ndarray, x: np.ndarray, y: np.ndarray, last: np.ndarray, dt: int,
             keep: np.ndarray) -> None:
    # ``last`` is padded by one pixel on each side, so the 8 neighbours need no bounds checks
    for i in range(t.shape[0]):
        xi = np.int64(x[i]) + 1
        yi = np.int64(y[i]) + 1
        ti = t[i]
        ok = False
        for dy in range(-1, 2):
            row = last[yi + dy]
            for dx in range(-1, 2):
                if (dx != 0 or dy != 0) and ti - row[xi + dx] <= dt:
                    ok = True
        keep[i] = ok
        last[yi, xi] = ti


class BackgroundActivityFilter:
    """The filter's state for one event stream of a ``width`` x ``height`` sensor."""

    def __init__(self, width: int, height: int, dt_us: int) -> None:
        if dt_us <= 0:
            raise EvtoolError(f"the background-activity filter's dt must be positive, got {dt_us} us")
        self.width, self.height, self.dt_us = width, height, int(dt_us)
        self._last = np.full((height + 2, width + 2), _NEVER, np.int64)

    def keep(self, events: np.ndarray) -> np.ndarray:
        """The mask of the events of this chunk that pass (the chunk follows the previous one)."""
        if events.dtype != EVENT_DTYPE:
            raise EvtoolError(f"events must have dtype {EVENT_DTYPE}, got {events.dtype}")
        mask = np.empty(len(events), np.bool_)
        if len(events):
            if int(events["x"].max()) >= self.width or int(events["y"].max()) >= self.height:
                raise EvtoolError(f"events outside the {self.width}x{self.height} sensor")
            _support(events["t"], events["x"], events["y"], self._last, self.dt_us, mask)
        return mask

    def __call__(self, events: np.ndarray) -> np.ndarray:
        """The events of this chunk that pass (a copy; the input is not modified)."""
        return events[self.keep(events)]


def denoise_chunks(chunks: Iterable[np.ndarray], width: int, height: int, dt_us: int
                   ) -> Iterator[np.ndarray]:
    """A stream of event chunks with the background activity removed (empty chunks dropped)."""
    f = BackgroundActivityFilter(width, height, dt_us)
    for chunk in chunks:
        out = f(chunk)
        if len(out):
            yield out


@dataclass(frozen=True)
class BackgroundActivity:
    """What the filter at ``dt_us`` removed from the first ``seconds`` of a recording."""

    events: int
    removed: int
    seconds: float
    width: int
    height: int
    dt_us: int = AUTO_DT_US

    @property
    def share(self) -> float:
        return self.removed / max(self.events, 1)

    @property
    def hz_per_pixel(self) -> float:
        return self.removed / max(self.seconds, 1e-6) / (self.width * self.height)

    def auto_dt_us(self, threshold_hz: float = AUTO_MIN_REMOVED_HZ) -> int | None:
        """``auto``'s choice: the filter's dt when the removed rate reaches the threshold, else
        None (off)."""
        return self.dt_us if self.hz_per_pixel >= threshold_hz else None

    def to_dict(self) -> dict[str, Any]:
        """The measure and ``auto``'s choice, as runs and reports record them."""
        return {"measured_dt_us": self.dt_us, "seconds": round(self.seconds, 3),
                "events": self.events, "removed_share": round(self.share, 4),
                "removed_hz_per_pixel": round(self.hz_per_pixel, 3),
                "threshold_hz_per_pixel": AUTO_MIN_REMOVED_HZ, "chosen_us": self.auto_dt_us()}

    def describe(self) -> str:
        dt = self.auto_dt_us()
        return (f"the background-activity filter at {self.dt_us / 1000:g} ms removes "
                f"{self.hz_per_pixel:.2f} Hz/pixel ({self.share:.0%} of the first {self.seconds:.3g} s"
                + ("; too short to measure well: the filter's first dt has no neighbours yet"
                   if self.seconds < 100 * self.dt_us * 1e-6 else "") + "): "
                + (f"auto turns it on (>= {AUTO_MIN_REMOVED_HZ} Hz/pixel)" if dt is not None
                   else f"auto leaves it off (< {AUTO_MIN_REMOVED_HZ} Hz/pixel)"))


def measure_background(chunks: Iterable[np.ndarray], width: int, height: int,
                       dt_us: int = AUTO_DT_US, seconds: float | None = AUTO_SECONDS
                       ) -> BackgroundActivity:
    """Run the filter over the first ``seconds`` of a time-ordered stream (None: all of it) and
    count what it removes (the stream is read no further than that)."""
    f = BackgroundActivityFilter(width, height, dt_us)
    total = removed = 0
    t0 = t_last = None
    for chunk in chunks:
        if not len(chunk):
            continue
        if t0 is None:
            t0 = int(chunk["t"][0])
        end = None if seconds is None else t0 + int(seconds * 1e6)
        last = (chunk if end is None or int(chunk["t"][-1]) < end
                else chunk[: int(np.searchsorted(chunk["t"], end))])
        if len(last):
            keep = f.keep(last)
            total += len(last)
            removed += int(len(last) - np.count_nonzero(keep))
            t_last = int(last["t"][-1])
        if len(last) < len(chunk):
            break
    if t0 is None or t_last is None:
        raise EvtoolError("no events to measure the background activity of")
    span = max((t_last - t0) * 1e-6, 1e-6)
    return BackgroundActivity(total, removed, span, width, height, int(dt_us))


@functools.lru_cache(maxsize=64)
def _measured(path: str, _stamp: tuple[int, int]) -> BackgroundActivity:
    from runtime.io import open_events

    src = open_events(path)
    bg = measure_background(src.chunks(), src.width, src.height)
    logger.info("%s: %s", Path(path).name, bg.describe())
    return bg


def background_of(recording: str | Path) -> BackgroundActivity:
    """:func:`measure_background` of an event file or scene directory (cached per file
    version)."""
    p = Path(recording).resolve()
    st = os.stat(p)
    return _measured(str(p), (st.st_mtime_ns, st.st_size))


def resolve_denoise(setting: int | str | None, recording: str | Path | None = None) -> int | None:
    """The filter's dt in µs for ``setting`` (None or 0: off; ``"auto"``: decided on
    ``recording`` by :meth:`BackgroundActivity.auto_dt_us`; else the dt in µs)."""
    if setting is None or setting == 0:
        return None
    if setting == AUTO:
        if recording is None:
            raise EvtoolError("the background-activity filter's auto setting is decided on a "
                              "recording: give the room's events, or a dt in ms")
        return background_of(recording).auto_dt_us()
    if isinstance(setting, str):
        raise EvtoolError(f"background-activity filter: expected a dt, off or auto, got {setting!r}")
    if setting < 0:
        raise EvtoolError(f"the background-activity filter's dt must be positive, got {setting} us")
    return int(setting)
