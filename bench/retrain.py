"""Re-training cost on this CPU: seconds per step, and per epoch per minute of events.

    .venv/bin/python bench/retrain.py [--models tiny,e2vid] [--steps 2]

A 240x180 `room` scene from the simulator gives the event rate; a random public base of each
size is the frozen Θ. One step = batch x unroll windows through the private network and both
swapped combinations, forward and backward (the paper's loss). The e2vid size is timed at
batch 1, unroll 2 and scaled linearly to the paper's batch 2, unroll 10 (the cost is linear in
both). Paper: 0.5 h on an RTX 2080, 3 h on an i7-7500U CPU, for 10 epochs on ~70 s of events.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from runtime.events import read_events
from toolkit.models.e2vid import PRESETS, E2VIDRecurrent
from toolkit.models.split import make_split
from toolkit.retrain import _crop_batch, _teacher, _Trainer, reference_voxels, retrain_config


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default="tiny,small,e2vid")
    ap.add_argument("--steps", type=int, default=2)
    args = ap.parse_args()
    from toolkit.simulator import preset_config, simulate_scene

    with tempfile.TemporaryDirectory() as d:
        scene = simulate_scene(Path(d) / "s", preset_config("room", duration_s=2.0), txt=False)
        rec = read_events(scene)
        rate = len(rec) / rec.duration_s
        w, h = rec.width, rec.height
        windows_per_min = rate * 60 / round(0.35 * w * h)
        print(f"retrain step cost at {w}x{h}, {torch.get_num_threads()} torch threads; "
              f"{rate / 1e6:.2f} Mev/s -> {windows_per_min:.0f} windows per minute of events")
        for name in args.models.split(","):
            torch.manual_seed(0)
            public = E2VIDRecurrent(PRESETS[name]).eval()
            for p in public.parameters():
                p.requires_grad_(False)
            big = name == "e2vid"
            cfg = dataclasses.replace(retrain_config("paper"), batch_size=1 if big else 2,
                                      unroll=2 if big else 10)
            seqs, _ = reference_voxels(scene, 5, cfg.unroll, 1.0)
            seqs = seqs[:cfg.batch_size]
            teacher = _teacher(public, seqs)
            private = E2VIDRecurrent(public.cfg)
            opt = torch.optim.Adam(private.parameters(), lr=cfg.lr)
            wm = np.random.default_rng(0).standard_normal((5, h, w)).astype(np.float32)
            tr = _Trainer(public, private, make_split(public, 2, 2), cfg, torch.from_numpy(wm))
            times = []
            for i in range(args.steps):
                vox, tea, wmb = _crop_batch(seqs, teacher, wm, np.arange(cfg.batch_size), None,
                                            np.random.default_rng(i), public.cfg.pad_multiple)
                t0 = time.perf_counter()
                loss = tr.losses(vox, tea, wmb)["total"]
                opt.zero_grad()
                loss.backward()
                opt.step()
                times.append(time.perf_counter() - t0)
            step = min(times) * (2 / cfg.batch_size) * (10 / cfg.unroll)  # paper's batch 2, unroll 10
            steps_per_epoch = windows_per_min / 10 / 2
            epoch = step * steps_per_epoch
            print(f"  {name:6s} ({sum(p.numel() for p in private.parameters()) / 1e6:.1f} M params): "
                  f"{step:8.2f} s/step (batch 2 x 10 windows)"
                  f"{' [scaled from batch 1 x 2]' if big else ''}, {epoch / 3600:7.2f} h per epoch "
                  f"per minute of events; 10 epochs on 70 s: {10 * epoch * 70 / 60 / 3600:7.1f} h")


if __name__ == "__main__":
    main()
