"""Windows and blocks (DESIGN §3).

A *window* is N consecutive events (default ``N = 0.35·W·H``, E2VID's rule) or a fixed
duration; each window becomes one voxel grid. A *block* is ``unroll`` consecutive windows
(default 10); each block yields one image, and the recurrent state is reset at the start of
every block, as the paper's code does.

Everything here streams: windows are cut from an iterator of event chunks, so memory stays
bounded by one chunk plus one window.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from runtime.errors import EvtoolError

E2VID_WINDOW_FACTOR = 0.35  # events per window = 0.35 * W * H (E2VID)
DEFAULT_UNROLL = 10  # windows per block (the paper's code: num_unroll = 10)


def default_window_events(width: int, height: int) -> int:
    """E2VID's window size rule: ``round(0.35 * W * H)`` events."""
    return max(1, int(round(E2VID_WINDOW_FACTOR * width * height)))


@dataclass(frozen=True)
class WindowSpec:
    """How events are cut into windows. Exactly one of the two sizes applies.

    ``num_events``: events per window (``None`` and ``duration_us`` ``None`` means E2VID's
    rule for the sensor). ``duration_us``: fixed-duration windows, aligned to the first event.
    """

    num_events: int | None = None
    duration_us: int | None = None

    def __post_init__(self) -> None:
        if self.num_events is not None and self.duration_us is not None:
            raise EvtoolError("give a window size in events or in time, not both")
        if self.num_events is not None and self.num_events <= 0:
            raise EvtoolError(f"window size must be positive, got {self.num_events} events")
        if self.duration_us is not None and self.duration_us <= 0:
            raise EvtoolError(f"window duration must be positive, got {self.duration_us} us")

    def resolved(self, width: int, height: int) -> WindowSpec:
        """This spec with E2VID's default filled in for a ``width`` x ``height`` sensor."""
        if self.num_events is None and self.duration_us is None:
            return WindowSpec(num_events=default_window_events(width, height))
        return self


def iter_windows(
    chunks: Iterable[np.ndarray],
    spec: WindowSpec,
    *,
    width: int | None = None,
    height: int | None = None,
    keep_partial: bool = False,
) -> Iterator[np.ndarray]:
    """Cut a stream of event chunks into windows.

    Count windows hold exactly ``num_events`` events; a trailing shorter window is yielded
    only with ``keep_partial``. Duration windows are ``[t0 + k·T, t0 + (k+1)·T)`` with ``t0``
    the first event's time; empty windows are yielded too (so window ``k`` always covers the
    same time span), and the trailing incomplete span only with ``keep_partial``.
    Windows are views into the chunks where possible (no copy), never modified.
    """
    if spec.num_events is None and spec.duration_us is None:
        if width is None or height is None:
            raise EvtoolError("E2VID's default window size needs the sensor size")
        spec = spec.resolved(width, height)
    if spec.num_events is not None:
        yield from _count_windows(chunks, spec.num_events, keep_partial)
    else:
        assert spec.duration_us is not None
        yield from _time_windows(chunks, spec.duration_us, keep_partial)


def _count_windows(chunks: Iterable[np.ndarray], n: int, keep_partial: bool
                   ) -> Iterator[np.ndarray]:
    pending: list[np.ndarray] = []
    have = 0
    for chunk in chunks:
        start = 0
        if pending:  # complete the window started in an earlier chunk
            need = n - have
            pending.append(chunk[:need])
            have += len(pending[-1])
            start = need
            if have < n:
                continue
            yield np.concatenate(pending)
            pending, have = [], 0
        full = (len(chunk) - start) // n
        for k in range(full):
            yield chunk[start + k * n: start + (k + 1) * n]
        rest = chunk[start + full * n:]
        if len(rest):
            pending, have = [rest], len(rest)
    if keep_partial and have:
        yield np.concatenate(pending)


def _time_windows(chunks: Iterable[np.ndarray], dt: int, keep_partial: bool
                  ) -> Iterator[np.ndarray]:
    t0: int | None = None
    k = 0  # index of the window being filled
    pending: list[np.ndarray] = []
    for chunk in chunks:
        if not len(chunk):
            continue
        if t0 is None:
            t0 = int(chunk["t"][0])
        idx = (chunk["t"] - t0) // dt  # window index of each event (sorted)
        last = int(idx[-1])
        bounds = np.searchsorted(idx, np.arange(k, last + 1), side="left")
        for j in range(last - k):
            part = chunk[bounds[j]: bounds[j + 1]]
            yield np.concatenate([*pending, part]) if pending else part
            pending = []
        # events of window `last` stay pending: later chunks may add to it
        pending.append(chunk[bounds[-1]:])
        k = last
    if keep_partial and pending:
        yield np.concatenate(pending)


def iter_blocks(windows: Iterable[np.ndarray], unroll: int = DEFAULT_UNROLL, *, keep_partial: bool = False
                ) -> Iterator[list[np.ndarray]]:
    """Group windows into blocks of ``unroll`` (the recurrent state resets at each block)."""
    if unroll <= 0:
        raise EvtoolError(f"unroll must be positive, got {unroll}")
    block: list[np.ndarray] = []
    for w in windows:
        block.append(w)
        if len(block) == unroll:
            yield block
            block = []
    if keep_partial and block:
        yield block

