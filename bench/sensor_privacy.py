"""Sensor-level protection, measured: face blurring and localization cost per filter variant on
held-out simulated scenes (paper Table sensor_eval (a), (b); Tables A.2 / A.3 with --all).

    .venv/bin/python bench/sensor_privacy.py [--all] [--work DIR] [--json OUT]
    .venv/bin/python bench/sensor_privacy.py --sweep --presets people --people 9104:8,9201:12

Scenes (8 s, 240x180, seeds the base never saw): `people` (faces with masks; its map comes from
the `room` recording of the same seed: same room, same path, no people, as the paper maps its
human scenes from references captured in normal conditions) and `room`, `fast`, `dark` (their
own reference part). Each row: localization accuracy (0.1 m / 5°) with the filter on the
queries, and on `people` the face sharpness ratio and SSIM faces / background between the
filtered and unfiltered reconstructions, the share of the face and of the room pixels the
filter acted on, and the faces a detector still finds; the last row acts on the true face
masks (the bound a perfect face mask would reach). `--rows "face mask"` keeps the face-mask
rows and the bound. `--sweep` replaces the ablations by the default filter, the published sizes
on the face mask, and the published sizes with one setting changed per row (mask threshold and
dilation, temporal median, mean pre-filter), next to the bound. `--people SEED:SECONDS,...`
chooses the held-out `people` scenes (default 9104:8). Goals (issue): ratio <= 0.6, SSIM gap
>= 0.2, accuracy within 0.1 of the unfiltered queries in every preset.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import replace
from pathlib import Path

import torch

from runtime.device.filter import FilterConfig, default_filter
from toolkit.audit.sensor import (
    DEFAULT_ROW,
    SensorAuditConfig,
    Variant,
    default_variants,
    paper_variants,
    run,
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


def sweep_variants(face_mask: str = "") -> list[Variant]:
    """The default filter (the published one with a 9x9 mean pre-filter, on the face mask), the
    published sizes on the face mask, and the published sizes with one setting changed per row:
    the mask's threshold and dilation, the temporal median's length and the pre-filter's size;
    the bound at the default mask dilation and at a wider one."""
    default = replace(default_filter(), mask_model=face_mask)
    published = FilterConfig.for_variant("reference-code", mask="faces", mask_model=face_mask)
    rows = [Variant("no filter", None),
            Variant(DEFAULT_ROW, default),
            Variant(f"published sizes (pre-filter {published.prefilter})", published)]
    for label, kw in (("mask threshold 0.3", {"mask_threshold": 0.3}),
                      ("mask dilate 11", {"mask_dilate": 11}),
                      ("mask dilate 15", {"mask_dilate": 15}),
                      ("median 9", {"median": 9}),
                      ("median 9, mask dilate 11", {"median": 9, "mask_dilate": 11}),
                      ("pre-filter 9, median 9", {"prefilter": 9, "median": 9})):
        rows.append(Variant(f"published sizes, {label}", replace(published, **kw)))
    bound = true_mask_bound()
    rows.append(bound)
    rows.append(Variant("reference-code on the true face masks dilated 11 (bound)",
                        replace(bound.config, mask_dilate=11), true_masks=True))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--all", action="store_true", help="every row of Tables A.2 and A.3")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--presets", default="people,room,fast,dark")
    ap.add_argument("--rows", default="", help="only the rows whose label contains one of these "
                    "comma-separated strings (the no-filter row always)")
    ap.add_argument("--face-mask", default="", help="face mask model (default: the shipped one)")
    ap.add_argument("--sweep", action="store_true", help="face-mask settings, median and pre-filter sizes")
    ap.add_argument("--people", default="9104:8", help="people scenes as SEED:SECONDS,...")
    ap.add_argument("--scenes", default="", help="other held-out scenes instead of the presets' "
                    "own, as PRESET:SEED:SECONDS,... (e.g. room:9601:24 for >= 30 queries)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    work = args.work or Path(tempfile.mkdtemp(prefix="sensor-privacy-"))
    model, _ = load_checkpoint(BASE)
    try:
        people = [(int(s), float(d)) for s, d in (x.split(":") for x in args.people.split(","))]
    except ValueError:
        ap.error(f"--people takes SEED:SECONDS,... (e.g. 9104:8,9201:12), got {args.people!r}")
    scenes = {"room": [(9101, 8.0)], "fast": [(9102, 8.0)], "dark": [(9103, 8.0)], "people": people}
    if args.scenes:
        try:
            given = [(p, int(s), float(d)) for p, s, d in (x.split(":") for x in args.scenes.split(","))]
        except ValueError:
            ap.error(f"--scenes takes PRESET:SEED:SECONDS,... (e.g. room:9601:24), got {args.scenes!r}")
        scenes = {p: [(s, d) for q, s, d in given if q == p] for p in dict.fromkeys(q for q, _, _ in given)}
    wanted = list(scenes) if args.scenes else args.presets.split(",")
    if unknown := set(wanted) - set(scenes):
        ap.error(f"unknown presets {sorted(unknown)} (expected some of {', '.join(scenes)})")
    rows = sweep_variants(args.face_mask) if args.sweep else variants(args.all, args.face_mask)
    if args.rows:
        keep = args.rows.split(",")
        rows = [r for r in rows if r.config is None or any(k in r.label for k in keep)]
    results = {}
    for preset, seed, duration in ((p, *sd) for p in wanted for sd in scenes[p]):
        scene = work / f"{preset}{seed}"
        if not (scene / "scene.yaml").exists():
            simulate_scene(scene, preset_config(preset, duration_s=duration, seed=seed), txt=False)
        map_scene = None
        if preset == "people":
            map_scene = work / f"room{seed}"
            if not (map_scene / "scene.yaml").exists():
                simulate_scene(map_scene, preset_config("room", duration_s=duration, seed=seed), txt=False)
        here = rows if preset == "people" else [r for r in rows if not r.true_masks]
        res = run(scene, model, SensorAuditConfig(variants=tuple(here), map_scene=map_scene),
                  work=work / f"audit-{preset}{seed}", show_progress=False)
        results[f"{preset}{seed}"] = res.to_json()
        assert res.map is not None
        print(f"\n{preset} (seed {seed}): {res.face_blocks} face blocks of {res.blocks}; map "
              f"{res.map.num_registered}/{res.map.num_reference} registered")
        print(f"  {'variant':46s} {'accuracy':>14s} {'t / R err':>14s} {'face sharp':>10s} "
              f"{'SSIM face/bg':>13s} {'PSNR face/bg':>13s} {'mask face/room':>14s}  faces detected")
        for r, row in zip(res.table(), res.rows, strict=True):
            cover = (f"{row.mask_face_cover:.2f} / {row.mask_bg_cover:.2f}"
                     if row.mask_face_cover is not None and row.mask_bg_cover is not None else "-")
            print(f"  {r[0]:46s} {r[1]:>14s} {r[2]:>14s} {r[3]:>10s} {r[4]:>13s} {r[5]:>13s} "
                  f"{cover:>14s}  {r[6]}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=float))


if __name__ == "__main__":
    main()
