"""Line queries against point queries at several line inlier thresholds, on `eval table`'s own
images and maps: what chose ``runtime.server.localizer.MAX_LINE_ERROR_PX``.

    evtool eval table SCENE --tables b --work WORK        # builds (or reuses) the images and maps
    .venv/bin/python bench/line_threshold.py SCENE... --work WORK [--method none|intensity]
        [--thresholds 8 4 2 1]

For each scene, the table's query images of ``--method`` (``none``: the events row of the
shipped base with the table's defaults; ``intensity``: the frames) against each of its map
draws: point queries (8 px, the localizer's default) and line queries (a random line through
each keypoint, seeded by the query's index as the table seeds them) at each threshold. Prints
the accuracy at 0.1 m / 5° over queries × draws and the median translation error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def score(maps: list[Any], feats: list[tuple[np.ndarray, np.ndarray]], truth: list[Any],
          lines: bool, threshold: float) -> tuple[float, float]:
    """Accuracy over queries x map draws, and the median translation error."""
    from runtime.device.query_lines import line_query
    from runtime.server.localizer import Localizer
    from toolkit.eval.protocol import PROTOCOL

    ok, t_err = [], []
    for amap in maps:
        loc = Localizer(amap.root, max_line_error_px=threshold)
        for i, ((kp, desc), (r_gt, c_gt)) in enumerate(zip(feats, truth, strict=True)):
            if lines:
                ln, ld = line_query(kp, desc, np.random.default_rng(i))
                res = loc.localize_lines(ln, ld)
            else:
                res = loc.localize(kp, desc)
            t, r = amap.errors(res.qvec, res.tvec, r_gt, c_gt)[:2] if res.ok else (np.inf, np.inf)
            ok.append(bool(PROTOCOL.localized(t, r)))
            t_err.append(t)
    return float(np.mean(ok)), float(np.median(t_err))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenes", type=Path, nargs="+")
    ap.add_argument("--work", type=Path, required=True, help="eval table's --work (its cache)")
    ap.add_argument("--method", default="none", choices=("none", "intensity"))
    ap.add_argument("--thresholds", type=float, nargs="+", default=[8.0, 4.0, 2.0, 1.0])
    a = ap.parse_args()
    from _timing import cpu

    from runtime.features import extract_sift
    from runtime.io.scene import load_scene
    from runtime.server.localizer import MAX_LINE_ERROR_PX
    from toolkit.eval.table import Network, TableRunner
    from toolkit.models.checkpoint import SHIPPED_BASE, load_checkpoint

    print(f"CPU: {cpu()}; the localizer's line threshold today: {MAX_LINE_ERROR_PX:g} px")
    base, _ = load_checkpoint(SHIPPED_BASE)
    runner = TableRunner(a.work, Network(base))
    for scene in a.scenes:
        ref, qry, ref_key, _ = runner.images(scene, a.method)
        maps = [runner.aligned_map(scene, ref, ref_key, d) for d in range(runner.map_draws)]
        sc = load_scene(scene)
        feats = [extract_sift(img) for img in qry.images]
        truth = [sc.pose_at(t) for t in qry.times_us]

        n = f"{len(qry.names)} q x {len(maps)} maps"
        acc, t_med = score(maps, feats, truth, False, MAX_LINE_ERROR_PX)
        print(f"{scene.name} {a.method}: points {acc:.3f} ({n}), median t {t_med:.3f} m", flush=True)
        for thr in a.thresholds:
            acc, t_med = score(maps, feats, truth, True, thr)
            print(f"{scene.name} {a.method}: lines at {thr:g} px {acc:.3f}, median t {t_med:.3f} m",
                  flush=True)


if __name__ == "__main__":
    main()
