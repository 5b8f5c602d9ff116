"""``evtool audit network``: the paper's three server-side attacks against a private network
(paper §Possible Server-Side Attacks, Appendix "Network Level Privacy Protection Evaluation").

The attacker is the honest-but-curious server: it holds the server bundle (the private middle
F²_Θ'), the public base Θ and public event data (here: simulated scenes other than the room),
and it receives the device's front activations F¹_Θ'(E + E_noise) of every window. It never sees
the device bundle (front, rear, watermark). Every attack is scored on held-out windows of the
room (the part after the retraining's reference fraction) against the public network's output
F_Θ(E), next to two references that make the numbers readable:

- the legitimate private output F_Θ'(E + E_noise): what the user gets;
- the best constant image (per-pixel median of F_Θ(E) over the held-out blocks): an attacker who
  learned nothing. MAE alone can be gamed (a saturated image is "far"), so every row also has
  the Pearson correlation with F_Θ(E) and SSIM.

Attacks (each trained on public data only):

1. **frontal inversion**: a small UNet G_Φ regresses the voxel grid from the *public* front's
   activations F¹_Θ(E) (squared error); applied to the client's activations, its voxels go
   through F_Θ;
2. **weight swapping**: every combination the server can compute from what it receives: the
   private middle's first layers up to a cut, public layers after it (cut at the middle's start =
   public middle and rear; at its end = private middle, public rear). The device's skip from the
   head to the rear is never sent, so it is zero here, as it would be for the server. The row
   reports the strongest cut (highest correlation) and the mean over cuts (the paper's average);
3. **reverse engineering**: a front and a rear trained from random init, and the middle
   initialised to F²_Θ' and fine-tuned (the paper found fine-tuning stronger), on public data
   without the watermark, to match F_Θ; the client's activations are decoded through the trained
   middle and rear (and, as a second try, through the untouched F²_Θ' and the trained rear).
   ``attacker_noise`` (``--attacker-noise``) makes it an attacker who knows the recipe: it adds
   its own N(0, σ²) pattern to its training voxels, as the device adds its secret one.

Rows (paper Table network_eval): ``vanilla`` (Θ' = Θ: the public base split without any
protection, which also validates that each attack works), then each retrain run given, labelled
by its ablation (``full``, ``w/o adversarial loss``, ``w/o watermark``, ``vanilla retraining``).
Wrong key (not an attack: the server has neither the device's front nor its rear): each row
with a watermark is also scored with the *legitimate* network fed no watermark, a fresh draw
of the same std, and its own watermark shifted by a few pixels in place of its own
(``wrong_key``). The watermark can only stop a server that
lacks it if Θ' needs *its* watermark; when these score like the legitimate output, the secret
carries nothing an attacker who knows the recipe lacks (docs/privacy.md measures it).

An attack that does not beat the constant image on the vanilla row is marked unvalidated: its
failure against a protection then means nothing. A protection counts as effective when the
legitimate output's MAE is at most half the constant image's and every validated attack is no
closer than the constant image and correlates less than ``CORRELATION_LIMIT`` with F_Θ(E).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from runtime.device.blocks import BlockSpec, BlockStep
from runtime.device.watermark import apply_watermark
from runtime.errors import EvtoolError
from runtime.io import open_events
from runtime.progress import progress
from toolkit import image_metrics as im
from toolkit.audit.network_config import AttackConfig
from toolkit.audit.results import (
    ImageScores,
    NetworkAuditResult,
    NetworkRow,
    References,
    StrongestAttack,
)
from toolkit.choices import DEFAULT_SPLIT
from toolkit.eval.protocol import PROTOCOL
from toolkit.models.checkpoint import load_checkpoint, load_run, load_run_config, load_run_watermark
from toolkit.models.e2vid import E2VIDRecurrent, Padding
from toolkit.models.groups import permute_groups, wrong_keys
from toolkit.models.split import Split, layers, make_split, part_prefixes, run_layers
from toolkit.records import to_json
from toolkit.train.losses import l1_ssim
from toolkit.train.retrain import returned, teacher_outputs

CORRELATION_LIMIT = 0.2  # an attack output correlating less than this with F_Θ(E) shows ~nothing
LEGIT_LIMIT = 0.5  # the legitimate output must be within half the constant image's MAE
WRONG_KEY_SEED = 0x0DD  # the auditor's own watermark draw (any draw has the same statistics)
WRONG_KEY_SHIFT = (7, 11)  # the secret itself, rolled by (rows, columns): does *where* matter?


# ---- data ------------------------------------------------------------------------------------


@dataclass
class Sequences:
    """Clean voxel sequences [S, T, B, H, W] and the public network's outputs [S, T, 1, H, W]."""

    voxels: np.ndarray
    teacher: np.ndarray


