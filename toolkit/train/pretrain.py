"""``evtool pretrain``: train the public base network Θ from simulated data (E2VID's recipe).

Data: a pool of random training sequences (:mod:`toolkit.simulator.training`), each a fresh
random room, trajectory, sensor and illumination; every step trains on ``batch_size`` random
64x64 crops (random flips) of pool sequences, then replaces ``refresh`` pool entries with new
sequences. Loss: L1 + (1 - SSIM) against the sharp frame at each window's end, summed over the
windows of a sequence with truncated back-propagation through the whole sequence (state reset
at the sequence start, as at a block start). Adam with a cosine decay from ``lr`` to ``lr_min``.
``init`` starts from a trained base's weights (a fine-tune, e.g. onto ``low_light_share``'s
low-light sequences) instead of random ones.

The run directory holds ``config.yaml``, ``model.safetensors`` (latest weights),
``train_state.pt`` (optimizer, step, RNG states, pool seeds: ``--resume`` rebuilds the same
pool), and ``log.jsonl``. Ctrl-C saves a usable checkpoint first.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from runtime.errors import EvtoolError
from runtime.progress import progress
from toolkit.config import from_preset
from toolkit.models.checkpoint import RUN_MODEL, load_checkpoint, save_checkpoint
from toolkit.models.e2vid import PRESETS, E2VIDRecurrent
from toolkit.simulator.training import training_sequence
from toolkit.train.losses import l1_ssim
from toolkit.train.stopping import terminate_as_interrupt


@dataclass(frozen=True)
class PretrainConfig:
    model: str = "small"  # architecture preset: tiny | small | e2vid
    steps: int = 3000
    batch_size: int = 4
    num_windows: int = 8
    crop: int = 64
    lr: float = 1e-3
    lr_min: float = 1e-4
    seed: int = 0
    pool: int = 24
    refresh_every: int = 2  # steps between two new pool sequences
    sim_width: int = 128
    sim_height: int = 96
    checkpoint_every: int = 100
    device: str = "cpu"
    minutes: float | None = None  # stop (and save) after this wall time
    low_light_share: float = 0.0  # share of sequences seen by the low-light DVS (training.py)
    init: str | None = None  # start from this checkpoint's weights instead of random ones


PRETRAIN_PRESETS: dict[str, PretrainConfig] = {
    "tiny": PretrainConfig(model="tiny", steps=12, batch_size=2, num_windows=4, crop=32, pool=2,
                           sim_width=64, sim_height=48, checkpoint_every=4, lr=3e-3,
                           lr_min=1e-3, refresh_every=1000),
    "small": PretrainConfig(),
    "e2vid": PretrainConfig(model="e2vid", batch_size=2),
}


def pretrain_config(preset: str, **overrides: Any) -> PretrainConfig:
    return from_preset(PRETRAIN_PRESETS, preset, overrides, "pretrain")


class _Pool:
    """Training sequences generated from recorded seeds (so a resume rebuilds them)."""

    def __init__(self, cfg: PretrainConfig, seeds: list[int]) -> None:
        self.cfg = cfg
        self.seeds = list(seeds)
        self.items = [self._make(s) for s in self.seeds]

    def _make(self, seed: int) -> tuple[np.ndarray, np.ndarray]:
        c = self.cfg
        return training_sequence(np.random.default_rng(seed), c.sim_width, c.sim_height,
                                 c.num_windows, low_light_share=c.low_light_share)

    def replace(self, i: int, seed: int) -> None:
        self.seeds[i] = seed
        self.items[i] = self._make(seed)


def _batch(pool: _Pool, rng: np.random.Generator, cfg: PretrainConfig
           ) -> tuple[torch.Tensor, torch.Tensor]:
    vs, fs = [], []
    for i in rng.integers(0, len(pool.items), cfg.batch_size):
        v, f = pool.items[int(i)]
        h, w = f.shape[1:]
        y0 = int(rng.integers(0, h - cfg.crop + 1))
        x0 = int(rng.integers(0, w - cfg.crop + 1))
        v = v[:, :, y0:y0 + cfg.crop, x0:x0 + cfg.crop]
        f = f[:, y0:y0 + cfg.crop, x0:x0 + cfg.crop]
        if rng.random() < 0.5:
            v, f = v[..., ::-1], f[..., ::-1]
        if rng.random() < 0.5:
            v, f = v[..., ::-1, :], f[..., ::-1, :]
        vs.append(np.ascontiguousarray(v))
        fs.append(np.ascontiguousarray(f))
    # [T, N, B, h, w] and [T, N, 1, h, w]
    return (torch.from_numpy(np.stack(vs, 1)), torch.from_numpy(np.stack(fs, 1)[:, :, None]))


def sequence_loss(model: E2VIDRecurrent, vox: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    states = None
    loss = vox.new_zeros(())
    for t in range(vox.shape[0]):
        img, states = model(vox[t], states)
        loss = loss + l1_ssim(img, target[t])
    return loss / vox.shape[0]


def _lr(cfg: PretrainConfig, step: int) -> float:
    progress_ = min(step, cfg.steps) / cfg.steps
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * progress_))


def _initial_model(cfg: PretrainConfig) -> E2VIDRecurrent:
    """Random weights, or ``cfg.init``'s (which must have the preset's architecture)."""
    if cfg.init is None:
        return E2VIDRecurrent(PRESETS[cfg.model]).to(cfg.device)
    model, _ = load_checkpoint(cfg.init)
    if model.cfg != PRESETS[cfg.model]:
        raise EvtoolError(f"{cfg.init}: its architecture is not preset {cfg.model!r}'s; "
                          "choose the preset it was trained with")
    return model.to(cfg.device)


def pretrain(out: str | Path, cfg: PretrainConfig, *, resume: bool = False,
             show_progress: bool | None = None) -> Path:
    """Train (or resume) into run directory ``out``; returns the model path."""
    out = Path(out)
    state_path = out / "train_state.pt"
    if out.exists() and (out / "config.yaml").exists() and not resume:
        raise EvtoolError(f"{out} already holds a run; pass --resume to continue it or choose "
                          "another --out")
    if not resume and out.is_dir() and any(out.iterdir()):  # a run writes its files there
        raise EvtoolError(f"{out}: not empty and not a run; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    model = _initial_model(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    step = 0
    seeds = [int(s) for s in rng.integers(0, 2 ** 31, cfg.pool)]
    if resume:
        if not state_path.is_file():
            raise EvtoolError(f"{out}: nothing to resume (no train_state.pt)")
        # the run's own settings win, except how long to go on (steps, minutes)
        saved = yaml.safe_load((out / "config.yaml").read_text())
        cfg = PretrainConfig(**{**saved, "steps": cfg.steps, "minutes": cfg.minutes})
        model = E2VIDRecurrent(PRESETS[cfg.model]).to(cfg.device)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        st = torch.load(state_path, map_location=cfg.device, weights_only=True)
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        step = int(st["step"])
        rng = np.random.default_rng()
        rng.bit_generator.state = json.loads(st["rng"])
        torch.set_rng_state(st["torch_rng"])
        seeds = [int(s) for s in st["pool_seeds"]]
    (out / "config.yaml").write_text(yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False))
    pool = _Pool(cfg, seeds)
    t_start = time.perf_counter()
    log = open(out / "log.jsonl", "a")

    def save() -> None:
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step,
                    "rng": json.dumps(rng.bit_generator.state), "torch_rng": torch.get_rng_state(),
                    "pool_seeds": torch.tensor(pool.seeds)}, state_path)
        save_checkpoint(model, out / RUN_MODEL, extra={"trained_steps": step,
                                                       "pretrain": dataclasses.asdict(cfg)})

    running = None
    try:
        with progress("pretrain", total=cfg.steps, unit="steps", enabled=show_progress,
                      completed=step) as bar, terminate_as_interrupt():
            while step < cfg.steps:
                model.train()
                for g in opt.param_groups:
                    g["lr"] = _lr(cfg, step)
                vox, target = _batch(pool, rng, cfg)
                loss = sequence_loss(model, vox.to(cfg.device), target.to(cfg.device))
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
                opt.step()
                step += 1
                value = loss.item()
                running = value if running is None else 0.95 * running + 0.05 * value
                if step % cfg.refresh_every == 0:
                    pool.replace(int(rng.integers(0, len(pool.items))), int(rng.integers(0, 2 ** 31)))
                bar.advance(1)
                bar.update(info=f"loss {running:.4f}")
                elapsed = time.perf_counter() - t_start
                done = cfg.minutes is not None and elapsed > 60 * cfg.minutes
                if step % cfg.checkpoint_every == 0 or step == cfg.steps or done:
                    log.write(json.dumps({"step": step, "loss": value, "loss_avg": running,
                                          "lr": _lr(cfg, step), "elapsed_s": round(elapsed, 1)}) + "\n")
                    log.flush()
                    save()
                if done:
                    break
    except KeyboardInterrupt:
        save()
        raise
    finally:
        log.close()
    model.eval()
    return out / RUN_MODEL


def publish_base(run: str | Path, out: str | Path, *, name: str, produced_by: str,
                 hardware: str, wall_time_min: float) -> Path:
    """Store a pretrain run's model as a shipped base (models/README.md): float16, with the
    run's provenance (``trained_steps``, ``pretrain`` settings) and how it was made in the
    header."""
    from toolkit.models.checkpoint import load_run

    model, info = load_run(run)
    extra = {**info["extra"], "name": name, "produced_by": produced_by, "hardware": hardware,
             "wall_time_min": wall_time_min}
    return save_checkpoint(model, out, extra=extra, half=True)
