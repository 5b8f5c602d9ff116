"""Localization time per query, split into retrieval, matching and PnP (server side), plus
SIFT extraction (device side).

    .venv/bin/python bench/localize.py [--duration 8]

Maps a simulated 240x180 `room` scene from its intensity frames (80 references, exhaustive
matching) and localizes every query frame of the last 30%, 1 thread.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from runtime.features import extract_sift
from runtime.server.localizer import Localizer
from toolkit.eval.localize import frame_images, make_map


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=8.0)
    args = ap.parse_args()
    from toolkit.simulator import preset_config, simulate_scene

    with tempfile.TemporaryDirectory() as d:
        scene = simulate_scene(Path(d) / "room", preset_config("room", duration_s=args.duration),
                               txt=False)
        ref, qry = frame_images(scene)
        t0 = time.perf_counter()
        info = make_map(scene, ref, Path(d) / "map")
        t_map = time.perf_counter() - t0
        loc = Localizer(Path(d) / "map")
        stages: dict[str, list[float]] = {"sift": [], "retrieval": [], "matching": [], "pnp": []}
        ok = 0
        for img in qry.images:
            t0 = time.perf_counter()
            kp, desc = extract_sift(img)
            stages["sift"].append(time.perf_counter() - t0)
            r = loc.localize(kp, desc)
            ok += r.ok
            for k, v in r.timings_s.items():
                stages[k].append(v)
    print(f"map: {info.num_registered}/{info.num_images} registered, {info.num_points3D} points, "
          f"{t_map:.1f} s; {ok}/{len(qry.images)} queries localized")
    total = 0.0
    for k, v in stages.items():
        ms = 1e3 * float(np.median(v))
        total += ms
        print(f"  {k:9s} {ms:7.2f} ms / query (median)")
    print(f"  total     {total:7.2f} ms / query")


if __name__ == "__main__":
    main()
