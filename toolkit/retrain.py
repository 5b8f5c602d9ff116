"""``evtool retrain``: per-scene private re-training (paper §Network-Level, eqs. recon/adv,
Appendix C).

Θ' (same architecture as the public Θ) is trained from random init on the scene's reference
events (the first 70% by default) with the public network frozen::

    L = L_recon + λ L_adv
    L_recon = d(F_Θ(E), F_Θ'(Ẽ))
    L_adv   = s(F³_Θ ∘ F²_Θ ∘ F¹_Θ'(Ẽ)) + s(F³_Θ ∘ F²_Θ' ∘ F¹_Θ'(Ẽ))
    Ẽ = E + E_noise,   E_noise ~ N(0, 1)^[B, H, W] from a secret seed

with F¹/F²/F³ the front / middle / rear of the split, s the mean Sobel gradient magnitude and d
L1 + (1 - SSIM) by default (LPIPS, the paper's d, needs backbone weights that cannot be
fetched here). Every term runs over sequences of ``unroll`` windows with the recurrent states
carried (TBPTT), reset at each sequence start as at a block start.

Ablations: ``--no-adv`` (λ = 0: "w/o adversarial loss"), ``--no-watermark`` (E_noise = 0: "w/o
noise watermark"), both ("vanilla re-training").

Run directory: ``config.yaml``, ``model.safetensors`` (latest Θ'), ``watermark.npy`` (0600,
the device's secret), ``checkpoints/epoch_XXX.safetensors``, ``train_state.pt`` (optimizer and
position, for ``--resume``), ``log.jsonl`` (one line per epoch with every loss term and the
privacy measures). Order and crops derive from (seed, epoch, step), so an interrupted run
resumed from its state ends with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import Tensor

from runtime.errors import EvtoolError
from runtime.events import open_events
from runtime.progress import progress
from runtime.voxel import events_to_voxel
from runtime.windows import WindowSpec, iter_blocks, iter_windows
from toolkit.config import from_preset
from toolkit.losses import l1_ssim, sobel_sharpness
from toolkit.models.checkpoint import RUN_MODEL, RUN_WATERMARK, load_checkpoint, save_checkpoint
from toolkit.models.e2vid import E2VIDRecurrent, Padding
from toolkit.models.split import Split, forward_layers, make_split, mixed


@dataclass(frozen=True)
class RetrainConfig:
    epochs: int = 10
    lr: float = 1e-4
    batch_size: int = 2
    adv_weight: float = 1.0
    distance: str = "l1ssim"
    adv: bool = True
    watermark: bool = True
    split: tuple[int, int] = (2, 2)
    reference_fraction: float = 0.7
    unroll: int = 10
    crop: int | None = None  # random square crops (None: whole frames)
    max_sequences: int | None = None  # cap on training sequences per epoch
    seed: int | None = None  # None: secret watermark from os.urandom, random order
    device: str = "cpu"


RETRAIN_PRESETS: dict[str, RetrainConfig] = {
    "paper": RetrainConfig(),  # Adam 1e-4, batch 2, 10 epochs (paper, Appendix C)
    "tiny": RetrainConfig(epochs=10, lr=1e-3, batch_size=2, unroll=4, crop=32, max_sequences=8),
}


def retrain_config(preset: str, **overrides: Any) -> RetrainConfig:
    cfg = from_preset(RETRAIN_PRESETS, preset, overrides, "retrain")
    if cfg.distance not in ("l1ssim", "lpips"):
        raise EvtoolError(f"--distance must be l1ssim or lpips, got {cfg.distance!r}")
    if not 0 < cfg.reference_fraction <= 1:
        raise EvtoolError("the reference fraction must be in (0, 1]")
    return cfg


def make_watermark(num_bins: int, height: int, width: int, seed: int | None) -> np.ndarray:
    """E_noise ~ N(0, 1) of shape [B, H, W]; the seed is secret (os.urandom) unless given."""
    s = seed if seed is not None else int.from_bytes(os.urandom(16), "little")
    return np.random.default_rng([s, 0x5EC7E7]).standard_normal((num_bins, height, width)).astype(np.float32)


def reference_voxels(scene: str | Path, num_bins: int, unroll: int, fraction: float
                     ) -> tuple[np.ndarray, tuple[int, int]]:
    """Voxel sequences of the reference part: [S, unroll, B, H, W] and the sensor size."""
    src = open_events(scene)
    w, h = src.width, src.height
    rec = src.read()
    t_end = rec.t_start_us + fraction * (rec.t_end_us - rec.t_start_us)
    ev = rec.events[rec.events["t"] <= t_end]
    seqs = [np.stack([events_to_voxel(x, num_bins, w, h) for x in block])
            for block in iter_blocks(iter_windows([ev], WindowSpec().resolved(w, h)), unroll)]
    if not seqs:
        raise EvtoolError(f"{scene}: the reference part holds fewer than {unroll} windows of "
                          f"{WindowSpec().resolved(w, h).num_events} events")
    return np.stack(seqs), (w, h)


def _distance(name: str) -> Any:
    if name == "l1ssim":
        return l1_ssim
    try:
        import lpips  # noqa: F401
    except ImportError:
        raise EvtoolError("--distance lpips needs the lpips package and its backbone weights "
                          "available locally; use the default l1ssim") from None
    import lpips as lp

    net = lp.LPIPS(net="alex", verbose=False)

    def d(a: Tensor, b: Tensor) -> Tensor:
        return net(a * 2 - 1, b * 2 - 1).mean()

    return d


def combinations(public: E2VIDRecurrent, private: E2VIDRecurrent, split: Split
                 ) -> dict[str, list[E2VIDRecurrent]]:
    """The private network and the two swapped combinations of the adversarial loss."""
    return {
        "private": mixed(public, private, split, {"front", "middle", "rear"}),
        "swap_front": mixed(public, private, split, {"front"}),  # F³_Θ ∘ F²_Θ ∘ F¹_Θ'
        "swap_rear": mixed(public, private, split, {"front", "middle"}),  # F³_Θ ∘ F²_Θ' ∘ F¹_Θ'
    }


class _Trainer:
    def __init__(self, public: E2VIDRecurrent, private: E2VIDRecurrent, split: Split,
                 cfg: RetrainConfig, watermark: Tensor) -> None:
        self.public, self.private, self.split, self.cfg = public, private, split, cfg
        self.wm = watermark
        self.d = _distance(cfg.distance)
        self.nets = combinations(public, private, split)

    def losses(self, vox: Tensor, teacher: Tensor, wm: Tensor) -> dict[str, Tensor]:
        """vox [T, N, B, h, w] clean voxels, teacher [T, N, 1, h, w], wm [N, B, h, w]."""
        states: dict[str, Any] = {k: None for k in self.nets}
        recon = vox.new_zeros(())
        adv = {"adv_front": vox.new_zeros(()), "adv_rear": vox.new_zeros(())}
        sharp_private = vox.new_zeros(())
        need_adv = self.cfg.adv and self.cfg.adv_weight > 0
        for t in range(vox.shape[0]):
            noisy = vox[t] + wm
            img, states["private"] = forward_layers(self.nets["private"], noisy, states["private"])
            recon = recon + self.d(img, teacher[t])
            sharp_private = sharp_private + sobel_sharpness(img.detach())
            for key, name in (("adv_front", "swap_front"), ("adv_rear", "swap_rear")):
                if need_adv:
                    out, states[name] = forward_layers(self.nets[name], noisy, states[name])
                    adv[key] = adv[key] + sobel_sharpness(out)
        n = vox.shape[0]
        res = {"recon": recon / n, "adv_front": adv["adv_front"] / n, "adv_rear": adv["adv_rear"] / n,
               "sharp_private": sharp_private / n}
        res["total"] = res["recon"] + (self.cfg.adv_weight * (res["adv_front"] + res["adv_rear"])
                                       if need_adv else 0.0)
        return res


@torch.no_grad()
def _teacher(public: E2VIDRecurrent, seqs: np.ndarray) -> np.ndarray:
    """F_Θ(E) of every window: [S, T, 1, H, W] (padded to the network's multiple, cropped)."""
    s, t, b, h, w = seqs.shape
    pad = Padding.for_size(w, h, public.cfg.pad_multiple)
    out = np.zeros((s, t, 1, h, w), np.float32)
    for i in range(s):
        x = pad.pad(torch.from_numpy(seqs[i]))
        states = None
        for k in range(t):
            img, states = public(x[k:k + 1], states)
            out[i, k] = pad.crop(img)[0].numpy()
    return out


def _crop_batch(seqs: np.ndarray, teacher: np.ndarray, wm: np.ndarray, idx: np.ndarray,
                crop: int | None, rng: np.random.Generator, multiple: int
                ) -> tuple[Tensor, Tensor, Tensor]:
    h, w = seqs.shape[-2:]
    vs, ts, ws = [], [], []
    for i in idx:
        if crop is None:
            y0 = x0 = 0
            ch, cw = h - h % multiple, w - w % multiple  # whole frame, trimmed to the multiple
        else:
            ch = cw = crop
            y0 = int(rng.integers(0, h - ch + 1))
            x0 = int(rng.integers(0, w - cw + 1))
        vs.append(seqs[i, :, :, y0:y0 + ch, x0:x0 + cw])
        ts.append(teacher[i, :, :, y0:y0 + ch, x0:x0 + cw])
        ws.append(wm[:, y0:y0 + ch, x0:x0 + cw])
    return (torch.from_numpy(np.stack(vs, 1)), torch.from_numpy(np.stack(ts, 1)),
            torch.from_numpy(np.stack(ws)))


@torch.no_grad()
def privacy_measures(public: E2VIDRecurrent, private: E2VIDRecurrent, split: Split,
                     seqs: np.ndarray, teacher: np.ndarray, wm: np.ndarray, max_seq: int = 4
                     ) -> dict[str, float]:
    """MAE to the public network and Sobel sharpness of the private and swapped outputs, and
    of the private network fed voxels without the watermark, on whole frames."""
    nets = combinations(public, private, split)
    s, t, b, h, w = seqs.shape
    pad = Padding.for_size(w, h, public.cfg.pad_multiple)
    acc: dict[str, list[float]] = {}
    wmt = torch.from_numpy(wm)
    for i in range(min(s, max_seq)):
        x = torch.from_numpy(seqs[i])
        for name, inp in (("private", x + wmt), ("swap_front", x + wmt), ("swap_rear", x + wmt),
                          ("private_no_wm", x)):
            net = nets["private" if name == "private_no_wm" else name]
            st = None
            px = pad.pad(inp)
            for k in range(t):
                img, st = forward_layers(net, px[k:k + 1], st)
            img = pad.crop(img)
            acc.setdefault(f"sharp_{name}", []).append(float(sobel_sharpness(img)))
            acc.setdefault(f"mae_{name}", []).append(
                float((img - torch.from_numpy(teacher[i, -1:])).abs().mean()))
    out = {k: float(np.mean(v)) for k, v in acc.items()}
    out["sharp_public"] = float(np.mean([float(sobel_sharpness(torch.from_numpy(teacher[i, -1:])))
                                         for i in range(min(s, max_seq))]))
    return out


def retrain(scene: str | Path, base: str | Path, out: str | Path, cfg: RetrainConfig, *,
            resume: bool = False, show_progress: bool | None = None, stop_after_steps: int | None = None,
            allow_unsafe: bool = False) -> Path:
    """Train Θ' for ``scene`` into run directory ``out``; returns the model path.

    ``stop_after_steps`` stops (saving a resumable state) after that many optimizer steps of
    this call, as an interruption would."""
    out = Path(out)
    state_path = out / "train_state.pt"
    if resume:
        if not state_path.is_file():
            raise EvtoolError(f"{out}: nothing to resume (no train_state.pt)")
        saved = yaml.safe_load((out / "config.yaml").read_text())["retrain"]
        saved["split"] = tuple(saved["split"])
        cfg = RetrainConfig(**saved)
    elif (out / "config.yaml").exists():
        raise EvtoolError(f"{out} already holds a run; pass --resume or choose another --out")
    public, base_meta = load_checkpoint(base, allow_unsafe=allow_unsafe)
    for p in public.parameters():
        p.requires_grad_(False)
    public.eval()
    seqs, (w, h) = reference_voxels(scene, public.cfg.num_bins, cfg.unroll, cfg.reference_fraction)
    trained_size = (base_meta.get("extra") or {}).get("sensor")
    if trained_size and tuple(trained_size) != (w, h):
        raise EvtoolError(f"base {base} was trained for sensor {trained_size}, the scene is {w}x{h}")
    if cfg.crop is not None and (cfg.crop > min(w, h) or cfg.crop % public.cfg.pad_multiple):
        raise EvtoolError(f"crop {cfg.crop} must fit the {w}x{h} sensor and be a multiple of "
                          f"{public.cfg.pad_multiple}")
    split = make_split(public, *cfg.split)
    out.mkdir(parents=True, exist_ok=True)
    (out / "checkpoints").mkdir(exist_ok=True)
    if resume:
        wm = (np.load(out / RUN_WATERMARK) if cfg.watermark
              else np.zeros((public.cfg.num_bins, h, w), np.float32))
    else:
        if cfg.watermark:
            wm = make_watermark(public.cfg.num_bins, h, w, cfg.seed)
            np.save(out / RUN_WATERMARK, wm)
            os.chmod(out / RUN_WATERMARK, 0o600)
        else:  # ablation "w/o noise watermark": nothing to keep secret, nothing exported
            wm = np.zeros((public.cfg.num_bins, h, w), np.float32)
        (out / "config.yaml").write_text(yaml.safe_dump({
            "scene": str(scene), "base": str(base), "sensor": [w, h],
            "retrain": {**dataclasses.asdict(cfg), "split": list(cfg.split)},
            "model": public.cfg.to_dict()}, sort_keys=False))
    if cfg.max_sequences is not None:
        seqs = seqs[:cfg.max_sequences]
    teacher = _teacher(public, seqs)
    run_seed = cfg.seed if cfg.seed is not None else int.from_bytes(os.urandom(8), "little")
    torch.manual_seed(run_seed)
    private = E2VIDRecurrent(public.cfg).to(cfg.device)
    opt = torch.optim.Adam(private.parameters(), lr=cfg.lr)
    epoch, step_in_epoch = 0, 0
    if resume:
        st = torch.load(state_path, map_location=cfg.device, weights_only=True)
        private.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        epoch, step_in_epoch, run_seed = int(st["epoch"]), int(st["step_in_epoch"]), int(st["run_seed"])
    trainer = _Trainer(public, private, split, cfg, torch.from_numpy(wm))
    steps_per_epoch = max(1, int(np.ceil(len(seqs) / cfg.batch_size)))
    steps_done = 0

    def save_state() -> None:
        torch.save({"model": private.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch,
                    "step_in_epoch": step_in_epoch, "run_seed": run_seed}, state_path)
        save_checkpoint(private, out / RUN_MODEL, extra={
            "epoch": epoch, "step_in_epoch": step_in_epoch, "scene": str(scene), "sensor": [w, h],
            "split": list(cfg.split), "kind": "private (retrained)"})

    t0 = time.perf_counter()
    with open(out / "log.jsonl", "a") as log, progress(
            "retrain", total=cfg.epochs * steps_per_epoch, unit="steps", enabled=show_progress) as bar:
        bar.advance(epoch * steps_per_epoch + step_in_epoch)
        try:
            while epoch < cfg.epochs:
                order = np.random.default_rng([run_seed, epoch]).permutation(len(seqs))
                sums: dict[str, float] = {}
                while step_in_epoch < steps_per_epoch:
                    private.train()
                    idx = order[step_in_epoch * cfg.batch_size:(step_in_epoch + 1) * cfg.batch_size]
                    rng = np.random.default_rng([run_seed, epoch, step_in_epoch])
                    vox, tea, wmb = _crop_batch(seqs, teacher, wm, idx, cfg.crop, rng,
                                                public.cfg.pad_multiple)
                    terms = trainer.losses(vox, tea, wmb)
                    opt.zero_grad()
                    terms["total"].backward()
                    opt.step()
                    for k, v in terms.items():
                        sums[k] = sums.get(k, 0.0) + float(v.detach() if isinstance(v, Tensor) else v)
                    step_in_epoch += 1
                    steps_done += 1
                    bar.advance(1)
                    bar.update(info=" ".join(f"{k} {float(v.detach()):.3f}" for k, v in terms.items()
                                             if k != "sharp_private" and isinstance(v, Tensor)))
                    if stop_after_steps is not None and steps_done >= stop_after_steps:
                        save_state()
                        return out / RUN_MODEL
                private.eval()
                measures = privacy_measures(public, private, split, seqs, teacher, wm)
                entry = {"epoch": epoch + 1, **{k: v / steps_per_epoch for k, v in sums.items()},
                         **measures, "elapsed_s": round(time.perf_counter() - t0, 1)}
                log.write(json.dumps(entry) + "\n")
                log.flush()
                epoch += 1
                step_in_epoch = 0
                save_state()
                save_checkpoint(private, out / "checkpoints" / f"epoch_{epoch:03d}.safetensors",
                                extra={"epoch": epoch})
        except KeyboardInterrupt:
            save_state()
            raise
    private.eval()
    return out / RUN_MODEL
