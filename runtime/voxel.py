"""E2VID voxel grids (DESIGN §3, paper eq. voxel).

For a window of events with first/last timestamps ``t0``/``t_last``, each event spreads its
polarity over the two nearest of ``B`` temporal bins with bilinear weights::

    t* = (B - 1) (t - t0) / (t_last - t0)          (t_last == t0: t* = 0)
    E(b, y, x) = sum_i p_i max(0, 1 - |b - t*_i|)

then E2VID's normalisation: the nonzero entries get zero mean and unit standard deviation
(``mean = sum / nnz``, ``std = sqrt(sum(E²) / nnz - mean²)``), zeros stay zero. Where E2VID
would divide by a zero standard deviation (all nonzero entries equal, e.g. a single event),
we divide by 1 instead of producing NaN.

The kernel is one numba pass over the events (``bench/voxel.py`` compares it against the
``np.add.at`` formulation in :mod:`toolkit.reference`). Input arrays are never modified.
"""

from __future__ import annotations

import numba
import numpy as np

from runtime.events import EVENT_DTYPE

DEFAULT_BINS = 5


@numba.njit(cache=True, nogil=True)
def _accumulate(t: np.ndarray, x: np.ndarray, y: np.ndarray, p: np.ndarray,
                acc: np.ndarray) -> None:
    # Same arithmetic and order as E2VID's events_to_voxel_grid (float64 weights added into a
    # float32 grid, all left-bin weights first, then all right-bin weights, events in time
    # order), so results are bit-identical and E2VID's "nonzero" mask sees the same zeros.
    n = t.shape[0]
    num_bins, height, width = acc.shape
    flat = acc.reshape(-1)
    plane = height * width
    t0 = t[0]
    span = float(t[n - 1] - t0)
    if span <= 0:
        span = 1.0
    for side in range(2):
        for i in range(n):
            ts = (num_bins - 1) * float(t[i] - t0) / span
            tb = int(ts)
            b = tb + side
            if b < num_bins:
                w = ts - tb if side else 1.0 - (ts - tb)
                flat[b * plane + np.int64(y[i]) * width + x[i]] += np.float32(p[i] * w)


@numba.njit(cache=True, nogil=True)
def _finish(acc: np.ndarray, out: np.ndarray, normalize: bool) -> None:
    """out = float32(acc), normalised over acc's nonzero entries when asked (E2VID)."""
    a = acc.reshape(-1)
    o = out.reshape(-1)
    if not normalize:
        for i in range(a.shape[0]):
            o[i] = a[i]
        return
    nnz = 0
    s = 0.0
    s2 = 0.0
    for i in range(a.shape[0]):
        e = a[i]
        if e != 0:
            nnz += 1
            s += e
            s2 += e * e
    if nnz == 0:
        for i in range(a.shape[0]):
            o[i] = 0.0
        return
    mean = s / nnz
    var = s2 / nnz - mean * mean
    std = np.sqrt(var) if var > 0 else 0.0
    if std < 1e-12:  # E2VID divides by zero here; we keep the centred values (all zero)
        std = 1.0
    inv = 1.0 / std
    for i in range(a.shape[0]):
        e = a[i]
        o[i] = (e - mean) * inv if e != 0 else 0.0


def events_to_voxel(events: np.ndarray, num_bins: int, width: int, height: int,
                    *, normalize: bool = True) -> np.ndarray:
    """Voxel grid of one window: ``events`` [N] of :data:`EVENT_DTYPE` -> ``[B, H, W]`` float32.

    An empty window gives zeros. Coordinates must lie inside the sensor (the readers check it).
    """
    if events.dtype != EVENT_DTYPE:
        raise TypeError(f"expected events of dtype {EVENT_DTYPE}, got {events.dtype}")
    if num_bins < 1:
        raise ValueError(f"num_bins must be >= 1, got {num_bins}")
    out = np.zeros((num_bins, height, width), dtype=np.float32)
    if len(events):
        acc = np.zeros((num_bins, height, width), dtype=np.float32)
        _accumulate(events["t"], events["x"], events["y"], events["p"], acc)
        _finish(acc, out, normalize)
    return out


def normalize_voxel(voxel: np.ndarray) -> np.ndarray:
    """E2VID's normalisation of a voxel grid, returned as a new float32 array."""
    acc = np.ascontiguousarray(voxel, dtype=np.float32)
    out = np.empty(acc.shape, dtype=np.float32)
    _finish(acc, out, True)
    return out
