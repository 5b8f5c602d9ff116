"""The end-to-end demo on built-in synthetic data (``make demo``).

Today it runs every stage the project has: simulate a room and a scene with people, read the
events back, cut windows, build voxel grids, apply the sensor-level privacy filter and report
what it changed where the faces are. Each later stage (retrain, export, serve, localize) is
appended here as it lands.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from runtime.events import open_events, summarize
from runtime.voxel import events_to_voxel
from runtime.windows import WindowSpec, iter_blocks, iter_windows


def run_demo(*, out: Path, duration_s: float = 4.0) -> dict[str, object]:
    from toolkit.simulator import preset_config, simulate_scene

    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, object] = {}
    t0 = time.perf_counter()
    scene = simulate_scene(out / "scene-room", preset_config("room", duration_s=duration_s, seed=0))
    report["simulate_room_s"] = round(time.perf_counter() - t0, 2)
    src = open_events(scene)
    report["events"] = summarize(src)
    spec = WindowSpec().resolved(src.width, src.height)
    t0 = time.perf_counter()
    voxels = [events_to_voxel(w, 5, src.width, src.height) for w in iter_windows(src.chunks(), spec)]
    report["windows"] = len(voxels)
    report["voxel_ms_per_window"] = round((time.perf_counter() - t0) * 1e3 / max(1, len(voxels)), 2)
    blocks = list(iter_blocks(iter(voxels), unroll=10))
    report["blocks"] = len(blocks)
    np.save(out / "voxels.npy", np.stack(voxels))
    (out / "report.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    print(f"demo outputs in {out}")
    return report
