"""The private retrain's recipe (:class:`RetrainConfig`), its presets and their checks: light
to import (no torch), so ``evtool retrain`` derives its options from the fields."""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.device.denoise import AUTO, resolve_denoise
from runtime.device.windows import DEFAULT_UNROLL
from runtime.errors import EvtoolError
from runtime.outputs import read_yaml_mapping
from toolkit.choices import DEFAULT_SPLIT
from toolkit.config import cli_option, from_preset
from toolkit.eval.protocol import PROTOCOL
from toolkit.records import RecordError, value_of

__all__ = ["ADV_CUTS", "RETRAIN_PRESETS", "RetrainConfig", "read_retrain_settings", "retrain_config"]


@dataclass(frozen=True)
class RetrainConfig:
    """One private retrain's recipe. A field with ``cli_option`` metadata is also an option of
    ``evtool retrain`` (its flag, help and bound come from here; None there keeps the preset's)."""

    epochs: int = field(default=10, metadata=cli_option(
        "Epochs over the room's sequences (--steps, when given, sets them).", min=1))
    steps: int | None = field(default=None, metadata=cli_option(
        "Optimizer steps (sets the epochs).", min=1))
    lr: float = field(default=1e-4, metadata=cli_option("Learning rate (Adam)."))
    batch_size: int = field(default=2, metadata=cli_option("Sequences per step.", min=1))
    adv_weight: float = field(default=1.0, metadata=cli_option(
        "Weight of the adversarial Sobel loss against weight swapping."))
    # the reconstruction loss alone first: from the start L_adv stalls it (docs/privacy.md)
    adv_start: float = field(default=0.0, metadata=cli_option(
        "Fraction of the steps before the adversarial loss starts."))
    # "ends": the paper's two swaps (public middle and rear, public rear; the dataclass default,
    # so "paper" is the paper's); "every" (quick's): also, each step, one cut inside the middle
    # drawn at random: the private middle up to it, public layers after it, no device head skip,
    # as the audit's swap
    adv_cuts: str = field(default="ends", metadata=cli_option(
        "Swaps the adversarial loss penalises: ends (the paper's two) | every (also one random "
        "cut inside the middle per step; quick's default; docs/privacy.md)."))
    # λ_rev (not in the paper; docs/privacy.md): a rear R_ψ trained alongside on the private
    # middle's output without the device's head skip (the reverse-engineering attacker's
    # decoder, given the room's own data), Θ' penalised by its sharpness or its correlation with
    # F_Θ(E) (rev_loss)
    rev_weight: float = field(default=0.0, metadata=cli_option(
        "Learned-rear term against reverse engineering (0: off; docs/privacy.md).", min=0.0))
    rev_loss: str = field(default="sharpness", metadata=cli_option(
        "What the learned-rear term penalises: sharpness (as L_adv) | corr (squared correlation "
        "with F_Θ(E))."))
    # λ_key (not in the paper; docs/privacy.md): Θ' fed E plus a fresh N(0, std²) draw instead
    # of its own watermark (what an attacker who knows the recipe can add), from the first step.
    # Without it a trained Θ' gives the same output whatever noise it gets.
    key_weight: float = field(default=0.0, metadata=cli_option(
        "Wrong-key term: penalise the output's correlation with F_Θ(E) under a fresh watermark "
        "draw (0: off; docs/privacy.md).", min=0.0))
    # toolkit/models/groups.py; the privacy notebook's "A middle with no order of its own"
    middle_groups: int = field(default=1, metadata=cli_option(
        "A middle equivariant to permutations of this many channel groups: its weights cannot "
        "hold the group order, the device's front and rear do (1: off; docs/privacy.md).", min=1))
    # a rear that reads the groups in another order must learn nothing
    group_key_weight: float = field(default=1.0, metadata=cli_option(
        "With --middle-groups: penalise the private rear's correlation with F_Θ(E) when it "
        "reads the groups in a wrong order (default 1).", min=0.0))
    distance: str = field(default="l1ssim", metadata=cli_option(
        "Reconstruction distance: l1ssim | lpips."))
    adv: bool = True  # --no-adv: the ablation
    watermark: bool = True  # --no-watermark: the ablation
    watermark_std: float = field(default=1.0, metadata=cli_option(
        "Watermark N(0, std²) (paper: 1; docs/privacy.md).", min=1e-3))
    split: tuple[int, int] = DEFAULT_SPLIT
    reference_fraction: float = field(default=PROTOCOL.reference_fraction, metadata=cli_option(
        "Part of the recording to train on (default 0.7)."))
    unroll: int = DEFAULT_UNROLL
    # None: unroll, no overlap
    stride: int | None = field(default=None, metadata=cli_option(
        "Windows between training sequences (overlap; default: the preset's).", min=1))
    # the background-activity filter's dt on the room's events (runtime/device/denoise.py; None
    # or 0: off; "auto": decided on the room's events when the run starts, the config then holds
    # the choice and config.yaml's ``denoise_auto`` the measure); recorded in the run's block
    # settings, so the exported device runs it too
    denoise_us: int | str | None = None
    crop: int | None = field(default=None, metadata=cli_option(
        "Random square crops (pixels; default: whole frames).", min=8))
    max_sequences: int | None = field(default=None, metadata=cli_option(
        "Use at most this many training sequences.", min=1))
    init: str = field(default="random", metadata=cli_option("random (paper) | public (start from Θ)."))
    warmup_steps: int = 0
    schedule: str = "constant"  # constant | cosine (to lr_min_ratio·lr at the last step)
    lr_min_ratio: float = 0.05
    grad_clip: float | None = None
    seed: int | None = field(default=None, metadata=cli_option(
        "Seed for order and crops (the watermark stays secret: os.urandom)."))
    test_watermark_seed: int | None = None  # tests only: a reproducible, NOT secret watermark
    device: str = field(default="cpu", metadata=cli_option("cpu | cuda"))


