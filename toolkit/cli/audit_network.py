"""evtool audit network: the paper's attacks on a private network."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.audit import audit_app
from toolkit.cli.common import (
    given_options,
    print_rows,
)


@audit_app.command("network")
def audit_network_cmd(
    runs: Annotated[list[Path], typer.Argument(help="Retrain runs of one room (the rows).")],
    public: Annotated[list[Path], typer.Option("--public", help="Public scenes the attacker trains on.")],
    base: Annotated[Path | None, typer.Option(help="Public base (default: the runs').")] = None,
    preset: Annotated[str, typer.Option(help="quick | tiny (attack training budget).")] = "quick",
    seeds: Annotated[int | None, typer.Option(min=1, help="Attacker seeds (strongest kept).")] = None,
    attacks: Annotated[str | None, typer.Option(
        help="Comma-separated subset of inversion,swap,reverse (default: all three; a subset is "
             "never reported effective).")] = None,
    attacker_noise: Annotated[float | None, typer.Option(
        min=0.0, help="Reverse engineering trains on the attacker's own N(0, σ²) noise of this std "
                      "(an attacker who knows the recipe, not the watermark; default 0: the "
                      "paper's attacker).")] = None,
    attack_steps: Annotated[int | None, typer.Option(
        "--attack-steps", min=1, help="Training steps of inversion and reverse engineering (quick: "
                                      "600; fewer is a weaker attacker, and the JSON says so).")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the results as JSON.")] = None,
    figures: Annotated[Path | None, typer.Option(help="Save example images per attack here.")] = None,
    save_attackers: Annotated[Path | None, typer.Option(
        "--save-attackers", help="Save each row's reverse-engineering network here (safetensors).")
                              ] = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load")] = False,
) -> None:
    """The paper's three attacks (inversion, weight swapping, reverse engineering) per run."""
    from toolkit.audit.network import audit_network
    from toolkit.audit.network_config import attack_config
    from toolkit.audit.results import NETWORK_HEADER

    chosen = None if attacks is None else tuple(a.strip() for a in attacks.split(",") if a.strip())
    cfg = attack_config(preset, **given_options(seeds=seeds, attacks=chosen, attacker_noise=attacker_noise,
                                         inversion_steps=attack_steps, reverse_steps=attack_steps))
    res = audit_network(runs, public, base=base, cfg=cfg, figures=figures, allow_unsafe=unsafe_load,
                        save_attackers=save_attackers)
    if json_out is not None:
        json_out.write_text(json.dumps(res.to_json(), indent=2))
    print_rows(f"attacks on {res.scene} ({res.held_out_blocks} held-out blocks; MAE / "
               "correlation with F_Θ(E))", list(NETWORK_HEADER), res.table())
    for r in res.rows:
        for note in r.notes():
            typer.echo(note)
