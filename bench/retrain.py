"""Re-training step cost on this CPU, lever by lever, in one process.

    .venv/bin/python bench/retrain.py [--repeat 3] [--levers all]

One step = a batch of sequences of 10 windows through the private network and both swapped
combinations of the adversarial loss, forward and backward (the paper's loss), with the
shipped base as the frozen Θ. Levers, each timed against the `quick` preset's step in this
run: the shared prefix of the three paths (vs three separate passes), crop size (vs whole
240x180 frames), batch size, torch threads (1 vs 2), channels_last, bfloat16 autocast (the
brief said AVX512-BF16 and AMX; /proc/cpuinfo of this 2-core AMD EPYC lists AVX2 only, so bf16
is emulated), the loss without the adversarial terms, and with the learned
rear R_ψ (``--rev-weight``: its adversarial path and its own fit). The teacher F_Θ(E)
is computed once per run and cached (its cost is printed once). What the levers do to
*learning* (initialisation, schedule, watermark scale) is measured by training runs, not
here: docs/privacy.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from toolkit.models.checkpoint import load_checkpoint
from toolkit.models.e2vid import E2VIDRecurrent
from toolkit.models.split import make_split
from toolkit.train.config import RetrainConfig, retrain_config
from toolkit.train.losses import l1_ssim, sobel_sharpness
from toolkit.train.retrain import _Trainer, teacher_outputs

BASE = Path(__file__).resolve().parents[1] / "models" / "base-small.safetensors"


def unshared_losses(tr: _Trainer, vox: torch.Tensor, tea: torch.Tensor, wm: torch.Tensor
                    ) -> torch.Tensor:
    """The same loss with the three paths run separately (what the code did before)."""
    from toolkit.models.split import run_layers

    p, sp = tr.paths, tr.paths.split
    n = sp.bounds("rear")[1]
    combos = {"private": [(p.private, 0, n)],
              "swap_front": [(p.private, 0, sp.k), (p.public, sp.k, n)],
              "swap_rear": [(p.private, 0, sp.bounds("rear")[0]), (p.public, sp.bounds("rear")[0], n)]}
    states: dict[str, list[dict]] = {k: [{} for _ in v] for k, v in combos.items()}
    total = vox.new_zeros(())
    for t in range(vox.shape[0]):
        for name, segs in combos.items():
            x, skips = vox[t] + wm, {}
            for (net, lo, hi), st in zip(segs, states[name], strict=True):
                x = run_layers(net, lo, hi, x, st, skips)
            total = total + (l1_ssim(x, tea[t]) if name == "private" else sobel_sharpness(x))
    return total / vox.shape[0]


def time_step(fn: Callable[[], torch.Tensor], opt: torch.optim.Optimizer, repeat: int) -> float:
    best = float("inf")
    for i in range(repeat + 1):
        t0 = time.perf_counter()
        loss = fn()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i:  # the first step warms the allocator and the kernels
            best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--levers", default="all", help="comma list or all")
    args = ap.parse_args()
    torch.set_num_threads(2)
    public, _ = load_checkpoint(BASE)
    for p in public.parameters():
        p.requires_grad_(False)
    rng = np.random.default_rng(0)
    h, w, t = 180, 240, 10
    vox = rng.normal(0, 1, (4, t, 5, h, w)).astype(np.float32)
    vox[rng.random(vox.shape) > 0.15] = 0  # ~15% nonzero, like E2VID windows
    t0 = time.perf_counter()
    teacher = teacher_outputs(public, vox)
    print(f"teacher F_Θ(E), once per run: {(time.perf_counter() - t0) / (4 * t) * 1e3:.0f} ms per "
          f"240x180 window (cached for every step)")
    wm = rng.standard_normal((5, h, w)).astype(np.float32)
    quick = retrain_config("quick")

    def step_for(cfg: RetrainConfig, crop: int | None, batch: int, unshared: bool = False,
                 channels_last: bool = False, bf16: bool = False) -> float:
        torch.manual_seed(0)
        private = E2VIDRecurrent(public.cfg)
        pub = public
        if channels_last:
            private = private.to(memory_format=torch.channels_last)
            pub = public.to(memory_format=torch.channels_last)
        tr = _Trainer(pub, private, make_split(public, 2, 2), cfg)
        opt = torch.optim.Adam(private.parameters(), lr=1e-3)
        c = crop or 176  # whole frames trimmed to the multiple of 8 (E2VID padding aside)
        cw = crop or 240
        v = torch.from_numpy(np.ascontiguousarray(vox[:batch, :, :, :c, :cw].transpose(1, 0, 2, 3, 4)))
        te = torch.from_numpy(np.ascontiguousarray(teacher[:batch, :, :, :c, :cw].transpose(1, 0, 2, 3, 4)))
        wmb = torch.from_numpy(np.ascontiguousarray(np.broadcast_to(wm[:, :c, :cw], (batch, 5, c, cw))))
        if channels_last:
            v = v.contiguous(memory_format=torch.channels_last) if v.dim() == 4 else v
        if unshared:
            return time_step(lambda: unshared_losses(tr, v, te, wmb), opt, args.repeat)

        cuts = tr.paths.interior_cuts()  # "every": one interior cut a step (the middle one here)
        cut = cuts[len(cuts) // 2] if cfg.adv_cuts == "every" else None

        def fn() -> torch.Tensor:
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                terms = tr.losses(v, te, wmb, cut=cut)
            return terms["total"] + terms.get("rear_fit", 0.0)  # R_ψ's fit: its own graph

        return time_step(fn, opt, args.repeat)

    base = step_for(quick, quick.crop, quick.batch_size)
    print(f"quick preset step (batch {quick.batch_size} x {t} windows, {quick.crop} px crops, 2 threads, "
          f"shared paths): {base:.2f} s -> {quick.steps} steps = {base * (quick.steps or 0) / 60:.0f} min")
    levers: dict[str, Callable[[], float]] = {
        "unshared paths (before)": lambda: step_for(quick, quick.crop, quick.batch_size, unshared=True),
        "the paper's two cuts (ends)": lambda: step_for(dataclasses.replace(quick, adv_cuts="ends"),
                                                        quick.crop, quick.batch_size),
        "no adversarial terms": lambda: step_for(dataclasses.replace(quick, adv=False), quick.crop,
                                                 quick.batch_size),
        "learned rear (rev 1)": lambda: step_for(dataclasses.replace(quick, rev_weight=1.0),
                                                 quick.crop, quick.batch_size),
        "crop 96": lambda: step_for(quick, 96, quick.batch_size),
        "whole frames": lambda: step_for(quick, None, quick.batch_size),
        "batch 4": lambda: step_for(quick, quick.crop, 4),
        "channels_last": lambda: step_for(quick, quick.crop, quick.batch_size, channels_last=True),
        "1 thread": lambda: (torch.set_num_threads(1), step_for(quick, quick.crop, quick.batch_size),
                             torch.set_num_threads(2))[1],
        "bfloat16 autocast": lambda: step_for(quick, quick.crop, quick.batch_size, bf16=True),
    }
    chosen = levers if args.levers == "all" else {k: v for k, v in levers.items()
                                                  if any(x in k for x in args.levers.split(","))}
    for name, fn in chosen.items():
        s = fn()
        print(f"  {name:26s} {s:7.2f} s/step  ({s / base:5.2f}x the quick step)", flush=True)


if __name__ == "__main__":
    main()
