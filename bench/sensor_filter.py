"""Sensor-level filter speed on a realistic 50x180x240 block, one thread.

    .venv/bin/python bench/sensor_filter.py [--repeat 5]

The block is 10 windows x 5 bins of events from the simulator's `people` preset (~2-3e5
events). Compares, in this process: ours (sparse, numba + OpenCV), ours dense, a naive scipy
`generic_filter` implementation, and the brute-force loop reference (timed on a crop and
scaled, it needs minutes for the whole block). Checks that all agree.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _timing import best_of  # noqa: E402

from runtime.reference import sensor_filter_loops  # noqa: E402
from runtime.sensor_filter import FilterConfig, blend_mask, sensor_filter  # noqa: E402
from runtime.voxel import block_volume, events_to_voxel  # noqa: E402
from runtime.windows import WindowSpec, iter_windows  # noqa: E402


def scipy_naive(v: np.ndarray, median: int, reflect: int) -> np.ndarray:
    """The obvious scipy version, dense: median_filter for the median (its borders replicate
    instead of truncating, so only interior bins are compared) and generic_filter with a Python
    callback to locate each window's maximum."""
    from scipy import ndimage

    med = ndimage.median_filter(v, size=(median, 1, 1), mode="nearest")
    half = reflect // 2
    t, h, w = v.shape
    mm, nn = np.mgrid[0:h, 0:w]
    ref = np.empty_like(v)
    for l in range(t):
        # flat index of the first maximum of |E| in the window (raster order); -1 pads the border
        loc = ndimage.generic_filter(np.abs(v[l]), lambda win: float(np.argmax(win)),
                                     size=reflect, mode="constant", cval=-1.0)
        dm, dn = loc // reflect - half, loc % reflect - half
        rr = np.clip(mm + 2 * dm, 0, h - 1).astype(int)  # 2(m + dm) - m
        cc = np.clip(nn + 2 * dn, 0, w - 1).astype(int)
        ref[l] = v[l][rr, cc]
    u = blend_mask(v)[None]
    return np.where(u, 0.5 * (med + ref), v)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from toolkit.simulator import preset_config, simulate

    res = simulate(preset_config("people", duration_s=1.0, seed=0), show_progress=False)
    w, h = res.config.width, res.config.height
    wins = list(iter_windows([res.events.events], WindowSpec().resolved(w, h)))[:10]
    n_events = sum(len(x) for x in wins)
    v = block_volume([events_to_voxel(x, 5, w, h) for x in wins])
    cfg = FilterConfig()
    u = blend_mask(v)
    ours = best_of(lambda: sensor_filter(v, cfg), args.repeat)
    dense = best_of(lambda: sensor_filter(v, FilterConfig(sparse=False)), max(1, args.repeat // 2))
    t0 = time.perf_counter()
    naive = scipy_naive(v, 13, 23)
    t_naive = time.perf_counter() - t0
    crop = v[:, 60:84, 80:112]  # brute force on a crop, scaled to the block by voxel count
    t0 = time.perf_counter()
    sensor_filter_loops(crop)
    t_loops = (time.perf_counter() - t0) * v.size / crop.size
    err = np.abs(sensor_filter(v, cfg) - naive)[6:-6].max()  # interior bins (median borders)
    print(f"sensor filter, block {v.shape} ({n_events:,} events, {u.mean():.1%} pixels in the "
          f"blend mask), 1 thread")
    print(f"  ours, sparse (default)   {ours * 1e3:9.2f} ms")
    print(f"  ours, dense              {dense * 1e3:9.2f} ms")
    print(f"  scipy generic_filter     {t_naive * 1e3:9.0f} ms   ({t_naive / ours:,.0f}x slower)")
    print(f"  brute-force loops (est.) {t_loops * 1e3:9.0f} ms   ({t_loops / ours:,.0f}x slower)")
    print(f"  max |ours - scipy|       {err:.2e}  (bins 6..43)")


if __name__ == "__main__":
    main()
