"""``evtool audit frontier``: what the server recovers at each split, with and without noise on
the features the device sends, next to the device's share of the compute.

Every cell runs the **public** base split at (k, j) (no retraining, so every split `evtool
plan` offers can be measured in minutes), with fresh Gaussian noise of ``σ`` times the sent
tensor's own standard deviation (measured on the public scenes) added to the front's output
every window. The device keeps the skips its front produces (``plan``'s "device skips"): the
rear adds them back, the server never gets them. Scored on the held-out blocks of a room, as
``evtool audit network`` scores them (MAE / SSIM / correlation to F_Θ(E) of the last window of
each block, next to the best constant image):

- ``legitimate``: the device's image (the public rear with its own skips, on the noisy middle
  output);
- ``server rear``: what the server computes with the public weights it holds: the public rear
  on its own middle output, without the device's skips (the swap of an unprotected network);
- ``trained rear``: the public rear fine-tuned by the server on public scenes to read the noisy
  middle output without the skips (it knows σ and the base): the strongest of the two is the
  cell's attack.

The frontal inversion is not run here: on the public base the server holds the front's own
weights, and the rear it can run is the stronger attack (validated in ``audit network``: 0.98
against 0.96 correlation on the unprotected base). Retrained protections (the paper's recipe,
the grouped middle) are rows of ``evtool audit network``; ``evtool plan --audit`` reads both
JSONs.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from runtime.errors import EvtoolError
from runtime.progress import progress
from toolkit import image_metrics as im
from toolkit.audit.network import (
    LEGIT_LIMIT,
    Sequences,
    image_scores,
    recovers_view,
    scene_sequences,
    training_crops,
)
from toolkit.audit.results import ImageScores, LeakageRow, NetworkAuditResult
from toolkit.eval.protocol import PROTOCOL
from toolkit.models.e2vid import E2VIDRecurrent, Padding
from toolkit.models.split import Split, layers, make_split, part_prefixes, run_layers
from toolkit.records import from_json, to_json
from toolkit.train.losses import l1_ssim

DEFAULT_SPLITS = ((1, 2), (2, 2), (3, 3), (5, 4))
DEFAULT_SIGMAS = (0.0, 1.0, 4.0)


@dataclass(frozen=True)
class FrontierConfig:
    splits: tuple[tuple[int, int], ...] = DEFAULT_SPLITS
    sigmas: tuple[float, ...] = DEFAULT_SIGMAS  # noise std in units of the sent tensor's std
    rear_steps: int = 200  # the server's fine-tuning of the public rear
    crop: int = 64
    batch_size: int = 2
    windows: int = 10
    lr: float = 1e-3
    held_out_blocks: int = 12
    public_blocks: int = 32  # evenly spaced blocks of each public scene the server trains on
    reference_fraction: float = PROTOCOL.reference_fraction
    seed: int = 0


def _front(public: E2VIDRecurrent, split: Split, x: Tensor, st: dict[int, tuple[Tensor, ...]]
           ) -> tuple[Tensor, dict[str, Tensor]]:
    skips: dict[str, Tensor] = {}
    return run_layers(public, *split.bounds("front"), x, st, skips), skips


def sent_std(public: E2VIDRecurrent, split: Split, data: Sequences, n: int = 4) -> float:
    """The standard deviation of what the front sends, over ``n`` public sequences."""
    vals = []
    with torch.no_grad():
        for i in range(min(n, len(data.voxels))):
            st: dict[int, tuple[Tensor, ...]] = {}
            for t in range(data.voxels.shape[1]):
                f, _ = _front(public, split, torch.from_numpy(data.voxels[i, t])[None], st)
                vals.append(float(f.std()))
    return float(np.mean(vals))


class _Chain:
    """The split public network over one sequence, noise on the wire, both readers at once."""

    def __init__(self, public: E2VIDRecurrent, split: Split, noise_std: float,
                 gen: torch.Generator, rear: E2VIDRecurrent | None = None) -> None:
        self.public, self.split, self.noise_std, self.gen = public, split, noise_std, gen
        self.rear = rear
        self.st: dict[str, dict[int, tuple[Tensor, ...]]] = {"dev": {}, "mid": {}, "leg": {}, "srv": {},
                                                             "att": {}}

    def middle(self, x: Tensor) -> tuple[Tensor, dict[str, Tensor], dict[str, Tensor]]:
        """One window: the middle's output (the server's), its skips, the device's skips."""
        f, dev = _front(self.public, self.split, x, self.st["dev"])
        if self.noise_std > 0:
            f = f + self.noise_std * torch.randn(f.shape, generator=self.gen)
        server: dict[str, Tensor] = {}
        m = run_layers(self.public, *self.split.bounds("middle"), f, self.st["mid"], server)
        return m, server, dev

    def images(self, x: Tensor) -> dict[str, Tensor]:
        m, server, dev = self.middle(x)
        lo, hi = self.split.bounds("rear")
        out = {"legitimate": run_layers(self.public, lo, hi, m, self.st["leg"], {**server, **dev}),
               "server rear": run_layers(self.public, lo, hi, m, self.st["srv"], dict(server))}
        if self.rear is not None:
            out["trained rear"] = run_layers(self.rear, lo, hi, m, self.st["att"], dict(server))
        return out


