"""Classical event-to-image baselines that need no training (for ``evtool eval-recon``).

- ``direct_integration``: the block's events summed per pixel, ``L = sum p·C``, shown as
  ``exp(L)``: brightness change since the block start.
- ``leaky_integration``: a per-pixel high-pass (leaky) integrator of the log intensity,
  ``L(T) = sum_i p_i C exp(-alpha (T - t_i))`` over all events before ``T`` (Scheerlinck et
  al.'s complementary filter without frames); alpha in 1/s.

Both are relative: ``evtool eval-recon`` compares every method after the best affine
intensity match to the ground truth (see :func:`toolkit.eval.recon.affine_match`).

The structure-based localization baselines of the paper's Table loc_eval (a) feed other event
representations of a block to the same map-and-localize path (:data:`REPRESENTATIONS`, used by
``evtool eval table``): the binary event image, the timestamp image and direct integration,
each an [H, W] float32 image in [0, 1] of one block's events.
"""

from __future__ import annotations

from collections.abc import Callable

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


def binary_image(events: np.ndarray, width: int, height: int) -> np.ndarray:
    """1 where the block has an event, 0 elsewhere."""
    img = np.zeros(height * width, np.float32)
    img[events["y"].astype(np.int64) * width + events["x"]] = 1.0
    return img.reshape(height, width)


def timestamp_image(events: np.ndarray, width: int, height: int) -> np.ndarray:
    """The time of each pixel's latest event in the block, scaled to (0, 1]; 0 where none."""
    img = np.zeros(height * width, np.float32)
    if len(events):
        t = events["t"].astype(np.float64)
        span = max(t[-1] - t[0], 1.0)
        # events are in time order: the last write of a pixel is its latest event
        img[events["y"].astype(np.int64) * width + events["x"]] = \
            ((t - t[0] + 1.0) / (span + 1.0)).astype(np.float32)
    return img.reshape(height, width)


def integration_image(events: np.ndarray, width: int, height: int) -> np.ndarray:
    """:func:`direct_integration` of the block in [0, 1] (1st-99th percentile stretch)."""
    img = np.log(direct_integration(events, width, height))
    lo, hi = np.percentile(img, (1, 99))
    return np.clip((img - lo) / max(hi - lo, 1e-6), 0, 1).astype(np.float32)


Representation = Callable[[np.ndarray, int, int], np.ndarray]
REPRESENTATIONS: dict[str, Representation] = {
    "binary": binary_image, "timestamp": timestamp_image, "integration": integration_image}
