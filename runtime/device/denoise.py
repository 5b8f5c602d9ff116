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

The filter streams: :class:`BackgroundActivityFilter` keeps the map between chunks, so a
stream cut into chunks anywhere gives the same events as the whole array (tested).
:func:`toolkit.reference.background_activity_brute` is the brute-force definition above.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numba
import numpy as np

from runtime.errors import EvtoolError
from runtime.io import EVENT_DTYPE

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
