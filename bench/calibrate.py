"""`evtool calibrate` on simulated board recordings against the lens the simulator was given.

    .venv/bin/python bench/calibrate.py [--seeds 56101 56102] [--duration 20] [--work DIR]

For each seed (never used before): the `board` preset (a 9x6 checkerboard waved before a lens
with k1 = -0.2, k2 = 0.05, small tangential terms and a principal point 3 px / -2 px off
centre, 240x180) is simulated, calibrated from its events alone (the shipped base's
reconstructions, toolkit.calibrate) and, as a reference, from the simulator's intensity frames
(the same views a frame camera would give, same detector and solver). Printed: focal length
errors (%), principal point errors (px), k1 error, RMS, views used; the goals (issue 56): focal
within 1%, principal point within 1 px, k1 within 0.02.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from runtime.calibration import Calibration
from runtime.io.scene import load_scene
from toolkit.calibrate import BoardFinder, CalibrateConfig, View, board_sharpness, calibrate_views, find_views
from toolkit.models.checkpoint import SHIPPED_BASE, load_checkpoint
from toolkit.simulator import preset_config, simulate_scene


def errors(got: Calibration, true: Calibration) -> str:
    return (f"fx {100 * (got.fx / true.fx - 1):+.2f}% fy {100 * (got.fy / true.fy - 1):+.2f}% "
            f"cx {got.cx - true.cx:+.2f} px cy {got.cy - true.cy:+.2f} px "
            f"k1 {got.distortion[0] - true.distortion[0]:+.4f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[56101, 56102])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(2)
    model, _ = load_checkpoint(SHIPPED_BASE)
    work = args.work or Path(tempfile.mkdtemp(prefix="calibrate-"))
    for seed in args.seeds:
        cfg = preset_config("board", duration_s=args.duration, seed=seed)
        scene = work / f"board-{seed}"
        if not (scene / "scene.yaml").exists():
            simulate_scene(scene, cfg, txt=False)
        ccfg = CalibrateConfig(board=cfg.board, square_m=cfg.board_square_m)
        t0 = time.perf_counter()
        views, blocks, w, h = find_views(scene / "events.npz", model, ccfg, show_progress=False)
        ev = calibrate_views(views, blocks, w, h, ccfg)
        took = time.perf_counter() - t0
        sc = load_scene(scene)
        find = BoardFinder(ccfg)
        fviews = []
        for i in range(0, len(sc.frame_paths), 2):
            img = sc.frame(i)
            found = find(img)
            if found is not None:
                fviews.append(View(int(sc.frame_times_us[i]), *found, board_sharpness(img, found[0])))
        fr = calibrate_views(fviews, len(sc.frame_paths) // 2, w, h, ccfg)
        true = cfg.calibration
        print(f"seed {seed}: events  {errors(ev.calibration, true)}  RMS {ev.rms_px:.3f} px, "
              f"{ev.views_used} of {ev.views_found} views in {blocks} blocks ({took:.0f} s)")
        print(f"seed {seed}: frames  {errors(fr.calibration, true)}  RMS {fr.rms_px:.3f} px, "
              f"{fr.views_used} of {fr.views_found} views")


if __name__ == "__main__":
    main()