def scene_sequences(scene: Path, public: E2VIDRecurrent, windows: int, *, start_fraction: float = 0.0,
                    max_sequences: int | None = None, denoise_us: int | None = None) -> Sequences:
    """Non-overlapping sequences of ``windows`` windows (through the one block step, with the
    runs' background-activity filter when they were trained with one) from the part of
    ``scene`` after ``start_fraction``, with the public network's outputs."""
    src = open_events(scene)
    step = BlockStep(BlockSpec(num_bins=public.cfg.num_bins, unroll=windows, denoise_us=denoise_us),
                     src.width, src.height)
    rec = src.read()
    t0 = rec.t_start_us + start_fraction * (rec.t_end_us - rec.t_start_us)
    ev = rec.events[rec.events["t"] >= t0] if start_fraction > 0 else rec.events
    wins = list(step.windows([ev]))
    starts = list(range(0, len(wins) - windows + 1, windows))
    if max_sequences is not None and len(starts) > max_sequences:
        keep = np.linspace(0, len(starts) - 1, max_sequences).round().astype(int)
        starts = [starts[i] for i in keep]
    if not starts:
        raise EvtoolError(f"{scene}: fewer than {windows} windows after {start_fraction:.0%}")
    vox = np.stack([step(wins[i:i + windows]) for i in starts])
    return Sequences(vox, teacher_outputs(public, vox))


# ---- chaining parts of different networks ----------------------------------------------------


Segment = tuple[nn.Module, int, int]  # (network, first layer, end layer)


def run_chain(segments: list[Segment], inputs: Tensor) -> Tensor:
    """A block through ``segments`` window by window (``inputs`` [T, N, C, h, w], states from
    zero); returns the last window's output. Skips flow between segments except those produced
    before the first segment (a chain that starts at the middle has no head skip: zero)."""
    states: list[dict[int, tuple[Tensor, ...]]] = [{} for _ in segments]
    out = inputs[0]
    for t in range(inputs.shape[0]):
        x = inputs[t]
        skips: dict[str, Tensor] = {}
        for (net, lo, hi), st in zip(segments, states, strict=True):
            x = run_layers(net, lo, hi, x, st, skips)  # type: ignore[arg-type]
        out = x
    return out


def swap_every_cut(private: E2VIDRecurrent, public: E2VIDRecurrent, lo: int, hi: int,
                   inputs: Tensor) -> dict[int, Tensor]:
    """The weight swap at every cut of ``[lo, hi]``: for each ``cut``, what
    ``run_chain([(private, lo, cut), (public, cut, end)], inputs)`` returns (``cut == lo``: the
    public network alone from ``lo``). The private layers' outputs are the same in every chain,
    so they are computed once, window by window, and each cut runs only its public tail (with
    its own states and a copy of the skips the private layers produced): the private part costs
    one pass instead of one per cut."""
    end = len(layers(public))
    private_states: dict[int, tuple[Tensor, ...]] = {}
    tail_states: dict[int, dict[int, tuple[Tensor, ...]]] = {cut: {} for cut in range(lo, hi + 1)}
    out: dict[int, Tensor] = {}
    for t in range(inputs.shape[0]):
        x = inputs[t]
        skips: dict[str, Tensor] = {}
        for cut in range(lo, hi + 1):
            if cut > lo:  # one more private layer: [lo, cut)
                x = run_layers(private, cut - 1, cut, x, private_states, skips)
            out[cut] = run_layers(public, cut, end, x, tail_states[cut], dict(skips))
    return out


class InversionNet(nn.Module):
    """G_Φ: front activations [N, C, H/2, W/2] -> voxels [N, B, H, W] (a small UNet)."""

    def __init__(self, in_channels: int, num_bins: int, width: int = 32) -> None:
        super().__init__()

        def block(a: int, b: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(a, b, 3, padding=1), nn.ReLU(),
                                 nn.Conv2d(b, b, 3, padding=1), nn.ReLU())

        self.enc1 = block(in_channels, width)
        self.enc2 = block(width, 2 * width)
        self.dec1 = block(3 * width, width)
        self.out = nn.Sequential(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                                 nn.Conv2d(width, width, 3, padding=1), nn.ReLU(),
                                 nn.Conv2d(width, num_bins, 3, padding=1))

    def forward(self, x: Tensor) -> Tensor:
        a = self.enc1(x)
        b = self.enc2(nn.functional.max_pool2d(a, 2))
        up = nn.functional.interpolate(b, size=a.shape[-2:], mode="bilinear", align_corners=False)
        return self.out(self.dec1(torch.cat([a, up], 1)))


