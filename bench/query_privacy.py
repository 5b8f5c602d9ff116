"""What the server learns from localization queries, and what line queries cost (issue 43).

    .venv/bin/python bench/query_privacy.py [--work DIR] [--steps 600] [--json OUT]

Held-out scenes (8 s, 240x180, seeds the base never saw): `room` 9601-9603 and `fast` 9604,
each with its own reference map (the public base network, mode none). Per preset, point and
line queries: the share within 0.1 m / 5 deg, the queries, and the server's time per query
(retrieval + matching + pose). Then the feature-inversion attack (`toolkit/audit/query.py`),
trained on public scenes (`room` 9611-9612, `fast` 9613, `people` 9614), scored on every
held-out query against the device's reconstruction: points, lines, lines with the positions
the solved pose pins down, the retrieved map image (what the descriptors alone give), and the
best constant image. Goals (issue 43): the attack's correlation >= 0.5 on points, <= 0.2 on
lines; line accuracy within 0.1 of points on room and fast with >= 30 queries per cell;
server time <= 100 ms per query. Prints the CPU; writes a figure next to the JSON.
"""

from __future__ import annotations

import argparse
import json
import pickle
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from _timing import cpu

from runtime.server.mapping import MapInfo, colmap_logs
from toolkit.audit import query as qa
from toolkit.eval.localize import AlignedMap, align_map, build_aligned_map, score_queries
from toolkit.eval.protocol import PROTOCOL
from toolkit.eval.reference_map import EventImages, Images
from toolkit.models.checkpoint import SHIPPED_BASE, load_checkpoint
from toolkit.simulator import preset_config, simulate_scene

EVAL = [("room", 9601), ("room", 9602), ("room", 9603), ("fast", 9604)]
TRAIN = [("room", 9611), ("room", 9612), ("fast", 9613), ("people", 9614)]


def scene_images(work: Path, preset: str, seed: int, duration: float, model: Any
                 ) -> tuple[Path, Images, Images]:
    scene = work / f"{preset}-{seed}"
    if not (scene / "scene.yaml").is_file():
        simulate_scene(scene, preset_config(preset, duration_s=duration, seed=seed), txt=False)
    cache = work / f"{preset}-{seed}.images.pkl"
    if cache.is_file():
        ref, qry = pickle.loads(cache.read_bytes())
    else:
        ref, qry = EventImages(model, "none").reference_and_queries(scene)
        cache.write_bytes(pickle.dumps((ref, qry)))
    return scene, ref, qry


def aligned(work: Path, scene: Path, ref: Images) -> AlignedMap:
    mdir = work / f"{scene.name}.map"
    if (mdir / "localizer.npz").is_file():
        return AlignedMap(mdir, MapInfo.read(mdir), *align_map(mdir, ref, scene))
    return build_aligned_map(scene, ref, mdir, overwrite=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, default=Path("/tmp/evtool-query-privacy"))
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(2)
    colmap_logs(args.work / "logs")
    print(cpu())
    model = load_checkpoint(SHIPPED_BASE)[0].eval()
    report: dict[str, Any] = {"localization": {}, "attack": {}}

    # ---- localization: points vs lines, pooled per preset
    cells: dict[str, dict[str, list[dict[str, Any]]]] = {}
    held_out: list[tuple[AlignedMap, Images, Images]] = []
    for preset, seed in EVAL:
        scene, ref, qry = scene_images(args.work, preset, seed, args.duration, model)
        amap = aligned(args.work, scene, ref)
        held_out.append((amap, ref, qry))
        for query in ("points", "lines"):
            rows = score_queries(amap, scene, qry, query)["queries"]
            cells.setdefault(preset, {}).setdefault(query, []).extend(rows)
    print("\nlocalization, held-out scenes (share within 0.1 m / 5 deg; server ms per query)")
    print(f"{'preset':8s} {'query':7s} {'queries':>7s} {'accuracy':>8s} {'median t':>9s} "
          f"{'server p50':>10s} {'p90':>6s} {'max':>6s}")
    for preset, by_query in cells.items():
        for query, rows in by_query.items():
            te = np.array([r["t_err_m"] for r in rows])
            re = np.array([r["r_err_deg"] for r in rows])
            ms = np.array([r["server_s"] for r in rows]) * 1e3
            acc = PROTOCOL.accuracy(te, re)
            report["localization"][f"{preset}/{query}"] = {
                "queries": len(rows), "accuracy": acc, "t_err_median_m": float(np.median(te)),
                "server_ms_p50": float(np.median(ms)), "server_ms_p90": float(np.percentile(ms, 90)),
                "server_ms_max": float(ms.max())}
            print(f"{preset:8s} {query:7s} {len(rows):7d} {acc:8.3f} {np.median(te):9.3f} "
                  f"{np.median(ms):10.1f} {np.percentile(ms, 90):6.1f} {ms.max():6.1f}")

    # ---- the attack: trained on public scenes, scored on every held-out query
    train_images: list[np.ndarray] = []
    for preset, seed in TRAIN:
        _, ref, qry = scene_images(args.work, preset, seed, args.duration, model)
        train_images += [*ref.images, *qry.images]
    result, outputs = qa.audit_query(train_images, [qa.HeldOut(a.root, ref, qry) for a, ref, qry in held_out],
                                     steps=args.steps, log=print)
    print(f"\nfeature inversion, {result.train_images} public training images, {result.queries} "
          f"held-out queries, {args.steps} steps each (against the device's reconstruction)")
    print(f"{'attack':22s} {'MAE':>6s} {'SSIM':>6s} {'corr':>6s}  verdict")
    for name, mae, ssim, corr, verdict in result.table():
        print(f"{name:22s} {mae:>6s} {ssim:>6s} {corr:>6s}  {verdict}")
    print(f"share of a line query's features its solved pose pins down: median "
          f"{result.pinned_share_median:.2f}")
    fig = qa.figure(result, outputs)
    report["attack"] = result.to_json()
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2))
        cv2.imwrite(str(args.json.with_suffix(".png")), (fig * 255).astype(np.uint8))
        print(f"figure (device image, {', '.join(qa.ATTACKS)}, retrieved map image): "
              f"{args.json.with_suffix('.png')}")

if __name__ == "__main__":
    main()
