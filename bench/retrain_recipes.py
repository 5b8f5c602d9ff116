"""What the re-training recipe does to learning: held-out MAE to F_Θ per step, recipe by recipe.

    .venv/bin/python bench/retrain_recipes.py [--steps 300] [--recipes vanilla,wm,wm-public,wm0.5]
                                             [--scene DIR]

A 30 s `room` scene (seed 101, 240x180; simulated once into --work) gives the reference part
(first 70%) to train on and the rest to score: every 50 steps, the private network's output
on 16 held-out blocks (whole frames, watermark added) against F_Θ(E): MAE, next to the best
constant image (per-pixel median of F_Θ(E) over those blocks), and the correlation. Every
recipe trains with the same data, crops (64 px), batch (2 x 10 windows), Adam with 20 warm-up
steps and cosine decay, gradient clipping 1.0. Recipes:

- ``vanilla``: no watermark, no adversarial loss, random init, lr 1e-3;
- ``wm``: the paper's watermark N(0, 1), random init, lr 1e-3;
- ``wm-public``: the watermark, initialised from Θ, lr 3e-4;
- ``wm0.5``: a watermark of standard deviation 0.5, random init, lr 1e-3;
- ``full``: watermark and adversarial loss, random init, lr 1e-3 (the ``quick`` preset).

Hours on this CPU for all of them; docs/privacy.md has the numbers of the last run.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import torch

from runtime.device.blocks import BlockSpec, BlockStep
from runtime.device.watermark import make_test_watermark
from runtime.io import open_events
from toolkit import image_metrics as im
from toolkit.eval.protocol import PROTOCOL
from toolkit.models.checkpoint import load_checkpoint
from toolkit.models.e2vid import E2VIDRecurrent, Padding
from toolkit.models.split import make_split
from toolkit.train.config import retrain_config
from toolkit.train.retrain import _crop_batch, _Trainer, teacher_outputs

BASE = Path(__file__).resolve().parents[1] / "models" / "base-small.safetensors"
RECIPES = {  # name: (watermark std, adversarial loss, init, lr)
    "vanilla": (0.0, False, "random", 1e-3),
    "wm": (1.0, False, "random", 1e-3),
    "wm-public": (1.0, False, "public", 3e-4),
    "wm0.5": (0.5, False, "random", 1e-3),
    "full": (1.0, True, "random", 1e-3),
}


def sequences(scene: Path, public: E2VIDRecurrent) -> tuple[np.ndarray, np.ndarray]:
    src = open_events(scene)
    step = BlockStep(BlockSpec(num_bins=public.cfg.num_bins), src.width, src.height)
    ev = src.read().events
    wins = list(step.windows([ev]))
    t_cut = ev["t"][0] + PROTOCOL.reference_fraction * (ev["t"][-1] - ev["t"][0])
    n_ref = sum(1 for w in wins if w["t"][-1] <= t_cut)
    ref = np.stack([step(wins[i:i + 10]) for i in range(0, n_ref - 9, 10)])
    held_idx = np.linspace(n_ref, len(wins) - 10, 16).round().astype(int)
    held = np.stack([step(wins[i:i + 10]) for i in held_idx])
    return ref, held


@torch.no_grad()
def score(private: E2VIDRecurrent, held: np.ndarray, wm: np.ndarray, targets: list[np.ndarray],
          pad: Padding) -> tuple[float, float]:
    """Held-out MAE and correlation of the private output (watermark added) to F_Θ(E)."""
    private.eval()
    outs = []
    for i in range(len(held)):
        x = pad.pad(torch.from_numpy(held[i] + wm))
        st = None
        for k in range(x.shape[0]):
            img, st = private(x[k:k + 1], st)
        outs.append(pad.crop(img)[0, 0].numpy())
    private.train()
    return (float(np.mean([im.mae(o, t) for o, t in zip(outs, targets, strict=True)])),
            float(np.mean([im.correlation(o, t) for o, t in zip(outs, targets, strict=True)])))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--recipes", default=",".join(RECIPES))
    ap.add_argument("--work", type=Path, default=Path("/tmp/evtool-retrain-recipes"))
    ap.add_argument("--scene", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(2)
    public, _ = load_checkpoint(BASE)
    for p in public.parameters():
        p.requires_grad_(False)
    scene = args.scene or args.work / "room30"
    if not (scene / "scene.yaml").exists():
        from toolkit.simulator import preset_config, simulate_scene

        simulate_scene(scene, preset_config("room", duration_s=30.0, seed=101), txt=False)
    ref, held = sequences(scene, public)
    ref_tea, held_tea = teacher_outputs(public, ref), teacher_outputs(public, held)
    targets = [held_tea[i, -1, 0] for i in range(len(held))]
    const = im.best_constant_image(np.stack(targets))
    const_mae = float(np.mean([im.mae(const, t) for t in targets]))
    _, _, b, h, w = ref.shape
    pad = Padding.for_size(w, h, public.cfg.pad_multiple)
    print(f"{len(ref)} training sequences, {len(held)} held-out blocks; best constant image MAE "
          f"{const_mae:.3f}")
    for name in args.recipes.split(","):
        std, adv, init, lr = RECIPES[name]
        wm = std * make_test_watermark(b, h, w, seed=12345)
        cfg = dataclasses.replace(retrain_config("quick"), adv=adv, lr=lr, init=init)
        torch.manual_seed(0)
        private = E2VIDRecurrent(public.cfg)
        if init == "public":
            private.load_state_dict(public.state_dict())
        trainer = _Trainer(public, private, make_split(public, 2, 2), cfg)
        opt = torch.optim.Adam(private.parameters(), lr=lr)
        rng = np.random.default_rng(0)
        t0 = time.perf_counter()

        for step in range(args.steps):
            frac = step / max(1, args.steps - 1)
            cosine = 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac))
            g_lr = lr * (step + 1) / 20 if step < 20 else lr * cosine
            for g in opt.param_groups:
                g["lr"] = g_lr
            idx = rng.integers(0, len(ref), cfg.batch_size)
            vox, tea, wmb = _crop_batch(ref, ref_tea, wm, idx, cfg.crop, rng, public.cfg.pad_multiple)
            loss = trainer.losses(vox, tea, wmb)["total"]
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(private.parameters(), 1.0)
            opt.step()
            if (step + 1) % 50 == 0 or step + 1 == args.steps:
                mae, corr = score(private, held, wm, targets, pad)
                print(f"  {name:9s} step {step + 1:5d}: MAE {mae:.3f} ({mae / const_mae:.2f} x constant), "
                      f"correlation {corr:.2f}, {time.perf_counter() - t0:6.0f} s", flush=True)


if __name__ == "__main__":
    main()
