"""Compile (or load) every numba kernel the device runs, once: ``python -m runtime.device.warmup``.

``make`` runs it after installing, so numba's cache (``cache=True`` on every kernel) is written
at install time and a device's first block after its first start costs what a warm start does
(``bench/cold_start.py`` on an AVX2 CPU: 8.1 s without the cache, 0.50 s with it)."""

from __future__ import annotations

import time

import numpy as np

from runtime.device.denoise import BackgroundActivityFilter
from runtime.device.face_detect import nms
from runtime.device.filter import FilterConfig, sensor_filter
from runtime.device.voxel import events_to_voxel
from runtime.io import random_recording


def warm_up(width: int = 240, height: int = 180, events: int = 150_000, bins: int = 5,
            windows: int = 10) -> float:
    """One block of random events through the background-activity filter, the voxel grid and
    the sensor filter, and the face detector's box suppression; seconds."""
    ev = random_recording(events, width, height, t_span_us=500_000).events
    t0 = time.perf_counter()
    BackgroundActivityFilter(width, height, 5000).keep(ev)
    vox = np.concatenate([events_to_voxel(ev[i::windows], bins, width, height) for i in range(windows)])
    for variant in ("paper", "reference-code"):  # the kernels of both filter families
        sensor_filter(vox, FilterConfig(variant=variant))
    for dtype in (np.float32, np.float64):  # the face detector's box suppression
        nms(np.array([[0, 0, 20, 20, 0.9], [2, 2, 22, 22, 0.8]], dtype), 0.5)
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"numba kernels ready ({warm_up():.1f} s)")