def train_server_rear(public: E2VIDRecurrent, split: Split, data: Sequences, noise_std: float,
                      cfg: FrontierConfig, show_progress: bool | None = None) -> E2VIDRecurrent:
    """The public rear fine-tuned on public scenes to read the noisy middle output without the
    device's skips (the server knows the base and σ)."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    net = copy.deepcopy(public)
    rear = part_prefixes(public, split, "rear")
    params = [p for n, p in net.named_parameters() if n.startswith(rear)]
    for n, p in net.named_parameters():
        p.requires_grad_(n.startswith(rear))
    opt = torch.optim.Adam(params, lr=cfg.lr)
    lo, hi = split.bounds("rear")
    with progress(f"frontier: server rear at {split.k},{split.j}", total=cfg.rear_steps, unit="steps",
                  enabled=show_progress) as bar:
        for _ in range(cfg.rear_steps):
            vox, tea = training_crops(data, rng, cfg.batch_size, cfg.crop, cfg.windows)
            chain = _Chain(public, split, noise_std, gen)
            st: dict[int, tuple[Tensor, ...]] = {}
            loss = vox.new_zeros(())
            for t in range(vox.shape[0]):
                with torch.no_grad():
                    m, server, _ = chain.middle(vox[t])
                loss = loss + l1_ssim(run_layers(net, lo, hi, m, st, dict(server)), tea[t])
            opt.zero_grad()
            (loss / vox.shape[0]).backward()
            opt.step()
            bar.advance(1)
    for p in net.parameters():
        p.requires_grad_(False)
    return net.eval()


def device_share(model: E2VIDRecurrent, width: int, height: int, unroll: int) -> dict[tuple[int, int], float]:
    """(k, j) -> the device's share of the full network's MACs per block (``evtool plan``'s)."""
    from export.plan import plan

    return {(r["k"], r["j"]): r["device_macs_block"] / (unroll * r["full_macs_window"])
            for r in plan(model, width, height, unroll)}


@torch.no_grad()
def _cell_images(public: E2VIDRecurrent, split: Split, held: Sequences, noise_std: float,
                 rear: E2VIDRecurrent, seed: int) -> dict[str, list[np.ndarray]]:
    s, t, b, h, w = held.voxels.shape
    pad = Padding.for_size(w, h, public.cfg.pad_multiple)
    gen = torch.Generator().manual_seed(seed + 1)
    outs: dict[str, list[np.ndarray]] = {}
    for i in range(s):
        chain = _Chain(public, split, noise_std, gen, rear)
        x = pad.pad(torch.from_numpy(held.voxels[i]))
        imgs: dict[str, Tensor] = {}
        for k in range(t):
            imgs = chain.images(x[k:k + 1])
        for name, img in imgs.items():
            outs.setdefault(name, []).append(pad.crop(img)[0, 0].numpy())
    return outs


def frontier(scene: Path, public_scenes: list[Path], public: E2VIDRecurrent,
             cfg: FrontierConfig | None = None, show_progress: bool | None = None,
             on_cell: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """One cell per (split, σ): the legitimate output, the server's two readers, the device's
    share of the compute, and the verdict (the audit's rules). ``on_cell`` gets the result so
    far after every cell (the CLI writes it to ``--json``, so an interrupted run keeps its cells)."""
    cfg = cfg or FrontierConfig()
    missing = [str(p) for p in [scene, *public_scenes] if not Path(p).exists()]
    if missing:
        raise EvtoolError(f"scene not found: {', '.join(missing)}")
    if not public_scenes:
        raise EvtoolError("give at least one public scene (--public) for the server's rear")
    if any(s < 0 for s in cfg.sigmas):
        raise EvtoolError("noise scales must be >= 0")
    if any(k == 0 for k, _ in cfg.splits):
        raise EvtoolError("k = 0 sends the voxels themselves: nothing to measure")
    splits = [make_split(public, k, j) for k, j in cfg.splits]
    t0 = time.perf_counter()
    held = scene_sequences(Path(scene), public, cfg.windows, start_fraction=cfg.reference_fraction,
                           max_sequences=cfg.held_out_blocks)
    pub = [scene_sequences(Path(p), public, cfg.windows, max_sequences=cfg.public_blocks)
           for p in public_scenes]
    data = Sequences(np.concatenate([p.voxels for p in pub]), np.concatenate([p.teacher for p in pub]))
    teacher = [held.teacher[i, -1, 0] for i in range(len(held.teacher))]
    const = image_scores([im.best_constant_image(np.stack(teacher))] * len(teacher), teacher)
    h, w = held.voxels.shape[-2:]
    share = device_share(public, w, h, cfg.windows)
    cells: list[dict[str, Any]] = []

    def result() -> dict[str, Any]:
        return {"scene": str(scene), "public_scenes": [str(p) for p in public_scenes],
                "held_out_blocks": len(teacher), "reference": {"constant": to_json(const)},
                "config": {**cfg.__dict__, "splits": [list(s) for s in cfg.splits],
                           "sigmas": list(cfg.sigmas)},
                "cells": cells, "seconds": round(time.perf_counter() - t0, 1),
                "complete": len(cells) == len(splits) * len(cfg.sigmas)}

    for sp in splits:
        std = sent_std(public, sp, data)
        for sigma in cfg.sigmas:
            rear = train_server_rear(public, sp, data, sigma * std, cfg, show_progress)
            outs = _cell_images(public, sp, held, sigma * std, rear, cfg.seed)
            scored = {n: image_scores(v, teacher) for n, v in outs.items()}
            legit = scored.pop("legitimate")
            best = max(scored, key=lambda n: scored[n].corr)
            strongest = scored[best]
            recovers = recovers_view(strongest, const)
            cells.append({
                "split": [sp.k, sp.j], "protection": "none" if sigma == 0 else f"noise {sigma:g}x",
                "sigma": sigma, "sent_std": std, "device_share": share[(sp.k, sp.j)],
                "server_sees": f"{layers(public)[sp.k - 1].name} activations",
                "device_skips": list(sp.device_skips), "legitimate": to_json(legit),
                "attacks": {n: to_json(v) for n, v in scored.items()},
                "strongest": {**to_json(strongest), "attack": best},
                "legit_useful": legit.mae <= LEGIT_LIMIT * const.mae,
                "attack_recovers_view": recovers})
            if on_cell is not None:
                on_cell(result())
    return result()


# ---- reading measured leakage next to the cost (evtool plan --audit) -------------------------


def leakage_rows(result: dict[str, Any]) -> list[LeakageRow]:
    """A frontier JSON or an ``audit network`` JSON as rows of (split, protection, legitimate,
    strongest attack): what ``evtool plan --audit`` prints next to each split (an audit JSON is
    read as its type: a field missing or mistyped is an error naming it)."""
    if not isinstance(result, dict) or "constant" not in result.get("reference", {}):
        raise EvtoolError("not an audit JSON (evtool audit network --json or audit frontier --json)")
    const = from_json(ImageScores, result["reference"]["constant"], "reference.constant")
    out = []
    if "cells" in result:
        for i, c in enumerate(result["cells"]):
            strongest = {k: v for k, v in c["strongest"].items() if k != "attack"}
            legit = from_json(ImageScores, c["legitimate"], f"cells[{i}].legitimate")
            out.append(LeakageRow(split=(int(c["split"][0]), int(c["split"][1])), protection=c["protection"],
                                  legitimate=legit, attack=c["strongest"]["attack"],
                                  scores=from_json(ImageScores, strongest, f"cells[{i}].strongest"),
                                  constant=const))
        return out
    if "rows" not in result or "split" not in result:
        raise EvtoolError("not an audit JSON (evtool audit network --json or audit frontier --json)")
    audit = NetworkAuditResult.from_json(result)
    k, j = audit.split
    for r in audit.rows:
        cands = r.attacks()
        if not cands:
            continue
        best = max(cands, key=lambda a: cands[a].corr)
        s = cands[best]
        out.append(LeakageRow(split=(k, j), protection=r.row, legitimate=r.legitimate,
                              attack=f"{best} ({s.best or best})",
                              scores=ImageScores(s.mae, s.ssim, s.corr), constant=const))
    return out


def plot(result: dict[str, Any], path: Path, extra: list[LeakageRow] | None = None) -> Path:
    """The frontier as a figure: the device's share of the compute against what the strongest
    attack recovers (correlation with F_Θ(E)), one marker per protection, each labelled with the
    legitimate output's MAE as a multiple of the constant image's; ``extra`` rows (from
    :func:`leakage_rows` of ``audit network`` JSONs, with a ``device_share``) join it."""
    try:
        import matplotlib
    except ImportError:
        raise EvtoolError("the frontier figure needs matplotlib: "
                          "pip install 'evtool-privloc[report]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    const = result["reference"]["constant"]["mae"]
    fig, ax = plt.subplots(figsize=(7.5, 4.6))
    def label(split: list[int], protection: str, legit_mae: float) -> str:
        return f"{split[0]},{split[1]} {protection}\nlegit {legit_mae / const:.2f}x"

    colour = {s: f"C{i}" for i, s in enumerate(sorted({c["sigma"] for c in result["cells"]}))}
    for c in result["cells"]:
        x, y = 100 * c["device_share"], c["strongest"]["corr"]
        ax.scatter(x, y, marker="o" if c["sigma"] == 0 else "s", s=40, c=colour[c["sigma"]])
        ax.annotate(label(c["split"], c["protection"], c["legitimate"]["mae"]), (x, y), fontsize=6,
                    xytext=(3, 2), textcoords="offset points")
    for r in extra or []:
        x, y = 100 * r.device_share, r.scores.corr
        ax.scatter(x, y, marker="*", s=90, c="k")
        ax.annotate(label(list(r.split), r.protection, r.legitimate.mae), (x, y), fontsize=6,
                    xytext=(3, -12), textcoords="offset points")
    ax.axhline(0.3, ls="--", c="gray", lw=0.8)
    ax.axvline(15, ls=":", c="gray", lw=0.8)
    ax.text(15.5, 0.02, "15% of the network", fontsize=7, color="gray")
    ax.text(0.5, 0.31, "goal: correlation <= 0.3", fontsize=7, color="gray")
    ax.set_xlabel("device share of the network's compute per block (%)")
    ax.set_ylabel("strongest attack: correlation with F_Θ(E)")
    ax.set_title("What the server recovers, by split and protection (legit: MAE / constant image's)",
                 fontsize=9)
    ax.set_ylim(-0.05, 1.05)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
