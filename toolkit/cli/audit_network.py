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
    from toolkit.audit.network import attack_config, audit_network, format_table

    chosen = None if attacks is None else tuple(a.strip() for a in attacks.split(",") if a.strip())
    cfg = attack_config(preset, **given_options(seeds=seeds, attacks=chosen, attacker_noise=attacker_noise,
                                         inversion_steps=attack_steps, reverse_steps=attack_steps))
    res = audit_network(runs, public, base=base, cfg=cfg, figures=figures, allow_unsafe=unsafe_load,
                        save_attackers=save_attackers)
    if json_out is not None:
        json_out.write_text(json.dumps(res, indent=2))
    print_rows(f"attacks on {res['scene']} ({res['held_out_blocks']} held-out blocks; MAE / "
                "correlation with F_Θ(E))",
                ["row", "legitimate", "", "legit., fresh watermark", "inversion", "swap (best cut)",
                 "reverse eng.", "effective"], format_table(res))
    for r in res["rows"]:
        for why in r["why_not"]:
            typer.echo(f"{r['row']}: {why}")
        keys = r.get("wrong_key") or {}
        if "order" in keys:
            o = keys["order"]
            typer.echo(f"{r['row']}: the private rear reading the groups in a wrong order scores MAE "
                       f"{o['mae']:.3f} / corr {o['corr']:.2f}: "
                       + ("it needs the device's order" if r["needs_own_order"] else
                          "it reads the view without the device's order"))
        if "fresh" in keys:
            f, z, m = keys["fresh"], keys["none"], keys["shifted"]
            verdict = ("it needs its own watermark" if r["needs_own_watermark"] else
                       "it works without its own watermark: the secret adds nothing an attacker "
                       "who knows the recipe lacks")
            typer.echo(f"{r['row']}: the private network fed a fresh watermark draw scores MAE "
                       f"{f['mae']:.3f} / corr {f['corr']:.2f}, its own shifted {m['mae']:.3f} / "
                       f"{m['corr']:.2f}, none {z['mae']:.3f} / {z['corr']:.2f}: {verdict}")
