"""Sensor-level protection, measured: face blurring and localization cost per filter variant on
held-out simulated scenes (paper Table sensor_eval (a), (b); Tables A.2 / A.3 with --all).

    .venv/bin/python bench/sensor_privacy.py [--all] [--work DIR] [--json OUT]

Scenes (8 s, 240x180, seeds the base never saw): `people` (faces with masks; its map comes from
the `room` recording of the same seed: same room, same path, no people, as the paper maps its
human scenes from references captured in normal conditions) and `room`, `fast`, `dark` (their
own reference part). Each row: localization accuracy (0.1 m / 5°) with the filter on the
queries, and on `people` the face sharpness ratio and SSIM faces / background between the
filtered and unfiltered reconstructions, the share of the face and of the room pixels the
filter acted on, and the faces a detector still finds; the last row acts on the true face
masks (the bound a perfect face mask would reach). `--rows "face mask"` keeps the face-mask
rows and the bound. Goals (issue): ratio <= 0.6, SSIM gap >= 0.2, accuracy
within 0.1 of the unfiltered queries in every preset.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import torch

from runtime.sensor_filter import FilterConfig
from toolkit.audit_sensor import (
    Variant,
    audit_sensor,
    default_variants,
    format_table,
    paper_variants,
    true_mask_bound,
)
from toolkit.models.checkpoint import load_checkpoint
from toolkit.simulator import preset_config, simulate_scene

BASE = Path(__file__).resolve().parents[1] / "models" / "base-small.safetensors"


def variants(all_rows: bool, face_mask: str = "") -> list[Variant]:
    """The audit's rows (paper, published, each on its own mask and on the face mask), the
    published filter's mask ablations, and the bound on the true face masks."""
    if all_rows:
        return [*paper_variants(face_mask), true_mask_bound()]
    fc = FilterConfig.for_variant
    return [*default_variants(face_mask),
            Variant("reference-code, no mean pre-filter", fc("reference-code", prefilter=1)),
            Variant("reference-code, mask k = 2", fc("reference-code", mad_k=2.0)),
            Variant("reference-code, mask k = 3", fc("reference-code", mad_k=3.0)),
            true_mask_bound()]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--all", action="store_true", help="every row of Tables A.2 and A.3")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--presets", default="people,room,fast,dark")
    ap.add_argument("--rows", default="", help="only the rows whose label contains one of these "
                    "comma-separated strings (the no-filter row always)")
    ap.add_argument("--face-mask", default="", help="face mask model (default: the shipped one)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    work = args.work or Path(tempfile.mkdtemp(prefix="sensor-privacy-"))
    model, _ = load_checkpoint(BASE)
    seeds = {"people": 9104, "room": 9101, "fast": 9102, "dark": 9103}
    rows = variants(args.all, args.face_mask)
    if args.rows:
        keep = args.rows.split(",")
        rows = [r for r in rows if r.config is None or any(k in r.label for k in keep)]
    results = {}
    for preset in args.presets.split(","):
        seed = seeds[preset]
        scene = work / f"{preset}{seed}"
        if not (scene / "scene.yaml").exists():
            simulate_scene(scene, preset_config(preset, duration_s=8.0, seed=seed), txt=False)
        map_scene = None
        if preset == "people":
            map_scene = work / f"room{seed}"
            if not (map_scene / "scene.yaml").exists():
                simulate_scene(map_scene, preset_config("room", duration_s=8.0, seed=seed), txt=False)
        here = rows if preset == "people" else [r for r in rows if not r.true_masks]
        res = audit_sensor(scene, model, variants=here, map_scene=map_scene, work=work / f"audit-{preset}",
                           show_progress=False)
        results[preset] = res
        print(f"\n{preset} (seed {seed}): {res['face_blocks']} face blocks of {res['blocks']}; map "
              f"{res['map']['num_registered']}/{res['map']['num_reference']} registered")
        print(f"  {'variant':46s} {'accuracy':>14s} {'t / R err':>14s} {'face sharp':>10s} "
              f"{'SSIM face/bg':>13s} {'PSNR face/bg':>13s} {'mask face/room':>14s}  faces detected")
        for r, row in zip(format_table(res), res["rows"], strict=True):
            cover = (f"{row['mask_face_cover']:.2f} / {row['mask_bg_cover']:.2f}"
                     if "mask_face_cover" in row else "-")
            print(f"  {r[0]:46s} {r[1]:>14s} {r[2]:>14s} {r[3]:>10s} {r[4]:>13s} {r[5]:>13s} "
                  f"{cover:>14s}  {r[6]}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=float))


if __name__ == "__main__":
    main()
