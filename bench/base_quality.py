"""Quality of a base network on held-out simulated scenes of every preset, against the two
classical baselines (models/README.md quotes this table).

    .venv/bin/python bench/base_quality.py [--model models/base-small.safetensors ...] [--blocks 8]

Several ``--model`` are scored on the same scenes, in one run.

Scenes: 3 s at 240x180, seeds 9001.. (never used in training: training sequences come from
random rooms of the pretrain seed stream). Metrics after the best affine intensity match
(toolkit/eval/recon.py): mean SSIM and MAE over the first --blocks blocks.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from toolkit.eval.recon import eval_recon
from toolkit.models.checkpoint import load_checkpoint


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", nargs="+", default=["models/base-small.safetensors"])
    ap.add_argument("--blocks", type=int, default=8)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    from toolkit.simulator import preset_config, simulate_scene

    models = {m: load_checkpoint(m)[0] for m in args.model}
    rows: dict[str, dict] = {m: {} for m in models}
    with tempfile.TemporaryDirectory() as d:
        for i, preset in enumerate(("room", "fast", "dark", "people")):
            scene = simulate_scene(Path(d) / preset, preset_config(preset, duration_s=3.0,
                                                                   seed=9001 + i), txt=False)
            for m, model in models.items():
                rows[m][preset] = eval_recon(scene, model, max_blocks=args.blocks)
    for m, table in rows.items():
        print(f"{m}: SSIM / MAE (affine-matched), {args.blocks} blocks per scene")
        print(f"  {'preset':8s} {'network':>15s} {'direct integr.':>15s} {'leaky integr.':>15s}")
        for preset, r in table.items():
            cells = [f"{r[k]['ssim']:.3f} / {r[k]['mae']:.3f}"
                     for k in ("network", "direct_integration", "leaky_integration")]
            print(f"  {preset:8s} " + " ".join(f"{c:>15s}" for c in cells))
    if args.json:
        Path(args.json).write_text(json.dumps(rows if len(rows) > 1 else rows[args.model[0]],
                                              indent=2))


if __name__ == "__main__":
    main()
