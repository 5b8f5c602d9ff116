"""Slow, literal implementations used as test oracles and benchmark baselines.

Each function here is written as directly as possible from the formula it implements, with
no regard for speed, so that the fast kernels elsewhere can be checked against it.
"""

from __future__ import annotations

import numpy as np


def events_to_voxel_addat(t: np.ndarray, x: np.ndarray, y: np.ndarray, p: np.ndarray,
                          num_bins: int, width: int, height: int,
                          normalize: bool = True) -> np.ndarray:
    """E2VID's ``events_to_voxel_grid`` + normalisation, in its ``np.add.at`` form.

    As in E2VID: float64 weights added into a float32 grid, left-bin weights first.
    """
    voxel = np.zeros(num_bins * height * width, dtype=np.float32)
    if len(t) == 0:
        return voxel.reshape(num_bins, height, width).astype(np.float32)
    t = t.astype(np.float64)
    span = t[-1] - t[0]
    ts = (num_bins - 1) * (t - t[0]) / (span if span > 0 else 1.0)
    if span == 0:
        ts = np.zeros_like(ts)
    tis = ts.astype(np.int64)
    dts = ts - tis
    pols = p.astype(np.float64)
    xs = x.astype(np.int64)
    ys = y.astype(np.int64)
    valid = tis < num_bins
    np.add.at(voxel, xs[valid] + ys[valid] * width + tis[valid] * width * height,
              pols[valid] * (1.0 - dts[valid]))
    valid = (tis + 1) < num_bins
    np.add.at(voxel, xs[valid] + ys[valid] * width + (tis[valid] + 1) * width * height,
              pols[valid] * dts[valid])
    voxel = voxel.reshape(num_bins, height, width)
    if normalize:
        nz = voxel != 0
        nnz = nz.sum()
        if nnz > 0:
            mean = voxel.sum() / nnz
            std = np.sqrt(max((voxel ** 2).sum() / nnz - mean ** 2, 0.0))
            if std < 1e-12:
                std = 1.0
            voxel = nz * (voxel.astype(np.float64) - mean) / std
    return voxel.astype(np.float32)


def events_to_voxel_loops(t: np.ndarray, x: np.ndarray, y: np.ndarray, p: np.ndarray,
                          num_bins: int, width: int, height: int) -> np.ndarray:
    """The paper's eq. (voxel) with a loop over every bin and event (no normalisation)."""
    out = np.zeros((num_bins, height, width), dtype=np.float64)
    if len(t) == 0:
        return out
    span = float(t[-1] - t[0])
    for i in range(len(t)):
        ts = (num_bins - 1) * (float(t[i]) - float(t[0])) / span if span > 0 else 0.0
        for b in range(num_bins):
            out[b, int(y[i]), int(x[i])] += float(p[i]) * max(0.0, 1.0 - abs(b - ts))
    return out
