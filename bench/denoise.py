"""Background-activity filter throughput: ours (numba, one pass over a timestamp map) against
the same algorithm as a plain Python loop, and its cost next to the voxel grid of the same
events (what the device pays per block for it).

    .venv/bin/python bench/denoise.py [--events 1000000] [--repeat 5]

Random events at 240x180 over one second (--events per second: the dark scenes hold ~0.9·10^6
per second), dt = 5 ms. The Python loop runs on the first 1/20 of the events and its rate is
scaled; both masks are compared on that part. All measured in this process.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _timing import best_of

from runtime.device.denoise import BackgroundActivityFilter
from runtime.device.voxel import events_to_voxel
from runtime.io import random_recording


def python_loop(t: np.ndarray, x: np.ndarray, y: np.ndarray, w: int, h: int, dt: int) -> np.ndarray:
    """The filter as one would write it first: a timestamp map and a Python loop."""
    last = [[-(1 << 62)] * (w + 2) for _ in range(h + 2)]
    keep = np.zeros(len(t), bool)
    for i, (ti, xi, yi) in enumerate(zip(t.tolist(), (x + 1).tolist(), (y + 1).tolist(), strict=True)):
        keep[i] = any(ti - last[yi + dy][xi + dx] <= dt
                      for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dx or dy)
        last[yi][xi] = ti
    return keep


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--events", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    n, w, h, dt = args.events, 240, 180, 5000
    ev = random_recording(n, w, h, t_span_us=1_000_000).events
    ours = best_of(lambda: BackgroundActivityFilter(w, h, dt).keep(ev), args.repeat)
    part = ev[: max(1, n // 20)]
    t0 = time.perf_counter()  # one run: it takes seconds, and its mask is the one compared
    loop_mask = python_loop(part["t"], part["x"].astype(np.int64), part["y"].astype(np.int64), w, h, dt)
    loop = time.perf_counter() - t0
    same = np.array_equal(BackgroundActivityFilter(w, h, dt).keep(part), loop_mask)
    block = ev[:151_200]  # one block of E2VID's windows at 240x180 (10 x 0.35·W·H events)
    filt_block = best_of(lambda: BackgroundActivityFilter(w, h, dt).keep(block), args.repeat)
    vox_block = best_of(lambda: [events_to_voxel(block[i::10], 5, w, h) for i in range(10)], args.repeat)
    rate_ours, rate_loop = n / ours, len(part) / loop
    print(f"background-activity filter, {n:,} events, {w}x{h}, dt {dt / 1000:g} ms (best of {args.repeat})")
    print(f"  ours (numba)      {ours * 1e3:8.2f} ms   {rate_ours / 1e6:8.1f} Mev/s")
    print(f"  Python loop       {len(part) / rate_loop * 1e3:8.2f} ms for {len(part):,} events"
          f"   {rate_loop / 1e6:8.3f} Mev/s   same mask: {same}")
    print(f"  speed-up          {rate_ours / rate_loop:8.0f}x")
    print(f"  one block ({len(block):,} events): filter {filt_block * 1e3:.2f} ms, "
          f"its voxel grids {vox_block * 1e3:.2f} ms ({filt_block / vox_block:.2f}x)")


if __name__ == "__main__":
    main()
