"""E2VID voxel grids (DESIGN §3, paper eq. voxel).

For a window of events with first/last timestamps ``t0``/``t_last``, each event spreads its
polarity over the two nearest of ``B`` temporal bins with bilinear weights::

    t* = (B - 1) (t - t0) / (t_last - t0)          (t_last == t0: t* = 0)
    E(b, y, x) = sum_i p_i max(0, 1 - |b - t*_i|)

then E2VID's normalisation: the nonzero entries get zero mean and unit standard deviation
(``mean = sum / nnz``, ``std = sqrt(sum(E²) / nnz - mean²)``), zeros stay zero. Where E2VID
would divide by a zero standard deviation (all nonzero entries equal, e.g. a single event),
we divide by 1 instead of producing NaN.

The kernel is one numba pass over the events plus one over the cells they touched
(``bench/voxel.py`` compares it against the ``np.add.at`` formulation in
:mod:`toolkit.reference`); :func:`events_to_voxel_into` writes a window straight into its
slice of a block volume. Input arrays are never modified.
"""

from __future__ import annotations

import numba
import numpy as np

from runtime.io import EVENT_DTYPE

DEFAULT_BINS = 5


@numba.njit(cache=True, nogil=True)
def _mean_and_inverse_std(nnz: int, s: float, s2: float) -> tuple[float, float]:
    """E2VID's normalisation from the nonzero entries' count, sum and sum of squares."""
    mean = s / nnz
    var = s2 / nnz - mean * mean
    std = np.sqrt(var) if var > 0 else 0.0
    if std < 1e-12:  # E2VID divides by zero here; we keep the centred values (all zero)
        std = 1.0
    return mean, 1.0 / std


@numba.njit(cache=True, nogil=True)
def _accumulate(t: np.ndarray, x: np.ndarray, y: np.ndarray, p: np.ndarray,
                acc: np.ndarray, normalize: bool) -> None:
    # Same arithmetic and order as E2VID's events_to_voxel_grid (float64 weights added into a
    # float32 grid, all left-bin weights first, then all right-bin weights, events in time
    # order), so the grid is bit-identical and E2VID's "nonzero" mask sees the same zeros.
    # ``acc`` must hold zeros. The first pass stores each event's cell and fraction, so the
    # packed event records are read once, and lists the cells touched (at most 2 per event):
    # the normalisation visits those, not the whole grid.
    n = t.shape[0]
    num_bins, height, width = acc.shape
    flat = acc.reshape(-1)
    plane = height * width
    t0 = t[0]
    span = float(t[n - 1] - t0)
    if span <= 0:
        span = 1.0
    cell = np.empty(n, np.int64)
    frac = np.empty(n, np.float64)
    pol = np.empty(n, np.float64)
    seen = np.zeros(flat.shape[0] if normalize else 0, np.uint8)
    touched = np.empty(2 * n if normalize else 0, np.int64)
    m = 0
    for i in range(n):
        ts = (num_bins - 1) * float(t[i] - t0) / span
        tb = int(ts)
        c = tb * plane + np.int64(y[i]) * width + x[i]
        cell[i] = c
        frac[i] = ts - tb
        pol[i] = p[i]
        flat[c] += np.float32(pol[i] * (1.0 - frac[i]))  # tb <= num_bins - 1 always
        if normalize and seen[c] == 0:
            seen[c] = 1
            touched[m] = c
            m += 1
    last = (num_bins - 1) * plane
    for i in range(n):
        if cell[i] < last:
            c = cell[i] + plane
            flat[c] += np.float32(pol[i] * frac[i])
            if normalize and seen[c] == 0:
                seen[c] = 1
                touched[m] = c
                m += 1
    if not normalize:
        return
    # E2VID: zero mean and unit std over the nonzero entries (float64 sums), zeros stay zero
    nnz = 0
    s = 0.0
    s2 = 0.0
    for k in range(m):
        e = flat[touched[k]]
        if e != 0:
            nnz += 1
            s += e
            s2 += e * e
    if nnz == 0:
        return  # every touched cell cancelled to zero: the grid is all zeros
    mean, inv = _mean_and_inverse_std(nnz, s, s2)
    for k in range(m):
        c = touched[k]
        e = flat[c]
        if e != 0:
            flat[c] = (e - mean) * inv


@numba.njit(cache=True, nogil=True)
def _normalize(acc: np.ndarray, out: np.ndarray) -> None:
    """out = acc normalised over acc's nonzero entries (E2VID), for a grid given whole."""
    a = acc.reshape(-1)
    o = out.reshape(-1)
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
    mean, inv = _mean_and_inverse_std(nnz, s, s2)
    for i in range(a.shape[0]):
        e = a[i]
        o[i] = (e - mean) * inv if e != 0 else 0.0


def events_to_voxel(events: np.ndarray, num_bins: int, width: int, height: int,
                    *, normalize: bool = True) -> np.ndarray:
    """Voxel grid of one window: ``events`` [N] of :data:`EVENT_DTYPE` -> ``[B, H, W]`` float32.

    An empty window gives zeros. Coordinates must lie inside the sensor (the readers check it).
    """
    if num_bins < 1:
        raise ValueError(f"num_bins must be >= 1, got {num_bins}")
    out = np.zeros((num_bins, height, width), dtype=np.float32)
    events_to_voxel_into(events, out, normalize=normalize)
    return out


def events_to_voxel_into(events: np.ndarray, out: np.ndarray, *, normalize: bool = True) -> None:
    """:func:`events_to_voxel` written into ``out`` ([B, H, W] float32, C-contiguous, **all
    zeros**), e.g. one window's slice of a block volume: no grid is allocated or copied."""
    if events.dtype != EVENT_DTYPE:
        raise TypeError(f"expected events of dtype {EVENT_DTYPE}, got {events.dtype}")
    if out.dtype != np.float32 or out.ndim != 3 or not out.flags.c_contiguous:
        raise ValueError("out must be a C-contiguous float32 [B, H, W] array")
    if len(events):
        _accumulate(events["t"], events["x"], events["y"], events["p"], out, normalize)


def normalize_voxel(voxel: np.ndarray) -> np.ndarray:
    """E2VID's normalisation of a voxel grid, returned as a new float32 array."""
    acc = np.ascontiguousarray(voxel, dtype=np.float32)
    out = np.empty(acc.shape, dtype=np.float32)
    _normalize(acc, out)
    return out
