"""Bundles: plan the split, export the device and server bundles."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from runtime.choices import (
    MiddlePrecision,
    WireCodec,
)
from toolkit.choices import ModelPreset
from toolkit.cli.common import (
    ExportDenoiseOpt,
    app,
    audit_rows,
    load_model,
    parse_denoise,
    parse_size,
    parse_split,
)

if TYPE_CHECKING:
    from toolkit.audit.results import LeakageRow


@app.command()
def plan(
    checkpoint: Annotated[Path | None, typer.Option("--checkpoint", help="Checkpoint or run dir.")] = None,
    preset: Annotated[ModelPreset | None, typer.Option(help="Architecture only (untrained).")] = None,
    size: Annotated[str | None, typer.Option(help="Sensor size WxH (240x180).")] = None,
    unroll: Annotated[int | None, typer.Option(min=1, help="Windows per block (10).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON rows.")] = False,
    audits: Annotated[list[Path] | None, typer.Option(
        "--audit", help="audit network / audit frontier JSONs: print their measured leakage per split.")
                      ] = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load", help="Allow full unpickling.")] = False,
) -> None:
    """The configurations a user picks from (what the device computes per localization query,
    what the server receives) and the cost of every candidate split: device/server MACs, wire
    bytes, state placement (with --audit: what the audits measured the server recovers)."""
    from export.plan import configurations
    from export.plan import plan as plan_rows
    from runtime.device.localize_client import QUERY_UNROLL
    from runtime.device.windows import DEFAULT_UNROLL
    from runtime.io import DAVIS240C_SIZE

    name = preset.value if preset else (ModelPreset.E2VID.value if checkpoint is None else None)
    model, _ = load_model(checkpoint, name, unsafe_load)
    w, h = parse_size(size) if size else DAVIS240C_SIZE
    unroll = unroll or DEFAULT_UNROLL
    rows = plan_rows(model, w, h, unroll)
    leak = audit_rows(audits or [], model, unroll, (w, h))  # a bad JSON is refused before printing
    confs = configurations(model, w, h, QUERY_UNROLL, unroll)
    if as_json:
        from toolkit.records import to_json

        leakage = [to_json(r) for r in leak]
        typer.echo(json.dumps({"configurations": confs, "splits": rows, "leakage": leakage}
                              if audits else {"configurations": confs, "splits": rows}))
        return
    from rich.console import Console
    from rich.table import Table

    console = Console()
    ct = Table(title=f"configurations at {w}x{h}: one localization query ({QUERY_UNROLL} windows "
                     f"reconstructed; the sensor filter sees {unroll})",
               caption="network compute on the device per query; MB of network tensors per query "
                       "(fp16); latency and accuracy: README.md, bench/query.py")
    ct.add_column("configuration", overflow="fold", max_width=20)
    ct.add_column("device GMAC", no_wrap=True)
    ct.add_column("% full", no_wrap=True)
    ct.add_column("MB up/down", no_wrap=True)
    ct.add_column("server receives", overflow="fold", min_width=12)
    if audits:
        ct.add_column("server recovers (audit)", overflow="fold", min_width=12)
    for c in confs:
        cells = [c["configuration"], f"{c['device_macs_query'] / 1e9:.1f}", f"{100 * c['device_share']:.0f}%",
                 f"{c['up_bytes_query'] / 1e6:.1f}/{c['down_bytes_query'] / 1e6:.1f}", c["server_receives"]]
        if audits:
            cells.append(_recovered(leak, c))
        ct.add_row(*cells)
    console.print(ct)
    full = rows[0]["full_macs_window"]
    t = Table(title=f"splits at {w}x{h}, {unroll} windows per block (MACs from the ONNX graphs)",
              caption="k,j: front, rear layers; GMAC per window / per block; MB on the wire per "
                      "window, fp16; server sees that layer's activations (k = 0: the voxels, "
                      "with the watermark); --json for every field")
    for col in ("k,j", "device GMAC", "% full", "server GMAC", "MB up/down"):
        t.add_column(col, no_wrap=True)
    t.add_column("device LSTMs", overflow="fold", max_width=10)
    t.add_column("server sees", overflow="fold", max_width=10)
    for r in rows:
        states = sorted({s.split(".")[0] for s in r["device_states"]})  # type: ignore[union-attr]
        t.add_row(f"{r['k']},{r['j']}", f"{r['device_macs_window'] / 1e9:.2f}/"
                  f"{r['device_macs_block'] / 1e9:.1f}",
                  f"{100 * r['device_macs_block'] / (unroll * full):.1f}%",  # type: ignore[operator]
                  f"{r['server_macs_window'] / 1e9:.2f}",
                  f"{r['up_bytes_fp16'] / 1e6:.2f}/{r['down_bytes_fp16'] / 1e6:.2f}",  # type: ignore[operator]
                  ", ".join(states) or "-",
                  str(r["server_sees"]).replace(" activations", "").replace(" (+ watermark)", ""))
    console.print(t)
    if audits:
        from toolkit.audit.network import CORRELATION_LIMIT, recovers_view

        lt = Table(title="measured leakage (MAE / SSIM / correlation with F_Θ(E), strongest attack)",
                   caption=f"measured on the audited network and room; % full is this plan's; an attack "
                           f"recovers the view when it is closer than the constant image or correlates "
                           f">= {CORRELATION_LIMIT}; docs/privacy.md")
        for col in ("k,j", "% full", "protection", "legit. (x const.)", "strongest attack",
                    "scores", "constant", "recovers"):
            lt.add_column(col, overflow="fold")
        for lr in sorted(leak, key=lambda x: (x.split, x.protection)):
            const, a = lr.constant, lr.scores
            lt.add_row(f"{lr.split[0]},{lr.split[1]}", f"{100 * lr.device_share:.1f}%", lr.protection,
                       f"{lr.legitimate.mae / const.mae:.2f}x", lr.attack,
                       f"{a.mae:.3f} / {a.ssim:.2f} / {a.corr:.2f}", const.text(),
                       "yes" if recovers_view(a, const) else "no")
        console.print(lt)


def _recovered(leak: list[LeakageRow], conf: dict[str, Any]) -> str:
    """What a server recovers in a configuration: the view where it holds the whole network or
    the public weights of its split, nothing of the network's where it all runs on the device,
    else the strongest audited attack at the configuration's split (``leak``: the audits' rows)."""
    from toolkit.audit.network import recovers_view

    if conf["split"] is None:
        return "no network tensor"
    if conf["split"] == [0, 0]:
        return "the view (it runs the network)"
    if not conf["private"]:
        return "the view (it has the public weights)"
    here = [r for r in leak if list(r.split) == conf["split"]]
    if not here:
        return "not audited at this split"
    worst = max(here, key=lambda r: r.scores.corr)
    verdict = "the view" if recovers_view(worst.scores, worst.constant) else "nothing"
    return f"{verdict} ({worst.attack}, corr. {worst.scores.corr:.2f})"


@app.command("export")
def export_cmd(
    source: Annotated[Path, typer.Argument(help="Checkpoint (.safetensors / E2VID .pth.tar) or run dir.")],
    device_bundle: Annotated[Path, typer.Option("--device-bundle", help="Device bundle directory.")],
    server_bundle: Annotated[Path, typer.Option("--server-bundle", help="Server bundle directory.")],
    split: Annotated[str | None, typer.Option(
        help="k,j: front and rear layer counts (default: the run's, else 2,2).")] = None,
    codec: Annotated[WireCodec | None, typer.Option(help="Wire codec (default fp16).")] = None,
    size: Annotated[str | None, typer.Option(
        help="Sensor size WxH (default: the run's or checkpoint's, else 240x180).")] = None,
    scene_id: Annotated[str | None, typer.Option("--scene-id", help="Scene name in manifests.")] = None,
    unroll: Annotated[int | None, typer.Option(min=1, help="Windows per block (default: the run's).")
                      ] = None,
    triton_sequences: Annotated[int | None, typer.Option(
        "--triton-sequences", min=1, help="Live sequences of the Triton python-backend middle "
        "(default 64).")] = None,
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="Replace non-empty directories that are not bundles.")] = False,
    denoise_ms: ExportDenoiseOpt = None,
    middle_precision: Annotated[MiddlePrecision, typer.Option(
        "--middle-precision", help="The server's middle: fp32, or int8 (QDQ, calibrated on "
        "--calibration; 3x faster on a VNNI CPU, bench/query.py).")] = MiddlePrecision.FP32,
    calibration: Annotated[Path | None, typer.Option(
        "--calibration", help="Event file or scene of the room, for the int8 middle's ranges.")
                           ] = None,
    calib: Annotated[Path | None, typer.Option(
        "--calib", help="The camera's calibration (`evtool calibrate`): the device undistorts its "
                        "images to the pinhole camera a --calib map was built with.")] = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load", help="Allow full unpickling.")] = False,
) -> None:
    """Write the device bundle (front/rear ONNX + watermark) and the server bundle (middle ONNX +
    Triton repositories: onnxruntime and python backends)."""
    from export.bundle import export_source

    dev, srv, wm = export_source(
        source, device_bundle, server_bundle, codec=codec.value if codec else None,
        split=parse_split(split) if split else None, size=parse_size(size) if size else None,
        unroll=unroll, scene_id=scene_id, overwrite=overwrite, allow_unsafe=unsafe_load,
        triton_sequences=triton_sequences, denoise=parse_denoise(denoise_ms),
        middle_precision=middle_precision.value, calibration_events=calibration, camera=calib)
    typer.echo(f"device bundle: {dev}  (watermark: {'yes' if wm else 'no'})")
    typer.echo(f"server bundle: {srv}")
