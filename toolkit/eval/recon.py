"""``evtool eval-recon``: reconstruct a scene's events block by block and compare with its
ground-truth frames.

Each block (``unroll`` windows of ``0.35·W·H`` events) gives one image at its last event's
time; the reference is the scene's intensity frame nearest in time. Metrics per method:
``mae`` and ``ssim`` after the best affine intensity match (least-squares gain and offset,
then clipped to [0, 1]) — fair to the classical baselines, which only know relative
brightness — and ``mae_raw`` / ``ssim_raw`` on the output as it is.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from runtime.device.blocks import BlockSpec, BlockStep
from runtime.device.voxel import DEFAULT_BINS
from runtime.device.windows import DEFAULT_UNROLL, iter_blocks
from runtime.io import open_events
from runtime.io.scene import load_scene
from toolkit.eval.baselines import direct_integration, leaky_integration
from toolkit.models.e2vid import E2VIDRecurrent
from toolkit.train.losses import ssim


def affine_match(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    a = np.stack([pred.ravel(), np.ones(pred.size)], 1)
    coef, *_ = np.linalg.lstsq(a, gt.ravel(), rcond=None)
    return np.clip(pred * coef[0] + coef[1], 0, 1).astype(np.float32)


def _ssim(a: np.ndarray, b: np.ndarray) -> float:
    return float(ssim(torch.from_numpy(a)[None, None], torch.from_numpy(b)[None, None]))


def metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    m = affine_match(pred, gt)
    raw = np.clip(pred, 0, 1).astype(np.float32)
    return {"mae": float(np.abs(m - gt).mean()), "ssim": _ssim(m, gt),
            "mae_raw": float(np.abs(raw - gt).mean()), "ssim_raw": _ssim(raw, gt)}


def reconstruct_scene(scene: str | Path, model: E2VIDRecurrent | None, *, unroll: int = DEFAULT_UNROLL,
                      max_blocks: int | None = None, first_fraction: float | None = None
                      ) -> list[dict[str, Any]]:
    """Per block: time, images of every method and the ground truth."""
    sc = load_scene(scene)
    src = open_events(scene)
    w, h = src.width, src.height
    step = BlockStep(BlockSpec(num_bins=model.cfg.num_bins if model is not None else DEFAULT_BINS,
                               unroll=unroll), w, h)
    everything = src.read().events
    out = []
    for block in iter_blocks(step.windows([everything]), unroll):
        t_end = int(block[-1]["t"][-1])
        if first_fraction is not None and t_end > everything["t"][0] + first_fraction * (
                everything["t"][-1] - everything["t"][0]):
            break
        fi = int(np.argmin(np.abs(sc.frame_times_us - t_end)))
        gt = sc.frame(fi).astype(np.float32) / 255.0
        block_events = np.concatenate(block)
        images: dict[str, np.ndarray] = {
            "direct_integration": direct_integration(block_events, w, h),
            # the leaky integrator forgets: events older than 10/alpha (alpha = 2/s) weigh < 5e-5
            "leaky_integration": leaky_integration(
                everything[np.searchsorted(everything["t"], t_end - 5_000_000):
                           np.searchsorted(everything["t"], t_end, side="right")], t_end, w, h),
        }
        if model is not None:
            images["network"] = model.reconstruct_block(torch.from_numpy(step(block))).numpy()
        out.append({"t_us": t_end, "frame": fi, "gt": gt, "images": images})
        if max_blocks is not None and len(out) >= max_blocks:
            break
    return out


def eval_recon(scene: str | Path, model: E2VIDRecurrent | None, **kw: Any) -> dict[str, Any]:
    blocks = reconstruct_scene(scene, model, **kw)
    methods = list(blocks[0]["images"]) if blocks else []
    result: dict[str, Any] = {"scene": str(scene), "blocks": len(blocks)}
    for name in methods:
        per = [metrics(b["images"][name], b["gt"]) for b in blocks]
        result[name] = {k: float(np.mean([p[k] for p in per])) for k in per[0]}
    if "network" in result:
        result["mae"] = result["network"]["mae"]
        result["ssim"] = result["network"]["ssim"]
    return result
