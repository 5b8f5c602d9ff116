"""How straight are maps built from event reconstructions, and how well do queries localize?

    .venv/bin/python bench/event_maps.py [--seeds 9001 9002 9003] [--runs 2]
        [--guided on off] [--min-inliers 60] [--intensity]

For each held-out 8 s `room` scene (simulated here, seeds not used by pre-training), the
shipped base reconstructs the reference and query blocks once (``--intensity``: the
simulator's frames instead); then the map is built `--runs` times for each setting of COLMAP's
guided matching and of the registration threshold ``min_inliers`` (same images, same
features). Printed per map: registered references, the reference cameras' own error after the
Sim3 to the ground truth (median / max, m and degrees: how much the map bends), localized
queries and accuracy (0.1 m, 5 deg). COLMAP's multithreaded mapping varies between runs,
hence several runs. About 2 min per seed for the images plus ~25 s per map on 2 cores.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from toolkit.eval.localize import evaluate_images
from toolkit.eval.reference_map import EventImages, frame_images
from toolkit.models.checkpoint import load_checkpoint
from toolkit.simulator import preset_config, simulate_scene

BASE = Path(__file__).resolve().parents[1] / "models" / "base-small.safetensors"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[9001, 9002, 9003])
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--guided", nargs="+", choices=["on", "off"], default=["off", "on"])
    ap.add_argument("--min-inliers", type=int, nargs="+", default=[60])
    ap.add_argument("--intensity", action="store_true", help="map the simulator's frames")
    ap.add_argument("--work", type=Path, default=None, help="keep scenes and maps here")
    args = ap.parse_args()
    settings = [(g == "on", m) for g in args.guided for m in args.min_inliers]
    torch.set_num_threads(2)
    model, _ = load_checkpoint(BASE)
    work = args.work or Path(tempfile.mkdtemp(prefix="event-maps-"))
    print(f"{'seed':>5} {'guided':>6} {'inliers':>7} {'reg':>6} {'map err median':>16} "
          f"{'map err max':>14} {'localized':>9} {'accuracy':>8}")
    summary: dict[tuple[bool, int], list[float]] = {s: [] for s in settings}
    for seed in args.seeds:
        scene = work / f"room{seed}"
        if not (scene / "scene.yaml").exists():
            simulate_scene(scene, preset_config("room", duration_s=8.0, seed=seed), txt=False)
        if args.intensity:
            ref, qry = frame_images(scene)
        else:
            ref, qry = EventImages(model, "none").reference_and_queries(scene)
        for run in range(args.runs):
            for guided, inliers in settings:
                r = evaluate_images(scene, ref, qry,
                                    work / f"eval{seed}-{int(guided)}-{inliers}-{run}",
                                    guided=guided, min_inliers=inliers)
                summary[guided, inliers].append(r["accuracy"])
                print(f"{seed:>5} {str(guided):>6} {inliers:>7} "
                      f"{r['num_registered']:>3}/{r['num_reference']:<2} "
                      f"{r['map_t_err_median_m']:7.3f} m {r['map_r_err_median_deg']:4.2f}° "
                      f"{r['map_t_err_max_m']:6.3f} m {r['map_r_err_max_deg']:4.1f}° "
                      f"{r['num_localized']:>4}/{r['num_queries']:<4} {r['accuracy']:8.3f}",
                      flush=True)
    for (guided, inliers), accs in summary.items():
        print(f"guided={guided} min_inliers={inliers}: accuracy mean {np.mean(accs):.3f}, "
              f"min {np.min(accs):.3f} over {len(accs)} maps")


if __name__ == "__main__":
    main()
