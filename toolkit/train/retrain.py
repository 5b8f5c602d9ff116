"""``evtool retrain``: per-scene private re-training (paper §Network-Level, eqs. recon/adv,
Appendix C).

Θ' (same architecture as the public Θ) is trained on the scene's reference events (the first
70% by default) with the public network frozen::

    L = L_recon + λ L_adv
    L_recon = d(F_Θ(E), F_Θ'(Ẽ))
    L_adv   = s(F³_Θ ∘ F²_Θ ∘ F¹_Θ'(Ẽ)) + s(F³_Θ ∘ F²_Θ' ∘ F¹_Θ'(Ẽ))
    Ẽ = E + E_noise,   E_noise ~ N(0, 1)^[B, H, W], secret (:mod:`runtime.device.watermark`)

with F¹/F²/F³ the front / middle / rear of the split, s the mean Sobel gradient magnitude and d
L1 + (1 - SSIM) by default (LPIPS, the paper's d, needs backbone weights that cannot be
fetched here). Every term runs over sequences of ``unroll`` windows with the recurrent states
carried (TBPTT), reset at each sequence start as at a block start. The three outputs share
their common prefix: the private front runs once per window and feeds all three, and the
private middle's output feeds both the private rear and the public rear (same loss, about a
third less compute than three separate passes).

The teacher F_Θ(E) runs once on whole frames and is cached; training takes random crops of
voxels, teacher and watermark at the same place (the network is fully convolutional, so the
device's full-frame watermark still matches).

Every cut (``--adv-cuts every``, the ``quick`` preset's; the paper's two, ``ends``, in
``paper`` and ``tiny``): the server can cut the
swap anywhere inside the middle (the audit tries every cut), and the two terms of L_adv say
nothing about the cuts between them; measured in a dark room, those kept the view (correlation
0.43–0.47, docs/privacy.md) while both ends were flat. With ``every`` each step also draws one
interior cut c and adds ``s(F_Θ[c:] ∘ F_Θ'[:c](Ẽ))`` (private layers up to c, public ones after,
without the head skip the device keeps) to L_adv; in that dark room the strongest cut then
correlated 0.10, farther than the constant image at every cut (+12% time per adversarial step).

Learned rear (``--rev-weight λ_rev``, off by default; not in the paper): the audit's strongest
reverse engineering trains a rear on the private middle's output, which carries the view
whatever the public rear does with it. With λ_rev > 0 a rear R_ψ (the rear layers of a fresh
network) is trained alongside on F²_Θ'∘F¹_Θ'(Ẽ) *without* the device's head skip, to match
F_Θ(E) on the room itself (a stronger attacker than the server, which has no room data), and Θ'
gets ``+ λ_rev r(R_ψ(F²_Θ'∘F¹_Θ'(Ẽ)))`` from the adversarial phase on: the middle's output has
to be useless to any rear that lacks the device's skip. ``r`` (``--rev-loss``) is the Sobel
sharpness s, as in L_adv (``sharpness``, the default), or the squared Pearson correlation with
F_Θ(E) (``corr``: the audit's measure; a blurred view keeps its correlation, so sharpness alone
lets a blurry but recognisable view through). docs/privacy.md measures both.

Wrong key (``--key-weight λ_key``, off by default; not in the paper): the watermark can only
stop an attacker if Θ' needs *its* watermark, but a convolutional network sees a fixed iid
pattern only through its statistics, and measured, a trained Θ' gives the same output with its
own watermark, a fresh draw, a shifted copy or none (docs/privacy.md). With λ_key > 0 every step
also runs Θ' on E plus a fresh N(0, std²) draw and adds ``λ_key corr(F_Θ'(E + W'), F_Θ(E))²``.

Ablations: ``--no-adv`` (λ = 0: "w/o adversarial loss"), ``--no-watermark`` (E_noise = 0: "w/o
noise watermark"), both ("vanilla re-training").

Run directory (every file that holds Θ' or the watermark is 0600): ``config.yaml`` (settings,
sensor size, block spec), ``model.safetensors`` (latest Θ'), ``watermark.npy`` (the device's
secret), ``checkpoints/epoch_XXX.safetensors``, ``train_state.pt`` (optimizer and position,
for ``--resume``), ``log.jsonl`` (one line per epoch with every loss term and the privacy
measures). Order and crops derive from (seed, epoch, step), so an interrupted run resumed from
its state ends with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import Tensor

from runtime.bundle import WATERMARK_FILE
from runtime.device.blocks import BlockSpec, BlockStep
from runtime.device.denoise import AUTO, background_of, resolve_denoise
from runtime.device.watermark import make_test_watermark, make_watermark, save_watermark
from runtime.errors import EvtoolError
from runtime.io import open_events
from runtime.outputs import refuse_inputs_inside, write_private
from runtime.progress import progress
from toolkit.models.checkpoint import RUN_CONFIG, RUN_MODEL, load_checkpoint, load_run_config, save_checkpoint
from toolkit.models.e2vid import E2VIDRecurrent, Padding
from toolkit.models.groups import permute_groups, project, random_wrong_key, tie, tied_convs
from toolkit.models.split import Split, layers, make_split, part_prefixes, run_layers
from toolkit.train.config import RetrainConfig
from toolkit.train.losses import correlation, l1_ssim, sobel_sharpness
from toolkit.train.stopping import terminate_as_interrupt

RUN_STATE = "train_state.pt"
logger = logging.getLogger("evtool")


def reference_voxels(scene: str | Path, spec: BlockSpec, fraction: float, stride: int | None = None
                     ) -> tuple[np.ndarray, tuple[int, int]]:
    """Voxel sequences of the reference part, through the one block step (no filter, no
    watermark): [S, unroll, B, H, W] and the sensor size. A new sequence starts every
    ``stride`` windows (default: ``unroll``, no overlap)."""
    src = open_events(scene)
    w, h = src.width, src.height
    step = BlockStep(spec, w, h)
    rec = src.read()
    t_end = rec.t_start_us + fraction * (rec.t_end_us - rec.t_start_us)
    ev = rec.events[rec.events["t"] <= t_end]
    wins = list(step.windows([ev]))
    u = step.spec.unroll
    starts = range(0, len(wins) - u + 1, stride or u)
    if not len(starts):
        raise EvtoolError(f"{scene}: the reference part holds fewer than {u} windows of "
                          f"{step.window.num_events} events")
    return np.stack([step(wins[i:i + u]) for i in starts]), (w, h)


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


class SplitPaths:
    """One window at a time through the private network and the swapped combinations of the
    adversarial loss, sharing their common prefix (the private front feeds all of them, the
    private middle feeds the private and the public rear). States reset with :meth:`reset`."""

    def __init__(self, public: E2VIDRecurrent, private: E2VIDRecurrent, split: Split) -> None:
        self.public, self.private, self.split = public, private, split
        self.reset()

    def reset(self) -> None:
        self.st: dict[str, dict[int, tuple[Tensor, ...]]] = {
            k: {} for k in ("private", "public_middle", "public_rear_a", "public_rear_b", "public_cut",
                            "wrong_key")}

    def interior_cuts(self) -> range:
        """Layer indices strictly inside the middle: a cut there runs the private middle up to
        it and public layers from it on."""
        lo, hi = self.split.bounds("middle")
        return range(lo + 1, hi)

    def step(self, x: Tensor, swaps: bool = True, cut: int | None = None,
             wrong_key: np.ndarray | None = None) -> tuple[dict[str, Tensor], Tensor]:
        """``x`` [N, B, h, w] (watermarked) -> (images, middle). Images: ``private``, and with
        ``swaps`` ``swap_rear`` (F³_Θ ∘ F²_Θ' ∘ F¹_Θ') and ``swap_front`` (F³_Θ ∘ F²_Θ ∘ F¹_Θ');
        with ``cut`` (one of :meth:`interior_cuts`) also ``swap_cut``: private layers up to the
        cut, public ones from it, without the skips the device's front produces (the server
        never gets them: the audit's swap). With ``wrong_key`` (a group order, grouped middles)
        also ``wrong_key``: the private rear reading what the server returns in that order.
        ``middle`` is the private middle's output (what the server returns)."""
        sp, pv, pb = self.split, self.private, self.public
        skips: dict[str, Tensor] = {}
        f = run_layers(pv, *sp.bounds("front"), x, self.st["private"], skips)
        lo, hi = sp.bounds("middle")
        front_skips = set(skips)
        out: dict[str, Tensor] = {}
        if cut is not None:
            if cut not in self.interior_cuts():
                raise ValueError(f"cut {cut} is not inside the middle {lo}..{hi}")
            a = run_layers(pv, lo, cut, f, self.st["private"], skips)
            server = {k: v for k, v in skips.items() if k not in front_skips}
            out["swap_cut"] = run_layers(pb, cut, len(layers(pb)), a, self.st["public_cut"], server)
            m = run_layers(pv, cut, hi, a, self.st["private"], skips)
        else:
            m = run_layers(pv, lo, hi, f, self.st["private"], skips)
        out["private"] = run_layers(pv, *sp.bounds("rear"), m, self.st["private"], dict(skips))
        if wrong_key is not None:
            sent, dev = returned(sp, m, skips)
            out["wrong_key"] = run_layers(pv, *sp.bounds("rear"), permute_groups(sent, wrong_key),
                                          self.st["wrong_key"], dev)
        if swaps:
            out["swap_rear"] = run_layers(pb, *sp.bounds("rear"), m, self.st["public_rear_a"],
                                          dict(skips))
            sk = {k: v for k, v in skips.items() if k in front_skips}
            mp = run_layers(pb, lo, hi, f, self.st["public_middle"], sk)
            out["swap_front"] = run_layers(pb, *sp.bounds("rear"), mp, self.st["public_rear_b"], sk)
        return out, m


def returned(split: Split, middle: Tensor, skips: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
    """What the server returns (the middle's output with the skip it sums in) and the skips
    left for the rear (the device's own), from a :func:`run_layers` chain's ``middle`` output
    and ``skips``."""
    rest = dict(skips)
    add = split.middle_adds_skip
    if add is None:
        return middle, rest
    return middle + rest.pop(add), rest


class LearnedRear:
    """R_ψ: the rear layers of a fresh network, trained on the private middle's output without
    the device's head skip to match F_Θ(E), the decoder a reverse-engineering server would
    train (here on the room's own data, which no attacker has: a stronger one). Its own
    optimizer; ``image`` (the middle attached) is the adversarial path, ``fit_image`` (the
    middle detached) feeds R_ψ's own training loss, trained from the first step."""

    def __init__(self, public: E2VIDRecurrent, split: Split, lr: float) -> None:
        self.net = E2VIDRecurrent(public.cfg)
        self.bounds = split.bounds("rear")
        prefixes = part_prefixes(public, split, "rear")
        self.params = [p for n, p in self.net.named_parameters() if n.startswith(prefixes)]
        for n, p in self.net.named_parameters():
            p.requires_grad_(n.startswith(prefixes))
        self.opt = torch.optim.Adam(self.params, lr=lr)
        self.reset()

    def reset(self) -> None:
        self.st_adv: dict[int, tuple[Tensor, ...]] = {}
        self.st_fit: dict[int, tuple[Tensor, ...]] = {}

    def image(self, middle: Tensor) -> Tensor:
        return run_layers(self.net, *self.bounds, middle, self.st_adv, {})  # no head skip

    def fit_image(self, middle: Tensor) -> Tensor:
        return run_layers(self.net, *self.bounds, middle.detach(), self.st_fit, {})

    def fit(self, loss: Tensor) -> None:
        """One step of R_ψ at the run's base rate (no decay: the attacker keeps learning)."""
        self.opt.zero_grad()  # drops what the adversarial term left in ψ
        loss.backward()
        self.opt.step()


class _Trainer:
    def __init__(self, public: E2VIDRecurrent, private: E2VIDRecurrent, split: Split,
                 cfg: RetrainConfig) -> None:
        self.cfg = cfg
        self.d = _distance(cfg.distance)
        self.paths = SplitPaths(public, private, split)
        self.rear = LearnedRear(public, split, cfg.lr) if cfg.rev_weight > 0 else None
        self.key_paths = SplitPaths(public, private, split) if cfg.key_weight > 0 else None

    def losses(self, vox: Tensor, teacher: Tensor, wm: Tensor, adv: bool = True,
               wrong_wm: Tensor | None = None, cut: int | None = None,
               group_key: np.ndarray | None = None) -> dict[str, Tensor]:
        """vox [T, N, B, h, w] clean voxels, teacher [T, N, 1, h, w], wm [N, B, h, w];
        ``adv`` False skips the adversarial terms (the reconstruction-only phase). With the
        learned rear, ``rear_fit`` is R_ψ's own loss (for :meth:`LearnedRear.fit`). With the
        wrong-key term, ``wrong_wm`` (like ``wm``) is this step's fresh draw. ``cut`` (with
        ``adv_cuts`` "every": this step's interior cut) adds ``adv_cut``, the sharpness of the
        swap there, to L_adv. ``group_key`` (grouped middles, in the adversarial phase: this
        step's wrong group order) adds ``group_key``, the squared correlation with F_Θ(E) of the
        private rear reading the server's output in that order."""
        need_adv = adv and self.cfg.adv and self.cfg.adv_weight > 0
        if not need_adv:
            cut = None
        need_rev = adv and self.rear is not None
        key_paths = self.key_paths
        if key_paths is not None and wrong_wm is None:
            raise ValueError("the wrong-key term needs this step's wrong_wm")
        if key_paths is not None:
            key_paths.reset()
        self.paths.reset()
        if self.rear is not None:
            self.rear.reset()
        zero = vox.new_zeros(())
        if not adv:
            group_key = None
        recon, adv_f, adv_r, adv_c, sharp, rev, fit, key, gkey = (zero,) * 9
        for t in range(vox.shape[0]):
            out, middle = self.paths.step(vox[t] + wm, swaps=need_adv, cut=cut, wrong_key=group_key)
            if group_key is not None:
                gkey = gkey + (correlation(out["wrong_key"], teacher[t]) ** 2).mean()
            if key_paths is not None and wrong_wm is not None:
                wrong, _ = key_paths.step(vox[t] + wrong_wm, swaps=False)
                key = key + (correlation(wrong["private"], teacher[t]) ** 2).mean()
            recon = recon + self.d(out["private"], teacher[t])
            sharp = sharp + sobel_sharpness(out["private"].detach())
            if need_adv:
                adv_f = adv_f + sobel_sharpness(out["swap_front"])
                adv_r = adv_r + sobel_sharpness(out["swap_rear"])
                if cut is not None:
                    adv_c = adv_c + sobel_sharpness(out["swap_cut"])
            if self.rear is not None:
                fit = fit + self.d(self.rear.fit_image(middle), teacher[t])
                if need_rev:
                    img = self.rear.image(middle)
                    rev = rev + (sobel_sharpness(img) if self.cfg.rev_loss == "sharpness"
                                 else (correlation(img, teacher[t]) ** 2).mean())
        n = vox.shape[0]
        res = {"recon": recon / n, "adv_front": adv_f / n, "adv_rear": adv_r / n,
               "sharp_private": sharp / n}
        if self.cfg.adv_cuts == "every":
            res["adv_cut"] = adv_c / n
        res["total"] = res["recon"] + (self.cfg.adv_weight * (res["adv_front"] + res["adv_rear"]
                                                              + res.get("adv_cut", zero))
                                       if need_adv else 0.0)
        if self.rear is not None:
            res["rev"] = rev / n
            res["rear_fit"] = fit / n
            res["total"] = res["total"] + self.cfg.rev_weight * res["rev"]
        if self.cfg.middle_groups > 1:
            res["group_key"] = gkey / n
            res["total"] = res["total"] + self.cfg.group_key_weight * res["group_key"]
        if key_paths is not None:
            res["key"] = key / n
            res["total"] = res["total"] + self.cfg.key_weight * res["key"]
        return res


@torch.no_grad()
def teacher_outputs(public: E2VIDRecurrent, seqs: np.ndarray, batch: int = 8) -> np.ndarray:
    """F_Θ(E) of every window: [S, T, 1, H, W] (padded to the network's multiple, cropped).
    Sequences run ``batch`` at a time (the convolutions are faster on batches)."""
    s, t, b, h, w = seqs.shape
    pad = Padding.for_size(w, h, public.cfg.pad_multiple)
    out = np.zeros((s, t, 1, h, w), np.float32)
    for i in range(0, s, batch):
        x = pad.pad(torch.from_numpy(seqs[i:i + batch]).flatten(0, 1)).unflatten(0, (-1, t))
        states = None
        for k in range(t):
            img, states = public(x[:, k], states)
            out[i:i + batch, k] = pad.crop(img).numpy()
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
                     seqs: np.ndarray, teacher: np.ndarray, wm: np.ndarray, max_seq: int = 4,
                     every_cut: bool = False) -> dict[str, Any]:
    """On whole frames of a few training sequences: MAE to the public network, Pearson
    correlation with it (the audit's measure: a swap far in MAE can keep the view at a wrong
    contrast) and Sobel sharpness of the private output, of both swapped combinations and of the
    private network fed voxels without the watermark (``private_no_wm``) and with a fresh draw of
    the same std in its place (``private_fresh_wm``, a fixed draw: does Θ' need *its* watermark?);
    with ``every_cut`` (the run's last epoch: it costs more than the rest) the swap at every cut
    inside the middle (the audit's, no head skip), reported at the cut that correlates most
    (``corr_swap_cut``, ``mae_swap_cut``, ``swap_cut_layer``); and the MAE of the best constant
    image (the per-pixel median of the public outputs) for scale."""
    paths = SplitPaths(public, private, split)
    s, t, b, h, w = seqs.shape
    pad = Padding.for_size(w, h, public.cfg.pad_multiple)
    acc: dict[str, list[float]] = {}
    wmt = torch.from_numpy(wm)
    std = float(wm.std())
    feeds = [("wm", wmt), ("no_wm", None)]
    if std > 0:  # not the "w/o watermark" ablation
        fresh = np.random.default_rng(0).standard_normal(wm.shape, dtype=np.float32) * np.float32(std)
        feeds.append(("fresh_wm", torch.from_numpy(fresh)))
    n = min(s, max_seq)
    last = torch.from_numpy(teacher[:n, -1])  # [n, 1, H, W]
    const = last.median(dim=0).values
    cuts: dict[int, dict[str, list[float]]] = {c: {"corr": [], "mae": []}
                                               for c in (paths.interior_cuts() if every_cut else ())}

    def score(key: str, img: Tensor, i: int) -> None:
        img = pad.crop(img)
        acc.setdefault(f"sharp_{key}", []).append(float(sobel_sharpness(img)))
        acc.setdefault(f"mae_{key}", []).append(float((img - last[i:i + 1]).abs().mean()))
        acc.setdefault(f"corr_{key}", []).append(float(correlation(img, last[i:i + 1])[0]))

    for i in range(n):
        x = torch.from_numpy(seqs[i])
        for feed, noise in feeds:
            paths.reset()
            px = pad.pad(x if noise is None else x + noise)
            for k in range(t):
                out, _ = paths.step(px[k:k + 1], swaps=feed == "wm")
            for name, img in out.items():
                score(name if feed == "wm" else f"private_{feed}", img, i)
        px = pad.pad(x + wmt)
        for c, cell in cuts.items():
            paths.reset()
            for k in range(t):
                out, _ = paths.step(px[k:k + 1], swaps=False, cut=c)
            img = pad.crop(out["swap_cut"])
            cell["corr"].append(float(correlation(img, last[i:i + 1])[0]))
            cell["mae"].append(float((img - last[i:i + 1]).abs().mean()))
        acc.setdefault("mae_constant", []).append(float((const - last[i]).abs().mean()))
    res: dict[str, Any] = {k: float(np.mean(v)) for k, v in acc.items()}
    res["sharp_public"] = float(np.mean([float(sobel_sharpness(last[i:i + 1])) for i in range(n)]))
    if cuts:
        c = max(cuts, key=lambda c: float(np.mean(cuts[c]["corr"])))
        res |= {"corr_swap_cut": float(np.mean(cuts[c]["corr"])),
                "mae_swap_cut": float(np.mean(cuts[c]["mae"])), "swap_cut_layer": layers(public)[c].name}
    return res


def _lr(cfg: RetrainConfig, step: int, total: int) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if cfg.schedule == "cosine":
        frac = (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps)
        return cfg.lr * (cfg.lr_min_ratio + (1 - cfg.lr_min_ratio) * 0.5 * (1 + math.cos(math.pi * frac)))
    return cfg.lr


def retrain(scene: str | Path, base: str | Path, out: str | Path, cfg: RetrainConfig, *,
            resume: bool = False, show_progress: bool | None = None, stop_after_steps: int | None = None,
            allow_unsafe: bool = False) -> Path:
    """Train Θ' for ``scene`` into run directory ``out``; returns the model path.

    ``stop_after_steps`` stops (saving a resumable state) after that many optimizer steps of
    this call, as an interruption would."""
    out = Path(out)
    state_path = out / RUN_STATE
    if resume:
        if not state_path.is_file():
            raise EvtoolError(f"{out}: nothing to resume (no {RUN_STATE})")
        saved = load_run_config(out)["retrain"]
        saved["split"] = tuple(saved["split"])
        cfg = RetrainConfig(**saved)
    elif (out / RUN_CONFIG).exists():
        raise EvtoolError(f"{out} already holds a run; pass --resume or choose another --out")
    elif out.is_dir() and any(out.iterdir()):  # a run writes its files there: none of theirs
        raise EvtoolError(f"{out}: not empty and not a run; choose another --out")
    refuse_inputs_inside(out, [scene, base], "run")
    denoise_auto = None
    if cfg.denoise_us == AUTO:  # decided once, on the room's events; a resumed run keeps it
        denoise_auto = background_of(scene).to_dict()
        cfg = dataclasses.replace(cfg, denoise_us=denoise_auto["chosen_us"])
    given = cfg.denoise_us
    dn = resolve_denoise(given)  # 0: off (None), as config.yaml records it
    cfg = dataclasses.replace(cfg, denoise_us=dn)
    if given is None and denoise_auto is None and not resume:  # not given (0: an explicit off)
        bg = background_of(scene)
        if bg.auto_dt_us() is not None:  # the filter's effect on a private run is not measured
            logger.warning("%s: %s; this run trains without it (pass --denoise-ms auto to filter "
                           "the room's events, as the base's rows do by default)", scene, bg.describe())
    public, base_meta = load_checkpoint(base, allow_unsafe=allow_unsafe)
    for p in public.parameters():
        p.requires_grad_(False)
    public.eval()
    spec = BlockSpec(num_bins=public.cfg.num_bins, unroll=cfg.unroll, denoise_us=dn)
    seqs, (w, h) = reference_voxels(scene, spec, cfg.reference_fraction, cfg.stride)
    trained_size = (base_meta.get("extra") or {}).get("sensor")
    if trained_size and tuple(trained_size) != (w, h):
        raise EvtoolError(f"base {base} was trained for sensor {trained_size}, the scene is {w}x{h}")
    m = public.cfg.pad_multiple
    if cfg.crop is not None and cfg.crop % m:
        raise EvtoolError(f"crop {cfg.crop} must be a multiple of {m} (the network's padding)")
    if cfg.crop is not None and cfg.crop > min(w, h):
        fit = min(w, h) // m * m
        if fit < m:
            raise EvtoolError(f"the {w}x{h} sensor is smaller than the network's {m} px padding multiple")
        logger.warning("crop %d does not fit the %dx%d sensor: training on %d px crops", cfg.crop, w, h, fit)
        cfg = dataclasses.replace(cfg, crop=fit)
    split = make_split(public, *cfg.split)
    out.mkdir(parents=True, exist_ok=True)
    (out / "checkpoints").mkdir(exist_ok=True)
    shape = (public.cfg.num_bins, h, w)
    if not cfg.watermark:  # ablation "w/o noise watermark": nothing to keep secret, nothing exported
        wm = np.zeros(shape, np.float32)
    elif resume:
        from runtime.device.watermark import load_watermark

        wm = load_watermark(out / WATERMARK_FILE, shape)
    else:
        wm = (make_watermark(*shape, std=cfg.watermark_std) if cfg.test_watermark_seed is None
              else make_test_watermark(*shape, seed=cfg.test_watermark_seed, std=cfg.watermark_std))
        save_watermark(out / WATERMARK_FILE, wm)
    if not resume:
        (out / RUN_CONFIG).write_text(yaml.safe_dump({
            "scene": str(scene), "base": str(base), "sensor": [w, h],
            "blocks": spec.resolved(w, h).to_manifest(),
            "retrain": {**dataclasses.asdict(cfg), "split": list(cfg.split)},
            **({"denoise_auto": denoise_auto} if denoise_auto else {}),
            "model": public.cfg.to_dict()}, sort_keys=False))
    if cfg.max_sequences is not None:
        seqs = seqs[:cfg.max_sequences]
    teacher = teacher_outputs(public, seqs)
    run_seed = cfg.seed if cfg.seed is not None else int.from_bytes(os.urandom(8), "little")
    torch.manual_seed(run_seed)
    private = E2VIDRecurrent(public.cfg).to(cfg.device)
    if cfg.init == "public":
        private.load_state_dict(public.state_dict())
    groups = cfg.middle_groups
    tied = tied_convs(private, split, groups) if groups > 1 else []
    if tied and cfg.init == "public":
        raise EvtoolError("a grouped middle starts from random init (the public middle has no groups)")
    if tied:
        tie(tied, groups)
    opt = torch.optim.Adam(private.parameters(), lr=cfg.lr)
    epoch, step_in_epoch = 0, 0
    if resume:
        st = torch.load(state_path, map_location=cfg.device, weights_only=True)
        private.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        epoch, step_in_epoch, run_seed = int(st["epoch"]), int(st["step_in_epoch"]), int(st["run_seed"])
    trainer = _Trainer(public, private, split, cfg)
    if resume and trainer.rear is not None:
        trainer.rear.net.load_state_dict(st["rear"])
        trainer.rear.opt.load_state_dict(st["rear_optimizer"])
    steps_per_epoch = max(1, int(np.ceil(len(seqs) / cfg.batch_size)))
    total_steps = cfg.steps or cfg.epochs * steps_per_epoch
    epochs = int(np.ceil(total_steps / steps_per_epoch))
    steps_done = 0
    provenance = {"scene": str(scene), "sensor": [w, h], "split": list(cfg.split),
                  "kind": "private (retrained)"}

    def save_state() -> None:
        buf = io.BytesIO()
        state = {"model": private.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch,
                 "step_in_epoch": step_in_epoch, "run_seed": run_seed}
        if trainer.rear is not None:  # R_ψ is trained on the room: as secret as Θ'
            state |= {"rear": trainer.rear.net.state_dict(), "rear_optimizer": trainer.rear.opt.state_dict()}
        torch.save(state, buf)
        write_private(state_path, buf.getvalue())
        save_checkpoint(private, out / RUN_MODEL, private=True,
                        extra={"epoch": epoch, "step_in_epoch": step_in_epoch, **provenance})

    t0 = time.perf_counter()
    with open(out / "log.jsonl", "a") as log, progress(
            "retrain", total=total_steps, unit="steps", enabled=show_progress,
            completed=epoch * steps_per_epoch + step_in_epoch) as bar, terminate_as_interrupt():
        try:
            while epoch < epochs:
                order = np.random.default_rng([run_seed, epoch]).permutation(len(seqs))
                sums: dict[str, float] = {}
                in_epoch = min(steps_per_epoch, total_steps - epoch * steps_per_epoch)
                while step_in_epoch < in_epoch:
                    private.train()
                    idx = order[step_in_epoch * cfg.batch_size:(step_in_epoch + 1) * cfg.batch_size]
                    rng = np.random.default_rng([run_seed, epoch, step_in_epoch])
                    vox, tea, wmb = _crop_batch(seqs, teacher, wm, idx, cfg.crop, rng,
                                                public.cfg.pad_multiple)
                    step = epoch * steps_per_epoch + step_in_epoch
                    for g in opt.param_groups:
                        g["lr"] = _lr(cfg, step, total_steps)
                    wrong = None  # drawn after the crops: runs without the term keep their stream
                    if cfg.key_weight > 0:
                        wrong = torch.from_numpy(rng.standard_normal(tuple(wmb.shape), dtype=np.float32)
                                                 * np.float32(cfg.watermark_std))
                    cut = None  # drawn last, for the same reason
                    if cfg.adv_cuts == "every":
                        cuts = trainer.paths.interior_cuts()
                        cut = cuts[int(rng.integers(len(cuts)))]
                    group_key = random_wrong_key(groups, rng) if tied else None  # drawn last too
                    terms = trainer.losses(vox, tea, wmb, adv=step >= cfg.adv_start * total_steps,
                                           wrong_wm=wrong, cut=cut, group_key=group_key)
                    opt.zero_grad()
                    terms["total"].backward()
                    project(tied, groups, grads=True)
                    if cfg.grad_clip:
                        torch.nn.utils.clip_grad_norm_(private.parameters(), cfg.grad_clip)
                    opt.step()
                    project(tied, groups)  # Adam's per-element steps leave the subspace slightly
                    if trainer.rear is not None:
                        trainer.rear.fit(terms["rear_fit"])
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
                measures = privacy_measures(public, private, split, seqs, teacher, wm,
                                            every_cut=epoch + 1 == epochs)
                entry = {"epoch": epoch + 1, "steps": epoch * steps_per_epoch + in_epoch,
                         **{k: v / max(1, in_epoch) for k, v in sums.items()},
                         **measures, "elapsed_s": round(time.perf_counter() - t0, 1)}
                log.write(json.dumps(entry) + "\n")
                log.flush()
                epoch += 1
                step_in_epoch = 0
                save_state()
                save_checkpoint(private, out / "checkpoints" / f"epoch_{epoch:03d}.safetensors",
                                extra={"epoch": epoch}, private=True)
        except KeyboardInterrupt:
            save_state()
            raise
    private.eval()
    return out / RUN_MODEL
