"""Classical event-to-image baselines that need no training (for ``evtool eval-recon``).

- ``direct_integration``: the block's events summed per pixel, ``L = sum p·C``, shown as
  ``exp(L)``: brightness change since the block start.
- ``leaky_integration``: a per-pixel high-pass (leaky) integrator of the log intensity,
  ``L(T) = sum_i p_i C exp(-alpha (T - t_i))`` over all events before ``T`` (Scheerlinck et
  al.'s complementary filter without frames); alpha in 1/s.

Both are relative: ``evtool eval-recon`` compares every method after the best affine
intensity match to the ground truth (see :func:`toolkit.eval_recon.affine_match`).
"""

from __future__ import annotations

import numpy as np


def direct_integration(events: np.ndarray, width: int, height: int, contrast: float = 0.25
                       ) -> np.ndarray:
    idx = events["y"].astype(np.int64) * width + events["x"]
    logimg = np.bincount(idx, weights=events["p"].astype(np.float64) * contrast,
                         minlength=width * height)
    return np.exp(logimg).reshape(height, width).astype(np.float32)


def leaky_integration(events: np.ndarray, t_end_us: int, width: int, height: int,
                      contrast: float = 0.25, alpha: float = 2.0) -> np.ndarray:
    """``events`` up to ``t_end_us``; contributions older than ~5/alpha are negligible."""
    idx = events["y"].astype(np.int64) * width + events["x"]
    age = (t_end_us - events["t"]) * 1e-6
    w = events["p"] * contrast * np.exp(-alpha * age)
    logimg = np.bincount(idx, weights=w, minlength=width * height)
    return np.exp(logimg).reshape(height, width).astype(np.float32)
