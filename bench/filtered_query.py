"""A filtered localization query: how many windows the sensor filter sees, and how many the
network reconstructs.

    .venv/bin/python bench/filtered_query.py SCENE... [--context 10] [--query 2] [--fill filter|mean]
                                             [--max-blocks 16]

The sensor filter's temporal median weakens on short blocks (faces at 0.73 of their unfiltered
sharpness with 10 windows, 0.88 with 2), so a filtered query used to reconstruct all 10 windows
(4x the network of an unfiltered 2-window query). The device holds the earlier windows anyway:
the filter can run over the last ``--context`` windows and the network reconstruct only the last
``--query`` of them. Per block of every ``SCENE`` (simulated, with face masks; the base
network, torch), three filtered images against their unfiltered references:

- ``10 filtered, 10 reconstructed``: the filtered query of before (reference: 10 unfiltered);
- ``2 filtered, 2 reconstructed``: the filter on the query's own 2 windows (reference: 2);
- ``10 filtered, last 2 reconstructed``: the design (reference: the same 2 windows unfiltered).

Face sharpness filtered / unfiltered on the face masks, and (with the ``audit`` extra) the share
of faces dlib's recogniser still calls the unfiltered person. Prints the CPU and the means.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from runtime.device.blocks import BlockSpec, BlockStep  # noqa: E402
from runtime.device.filter import default_filter  # noqa: E402
from runtime.io import open_events  # noqa: E402
from runtime.io.scene import load_scene  # noqa: E402
from toolkit import image_metrics as im  # noqa: E402
from toolkit.audit import identity as idt  # noqa: E402
from toolkit.models.checkpoint import SHIPPED_BASE, load_checkpoint  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenes", type=Path, nargs="+")
    ap.add_argument("--context", type=int, default=10)
    ap.add_argument("--query", type=int, default=2)
    ap.add_argument("--fill", default="filter")
    ap.add_argument("--max-blocks", type=int, default=16)
    a = ap.parse_args()
    torch.set_num_threads(2)
    print(f"{platform.processor() or platform.machine()}, torch {torch.__version__}")
    model, _ = load_checkpoint(SHIPPED_BASE)
    rec = idt.Recogniser.load() if idt.weights_folder() is not None else None
    cfg = dataclasses.replace(default_filter(), fill=a.fill)
    rows: dict[str, list[tuple[float, float]]] = {}
    same: dict[str, list[bool]] = {}
    c, q = a.context, a.query
    for scene in a.scenes:
        sc = load_scene(scene)
        src = open_events(scene)
        step = BlockStep(BlockSpec(unroll=c), src.width, src.height)
        filt = BlockStep(BlockSpec(unroll=c, sensor_filter=cfg), src.width, src.height)
        wins = list(step.windows(src.chunks()))
        for s in list(range(0, len(wins) - c + 1, c))[:a.max_blocks]:
            block = wins[s:s + c]
            mask = sc.mask_at(int(block[-1]["t"][-1]))
            if mask.sum() < 150:
                continue
            vol = step.volume(block)
            plain = step.from_volume(vol)
            short = step.volume(block[-q:])

            def recon(vox: np.ndarray) -> np.ndarray:
                return model.reconstruct_block(torch.from_numpy(np.ascontiguousarray(vox))).numpy()

            plain_c, plain_q = recon(plain), recon(plain[-q:])
            full = filt.from_volume(vol)
            images = {f"{c} filtered, {c} reconstructed": (recon(full), plain_c),
                      f"{q} filtered, {q} reconstructed": (recon(filt.from_volume(short)), plain_q),
                      f"{c} filtered, last {q} reconstructed": (recon(full[-q:]), plain_q)}
            for name, (img, ref) in images.items():
                rows.setdefault(name, []).append((im.sharpness(img, mask), im.sharpness(ref, mask)))
                if rec is not None:
                    boxes = [idt.face_boxes(mask, 150)]
                    score = idt.identity_scores(idt.describe_faces(rec, [ref], boxes),
                                                idt.describe_faces(rec, [img], boxes))
                    if score.faces and score.same_share is not None:
                        same.setdefault(name, []).extend([score.same_share] * score.faces)
        print(f"{scene.name}: {len(rows.get(next(iter(rows), ''), []))} face blocks so far", flush=True)
    print(f"\nfilter: {cfg.variant}, mask {cfg.mask}, fill {cfg.fill}")
    print("| query | face blocks | face sharpness filtered / unfiltered | same person as unfiltered |")
    print("| --- | --- | --- | --- |")
    for name, vals in rows.items():
        f, u = np.mean([v[0] for v in vals]), np.mean([v[1] for v in vals])
        who = f"{100 * np.mean(same[name]):.0f}%" if name in same else "-"
        print(f"| {name} | {len(vals)} | {f / u:.2f} | {who} |")


if __name__ == "__main__":
    main()
