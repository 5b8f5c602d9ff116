"""Maps from events alone against maps from the ground-truth layout, on held-out scenes.

    .venv/bin/python bench/events_only_map.py [--presets room fast dark] [--seeds 61001 61002]
        [--duration 12] [--work DIR] [--json OUT]

For each scene (simulated here, seeds never used before): the *layout* map is what `evtool eval
localize` builds (reference blocks every 3 windows in the first 70%, 80 evenly spaced, the
scene's calib.txt); the *events-only* map is `evtool map RECORDING --calib calib.txt
--fraction 0.7` on a copy of the scene stripped to its events and calib.txt (no frames, no
poses): references chosen by image motion (toolkit.eval.reference_map.map_recording). Both
maps are scored on the same query blocks (the last 30%, the public base, the default `auto`
background-activity filter), each after its own Sim3 alignment to the held-back ground truth
(the reference cameras at their block times). Printed per scene and pooled per preset:
registered references, accuracy (0.1 m, 5 deg) and its difference. The goal (issue 56): the
events-only map within 0.05 of the layout map, >= 30 queries per preset.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch

from runtime.calibration import load_calibration
from runtime.io.scene import load_scene
from runtime.server.mapping import colmap_logs
from toolkit.eval.localize import AlignedMap, align_map, evaluate_images, score_queries
from toolkit.eval.protocol import PROTOCOL
from toolkit.eval.reference_map import EventImages, Images, denoised_spec, map_recording
from toolkit.models.checkpoint import SHIPPED_BASE, load_checkpoint
from toolkit.simulator import preset_config, simulate_scene


def strip(scene: Path, out: Path) -> Path:
    """The scene's events and calib.txt alone (what a frameless camera and a calibration give)."""
    out.mkdir(parents=True, exist_ok=True)
    for name in ("events.npz", "calib.txt"):
        shutil.copy2(scene / name, out / name)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", nargs="+", default=["room", "fast", "dark"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[61001, 61002])
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(2)
    model, _ = load_checkpoint(SHIPPED_BASE)
    work = args.work or Path(tempfile.mkdtemp(prefix="events-only-"))
    colmap_logs(work / "logs")
    rows = []
    print(f"{'scene':>12} {'layout reg':>10} {'acc':>5} {'events-only reg':>15} {'acc':>5} "
          f"{'queries':>7} {'diff':>6}", flush=True)
    for preset in args.presets:
        for seed in args.seeds:
            scene = work / f"{preset}-{seed}"
            if not (scene / "scene.yaml").exists():
                simulate_scene(scene, preset_config(preset, duration_s=args.duration, seed=seed),
                               txt=False)
            spec = denoised_spec(None, model.cfg.num_bins, None, scene)
            ref, qry = EventImages(model, "none", None, spec).reference_and_queries(scene)
            layout = evaluate_images(scene, ref, qry, work / f"layout-{preset}-{seed}")
            bare = strip(scene, work / f"bare-{preset}-{seed}")
            sc = load_scene(scene)
            calib = load_calibration(bare / "calib.txt", sc.width, sc.height)
            rmap = map_recording(bare, work / f"events-only-{preset}-{seed}", calib,
                                 model=SHIPPED_BASE, fraction=PROTOCOL.reference_fraction, overwrite=True,
                                 show_progress=False)
            names = list(rmap.reference_times_us)
            refs = Images(names, [rmap.reference_times_us[n] for n in names], [])
            amap = AlignedMap(rmap.info.root, rmap.info, *align_map(rmap.info.root, refs, scene))
            ev = score_queries(amap, scene, qry)
            row = {"preset": preset, "seed": seed, "queries": layout["num_queries"],
                   "layout": {k: layout[k] for k in ("accuracy", "num_registered", "num_reference",
                                                     "t_err_median_m", "map_t_err_median_m")},
                   "events_only": {"accuracy": ev["accuracy"], "t_err_median_m": ev["t_err_median_m"],
                                   **amap.summary(), "candidates": rmap.candidates,
                                   "quality": {k: rmap.meta[k] for k in (
                                       "mean_reprojection_error_px", "mean_track_length",
                                       "extent_cameras")}},
                   "layout_hits": [bool(PROTOCOL.localized(q["t_err_m"], q["r_err_deg"]))
                                   for q in layout["queries"]],
                   "events_only_hits": [bool(PROTOCOL.localized(q["t_err_m"], q["r_err_deg"]))
                                        for q in ev["queries"]]}
            row["events_only"].pop("reference_centers", None)
            rows.append(row)
            e = row["events_only"]
            name = f"{preset}-{seed}"
            print(f"{name:>12} {layout['num_registered']:>5}/{layout['num_reference']:<4} "
                  f"{layout['accuracy']:>5.2f} {e['num_registered']:>9}/{e['num_reference']:<5} "
                  f"{ev['accuracy']:>5.2f} {layout['num_queries']:>7} "
                  f"{ev['accuracy'] - layout['accuracy']:>+6.2f}", flush=True)
            if args.json:
                args.json.write_text(json.dumps(rows, indent=2))
    print("\npooled per preset (queries of every seed):")
    for preset in args.presets:
        mine = [r for r in rows if r["preset"] == preset]
        lay = np.concatenate([r["layout_hits"] for r in mine]).astype(float)
        evo = np.concatenate([r["events_only_hits"] for r in mine]).astype(float)
        print(f"  {preset}: layout {lay.mean():.3f}, events-only {evo.mean():.3f} "
              f"({len(lay)} queries): {evo.mean() - lay.mean():+.3f}")


if __name__ == "__main__":
    main()
