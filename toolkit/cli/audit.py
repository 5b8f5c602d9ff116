"""Privacy audits: the localization queries, the sensor filter, the split frontier."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from runtime.choices import (
    FilterVariant,
)
from runtime.errors import EvtoolError
from toolkit.audit.sensor_config import SensorAuditConfig
from toolkit.cli.common import (
    BaseOpt,
    app,
    audit_rows,
    config_options,
    given_options,
    load_model,
    log,
    parse_split,
    print_rows,
    shipped_base,
)

audit_app = typer.Typer(help="Privacy audits: the paper's attacks and face blurring.",
                        no_args_is_help=True)


app.add_typer(audit_app, name="audit")


@audit_app.command("query")
def audit_query_cmd(
    scenes: Annotated[list[Path], typer.Argument(help="Held-out scenes (the device's queries).")],
    train: Annotated[list[Path], typer.Option(
        "--train", help="Public scenes the server trains its attack on (repeat).")],
    model: BaseOpt = None,
    steps: Annotated[int, typer.Option(min=1, help="Training steps per attack.")] = 600,
    attack: Annotated[list[str] | None, typer.Option(
        help="points, lines, lines+pose (repeat; default: all three).")] = None,
    work: Annotated[Path, typer.Option("--work", help="Where the held-out maps go.")] = Path("audit-query"),
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the result as JSON.")] = None,
    figure_out: Annotated[Path | None, typer.Option("--figure", help="Write example inversions (PNG).")
                          ] = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load")] = False,
) -> None:
    """What the server recovers of the view from localization queries: a feature-inversion
    network trained on public scenes, on point and line queries, against the constant image."""
    import cv2

    from runtime.server.mapping import colmap_logs
    from toolkit.audit.query import ATTACKS, HeldOut, audit_query, figure
    from toolkit.eval.localize import build_aligned_map
    from toolkit.eval.reference_map import EventImages
    from toolkit.models.checkpoint import load_checkpoint

    attacks = attack or list(ATTACKS)
    bad = [a for a in attacks if a not in ATTACKS]
    if bad:
        raise EvtoolError(f"unknown attack {bad[0]!r} (expected one of {', '.join(ATTACKS)})")
    colmap_logs(work / "logs")
    net = load_checkpoint(shipped_base(model), allow_unsafe=unsafe_load)[0].eval()
    images = EventImages(net, "none")
    train_images = []
    for s in train:
        ref, qry = images.reference_and_queries(s)
        train_images += [*ref.images, *qry.images]
    held = []
    for s in scenes:
        ref, qry = images.reference_and_queries(s)
        amap = build_aligned_map(s, ref, work / Path(s).name / "map", overwrite=True)
        held.append(HeldOut(amap.root, ref, qry))
    result, outputs = audit_query(train_images, held, steps=steps, attacks=attacks,
                                  log=lambda m: log.info("%s", m))
    if figure_out is not None:
        cv2.imwrite(str(figure_out), (figure(result, outputs) * 255).astype("uint8"))
    if json_out is not None:
        json_out.write_text(json.dumps(result.to_json(), indent=2))
    c = result.reference["constant image"]
    print_rows(f"feature inversion on {result.queries} held-out queries ({result.train_images} "
               f"public training images; constant image corr {c.corr:.2f})",
               ["attack", "MAE", "SSIM", "corr", "verdict"], result.table())


@audit_app.command("sensor")
@config_options(SensorAuditConfig)
def audit_sensor_cmd(
    scene: Annotated[Path, typer.Argument(
        help="Scene with face masks (simulator preset people), or a recording with --labels.")],
    model: BaseOpt = None,
    variant: Annotated[list[FilterVariant] | None, typer.Option(
        help="Filter variants to audit (repeatable; default: paper and reference-code).")] = None,
    all_variants: Annotated[bool, typer.Option(
        "--all-variants", help="Every row of Tables sensor_eval, A.2 and A.3.")] = False,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the results as JSON.")] = None,
    figures: Annotated[Path | None, typer.Option(help="Save side-by-side face crops here.")] = None,
    mask_model: Annotated[Path | None, typer.Option(
        "--mask-model", help="Face mask ONNX for the face-mask rows (default: models/face-mask.onnx).")
                          ] = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load")] = False,
    **settings: Any,
) -> None:
    """Does the sensor filter blur faces, hide who they are, and keep localization? (paper
    Table sensor_eval, plus identity: dlib's face recogniser, the audit extra)."""
    from runtime.device.filter import FilterConfig
    from toolkit.audit.results import ROW_HEADER
    from toolkit.audit.sensor import Variant, default_variants, paper_variants, run

    net, _ = load_model(shipped_base(model), None, unsafe_load)
    fm = "" if mask_model is None else str(mask_model)
    if all_variants:
        rows = paper_variants(fm)
    elif variant:
        rows = [Variant("no filter", None)] + [Variant(v.value, FilterConfig.for_variant(v.value))
                                               for v in variant]
    else:
        rows = default_variants(fm)
    cfg = SensorAuditConfig(variants=tuple(rows), **given_options(**settings))
    res = run(scene, net, cfg, figures=figures)
    if json_out is not None:
        json_out.write_text(json.dumps(res.to_json(), indent=2, default=float))
    print_rows(f"{scene}: {res.face_blocks} of {res.blocks} blocks with a face", list(ROW_HEADER),
               res.table())
    floors = res.identity_text()
    if floors:
        typer.echo(floors)


@audit_app.command("frontier")
def audit_frontier_cmd(
    scene: Annotated[Path, typer.Argument(help="The room (its held-out blocks are scored).")],
    public: Annotated[list[Path], typer.Option("--public", help="Public scenes the server trains on.")],
    model: BaseOpt = None,
    splits: Annotated[str | None, typer.Option(
        help="Splits k,j separated by ';' (default 1,2;2,2;3,3;5,4).")] = None,
    sigmas: Annotated[str | None, typer.Option(
        help="Noise on the sent features, in units of their std, comma-separated (default 0,1,4).")] = None,
    rear_steps: Annotated[int | None, typer.Option("--rear-steps", min=1,
                                                   help="The server's rear fine-tuning (200).")] = None,
    blocks: Annotated[int | None, typer.Option(min=1, help="Held-out blocks scored (12).")] = None,
    audits: Annotated[list[Path] | None, typer.Option(
        "--audit", help="evtool audit network JSONs whose rows join the figure.")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the cells as JSON.")] = None,
    figure: Annotated[Path | None, typer.Option(help="Save the frontier figure (PNG) here.")] = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load")] = False,
) -> None:
    """Leakage against the device's share of the compute, for each split and noise scale on
    the sent features (the public base: no retraining; docs/privacy.md)."""
    from toolkit.audit.frontier import FrontierConfig, frontier, plot
    from toolkit.audit.network import recovers_view
    from toolkit.models.checkpoint import load_checkpoint

    base, _ = load_checkpoint(shipped_base(model), allow_unsafe=unsafe_load)
    base.eval()
    for p in base.parameters():
        p.requires_grad_(False)
    over: dict[str, Any] = {}
    if splits:
        over["splits"] = tuple(parse_split(x.strip()) for x in splits.split(";") if x.strip())
    if sigmas:
        try:
            over["sigmas"] = tuple(float(x) for x in sigmas.split(",") if x.strip())
        except ValueError:
            raise EvtoolError(f"--sigmas must be numbers separated by commas, got {sigmas[:40]!r}") from None
    if rear_steps:
        over["rear_steps"] = rear_steps
    if blocks:
        over["held_out_blocks"] = blocks
    fcfg = FrontierConfig(**over)
    extra = audit_rows(audits or [], base, fcfg.windows)  # a bad JSON is refused before the run

    def write(partial: dict[str, Any]) -> None:
        if json_out is not None:
            json_out.write_text(json.dumps(partial, indent=2))

    res = frontier(scene, public, base, fcfg, on_cell=write)
    if figure is not None:
        plot(res, figure, extra)
    c = res["reference"]["constant"]
    rows = [[f"{x['split'][0]},{x['split'][1]}", x["protection"], f"{100 * x['device_share']:.1f}%",
             f"{x['legitimate']['mae']:.3f} ({x['legitimate']['mae'] / c['mae']:.2f}x) / "
             f"{x['legitimate']['corr']:.2f}",
             f"{x['strongest']['mae']:.3f} / {x['strongest']['ssim']:.2f} / {x['strongest']['corr']:.2f}",
             x["strongest"]["attack"], "yes" if x["attack_recovers_view"] else "no"] for x in res["cells"]]
    rows += [[f"{r.split[0]},{r.split[1]}", r.protection, f"{100 * r.device_share:.1f}%",
              f"{r.legitimate.mae:.3f} ({r.legitimate.mae / c['mae']:.2f}x) / {r.legitimate.corr:.2f}",
              f"{r.scores.mae:.3f} / {r.scores.ssim:.2f} / {r.scores.corr:.2f}",
              r.attack, "yes" if recovers_view(r.scores, r.constant) else "no"] for r in extra]
    print_rows(f"the frontier on {scene} ({res['held_out_blocks']} held-out blocks; constant image "
                f"{c['mae']:.3f} / {c['ssim']:.2f} / {c['corr']:.2f})",
                ["k,j", "protection", "device", "legitimate MAE / corr", "strongest attack MAE / SSIM / corr",
                 "attack", "recovers the view"], rows)
