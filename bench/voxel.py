"""Voxel grid throughput: ours (numba, one pass) vs E2VID's np.add.at formulation.

    .venv/bin/python bench/voxel.py [--events 1000000] [--repeat 5]

10^6 random events at 240x180, B = 5, normalisation included in both. Prints events/s and
the ratio, both measured in this process (best of --repeat runs, after one warm-up).
"""

from __future__ import annotations

import argparse

import numpy as np
from _timing import best_of

from runtime.device.voxel import events_to_voxel
from runtime.io import random_recording
from toolkit.reference import events_to_voxel_addat


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--events", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    n, w, h, b = args.events, 240, 180, 5
    ev = random_recording(n, w, h, t_span_us=50_000).events
    ours = best_of(lambda: events_to_voxel(ev, b, w, h), args.repeat)
    ref = best_of(lambda: events_to_voxel_addat(ev["t"], ev["x"], ev["y"], ev["p"], b, w, h),
               args.repeat)
    err = np.abs(events_to_voxel(ev, b, w, h)
                 - events_to_voxel_addat(ev["t"], ev["x"], ev["y"], ev["p"], b, w, h)).max()
    print(f"voxel grid, {n:,} events, {w}x{h}, B={b}, normalised (best of {args.repeat})")
    print(f"  ours (numba)     {ours * 1e3:8.2f} ms   {n / ours / 1e6:7.1f} Mev/s")
    print(f"  np.add.at ref    {ref * 1e3:8.2f} ms   {n / ref / 1e6:7.1f} Mev/s")
    print(f"  speed-up         {ref / ours:8.1f}x    max |diff| {err:.2e}")


if __name__ == "__main__":
    main()