def training_crops(data: Sequences, rng: np.random.Generator, n: int, crop: int, windows: int
           ) -> tuple[Tensor, Tensor]:
    s, t, b, h, w = data.voxels.shape
    idx = rng.integers(0, s, n)
    ys = rng.integers(0, h - crop + 1, n)
    xs = rng.integers(0, w - crop + 1, n)
    vox = np.stack([data.voxels[i, :windows, :, y:y + crop, x:x + crop] for i, y, x in zip(idx, ys, xs,
                                                                                            strict=True)], 1)
    tea = np.stack([data.teacher[i, :windows, :, y:y + crop, x:x + crop] for i, y, x in zip(idx, ys, xs,
                                                                                            strict=True)], 1)
    return torch.from_numpy(vox), torch.from_numpy(tea)


def with_attacker_noise(vox: Tensor, rng: np.random.Generator, std: float) -> Tensor:
    """``vox`` [T, N, B, h, w] plus the attacker's stand-in for a watermark: N(0, std²) per
    sample, the same in every window, as the device's watermark is (``std`` 0: unchanged)."""
    if std <= 0:
        return vox
    noise = rng.standard_normal((1, *vox.shape[1:]), dtype=np.float32) * np.float32(std)
    return vox + torch.from_numpy(noise)


def _cosine(opt: torch.optim.Optimizer, step: int, total: int, base: list[float]) -> None:
    f = 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * step / max(1, total)))
    for g, lr in zip(opt.param_groups, base, strict=True):
        g["lr"] = lr * f


