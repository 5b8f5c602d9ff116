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
    report["sensor_filter"] = _filter_people(out, duration_s)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    print(f"demo outputs in {out}")
    return report


def _filter_people(out: Path, duration_s: float) -> dict[str, float]:
    """Sensor filter on a scene with faces: how much it changes voxels on faces vs elsewhere."""
    from runtime.sensor_filter import FilterConfig, sensor_filter
    from runtime.voxel import block_volume
    from toolkit.simulator import preset_config, simulate

    res = simulate(preset_config("people", duration_s=duration_s, seed=1))
    w, h = res.config.width, res.config.height
    spec = WindowSpec().resolved(w, h)
    on_face, off_face, times = [], [], []
    for block in iter_blocks(iter_windows([res.events.events], spec), 10):
        vol = block_volume([events_to_voxel(x, 5, w, h) for x in block])
        t0 = time.perf_counter()
        filt = sensor_filter(vol, FilterConfig())
        times.append(time.perf_counter() - t0)
        t_mid = 0.5 * (block[0]["t"][0] + block[-1]["t"][-1])
        mask = res.masks[int(np.argmin(np.abs(res.frame_times_us - t_mid)))] > 0  # type: ignore[index]
        change = np.abs(filt - vol).sum(0)
        mass = np.abs(vol).sum(0) + 1e-9
        on_face.append(change[mask].sum() / mass[mask].sum())
        off_face.append(change[~mask].sum() / mass[~mask].sum())
    return {"blocks": len(times), "ms_per_block": round(1e3 * float(np.mean(times)), 2),
            "relative_change_on_faces": round(float(np.mean(on_face)), 3),
            "relative_change_elsewhere": round(float(np.mean(off_face)), 3)}
