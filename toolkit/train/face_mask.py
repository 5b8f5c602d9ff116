"""``evtool face-mask train``: the sensor filter's learned face mask (:mod:`runtime.device.face_mask`).

Data: simulated scenes (the ``people`` preset writes exact face masks; scenes of other presets
are negatives: no face anywhere). Every block of 10 windows of a scene gives one sample: the
four summaries of :func:`runtime.device.face_mask.mask_features` and, as the target, the union of the
face masks of the frames inside the block (a face sweeps across the image during a block; the
filter has to cover all of it). Model: a small fully convolutional net (average-pool 2, five
3×3 convolutions, two of them dilated, one strided; receptive field ~66 px at full
resolution; 18 k parameters, ~48 M MACs at 240×180), trained with class-weighted binary
cross-entropy on 96 px crops (random flips), Adam with a cosine decay; exported to ONNX with
dynamic height and width so the device runs it on its sensor size with onnxruntime.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from runtime.device.blocks import BlockSpec, BlockStep
from runtime.device.face_mask import NUM_FEATURES, mask_features
from runtime.errors import EvtoolError
from runtime.io import open_events
from runtime.io.scene import load_scene
from runtime.progress import progress


class FaceMaskNet(nn.Module):
    def __init__(self, width: int = 24) -> None:
        super().__init__()
        c = width
        self.body = nn.Sequential(
            nn.Conv2d(NUM_FEATURES, 16, 3, padding=1), nn.ReLU(),
            nn.Conv2d(16, c, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(c, c, 3, padding=2, dilation=2), nn.ReLU(),
            nn.Conv2d(c, c, 3, padding=4, dilation=4), nn.ReLU(),
            nn.Conv2d(c, 16, 3, padding=1), nn.ReLU())
        self.head = nn.Conv2d(16, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.body(F.avg_pool2d(x, 2, ceil_mode=True))
        y = F.interpolate(y, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return self.head(y)


def scene_samples(scene: str | Path, spec: BlockSpec | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(features [N, 4, H, W], targets [N, H, W] uint8)``, one per block of ``scene``."""
    scene = Path(scene)
    sc = load_scene(scene)
    src = open_events(scene)
    spec = spec or BlockSpec()
    step = BlockStep(spec, src.width, src.height)
    wins = list(step.windows([src.read().events]))
    u = spec.unroll
    xs, ys = [], []
    for i in range(0, len(wins) - u + 1, u):
        block = wins[i:i + u]
        xs.append(mask_features(step.volume(block), spec.num_bins))
        ys.append(sc.mask_during(int(block[0]["t"][0]), int(block[-1]["t"][-1])) if sc.has_masks
                  else np.zeros((src.height, src.width), bool))
    if not xs:
        raise EvtoolError(f"{scene}: fewer than {u} windows")
    return np.stack(xs), np.stack(ys).astype(np.uint8)


def mask_scores(logits: np.ndarray, targets: np.ndarray, threshold: float = 0.5) -> dict[str, float]:
    """Share of face pixels covered, of background pixels covered, and IoU (at ``threshold``)."""
    pred = logits > np.log(threshold / (1 - threshold))
    t = targets.astype(bool)
    inter = (pred & t).sum()
    return {"face_cover": float(inter / max(t.sum(), 1)),
            "bg_cover": float((pred & ~t).sum() / max((~t).sum(), 1)),
            "iou": float(inter / max((pred | t).sum(), 1))}


def train_face_mask(scenes: list[Path], out: Path, *, steps: int = 1500, batch: int = 8,
                    crop: int = 96, lr: float = 3e-3, seed: int = 0, val: list[Path] | None = None,
                    show_progress: bool | None = None) -> dict[str, Any]:
    """Train on the blocks of ``scenes``, export ``out`` (ONNX) and ``out``.json (provenance)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    data = [scene_samples(s) for s in scenes]
    x = torch.from_numpy(np.concatenate([d[0] for d in data]))
    y = torch.from_numpy(np.concatenate([d[1] for d in data])).float()[:, None]
    pos = float(y.mean())
    if pos == 0:
        raise EvtoolError("no face pixel in the training scenes (simulate some with --preset people)")
    net = FaceMaskNet()
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=lr * 0.05)
    weight = torch.tensor(min(10.0, (1 - pos) / pos) ** 0.5)
    t0 = time.perf_counter()
    losses = []
    with progress("training the face mask", total=steps, unit="steps", enabled=show_progress) as bar:
        for _ in range(steps):
            idx = torch.from_numpy(rng.choice(len(x), size=min(batch, len(x)), replace=False))
            xb, yb = x[idx], y[idx]
            if crop and crop < min(xb.shape[-2:]):  # fully convolutional: train on crops
                r0 = int(rng.integers(0, xb.shape[-2] - crop + 1))
                c0 = int(rng.integers(0, xb.shape[-1] - crop + 1))
                xb, yb = xb[..., r0:r0 + crop, c0:c0 + crop], yb[..., r0:r0 + crop, c0:c0 + crop]
            if rng.uniform() < 0.5:
                xb, yb = xb.flip(-1), yb.flip(-1)
            if rng.uniform() < 0.5:
                xb, yb = xb.flip(-2), yb.flip(-2)
            loss = F.binary_cross_entropy_with_logits(net(xb), yb, pos_weight=weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            bar.advance(1)
    net.eval()
    report: dict[str, Any] = {"scenes": [s.name for s in scenes], "samples": len(x),
                              "face_share": pos, "steps": steps, "batch": batch, "crop": crop, "lr": lr,
                              "seed": seed, "final_loss": float(np.mean(losses[-50:])),
                              "minutes": round((time.perf_counter() - t0) / 60, 1),
                              "parameters": sum(p.numel() for p in net.parameters())}
    with torch.no_grad():
        report["train"] = mask_scores(torch.cat([net(x[i:i + 16]) for i in range(0, len(x), 16)]
                                                ).numpy()[:, 0], y.numpy()[:, 0])
        for s in val or []:
            vx, vy = scene_samples(s)
            report[f"val {s.name}"] = mask_scores(net(torch.from_numpy(vx)).numpy()[:, 0], vy)
    export_face_mask(net, out)
    out.with_suffix(".json").write_text(json.dumps(report, indent=2))
    return report


def export_face_mask(net: FaceMaskNet, out: Path) -> Path:
    import warnings

    import onnx

    out.parent.mkdir(parents=True, exist_ok=True)
    x = torch.zeros(1, NUM_FEATURES, 180, 240)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net.eval(), (x,), str(out), input_names=["features"],
                          output_names=["logits"], opset_version=17, dynamo=False,
                          dynamic_axes={"features": {2: "height", 3: "width"},
                                        "logits": {2: "height", 3: "width"}})
    onnx.checker.check_model(onnx.load(str(out)))
    return out