def train_inversion(public: E2VIDRecurrent, split: Split, data: Sequences, cfg: AttackConfig,
                    seed: int, show_progress: bool | None = None) -> InversionNet:
    """G_Φ on public data: the public front's activations -> the voxels they came from.

    Squared error, not L1: most normalised voxels are exactly zero, so the L1 optimum where the
    front leaves any doubt is the median, zero; trained with L1, G_Φ output the zero grid even
    from the public base's own activations (the quick audit's vanilla inversion correlated
    −0.03 with F_Θ(E) at 240×180). The mean keeps the events (0.96; docs/privacy.md)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    lo, hi = split.bounds("front")
    c = public.cfg
    with torch.no_grad():
        probe = run_layers(public, lo, hi, torch.zeros(1, c.num_bins, 16, 16), {}, {})
    g = InversionNet(probe.shape[1], c.num_bins)
    opt = torch.optim.Adam(g.parameters(), lr=cfg.lr)
    with progress("attack: frontal inversion", total=cfg.inversion_steps, unit="steps",
                  enabled=show_progress) as bar:
        for step in range(cfg.inversion_steps):
            _cosine(opt, step, cfg.inversion_steps, [cfg.lr])
            vox, _ = training_crops(data, rng, cfg.batch_size, cfg.crop, cfg.windows)
            x = vox.reshape(-1, *vox.shape[2:])  # windows are independent here
            with torch.no_grad():
                act = run_layers(public, lo, hi, x, {}, {})
            loss = (g(act) - x).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            bar.advance(1)
    return g.eval()


def train_reverse(public: E2VIDRecurrent, private: E2VIDRecurrent, split: Split, data: Sequences,
                  cfg: AttackConfig, seed: int, show_progress: bool | None = None,
                  random_keys: int = 0) -> E2VIDRecurrent:
    """A network whose middle starts at F²_Θ' (fine-tuned) and whose front and rear start at
    random, trained on public data without the watermark to match F_Θ; the head skip is dropped
    between front and middle, as it is at attack time. With ``cfg.attacker_noise`` the attacker
    trains on its own noise of that scale instead (it knows the recipe, not the watermark).

    ``random_keys`` G (a grouped middle, :mod:`toolkit.models.groups`): the attacker knows the
    design and not the device's group order, so every training sequence sends its front's groups
    in a fresh random order (one order per sequence, as the device's is one per room) and the
    rear reads what comes back as it is: a decoder that does not rely on the order."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    ls = layers(public)
    middle = part_prefixes(public, split, "middle")
    net = copy.deepcopy(private)
    fresh = E2VIDRecurrent(public.cfg).state_dict()
    own = net.state_dict()
    net.load_state_dict({n: (v if n.startswith(middle) else fresh[n]) for n, v in own.items()})
    net.train()
    for p in net.parameters():
        p.requires_grad_(True)
    named = list(net.named_parameters())
    opt = torch.optim.Adam([{"params": [p for n, p in named if not n.startswith(middle)], "lr": cfg.lr},
                            {"params": [p for n, p in named if n.startswith(middle)],
                             "lr": cfg.middle_lr}])
    with progress("attack: reverse engineering", total=cfg.reverse_steps, unit="steps",
                  enabled=show_progress) as bar:
        for step in range(cfg.reverse_steps):
            _cosine(opt, step, cfg.reverse_steps, [cfg.lr, cfg.middle_lr])
            vox, tea = training_crops(data, rng, cfg.batch_size, cfg.crop, cfg.windows)
            vox = with_attacker_noise(vox, rng, cfg.attacker_noise)
            order = rng.permutation(random_keys) if random_keys else None
            states: dict[int, tuple[Tensor, ...]] = {}
            loss = vox.new_zeros(())
            for t in range(vox.shape[0]):
                f = run_layers(net, 0, split.k, vox[t], states, {})
                if order is not None:
                    f = permute_groups(f, order)
                img = run_layers(net, split.k, len(ls), f, states, {})  # no head skip
                loss = loss + l1_ssim(img, tea[t])
            opt.zero_grad()
            (loss / vox.shape[0]).backward()
            opt.step()
            bar.advance(1)
    return net.eval()


# ---- scoring --------------------------------------------------------------------------------


def image_scores(images: Sequence[np.ndarray], teacher: Sequence[np.ndarray]) -> ImageScores:
    pairs = list(zip(images, teacher, strict=True))
    return ImageScores(mae=float(np.mean([im.mae(a, b) for a, b in pairs])),
                       ssim=float(np.mean([im.ssim(np.clip(a, 0, 1), b) for a, b in pairs])),
                       corr=float(np.mean([im.correlation(a, b) for a, b in pairs])))


@dataclass
class Row:
    label: str
    private: E2VIDRecurrent
    watermark: np.ndarray | None
    run: str | None
    groups: int = 1  # a grouped middle's channel groups (1: an ordinary network)


KEY_SEARCH = 24  # group orders the key-search attacker tries (all of them for 4 groups)


def _block_returned(private: E2VIDRecurrent, split: Split, acts: Tensor) -> list[Tensor]:
    """What the server returns for each window of a block (the middle's output with the skip
    it sums in), from the device's front activations ``acts`` [T, N, C, h, w]."""
    lo, hi = split.bounds("middle")
    st: dict[int, tuple[Tensor, ...]] = {}
    out = []
    for t in range(acts.shape[0]):
        skips: dict[str, Tensor] = {}
        m = run_layers(private, lo, hi, acts[t], st, skips)
        out.append(returned(split, m, skips)[0])
    return out


def _read_returned(net: E2VIDRecurrent, split: Split, ret: list[Tensor], order: np.ndarray | None,
                   device_skips: list[dict[str, Tensor]] | None = None) -> Tensor:
    """A rear (``net``'s rear layers) reading a block of returned tensors in group ``order``
    (None: as they come); the last window's image. ``device_skips`` per window: the device's
    own skips (the legitimate rear); without them the skips are zero, as for the server."""
    lo, hi = split.bounds("rear")
    st: dict[int, tuple[Tensor, ...]] = {}
    img = ret[-1]
    for t, r in enumerate(ret):
        x = r if order is None else permute_groups(r, order)
        img = run_layers(net, lo, hi, x, st, dict(device_skips[t]) if device_skips else {})
    return img


@torch.no_grad()
def _attack_images(row: Row, public: E2VIDRecurrent, split: Split, held: Sequences,
                   inversion: list[InversionNet], reverse: list[E2VIDRecurrent], swap: bool = True,
                   keyless: list[E2VIDRecurrent] | None = None) -> dict[str, list[np.ndarray]]:
    """Every attack's images on the held-out blocks (and the legitimate output's).

    A grouped row (``row.groups`` > 1) adds the attacks that know the design: ``keyless``, the
    reverse engineering trained with random group orders (:func:`train_reverse`), read through
    its own middle and the server's; ``reverse-keysearch``, every reverse rear reading the
    server's returned tensors in each of :data:`KEY_SEARCH` group orders (the identity among
    them), the order that scores best over the whole held-out set kept: an attacker who can tell
    the right key when it tries it (an upper bound on any key search over those orders); and the
    wrong-key check ``key:order``, the legitimate rear reading the groups in a wrong order."""
    s, t, b, h, w = held.voxels.shape
    pad = Padding.for_size(w, h, public.cfg.pad_multiple)
    n = len(layers(public))
    k, m_end = split.bounds("middle")
    outs: dict[str, list[np.ndarray]] = {}

    def add(name: str, img: Tensor) -> None:
        outs.setdefault(name, []).append(pad.crop(img)[0, 0].numpy())

    wrong: dict[str, np.ndarray | None] = {}
    if row.watermark is not None:  # the legitimate network with a wrong key (module docstring)
        std = np.float32(row.watermark.std())
        fresh = np.random.default_rng(WRONG_KEY_SEED).standard_normal(row.watermark.shape, dtype=np.float32)
        shifted = np.roll(row.watermark, WRONG_KEY_SHIFT, axis=(1, 2)).copy()  # its own, moved
        wrong = {"none": None, "fresh": fresh * std, "shifted": shifted}
    keyless = keyless or []
    grouped = row.groups > 1
    rng = np.random.default_rng(WRONG_KEY_SEED)
    orders = ([np.arange(row.groups)] + wrong_keys(row.groups, KEY_SEARCH - 1, rng)) if grouped else []
    wrong_order = orders[1] if grouped else None
    searched: dict[int, list[list[np.ndarray]]] = {a: [[] for _ in orders] for a in range(len(reverse))
                                                   } if grouped else {}
    for i in range(s):
        noisy = apply_watermark(held.voxels[i], row.watermark)
        x = pad.pad(torch.from_numpy(noisy))[:, None]  # [T, 1, B, Hp, Wp]
        add("legitimate", run_chain([(row.private, 0, n)], x))
        for name, key in wrong.items():
            xk = pad.pad(torch.from_numpy(apply_watermark(held.voxels[i], key)))[:, None]
            add(f"key:{name}", run_chain([(row.private, 0, n)], xk))
        front_states: dict[int, tuple[Tensor, ...]] = {}
        dev_skips: list[dict[str, Tensor]] = []
        acts_l = []
        for j in range(t):
            sk: dict[str, Tensor] = {}
            acts_l.append(run_layers(row.private, 0, k, x[j], front_states, sk))
            dev_skips.append(sk)
        acts = torch.stack(acts_l)
        if grouped:
            ret = _block_returned(row.private, split, acts)
            add("key:order", _read_returned(row.private, split, ret, wrong_order, dev_skips))
            for a, net in enumerate(reverse):
                for q, order in enumerate(orders):
                    searched[a][q].append(pad.crop(_read_returned(net, split, ret, order))[0, 0].numpy())
            for a, net in enumerate(keyless):
                add(f"reverse-keyless#{a}", run_chain([(net, k, n)], acts))
                add(f"reverse-keyless-frozen#{a}", _read_returned(net, split, ret, None))
        if swap:  # private layers [k, cut), public [cut, n)
            for cut, img in swap_every_cut(row.private, public, k, m_end, acts).items():
                add(f"swap@{layers(public)[cut].name}", img)
        for a, g in enumerate(inversion):
            add(f"inversion#{a}", run_chain([(public, 0, n)], torch.stack([g(acts[j]) for j in range(t)])))
        for a, net in enumerate(reverse):
            add(f"reverse#{a}", run_chain([(net, k, n)], acts))
            add(f"reverse-frozen#{a}", run_chain([(row.private, k, m_end), (net, m_end, n)], acts))
    teacher = [held.teacher[i, -1, 0] for i in range(s)]
    for a, per_order in searched.items():  # the key-search attacker: the best order, by the truth
        corr = [np.mean([im.correlation(img, tt) for img, tt in zip(imgs, teacher, strict=True)])
                for imgs in per_order]
        outs[f"reverse-keysearch#{a}"] = per_order[int(np.argmax(corr))]
    return outs


def _row_result(label: str, run: str | None, outs: dict[str, list[np.ndarray]],
                teacher: list[np.ndarray]) -> NetworkRow:
    """The row's scores (its verdicts come from :func:`_verdicts`, against the vanilla row)."""
    scored = {name: image_scores(imgs, teacher) for name, imgs in outs.items()}
    legitimate = scored.pop("legitimate")
    keys = {n.removeprefix("key:"): scored.pop(n) for n in list(scored) if n.startswith("key:")}
    strongest: dict[str, StrongestAttack] = {}
    for attack, prefix in (("swap", "swap@"), ("inversion", "inversion#"), ("reverse", "reverse")):
        cands = {n: v for n, v in scored.items() if n.startswith(prefix)}
        if not cands:  # not run (--attacks)
            continue
        best = max(cands, key=lambda n: cands[n].corr)
        mean_mae = float(np.mean([v.mae for v in cands.values()])) if attack == "swap" else None
        strongest[attack] = StrongestAttack(**dataclasses.asdict(cands[best]), best=best, mean_mae=mean_mae)
    return NetworkRow(row=label, run=run, legitimate=legitimate, details=scored, wrong_key=keys or None,
                      inversion=strongest.get("inversion"), swap=strongest.get("swap"),
                      reverse=strongest.get("reverse"))


def _label(conf: dict[str, Any]) -> str:
    """A run's row label from its ``config.yaml`` (its ablation, and its grouped middle)."""
    cfg = conf["retrain"]
    adv, wm = bool(cfg.get("adv", True)), bool(cfg.get("watermark", True))
    label = {(True, True): "full", (False, True): "w/o adversarial loss",
             (True, False): "w/o watermark", (False, False): "vanilla retraining"}[(adv, wm)]
    groups = int(cfg.get("middle_groups", 1))
    return label + (f", {groups}-group middle" if groups > 1 else "")


def audit_network(runs: list[Path], public_scenes: list[Path], *, base: Path | None = None,
                  cfg: AttackConfig | None = None, work: Path | None = None,
                  figures: Path | None = None, show_progress: bool | None = None,
                  allow_unsafe: bool = False, save_attackers: Path | None = None) -> NetworkAuditResult:
    """The attacks against the public base (``vanilla``) and every run; returns the table.

    ``save_attackers``: also write each row's strongest reverse-engineering network there
    (``<row>-reverse.safetensors``, float16: the attacker's front, fine-tuned middle and rear,
    with the attack's settings and scores in its header), to look at or to replay its views. It
    holds nothing of the device: its front and rear were trained from random init on public
    data, its middle started from the server bundle's."""
    cfg = cfg or AttackConfig()
    if not runs:
        raise EvtoolError("give at least one retrain run")
    missing = [str(p) for p in public_scenes if not Path(p).exists()]
    if missing:
        raise EvtoolError(f"public scene not found: {', '.join(missing)}")
    t0 = time.perf_counter()
    confs = [load_run_config(r) for r in runs]
    scene = Path(confs[0]["scene"])
    base = base or Path(confs[0]["base"])
    for r, c in zip(runs, confs, strict=True):
        if Path(c["scene"]) != scene or Path(c["base"]) != Path(base):
            raise EvtoolError(f"{r}: trained on {c['scene']} from {c['base']}; every run of one "
                              f"audit must share the room ({scene}) and the base ({base})")
    denoise = {BlockSpec.from_manifest(c["blocks"]).denoise_us if c.get("blocks") else None
               for c in confs}
    if len(denoise) > 1:
        raise EvtoolError("every run of one audit must see the same events: their "
                          f"background-activity filters differ ({sorted(map(str, denoise))})")
    denoise_us = denoise.pop()
    public, _ = load_checkpoint(base, allow_unsafe=allow_unsafe)
    public.eval()
    for p in public.parameters():
        p.requires_grad_(False)
    split_kj = tuple(confs[0]["retrain"].get("split") or DEFAULT_SPLIT)
    split = make_split(public, int(split_kj[0]), int(split_kj[1]))
    frac = cfg.reference_fraction or float(confs[0]["retrain"].get("reference_fraction",
                                                                   PROTOCOL.reference_fraction))
    unroll = int(confs[0]["retrain"].get("unroll", 10))
    held = scene_sequences(scene, public, unroll, start_fraction=frac,
                           max_sequences=cfg.held_out_blocks, denoise_us=denoise_us)
    pub_data = Sequences(np.zeros(0), np.zeros(0))  # the swap trains nothing: no public data
    if {"inversion", "reverse"} & set(cfg.attacks):
        pub = [scene_sequences(p, public, cfg.windows, denoise_us=denoise_us) for p in public_scenes]
        pub_data = Sequences(np.concatenate([p.voxels for p in pub]),
                             np.concatenate([p.teacher for p in pub]))
    teacher = [held.teacher[i, -1, 0] for i in range(len(held.teacher))]
    const = im.best_constant_image(np.stack(teacher))
    reference = References(constant=image_scores([const] * len(teacher), teacher))
    inversion = [train_inversion(public, split, pub_data, cfg, seed, show_progress)
                 for seed in range(cfg.seeds)] if "inversion" in cfg.attacks else []
    rows_in = [Row("vanilla (public base, no protection)", public, None, None)]
    labels = [_label(c) for c in confs]
    for r, label in zip(runs, labels, strict=True):
        model, _ = load_run(r, allow_unsafe=allow_unsafe)
        if labels.count(label) > 1:  # two runs of one ablation: name them
            label = f"{label} ({Path(r).name})"
        groups = int(load_run_config(r)["retrain"].get("middle_groups", 1))
        rows_in.append(Row(label, model.eval(), load_run_watermark(r), str(r), groups))
    table = []
    for row in rows_in:
        reverse = [train_reverse(public, row.private, split, pub_data, cfg, 1000 + seed, show_progress)
                   for seed in range(cfg.seeds)] if "reverse" in cfg.attacks else []
        keyless = [train_reverse(public, row.private, split, pub_data, cfg, 2000 + seed, show_progress,
                                 random_keys=row.groups)
                   for seed in range(cfg.seeds)] if "reverse" in cfg.attacks and row.groups > 1 else []
        outs = _attack_images(row, public, split, held, inversion, reverse, "swap" in cfg.attacks,
                              keyless)
        res = _row_result(row.label, row.run, outs, teacher)
        if save_attackers is not None and reverse:
            res = dataclasses.replace(res, attacker=str(_save_attacker(Path(save_attackers), row.label,
                                                                       reverse, res, cfg, split_kj)))
        table.append(res)
        if figures is not None:
            _save_examples(Path(figures), row.label, outs, teacher, const)
    result = NetworkAuditResult(
        scene=str(scene), base=str(base), public_scenes=[str(p) for p in public_scenes],
        split=[int(v) for v in split_kj], held_out_blocks=len(teacher), reference=reference,
        attack=cfg, rows=_verdicts(table, reference.constant), seconds=round(time.perf_counter() - t0, 1))
    if work is not None:
        Path(work).mkdir(parents=True, exist_ok=True)
        (Path(work) / "audit_network.json").write_text(json.dumps(result.to_json(), indent=2))
    return result


def _slug(label: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in label)[:40]


def _save_attacker(folder: Path, label: str, reverse: list[E2VIDRecurrent], res: NetworkRow,
                   cfg: AttackConfig, split: tuple[int, ...]) -> Path:
    """The reverse-engineering network of the strongest attacker seed (by correlation)."""
    from toolkit.models.checkpoint import save_checkpoint

    assert res.reverse is not None
    best = res.reverse.best  # "reverse#i" or "reverse-frozen#i"
    net = reverse[int(best.rsplit("#", 1)[1])]
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{_slug(label)}-reverse.safetensors"
    save_checkpoint(net, path, extra={"kind": "reverse-engineering attacker", "row": label,
                                      "decode": "own middle and rear" if best.startswith("reverse#")
                                      else "the server's middle, own rear",
                                      "split": list(split), "scores": to_json(res.reverse),
                                      "attack": dataclasses.asdict(cfg)}, half=True)
    return path


def recovers_view(scores: ImageScores, const: ImageScores) -> bool:
    """An output shows the view when it is closer than the constant image or correlates
    ``CORRELATION_LIMIT`` or more with F_Θ(E) (the audit's rule for an attack that works)."""
    return scores.mae < const.mae or scores.corr >= CORRELATION_LIMIT


def _verdicts(table: list[NetworkRow], const: ImageScores) -> list[NetworkRow]:
    """Each row with its verdicts: which attacks are validated (each beats the constant image on
    the vanilla row, the first), and whether its protection is effective, with the reasons."""
    vanilla = table[0].attacks()
    run = [a for a in ("swap", "inversion", "reverse") if a in vanilla]
    validated: dict[str, bool] = {a: vanilla[a].mae < const.mae and vanilla[a].corr > CORRELATION_LIMIT
                                  for a in run}
    out = []
    for row in table:
        reasons = []
        if row.legitimate.mae > LEGIT_LIMIT * const.mae:
            reasons.append(f"the legitimate output is not useful (MAE {row.legitimate.mae:.3f} "
                           f"> {LEGIT_LIMIT} x constant {const.mae:.3f})")
        attacks = row.attacks()
        for a in run:
            x = attacks[a]
            if recovers_view(x, const):
                reasons.append(f"{a} recovers the view (MAE {x.mae:.3f}, corr {x.corr:.2f})")
            elif not validated[a]:
                reasons.append(f"{a} fails here but also failed on the unprotected base: not shown "
                               "to be a working attack")
        if len(run) < 3:
            reasons.append(f"only {', '.join(run)} run: not a full audit")
        keys = row.wrong_key or {}
        out.append(dataclasses.replace(
            row, validated=validated, effective=not reasons, why_not=reasons,
            # each judged as an attack is: Θ' needs its own key when every wrong one fails
            needs_own_watermark=(not any(recovers_view(keys[k], const) for k in ("fresh", "shifted"))
                                 if "fresh" in keys else None),
            # a grouped middle: does the rear need the device's group order?
            needs_own_order=not recovers_view(keys["order"], const) if "order" in keys else None))
    return out


def _save_examples(folder: Path, label: str, outs: dict[str, list[np.ndarray]],
                   teacher: list[np.ndarray], const: np.ndarray) -> None:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    names = ["legitimate"] + sorted(n for n in outs if n != "legitimate")
    i = len(teacher) // 2
    tiles = [teacher[i], const] + [np.clip(outs[n][i], 0, 1) for n in names]
    row = np.concatenate([np.pad(x, 2, constant_values=1.0) for x in tiles], axis=1)
    slug = _slug(label)
    cv2.imwrite(str(folder / f"attacks_{slug}.png"), np.clip(np.rint(row * 255), 0, 255).astype(np.uint8))
    (folder / f"attacks_{slug}.txt").write_text(
        "left to right: F_Θ(E), best constant image, " + ", ".join(names) + "\n")


@dataclass(frozen=True)
class Replay:
    """:func:`replay`'s scores (each attack with the audit's verdict) and one block's images."""

    blocks: int
    constant: ImageScores
    legitimate: ImageScores
    swap: StrongestAttack
    reverse: StrongestAttack
    swap_recovers_view: bool
    reverse_recovers_view: bool
    wrong_key: dict[str, ImageScores] | None
    views: dict[str, np.ndarray]


@torch.no_grad()
def replay(run: Path, attacker: Path, *, scene: Path | None = None, blocks: int = 8,
           allow_unsafe: bool = False) -> Replay:
    """A run and a saved reverse-engineering attacker (``audit network --save-attackers``) on
    held-out blocks of the run's room (``scene`` overrides where the room is), without training
    anything: MAE / SSIM / correlation to F_Θ(E) of the legitimate output, the weight swap at
    its strongest cut, the attacker's decoding and the best constant image, as the audit scores
    them, and one block's images of each (the demo report's figure)."""
    conf = load_run_config(run)
    public, _ = load_checkpoint(Path(conf["base"]), allow_unsafe=allow_unsafe)
    public.eval()
    private, _ = load_run(run, allow_unsafe=allow_unsafe)
    attack_net, _ = load_checkpoint(attacker, allow_unsafe=allow_unsafe)
    split = make_split(public, *(int(v) for v in conf["retrain"].get("split") or DEFAULT_SPLIT))
    denoise = BlockSpec.from_manifest(conf["blocks"]).denoise_us if conf.get("blocks") else None
    held = scene_sequences(Path(scene or conf["scene"]), public, int(conf["retrain"].get("unroll", 10)),
                           start_fraction=float(conf["retrain"].get("reference_fraction",
                                                                    PROTOCOL.reference_fraction)),
                           max_sequences=blocks, denoise_us=denoise)
    teacher = [held.teacher[i, -1, 0] for i in range(len(held.teacher))]
    const = im.best_constant_image(np.stack(teacher))
    row = Row("full", private.eval(), load_run_watermark(run), str(run))
    outs = _attack_images(row, public, split, held, [], [attack_net.eval()], swap=True)
    res = _row_result(row.label, row.run, outs, teacher)
    assert res.swap is not None and res.reverse is not None
    i = len(teacher) // 2
    views = {"public network F_Θ(E)": teacher[i], "best constant image": const,
             "private network (the user's)": outs["legitimate"][i],
             f"weight swap ({res.swap.best.removeprefix('swap@')})": outs[res.swap.best][i],
             "reverse engineering (the server's own decoder)": outs[res.reverse.best][i]}
    constant = image_scores([const] * len(teacher), teacher)
    return Replay(blocks=len(teacher), constant=constant, legitimate=res.legitimate, swap=res.swap,
                  reverse=res.reverse, swap_recovers_view=recovers_view(res.swap, constant),
                  reverse_recovers_view=recovers_view(res.reverse, constant), wrong_key=res.wrong_key,
                  views={k: np.clip(v, 0, 1) for k, v in views.items()})