ADV_CUTS = ("ends", "every")

RETRAIN_PRESETS: dict[str, RetrainConfig] = {
    # the default: 32 minutes measured alone on this 2-core CPU, 30 s room at 240x180 (docs/privacy.md):
    # 64 px random crops, Adam 1e-3 with warm-up and cosine decay, 2000 steps (1000 leave the
    # legitimate output at 0.62x the constant image, 2000 at 0.42x), the adversarial loss from step
    # 1200 on (from the start it stalls the reconstruction: docs/privacy.md), at every swap cut
    # (the paper's two ends leave a dark room's interior cuts open; 39 minutes alone for the
    # normal room with every cut)
    "quick": RetrainConfig(steps=2000, lr=1e-3, batch_size=2, crop=64, warmup_steps=20,
                           schedule="cosine", grad_clip=1.0, adv_start=0.6, adv_cuts="every"),
    "paper": RetrainConfig(),  # Adam 1e-4, batch 2, 10 epochs (paper, Appendix C)
    "tiny": RetrainConfig(epochs=10, lr=1e-3, batch_size=2, unroll=4, crop=32, max_sequences=8),
}


def read_retrain_settings(path: Path) -> dict[str, Any]:
    """``evtool retrain --config FILE``: RetrainConfig's fields from a YAML mapping, or from a
    run's ``config.yaml`` (its ``retrain`` section: the run's whole recipe), each checked against
    its field's type; an unknown name is an error."""
    data = read_yaml_mapping(Path(path), f"{path}: no such settings file", "retrain settings")
    if isinstance(data.get("retrain"), dict):  # a run's config.yaml
        data = data["retrain"]
    hints = typing.get_type_hints(RetrainConfig)
    unknown = sorted(set(map(str, data)) - set(hints))
    if unknown:
        raise EvtoolError(f"{path}: unknown retrain settings {', '.join(unknown[:5])} (the names are "
                          "RetrainConfig's fields, as a run's config.yaml holds them)")
    try:
        return {k: value_of(hints[k], v, f"{path}: {k}") for k, v in data.items()}
    except RecordError as e:
        raise EvtoolError(str(e)) from None


def retrain_config(preset: str, settings: Mapping[str, Any] | None = None, **overrides: Any
                   ) -> RetrainConfig:
    """The preset's recipe, then ``settings`` (a settings file's: every value, None too), then
    the non-None ``overrides`` (the command line's), checked."""
    presets = RETRAIN_PRESETS
    if settings and preset in presets:
        presets = {preset: dataclasses.replace(presets[preset], **settings)}
    cfg = from_preset(presets, preset, overrides, "retrain")
    if cfg.distance not in ("l1ssim", "lpips"):
        raise EvtoolError(f"--distance must be l1ssim or lpips, got {cfg.distance!r}")
    if cfg.init not in ("random", "public"):
        raise EvtoolError(f"--init must be random or public, got {cfg.init!r}")
    if cfg.key_weight < 0 or (cfg.key_weight > 0 and not cfg.watermark):
        raise EvtoolError("--key-weight must be >= 0, and needs the watermark (it penalises "
                          "the output under a wrong one)")
    if cfg.adv_cuts not in ADV_CUTS:
        raise EvtoolError(f"--adv-cuts must be one of {', '.join(ADV_CUTS)}, got {cfg.adv_cuts!r}")
    if cfg.rev_loss not in ("sharpness", "corr"):
        raise EvtoolError(f"--rev-loss must be sharpness or corr, got {cfg.rev_loss!r}")
    if cfg.middle_groups < 1 or cfg.group_key_weight < 0:
        raise EvtoolError("--middle-groups must be >= 1 and --group-key-weight >= 0")
    if cfg.schedule not in ("constant", "cosine"):
        raise EvtoolError(f"the learning-rate schedule must be constant or cosine, got {cfg.schedule!r}")
    if not 0 <= cfg.adv_start < 1:
        raise EvtoolError("adv_start is the fraction of steps before the adversarial loss, in [0, 1)")
    if not 0 < cfg.reference_fraction <= 1:
        raise EvtoolError("the reference fraction must be in (0, 1]")
    if cfg.stride is not None and cfg.stride < 1:
        raise EvtoolError("the sequence stride must be >= 1 window")
    if cfg.denoise_us != AUTO:
        resolve_denoise(cfg.denoise_us)  # a bad dt fails here; retrain() resolves it (0: off)
    return cfg


