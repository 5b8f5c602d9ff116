"""``evtool audit network``'s attacker settings (:class:`AttackConfig`, its presets), light to
import: the command line and the audit's result type read them without torch."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from runtime.errors import EvtoolError
from toolkit.config import from_preset

ATTACKS = ("inversion", "swap", "reverse")


@dataclass(frozen=True)
class AttackConfig:
    inversion_steps: int = 600
    reverse_steps: int = 600
    crop: int = 64
    batch_size: int = 2
    windows: int = 10  # windows per training sequence (a block)
    lr: float = 1e-3
    middle_lr: float = 1e-4  # fine-tuning of F²_Θ' in the reverse-engineering attack
    seeds: int = 1  # attacker seeds: every attack is trained this many times, the strongest kept
    held_out_blocks: int = 24  # held-out room blocks scored (evenly spaced)
    reference_fraction: float | None = None  # None: the run's (the room's training part)
    # std of the attacker's own noise on its training voxels in reverse engineering (0: the
    # paper's attacker, without a watermark); one who knows the recipe adds N(0, σ²) like it
    attacker_noise: float = 0.0
    attacks: tuple[str, ...] = ("inversion", "swap", "reverse")  # which to run (ATTACKS)


ATTACK_PRESETS: dict[str, AttackConfig] = {
    "quick": AttackConfig(),
    "tiny": AttackConfig(inversion_steps=200, reverse_steps=60, crop=32, windows=4,
                         held_out_blocks=6),
}


def attack_config(preset: str, **overrides: Any) -> AttackConfig:
    cfg = from_preset(ATTACK_PRESETS, preset, overrides, "attack")
    unknown = [a for a in cfg.attacks if a not in ATTACKS]
    if unknown or not cfg.attacks:
        raise EvtoolError(f"unknown attack {unknown[0] if unknown else '(none)'!r} (choose from "
                          f"{', '.join(ATTACKS)})")
    return cfg
