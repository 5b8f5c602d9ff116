"""The ``evtool`` command line: a thin typer layer over library functions.

Commands parse options and call one function; heavy imports (torch, onnx, pycolmap) happen
inside the commands that need them, so ``evtool --help`` and the device commands work without
torch. Errors a user can cause (:class:`runtime.errors.EvtoolError`) end as one line on stderr
and exit code 2, never a traceback.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from runtime.choices import (
    FilterMask,
    FilterVariant,
    MiddlePrecision,
    ProtectionMode,
    QueryKind,
    Transport,
    WireCodec,
)
from runtime.errors import EvtoolError
from runtime.io.formats import FORMATS
from toolkit.choices import ModelPreset, RetrainPreset, SimPreset

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator

    from runtime.bundle import Bundle
    from runtime.device.client import KServeClient
    from runtime.device.reconstructor import BlockImage, Reconstructor
    from runtime.split_runtime import Middle
    from toolkit.models.e2vid import E2VIDRecurrent

app = typer.Typer(
    name="evtool",
    help="Privacy-preserving visual localization with event cameras.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

log = logging.getLogger("evtool")

WidthOpt = Annotated[int | None, typer.Option("--width", help="Sensor width (overrides the file).")]
HeightOpt = Annotated[int | None, typer.Option("--height", help="Sensor height (overrides the file).")]
FormatOpt = Annotated[str | None, typer.Option(
    "--format", help=f"{'|'.join(FORMATS)} (default: from the name, else the first bytes).")]
UnrollOpt = Annotated[int | None, typer.Option(
    "--unroll", min=1, help="Windows per block instead of the bundle's (a short clip; no re-export).")]
WindowEventsOpt = Annotated[int | None, typer.Option(
    "--window-events", min=1, help="Events per window instead of the bundle's (default 0.35*W*H).")]
BaseOpt = Annotated[Path | None, typer.Option(
    "--model", help="Checkpoint or retrain run (default: the shipped base, models/base-small.safetensors).")]
OverwriteFileOpt = Annotated[bool, typer.Option("--overwrite", help="Replace an existing --out file.")]
MaxGbOpt = Annotated[float, typer.Option(
    "--max-gb", min=0.0, help="Refuse, before writing, an output larger than this many GB.")]
QueryOpt = Annotated[QueryKind, typer.Option(
    "--query", help="What a localization query sends: points (SIFT keypoints and descriptors) or "
                    "lines (a random line through each keypoint: the positions stay on the "
                    "device; docs/privacy.md measures both).")]
DenoiseOpt = Annotated[str | None, typer.Option(
    "--denoise-ms", metavar="MS|auto|off",
    help="Background-activity filter on the events first: keep an event only if a neighbour "
         "fired within this many ms before it; auto: 5 ms where the room's events are noisy (it "
         "removes >= 3.5 Hz/pixel in their first 3 s), else off; off: none, even where a run "
         "was trained with one. Default: a run's own; auto for a checkpoint where a scene "
         "decides it (map, eval), off in retrain and a checkpoint's export "
         "(docs/localization.md).")]
ExportDenoiseOpt = Annotated[str | None, typer.Option(
    "--denoise-ms", metavar="MS|off",
    help="The device's background-activity filter: keep an event only if a neighbour fired "
         "within this many ms before it; off: none. Default: a run's own, off for a checkpoint "
         "(auto is decided on a room's events: `retrain --denoise-ms auto` records its choice "
         "in the run, which export keeps).")]


@app.callback()
def _main(verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False
          ) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def _given(**options: Any) -> dict[str, Any]:
    """The options the user gave (None = "keep the library's default")."""
    return {k: v for k, v in options.items() if v is not None}


def _shipped_base(model: Path | None) -> Path:
    from toolkit.models.checkpoint import SHIPPED_BASE

    return SHIPPED_BASE if model is None else model


def _denoise(ms: str | None) -> int | str | None:
    """``--denoise-ms``: None (the model's own), 0 (off), ``"auto"`` or the dt in µs."""
    from runtime.device.denoise import AUTO

    if ms is None:
        return None
    text = ms.strip().lower()
    if text in (AUTO, "off", "0"):
        return 0 if text != AUTO else AUTO
    try:
        value = float(text)
    except ValueError:
        raise typer.BadParameter(f"expected a dt in ms, auto or off, got {ms!r}",
                                 param_hint="--denoise-ms") from None
    if not value > 0 or value != value or value == float("inf"):
        raise typer.BadParameter(f"the dt must be a positive number of ms, got {ms!r}",
                                 param_hint="--denoise-ms")
    return max(1, int(round(value * 1000)))


def _size(width: int | None, height: int | None) -> dict[str, Any]:
    if (width is None) != (height is None):
        raise EvtoolError("give both --width and --height, or neither")
    return {"width": width, "height": height}


@app.command()
def info(
    file: Annotated[Path, typer.Argument(help="Event file or scene directory.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    width: WidthOpt = None,
    height: HeightOpt = None,
    format: FormatOpt = None,
) -> None:
    """Format, event count, duration, rate, sensor size and polarity balance of an event file,
    and the background activity that ``--denoise-ms auto`` decides by."""
    from runtime.device.denoise import measure_background
    from runtime.io import open_events, summarize

    src = open_events(file, format=format, **_size(width, height))
    stats = summarize(src)
    bg = measure_background(src.chunks(), src.width, src.height)
    stats["background_activity"] = bg.to_dict()
    if as_json:
        typer.echo(json.dumps(stats))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=str(file), show_header=False)
    rows = [
        ("format", stats["format"]),
        ("events", f"{stats['count']:,}"),
        ("sensor", f"{stats['width']} x {stats['height']}"),
        ("time", f"{stats['t_start_us']} .. {stats['t_end_us']} us"),
        ("duration", f"{stats['duration_s']:.3f} s"),
        ("rate", "n/a (all events at one instant)" if stats["rate_ev_per_s"] is None
         else f"{stats['rate_ev_per_s'] / 1e6:.3f} Mev/s"),
        ("polarity", f"{stats['positive_ratio']:.1%} positive"),
        ("background activity", bg.describe()),
    ]
    for k, v in rows:
        table.add_row(k, v)
    Console().print(table)


@app.command()
def voxel(
    file: Annotated[Path, typer.Argument(help="Event file or scene directory.")],
    out: Annotated[Path, typer.Option("--out", help="Output .npy: [num_windows, B, H, W] float32.")],
    bins: Annotated[int | None, typer.Option("--bins", min=1, max=256,
                                             help="Temporal bins B per window (5).")] = None,
    window_events: Annotated[int | None, typer.Option(
        "--window-events", min=1, help="Events per window (default 0.35*W*H).")] = None,
    window_ms: Annotated[float | None, typer.Option(
        "--window-ms", min=0.001, help="Fixed window duration in ms instead.")] = None,
    width: WidthOpt = None,
    height: HeightOpt = None,
    format: FormatOpt = None,
    no_normalize: Annotated[bool, typer.Option("--no-normalize", help="Skip E2VID normalisation.")] = False,
    overwrite: OverwriteFileOpt = False,
    max_gb: MaxGbOpt = 4.0,
) -> None:
    """Cut events into windows and write their E2VID voxel grids."""
    from runtime.device.pipeline import write_voxels
    from runtime.device.windows import WindowSpec

    spec = WindowSpec(num_events=window_events,
                      duration_us=None if window_ms is None else int(round(window_ms * 1000)))
    n, shape = write_voxels(file, out, spec=spec, normalize=not no_normalize, format=format,
                            overwrite=overwrite, max_bytes=int(max_gb * 1e9),
                            **_given(num_bins=bins), **_size(width, height))
    typer.echo(f"wrote {n} windows {shape} to {out}")


@app.command("filter")
def filter_cmd(
    file: Annotated[Path, typer.Argument(help="Event file or scene directory.")],
    out: Annotated[Path, typer.Option("--out", help="Output .npz: voxels [blocks, unroll*B, H, W].")],
    variant: Annotated[FilterVariant | None, typer.Option(
        help="Filter variant (paper tables; default: evtool's default filter, docs/privacy.md).")] = None,
    median: Annotated[int | None, typer.Option(
        help="Temporal median window (bins, odd; default: the variant's).")] = None,
    reflect: Annotated[int | None, typer.Option(
        help="Maximum-reflection window (pixels, odd; default: the variant's).")] = None,
    prefilter: Annotated[int | None, typer.Option(
        help="reference-code: mean pre-filter size (odd; 1 = off; default 9 in the default "
             "filter, 5 with --variant reference-code, the published code's).")] = None,
    mask: Annotated[FilterMask | None, typer.Option(
        help="Where the filter acts: people (the default filter's: a face detector's boxes and, "
             "under a still camera, whatever moves), events (the variant's event-density mask; "
             "the default with --variant), faces (the learned face mask) or detector (the boxes "
             "of MTCNN, a face detector trained on real faces, on the block's integrated "
             "events).")] = None,
    mask_model: Annotated[Path | None, typer.Option(
        "--mask-model", help="Face mask ONNX (default: models/face-mask.onnx).")] = None,
    fill: Annotated[str | None, typer.Option(
        help="What goes inside the mask: mean (each region's own mean per bin: no structure "
             "left to recognise; the default filter's), filter (the variant's median and "
             "reflection; the default with --variant) or drop (no events there).")] = None,
    detect_memory: Annotated[int | None, typer.Option(
        "--detect-memory", min=0, max=16,
        help="people / detector masks: the face boxes the detector is sure of (probability >= "
             "0.6) also mask the next N blocks, where it may miss the face (the default filter: 1; "
             "0: each block alone).")] = None,
    detect_mirror: Annotated[int | None, typer.Option(
        "--detect-mirror", min=0, max=128,
        help="people / detector masks: the detector's image mirrored by this many pixels at its "
             "left and right borders, so faces cut by them are found (the default filter: 32; "
             "0: off).")] = None,
    bins: Annotated[int | None, typer.Option(min=1, max=256, help="Temporal bins B per window.")] = None,
    unroll: Annotated[int | None, typer.Option(min=1, max=4096, help="Windows per block.")] = None,
    window_events: Annotated[int | None, typer.Option(
        "--window-events", min=1, help="Events per window (default 0.35*W*H).")] = None,
    width: WidthOpt = None,
    height: HeightOpt = None,
    format: FormatOpt = None,
    overwrite: OverwriteFileOpt = False,
    max_gb: MaxGbOpt = 4.0,
) -> None:
    """Sensor-level privacy filter: write filtered block voxels (and the raw ones).

    With no option it applies evtool's default filter (the people mask: a face detector's boxes
    and, under a still camera, whatever moves; each region filled with its own mean); --variant
    picks a paper variant on its own event mask. The .npz records the filter it ran (variant,
    mask, fill, sizes, the whole config as JSON)."""
    from runtime.device.pipeline import write_filtered_blocks
    from runtime.device.sensor_filter import FilterConfig, default_filter
    from runtime.device.windows import WindowSpec

    given = _given(median=median, reflect=reflect, prefilter=prefilter, fill=fill,
                   detect_memory=detect_memory, detect_mirror=detect_mirror,
                   mask=None if mask is None else mask.value,
                   mask_model=None if mask_model is None else str(mask_model))
    cfg = (dataclasses.replace(default_filter(), **given) if variant is None
           else FilterConfig.for_variant(variant.value, **given))
    n = write_filtered_blocks(file, out, cfg, spec=WindowSpec(num_events=window_events),
                              format=format, overwrite=overwrite, max_bytes=int(max_gb * 1e9),
                              **_given(num_bins=bins, unroll=unroll),
                              **_size(width, height))
    typer.echo(f"wrote {n} filtered blocks to {out}")


def _parse_split(split: str) -> tuple[int, int]:
    try:
        k, j = (int(v) for v in split.split(","))
    except ValueError:
        raise EvtoolError(f"--split must look like 2,2 (front layers, rear layers), got {split!r}") from None
    return k, j


def _load_model(source: Path | None, preset: str | None, unsafe: bool
                ) -> tuple[E2VIDRecurrent, dict[str, Any]]:
    from toolkit.models.checkpoint import load_checkpoint, load_run

    if source is not None:
        return load_run(source, allow_unsafe=unsafe) if source.is_dir() else load_checkpoint(
            source, allow_unsafe=unsafe)
    if preset is None:
        raise EvtoolError("give a checkpoint (or run directory) or --preset")
    from toolkit.models.e2vid import PRESETS, E2VIDRecurrent

    if preset not in PRESETS:
        raise EvtoolError(f"unknown preset {preset!r} (expected one of {', '.join(PRESETS)})")
    return E2VIDRecurrent(PRESETS[preset]).eval(), {"model": PRESETS[preset].to_dict(),
                                                    "untrained": True}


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
    model, _ = _load_model(checkpoint, name, unsafe_load)
    w, h = _parse_size(size) if size else DAVIS240C_SIZE
    unroll = unroll or DEFAULT_UNROLL
    rows = plan_rows(model, w, h, unroll)
    leak = _audit_rows(audits or [], model, unroll, (w, h))  # a bad JSON is refused before printing
    confs = configurations(model, w, h, QUERY_UNROLL, unroll)
    if as_json:
        typer.echo(json.dumps({"configurations": confs, "splits": rows, "leakage": leak}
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
        for r in sorted(leak, key=lambda r: (r["split"], r["protection"])):
            c, a = r["constant"], r["scores"]
            lt.add_row(f"{r['split'][0]},{r['split'][1]}", f"{100 * r['device_share']:.1f}%", r["protection"],
                       f"{r['legitimate']['mae'] / c['mae']:.2f}x", r["attack"],
                       f"{a['mae']:.3f} / {a['ssim']:.2f} / {a['corr']:.2f}",
                       f"{c['mae']:.3f} / {c['corr']:.2f}",
                       "yes" if recovers_view(a, c) else "no")
        console.print(lt)


def _recovered(leak: list[dict[str, Any]], conf: dict[str, Any]) -> str:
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
    here = [r for r in leak if list(r["split"]) == conf["split"]]
    if not here:
        return "not audited at this split"
    worst = max(here, key=lambda r: r["scores"]["corr"])
    verdict = "the view" if recovers_view(worst["scores"], worst["constant"]) else "nothing"
    return f"{verdict} ({worst['attack']}, corr. {worst['scores']['corr']:.2f})"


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
        split=_parse_split(split) if split else None, size=_parse_size(size) if size else None,
        unroll=unroll, scene_id=scene_id, overwrite=overwrite, allow_unsafe=unsafe_load,
        triton_sequences=triton_sequences, denoise=_denoise(denoise_ms),
        middle_precision=middle_precision.value, calibration_events=calibration, camera=calib)
    typer.echo(f"device bundle: {dev}  (watermark: {'yes' if wm else 'no'})")
    typer.echo(f"server bundle: {srv}")


@app.command()
def pretrain(
    out: Annotated[Path, typer.Option("--out", help="Run directory (model.safetensors, logs).")],
    preset: Annotated[ModelPreset, typer.Option(help="Network size and recipe.")] = ModelPreset.SMALL,
    steps: Annotated[int | None, typer.Option(min=1, help="Training steps.")] = None,
    minutes: Annotated[float | None, typer.Option(help="Stop after this many minutes.")] = None,
    seed: Annotated[int | None, typer.Option(help="Random seed.")] = None,
    device: Annotated[str, typer.Option(help="cpu | cuda")] = "cpu",
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out.")] = False,
    init: Annotated[Path | None, typer.Option(
        "--init", help="Start from this base's weights (same preset) instead of random ones.")] = None,
    low_light_share: Annotated[float | None, typer.Option(
        "--low-light-share", min=0.0, max=1.0,
        help="Share of training sequences seen by the low-light DVS (default 0).")] = None,
    lr: Annotated[float | None, typer.Option(
        "--lr", min=0.0, help="Peak learning rate; the cosine decays to a tenth of it.")] = None,
) -> None:
    """Train the public base network on simulated sequences (E2VID's recipe)."""
    from toolkit.train.pretrain import pretrain as run
    from toolkit.train.pretrain import pretrain_config

    cfg = pretrain_config(preset.value, steps=steps, minutes=minutes, seed=seed, device=device,
                          init=str(init) if init is not None else None,
                          low_light_share=low_light_share, lr=lr,
                          lr_min=lr / 10 if lr is not None else None)
    path = run(out, cfg, resume=resume)
    typer.echo(f"wrote {path}")


@app.command("eval-recon")
def eval_recon_cmd(
    scene: Annotated[Path, typer.Argument(help="Scene directory (ECD layout with frames).")],
    model: BaseOpt = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the results as JSON.")] = None,
    max_blocks: Annotated[int | None, typer.Option("--max-blocks", min=1)] = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load", help="Allow full unpickling.")] = False,
) -> None:
    """Reconstruction quality (MAE, SSIM) of a model and two classical baselines."""
    from toolkit.eval.recon import eval_recon

    net = _load_model(_shipped_base(model), None, unsafe_load)[0]
    res = eval_recon(scene, net, max_blocks=max_blocks)
    if json_out is not None:
        json_out.write_text(json.dumps(res, indent=2))
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{scene}: {res['blocks']} blocks (affine-matched / raw)")
    for c in ("method", "MAE", "SSIM", "MAE raw", "SSIM raw"):
        t.add_column(c)
    for name in ("network", "direct_integration", "leaky_integration"):
        if name in res:
            r = res[name]
            t.add_row(name, f"{r['mae']:.4f}", f"{r['ssim']:.4f}", f"{r['mae_raw']:.4f}",
                      f"{r['ssim_raw']:.4f}")
    Console(width=120).print(t)


client_app = typer.Typer(help="Device-side commands (no torch needed).", no_args_is_help=True)
app.add_typer(client_app, name="client")


def _tokens(token: list[str] | None, token_file: Path | None) -> list[str]:
    import os

    from runtime.server.app import load_tokens

    return load_tokens(token, token_file, os.environ.get("EVTOOL_TOKENS"))


@app.command()
def serve(
    server_bundle: Annotated[Path, typer.Argument(help="Server bundle directory.")],
    host: Annotated[str, typer.Option(help="Address to bind.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=1, max=65535, help="Port.")] = 8000,
    token: Annotated[list[str] | None, typer.Option(
        help="Accepted bearer token (repeatable; visible in `ps`: prefer --token-file or "
             "EVTOOL_TOKENS).")] = None,
    token_file: Annotated[Path | None, typer.Option(
        "--token-file", help="One token per line (keep it 0600).")] = None,
    threads: Annotated[int, typer.Option(min=1, help="onnxruntime threads per request.")] = 1,
    workers: Annotated[int | None, typer.Option(
        min=1, help="Inference runners: batches computed at once (default 4).")] = None,
    max_batch: Annotated[int | None, typer.Option(
        "--max-batch", min=1, help="Windows of different sequences stacked into one onnxruntime "
        "call (default 1: no batching; results are identical either way).")] = None,
    max_sequences: Annotated[int | None, typer.Option(
        "--max-sequences", min=1, help="Live stream sequences per token (default 64).")] = None,
    max_state_mb: Annotated[float | None, typer.Option(
        "--max-state-mb", min=1, help="Recurrent state held per token, MB (default 268).")] = None,
    idle_timeout: Annotated[float | None, typer.Option(
        "--idle-timeout", help="Seconds before an idle sequence is dropped (default 60).")] = None,
    max_pending: Annotated[int | None, typer.Option(
        "--max-pending", min=1, help="Infer requests admitted at once; beyond: 503 (default 64).")] = None,
    max_pending_per_token: Annotated[int | None, typer.Option(
        "--max-pending-per-token", min=1, help="Infer requests one token may have in progress; "
        "bodies still arriving included; beyond: 503, other tokens still served (default 32).")] = None,
    max_connections: Annotated[int | None, typer.Option(
        "--max-connections", min=1, help="Open connections (default 256).")] = None,
    header_timeout: Annotated[float | None, typer.Option(
        "--header-timeout", min=0.1, help="Seconds a connection has to send a request head "
        "(default 10).")] = None,
    body_timeout: Annotated[float | None, typer.Option(
        "--body-timeout", min=0.1, help="Seconds a request has to send its whole body after its "
        "head; beyond: 408 (default 30).")] = None,
    max_running_per_token: Annotated[int | None, typer.Option(
        "--max-running-per-token", min=1, help="Infer requests of one token running at once while "
        "other tokens are active; its others wait their turn, taken in turn with other tokens' "
        "(default: its share of the cores; a token alone: every inference thread but one).")] = None,
    max_unread_mb: Annotated[float | None, typer.Option(
        "--max-unread-mb", min=0.001, help="Answers one token's clients may leave unread, MB; "
        "beyond: 503 for that token (default 33).")] = None,
    write_timeout: Annotated[float | None, typer.Option(
        "--write-timeout", min=0.1, help="Seconds a client may stop reading its answer before its "
        "connection is closed (default 30).")] = None,
    ssl_certfile: Annotated[Path | None, typer.Option(
        "--ssl-certfile", help="TLS certificate (PEM).")] = None,
    ssl_keyfile: Annotated[Path | None, typer.Option("--ssl-keyfile", help="TLS private key (PEM).")] = None,
) -> None:
    """Serve the middle part (and the localizer, once mapped) over KServe v2 / HTTP(S)."""
    from runtime.server.app import serve as run
    from runtime.server.server_limits import ServingLimits

    limits = ServingLimits(**_given(
        max_sequences=max_sequences, idle_timeout_s=idle_timeout, workers=workers,
        max_batch=max_batch, max_pending=max_pending, max_connections=max_connections,
        max_pending_per_token=max_pending_per_token, header_timeout_s=header_timeout,
        body_timeout_s=body_timeout, max_running_per_token=max_running_per_token,
        write_timeout_s=write_timeout,
        max_unread_bytes_per_token=None if max_unread_mb is None else int(max_unread_mb * 1e6),
        max_state_bytes=None if max_state_mb is None else int(max_state_mb * 1e6)))
    run(server_bundle, host=host, port=port, tokens=_tokens(token, token_file), threads=threads,
        limits=limits, ssl_certfile=ssl_certfile, ssl_keyfile=ssl_keyfile)


@app.command("triton")
def triton_cmd(
    server_bundle: Annotated[Path, typer.Argument(help="Server bundle directory.")],
    http_port: Annotated[int, typer.Option("--http-port", min=1, max=65535)] = 8000,
    grpc_port: Annotated[int, typer.Option("--grpc-port", min=1, max=65535)] = 8001,
    metrics_port: Annotated[int, typer.Option("--metrics-port", min=1, max=65535)] = 8002,
    host: Annotated[str, typer.Option(
        "--host", help="Address to bind (default this machine only: tritonserver has no "
                       "authentication; 0.0.0.0 only behind an authenticating proxy).")
                    ] = "127.0.0.1",
) -> None:
    """Serve the bundle's python-backend repository on the real tritonserver (`make triton`).

    No authentication: it listens on 127.0.0.1 unless --host says otherwise; put an
    authenticating proxy in front (docs/serve.md)."""
    import os

    from runtime.bundle import load_bundle
    from toolkit.triton import triton_command

    bundle = load_bundle(server_bundle, kind="server")
    argv, env = triton_command(bundle.root / "triton-python", http_port=http_port, grpc_port=grpc_port,
                               metrics_port=metrics_port, host=host)
    exposed = "" if host in ("127.0.0.1", "localhost", "::1") else \
        " -- reachable from other machines: put an authenticating proxy in front"
    typer.echo(f"tritonserver on http://{host}:{http_port} (gRPC {grpc_port}); no authentication"
               f"{exposed}", err=True)
    os.execvpe(argv[0], argv, env)


def _middle(transport: Transport, dev: Bundle, server: str | None, token: str | None,
            server_bundle: Path | None, threads: int) -> tuple[Middle, KServeClient | None]:
    """The middle the device talks to, and the client to close afterwards (if any)."""
    import os

    if transport is Transport.LOCAL:
        if server_bundle is None:
            raise EvtoolError("--transport local needs --server-bundle")
        from runtime.bundle import check_pair, load_bundle
        from runtime.split_runtime import LocalMiddle

        srv = load_bundle(server_bundle, kind="server")
        check_pair(dev, srv)
        return LocalMiddle(srv, threads), None
    if server is None:
        raise EvtoolError(f"--transport {transport.value} needs --server URL")
    from runtime.device.client import BlockMiddle, KServeClient, StreamMiddle, check_server

    client = KServeClient(server, token or os.environ.get("EVTOOL_TOKEN"))
    check_server(client, dev)
    name = dev.model_name
    middle = BlockMiddle(client, name) if transport is Transport.BLOCK else StreamMiddle(client, name)
    return middle, client


def _localize_middle(transport: Transport, dev: Bundle, server: str, token: str | None,
                     server_bundle: Path | None) -> tuple[Middle, KServeClient]:
    """``client localize``'s middle and the client of the server's localizer: the middle on
    the server (block, stream) or, with ``--transport local``, on the device from
    ``server_bundle`` (the server then receives only the queries); either way the server's
    export is checked before any block is sent."""
    local = transport is Transport.LOCAL
    # the server's client (its export checked): the middle's too, unless the middle runs here
    middle, client = _middle(Transport.BLOCK if local else transport, dev, server, token, None, 1)
    assert client is not None
    if local:
        middle, _ = _middle(transport, dev, None, None, server_bundle, 1)
    return middle, client


def _fit_short_clip(make: Callable[[int | None], Reconstructor], unroll: int | None, events: Path,
                    width: int | None, height: int | None) -> tuple[Reconstructor, int]:
    """A reconstructor for ``events`` (``make(unroll)``) and the blocks it will make. A clip
    shorter than one block, with no ``--unroll`` given, is made one block of all its windows
    when it has at least two (said on stderr: what was chosen); with fewer the caller's
    message says what to pass."""
    rec = make(unroll)
    _, windows = rec.count(events, width, height)
    if windows // rec.step.spec.unroll == 0 and unroll is None and windows >= 2:
        typer.echo(f"{events}: a short clip of {windows} windows, fewer than a block of "
                   f"{rec.step.spec.unroll}: reconstructed as one block of {windows} (--unroll "
                   f"{windows})", err=True)
        rec = make(windows)
    return rec, windows // rec.step.spec.unroll


@client_app.command("reconstruct")
def client_reconstruct(
    bundle: Annotated[Path, typer.Option("--bundle", help="Device bundle directory.")],
    events: Annotated[Path, typer.Option("--events", help="Event file or scene directory.")],
    out: Annotated[Path, typer.Option("--out", help="Output directory (PNGs + images.txt).")],
    server: Annotated[str | None, typer.Option(help="Server URL, e.g. http://127.0.0.1:8000.")] = None,
    token: Annotated[str | None, typer.Option(help="Bearer token (or EVTOOL_TOKEN).")] = None,
    transport: Annotated[Transport, typer.Option(help="How to reach the middle.")] = Transport.BLOCK,
    server_bundle: Annotated[Path | None, typer.Option(
        "--server-bundle", help="For --transport local: run the middle in-process.")] = None,
    sensor_filter: Annotated[bool, typer.Option("--sensor-filter", help="Apply the sensor filter.")] = False,
    threads: Annotated[int, typer.Option(min=1)] = 1,
    unroll: UnrollOpt = None,
    window_events: WindowEventsOpt = None,
    width: WidthOpt = None,
    height: HeightOpt = None,
    max_images: Annotated[int, typer.Option(
        "--max-images", min=1, help="Refuse, before any work, a recording that would make more "
        "images than this (one PNG per block).")] = 100_000,
) -> None:
    """Reconstruct images from events with split inference against a server."""
    from runtime.bundle import load_bundle
    from runtime.device.reconstructor import IMAGES_KIND, Reconstructor, write_images
    from runtime.outputs import check_replaceable
    from runtime.progress import progress

    dev = load_bundle(bundle, kind="device")
    _size(width, height)
    inputs = [events, bundle] + ([server_bundle] if server_bundle is not None else [])
    check_replaceable(out, IMAGES_KIND, what="image directory", inputs=inputs)
    middle, client = _middle(transport, dev, server, token, server_bundle, threads)
    rec, planned = _fit_short_clip(
        lambda u: Reconstructor(dev, middle, sensor_filter_on=sensor_filter or None, threads=threads,
                                unroll=u, window_events=window_events), unroll, events, width, height)
    if planned > max_images:
        raise EvtoolError(f"{events}: would make {planned:,} images (one per block of "
                          f"{rec.step.spec.unroll} windows), above --max-images {max_images:,}; "
                          "give larger --window-events or --unroll, or raise --max-images")

    def images() -> Iterator[BlockImage]:
        with progress("reconstructing", total=planned, unit="blocks") as bar:
            for b in rec.iter_file(events, width, height):
                bar.advance(1)
                yield b

    try:
        blocks = images()
        first = next(blocks, None)
        if first is None:  # nothing to write: say why, and leave --out as it was
            raise EvtoolError(rec.too_short(events, width, height))
        n = write_images(itertools.chain([first], blocks), out, inputs=inputs)
    finally:
        if client is not None:
            client.close()
    typer.echo(f"wrote {n} images to {out}")


@app.command()
def retrain(
    scene: Annotated[Path, typer.Option("--scene", help="Scene directory or event file of the room.")],
    out: Annotated[Path, typer.Option("--out", help="Run directory.")],
    base: Annotated[Path | None, typer.Option(
        "--base", help="Public base checkpoint Θ (default: the shipped base, models/base-small.safetensors).")
                    ] = None,
    preset: Annotated[RetrainPreset, typer.Option(help="Recipe.")] = RetrainPreset.QUICK,
    split: Annotated[str | None, typer.Option(help="k,j (default 2,2).")] = None,
    steps: Annotated[int | None, typer.Option(min=1, help="Optimizer steps (sets the epochs).")] = None,
    epochs: Annotated[int | None, typer.Option(min=1)] = None,
    lr: Annotated[float | None, typer.Option()] = None,
    batch_size: Annotated[int | None, typer.Option("--batch-size", min=1)] = None,
    crop: Annotated[int | None, typer.Option(min=8, help="Random square crops (pixels).")] = None,
    stride: Annotated[int | None, typer.Option(
        min=1, help="Windows between training sequences (overlap; default: the preset's).")] = None,
    max_sequences: Annotated[int | None, typer.Option(
        "--max-sequences", min=1, help="Use at most this many training sequences.")] = None,
    reference_fraction: Annotated[float | None, typer.Option(
        "--reference-fraction", help="Part of the recording to train on (default 0.7).")] = None,
    init: Annotated[str | None, typer.Option(help="random (paper) | public (start from Θ).")] = None,
    adv_weight: Annotated[float | None, typer.Option("--adv-weight")] = None,
    adv_start: Annotated[float | None, typer.Option(
        "--adv-start", help="Fraction of the steps before the adversarial loss starts.")] = None,
    adv_cuts: Annotated[str | None, typer.Option(
        "--adv-cuts", help="Swaps the adversarial loss penalises: ends (the paper's two) | every "
                           "(also one random cut inside the middle per step; quick's default; "
                           "docs/privacy.md).")] = None,
    rev_weight: Annotated[float | None, typer.Option(
        "--rev-weight", min=0.0,
        help="Learned-rear term against reverse engineering (0: off; docs/privacy.md).")] = None,
    rev_loss: Annotated[str | None, typer.Option(
        "--rev-loss", help="What the learned-rear term penalises: sharpness (as L_adv) | corr "
                           "(squared correlation with F_Θ(E)).")] = None,
    key_weight: Annotated[float | None, typer.Option(
        "--key-weight", min=0.0,
        help="Wrong-key term: penalise the output's correlation with F_Θ(E) under a fresh "
             "watermark draw (0: off; docs/privacy.md).")] = None,
    middle_groups: Annotated[int | None, typer.Option(
        "--middle-groups", min=1,
        help="A middle equivariant to permutations of this many channel groups: its weights "
             "cannot hold the group order, the device's front and rear do (1: off; "
             "docs/privacy.md).")] = None,
    group_key_weight: Annotated[float | None, typer.Option(
        "--group-key-weight", min=0.0,
        help="With --middle-groups: penalise the private rear's correlation with F_Θ(E) when it "
             "reads the groups in a wrong order (default 1).")] = None,
    distance: Annotated[str | None, typer.Option(help="l1ssim | lpips")] = None,
    no_adv: Annotated[bool, typer.Option("--no-adv", help="Ablation: no adversarial loss.")] = False,
    no_watermark: Annotated[bool, typer.Option("--no-watermark", help="Ablation: no watermark.")] = False,
    watermark_std: Annotated[float | None, typer.Option(
        "--watermark-std", min=1e-3, help="Watermark N(0, std²) (paper: 1; docs/privacy.md).")] = None,
    seed: Annotated[int | None, typer.Option(
        help="Seed for order and crops (the watermark stays secret: os.urandom).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out.")] = False,
    denoise_ms: DenoiseOpt = None,
    device: Annotated[str | None, typer.Option(help="cpu | cuda")] = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load", help="Allow full unpickling.")] = False,
) -> None:
    """Per-room private re-training with the adversarial loss and the noise watermark."""
    from toolkit.train.retrain import retrain as run
    from toolkit.train.retrain import retrain_config

    cfg = retrain_config(preset.value, split=_parse_split(split) if split else None, epochs=epochs,
                         steps=steps,
                         lr=lr, batch_size=batch_size, crop=crop, stride=stride,
                         max_sequences=max_sequences, reference_fraction=reference_fraction,
                         init=init, adv_weight=adv_weight, adv_start=adv_start, adv_cuts=adv_cuts,
                         rev_weight=rev_weight,
                         rev_loss=rev_loss, key_weight=key_weight, middle_groups=middle_groups,
                         group_key_weight=group_key_weight, distance=distance, adv=False if no_adv else None,
                         watermark=False if no_watermark else None,
                         watermark_std=watermark_std, seed=seed, device=device,
                         denoise_us=_denoise(denoise_ms))
    path = run(scene, _shipped_base(base), out, cfg, resume=resume, allow_unsafe=unsafe_load)
    typer.echo(f"wrote {path} (watermark: {out / 'watermark.npy'}, keep it on the device)")


eval_app = typer.Typer(help="Evaluations (localization).", no_args_is_help=True)
app.add_typer(eval_app, name="eval")


@app.command("map")
def map_cmd(
    scene: Annotated[Path, typer.Argument(
        help="A scene directory (events + images.txt, groundtruth.txt, calib.txt), or a recording "
             "with events only (any format `evtool info` reads, or a folder holding one): then "
             "give --calib.")],
    out: Annotated[Path, typer.Option("--out", help="Map directory (e.g. SERVER_BUNDLE/map).")],
    calib: Annotated[Path | None, typer.Option(
        "--calib", help="Intrinsics and distortion (`evtool calibrate`'s calib.yaml, or a "
                        "calib.txt): maps a recording from its events alone, with no frames or "
                        "poses; the references are chosen along the recording by image motion.")
                     ] = None,
    model: BaseOpt = None,
    mode: Annotated[ProtectionMode, typer.Option(help="Protection mode.")] = ProtectionMode.NONE,
    from_frames: Annotated[bool, typer.Option("--from-frames", help="Map the intensity frames.")] = False,
    fraction: Annotated[float | None, typer.Option(
        help="Reference part of the sequence (a scene: 0.7, the rest are its queries; a recording "
             "with --calib: 1, all of it).")] = None,
    refine_intrinsics: Annotated[bool, typer.Option(
        "--refine-intrinsics", help="Let bundle adjustment refine the focal lengths and principal "
                                    "point (--calib maps; default: held at the calibration's).")
                                 ] = False,
    scale_distance: Annotated[tuple[float, float, float] | None, typer.Option(
        "--scale-distance", metavar="T_A T_B METRES",
        help="Metric scale: the camera moved METRES between the instants T_A and T_B (seconds "
             "from the recording's start). Without it a --calib map's scale is arbitrary.")
                              ] = None,
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="Replace a non-empty directory that is not a map.")] = False,
    denoise_ms: DenoiseOpt = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load")] = False,
) -> None:
    """Build the server's COLMAP map: from a scene's reference part, or (--calib) from a
    recording's events alone."""
    from runtime.io.scene import is_scene_dir

    quiet = logging.getLogger().level > logging.DEBUG  # COLMAP's log into OUT/logs/ unless -v
    if calib is None and not is_scene_dir(scene):
        raise EvtoolError(f"{scene}: a recording with no frames or poses; give --calib calib.yaml "
                          "(`evtool calibrate`, docs/your-camera.md), or a scene directory "
                          "(images.txt, groundtruth.txt, calib.txt)")
    if calib is not None:
        from runtime.calibration import load_calibration
        from runtime.io import open_events
        from toolkit.eval.reference_map import map_recording

        if from_frames or mode is not ProtectionMode.NONE:
            raise EvtoolError("a --calib map is made of the public network's reconstructions: "
                              "no --from-frames or --mode")
        from runtime.outputs import refuse_inputs_inside

        refuse_inputs_inside(out, [calib], "map")
        src = open_events(scene)
        res = map_recording(scene, out, load_calibration(calib, src.width, src.height),
                            model=_shipped_base(model), refine_intrinsics=refine_intrinsics,
                            scale_distance=scale_distance, overwrite=overwrite,
                            allow_unsafe=unsafe_load, denoise=_denoise(denoise_ms),
                            logs_in_map=quiet, **_given(fraction=fraction))
        typer.echo(f"map {out}: {res.describe()}")
        return
    if refine_intrinsics or scale_distance is not None:
        raise EvtoolError("--refine-intrinsics and --scale-distance go with --calib (a scene's map "
                          "uses its calib.txt and is aligned to its ground truth)")
    from toolkit.eval.reference_map import map_scene

    info = map_scene(scene, out, model=None if from_frames else _shipped_base(model), mode=mode.value,
                     from_frames=from_frames,
                     overwrite=overwrite, allow_unsafe=unsafe_load, denoise=_denoise(denoise_ms),
                     logs_in_map=quiet, **_given(fraction=fraction))
    typer.echo(f"map {out}: {info.num_registered} of {info.num_images} reference images registered, "
               f"{info.num_points3D} points")


@app.command()
def calibrate(
    recording: Annotated[Path, typer.Argument(
        help="Events of a checkerboard (or ChArUco board) moved before the camera: any format "
             "`evtool info` reads.")],
    board: Annotated[str, typer.Option(
        "--board", metavar="COLSxROWS",
        help="Checkerboard: inner corners (a 10x7-square board is 9x6); ChArUco: squares.")],
    square: Annotated[float, typer.Option("--square", help="A square's side in metres.")],
    out: Annotated[Path, typer.Option("--out", help="Calibration file to write.")] = Path("calib.yaml"),
    charuco: Annotated[bool, typer.Option(
        "--charuco", help="The board is a ChArUco board (OpenCV's DICT_4X4_50 markers).")] = False,
    max_views: Annotated[int, typer.Option("--max-views", min=3, help="Views calibrated on.")] = 40,
    min_views: Annotated[int, typer.Option(
        "--min-views", min=3, help="Fewest board views to calibrate on.")] = 8,
    width: WidthOpt = None,
    height: HeightOpt = None,
    overwrite: OverwriteFileOpt = False,
) -> None:
    """A frameless event camera's intrinsics and distortion: the board found in reconstructions
    made by the shipped base, sharp and varied views picked, OpenCV's calibration (prints the
    reprojection RMS and the views used; writes calib.yaml for --calib)."""
    from toolkit.calibrate import CalibrateConfig
    from toolkit.calibrate import calibrate as run

    cfg = CalibrateConfig(board=_parse_size(board, "--board"), square_m=square,
                          kind="charuco" if charuco else "checkerboard", max_views=max_views,
                          min_views=min_views)
    _size(width, height)
    res = run(recording, out, cfg, width=width, height=height, overwrite=overwrite)
    typer.echo(f"calibrated from {res.describe()}")
    typer.echo(f"wrote {out}")


@eval_app.command("localize")
def eval_localize(
    scenes: Annotated[list[Path], typer.Argument(help="Scene directories.")],
    model: BaseOpt = None,
    mode: Annotated[ProtectionMode, typer.Option(help="Protection mode.")] = ProtectionMode.NONE,
    baseline: Annotated[str | None, typer.Option(help="intensity: localize the frames.")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the results as JSON.")] = None,
    query: QueryOpt = QueryKind.POINTS,
    denoise_ms: DenoiseOpt = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load")] = False,
) -> None:
    """The paper's localization table: median errors and accuracy (0.1 m, 5°) per scene."""
    from toolkit.eval.localize import evaluate
    from toolkit.eval.reference_map import denoised_spec, load_mode_model

    net, wm, spec = load_mode_model(None if baseline else _shipped_base(model), allow_unsafe=unsafe_load)
    denoise = _denoise(denoise_ms)
    results = [evaluate(s, model=net, mode=mode.value, watermark=wm, baseline=baseline,
                        spec=denoised_spec(spec, net.cfg.num_bins, denoise, s) if net else spec,
                        query=query.value) for s in scenes]
    if json_out is not None:
        json_out.write_text(json.dumps(results if len(results) > 1 else results[0], indent=2))
    from rich.console import Console
    from rich.table import Table

    t = Table(title="localization (errors after Sim3 alignment to ground truth)")
    for c in ("scene", "mode", "t-err (m)", "R-err (°)", "acc", "queries", "registered/ref",
              "map err (m / °)"):
        t.add_column(c)
    for r in results:
        t.add_row(Path(r["scene"]).name, r["mode"], f"{r['t_err_median_m']:.3f}",
                  f"{r['r_err_median_deg']:.2f}", f"{r['accuracy']:.2f}", str(r["num_queries"]),
                  f"{r['num_registered']}/{r['num_reference']}",
                  f"{r['map_t_err_median_m']:.3f} / {r['map_r_err_median_deg']:.2f}")
    Console(width=120).print(t)


@eval_app.command("table")
def eval_table(
    scenes: Annotated[list[Path], typer.Argument(help="Scene directories (several seeds per condition).")],
    model: Annotated[Path | None, typer.Option(
        "--model", help="The public network (default: the shipped base, models/base-small.safetensors).")
                     ] = None,
    run: Annotated[list[Path] | None, typer.Option(
        "--run", help="Retrain run for the network / joint rows, used on the scene it was trained "
                      "on (repeat: one per room; else: not run).")] = None,
    tables: Annotated[str, typer.Option(help="Which of the paper's tables: b, c, a.")] = "b,c,a",
    work: Annotated[Path, typer.Option(
        "--work", help="Cache of images, maps and scores (reused by content).")] = Path("eval-table"),
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the report as JSON.")] = None,
    markdown: Annotated[Path | None, typer.Option("--markdown", help="Write the tables as Markdown.")] = None,
    query: QueryOpt = QueryKind.POINTS,
    denoise_ms: DenoiseOpt = None,
    map_draws: Annotated[int | None, typer.Option(
        "--map-draws", min=1, help="COLMAP maps per scene and row (seeded), pooled into each cell "
        "and its interval (default 3).")] = None,
    verbose: Annotated[bool, typer.Option(
        "--verbose", help="COLMAP's log lines on the terminal, not in WORK/logs/.")] = False,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load")] = False,
) -> None:
    """The paper's localization tables (loc_eval a, b, c) with 95% intervals over queries and
    scenes."""
    from runtime.server.mapping import colmap_logs
    from toolkit.eval.reference_map import load_mode_model
    from toolkit.eval.table import Network, TableRunner, run_table, runs_by_scene, to_markdown

    colmap_logs(None if verbose else work / "logs")
    net, _, spec = load_mode_model(_shipped_base(model), allow_unsafe=unsafe_load)
    assert net is not None
    private = {}
    for scene, r in runs_by_scene(scenes, run or []).items():
        pnet, wm, pspec = load_mode_model(r, allow_unsafe=unsafe_load)
        if wm is None:
            raise EvtoolError(f"{r}: not a retrain run (no watermark): --run takes `evtool "
                              "retrain`'s output directory")
        assert pnet is not None
        private[scene] = Network(pnet, wm, pspec)
    from toolkit.eval.table import DEFAULT_MAP_DRAWS

    runner = TableRunner(work, Network(net, None, spec), private, denoise=_denoise(denoise_ms),
                         query=query.value, map_draws=map_draws or DEFAULT_MAP_DRAWS)
    report = run_table(scenes, runner, [t.strip() for t in tables.split(",") if t.strip()])
    text = to_markdown(report)
    if json_out is not None:
        json_out.write_text(json.dumps(report, indent=2))
    if markdown is not None:
        markdown.write_text(text)
    typer.echo(text)


@client_app.command("localize")
def client_localize(
    bundle: Annotated[Path, typer.Option("--bundle", help="Device bundle directory.")],
    server: Annotated[str, typer.Option(help="Server URL.")],
    events: Annotated[Path | None, typer.Option(
        "--events", help="Event file or scene directory: every block of it.")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Output directory (poses.txt TUM + poses.json); with --live, the JSON-lines "
                      "file (default: standard output).")] = None,
    live: Annotated[str | None, typer.Option(
        "--live", help="A stream instead of --events: a file being written (followed), a pipe, "
                       "or - (standard input); Prophesee RAW EVT 2/3 or ECD text. The newest "
                       "block, --rate times a second.")] = None,
    rate: Annotated[float, typer.Option("--rate", min=0.01, help="--live: poses per second.")] = 2.0,
    stream_format: Annotated[str | None, typer.Option(
        "--format", help="--live: raw or text (default: from the name).")] = None,
    duration: Annotated[float | None, typer.Option(
        "--duration", min=0.0, help="--live: stop after this many seconds (default: when the "
        "stream ends, or Ctrl-C).")] = None,
    idle_exit: Annotated[float | None, typer.Option(
        "--idle-exit", min=0.0, help="--live on a file: stop when it has not grown for this many "
        "seconds (default: follow it until Ctrl-C).")] = None,
    replay: Annotated[bool, typer.Option(
        "--replay", help="--live: the source is a finished recording (any format), played at "
                         "its own speed, as a camera would deliver it.")] = False,
    token: Annotated[str | None, typer.Option(help="Bearer token (or EVTOOL_TOKEN).")] = None,
    transport: Annotated[Transport, typer.Option(
        help="How to reach the middle: block or stream (on the server), or local (everything "
             "on the device, with --server-bundle: the server receives only the localization "
             "queries); the localizer is always the server's.")] = Transport.BLOCK,
    server_bundle: Annotated[Path | None, typer.Option(
        "--server-bundle", help="--transport local: the server bundle whose middle runs here.")
                             ] = None,
    sensor_filter: Annotated[bool, typer.Option("--sensor-filter")] = False,
    query: QueryOpt = QueryKind.POINTS,
    unroll: UnrollOpt = None,
    window_events: WindowEventsOpt = None,
    width: WidthOpt = None,
    height: HeightOpt = None,
) -> None:
    """Reconstruct each block on the device, send only its SIFT features (keypoints, or lines
    through them, and descriptors), get poses. A query reconstructs the bundle's query windows
    (2); with the sensor filter the filter sees the bundle's whole block (10) first."""
    from runtime.bundle import load_bundle
    from runtime.device.localize_client import POSES_KIND, localize_stream, query_windows, write_poses
    from runtime.device.reconstructor import Reconstructor
    from runtime.outputs import check_replaceable

    dev = load_bundle(bundle, kind="device")
    _size(width, height)
    if live is not None:
        if events is not None:
            raise EvtoolError("give --events (a finished file) or --live (a stream), not both")
        return _localize_live(dev, live, server, token, transport, out, sensor_filter, query,
                              unroll, window_events, width, height, rate=rate, fmt=stream_format,
                              duration=duration, idle_exit=idle_exit, replay=replay,
                              server_bundle=server_bundle)
    if events is None or out is None:
        raise EvtoolError("client localize needs --events and --out (or --live SOURCE)")
    inputs = [events, bundle, *([server_bundle] if server_bundle is not None else [])]
    check_replaceable(out, POSES_KIND, what="poses folder", inputs=inputs)
    middle, client = _localize_middle(transport, dev, server, token, server_bundle)
    with client:
        filtered = sensor_filter or bool(dev.manifest.get("sensor_filter"))
        def query_reconstructor(u: int | None) -> Reconstructor:
            block, network = query_windows(dev.manifest, filtered, u)
            return Reconstructor(dev, middle, sensor_filter_on=sensor_filter or None, unroll=block,
                                 network_windows=network, window_events=window_events)

        rec, _ = _fit_short_clip(query_reconstructor, unroll, events, width, height)
        from runtime.progress import progress

        poses = []
        with progress("client localize", unit="blocks") as bar:
            for row in localize_stream(rec.iter_file(events, width, height), client,
                                       query=query.value):
                poses.append(row)
                bar.advance(1)
                bar.update(info=f"{sum(p['status'] == 'ok' for p in poses)} localized")
    if not poses:
        raise EvtoolError(rec.too_short(events, width, height))
    write_poses(poses, out, inputs=inputs)
    ok = sum(p["status"] == "ok" for p in poses)
    if ok == 0:  # nothing to use: not a success (the statuses say why)
        from collections import Counter

        why = ", ".join(f"{n} {s}" for s, n in Counter(p["status"] for p in poses).most_common())
        raise EvtoolError(f"localized none of {len(poses)} blocks ({why}); is the server's map of "
                          f"this room? (every block's status: {out}/poses.json)")
    typer.echo(f"localized {ok} of {len(poses)} blocks; poses in {out}")


def _localize_live(dev: Bundle, live: str, server: str, token: str | None, transport: Transport,
                   out: Path | None, sensor_filter: bool, query: QueryKind, unroll: int | None,
                   window_events: int | None, width: int | None, height: int | None, *,
                   rate: float, fmt: str | None, duration: float | None, idle_exit: float | None,
                   server_bundle: Path | None = None,
                   replay: bool) -> None:
    """``client localize --live``: the newest block of a stream, ``rate`` times a second."""
    import signal
    import sys
    import threading

    from runtime.device.live import json_lines, live_localize
    from runtime.device.localize_client import query_windows
    from runtime.device.reconstructor import Reconstructor, open_for_bundle
    from runtime.io.live import live_chunks, replay_chunks
    from runtime.outputs import check_output_file

    if out is not None and str(out) != "-":
        check_output_file(out, what="poses (JSON lines)")
    stop = threading.Event()
    if replay:
        src = open_for_bundle(live, dev, width, height)
        size, chunks = src.sensor_size, replay_chunks(src, stop)
    else:
        dec, chunks = live_chunks(live, stop, fmt=fmt, width=width, height=height,
                                  idle_exit_s=idle_exit, expect=dev.sensor_size)
        size = dec.size or dev.sensor_size  # a RAW stream's own is checked as its header arrives
    if size != dev.sensor_size:
        raise EvtoolError(f"{live}: sensor {size[0]}x{size[1]}, the bundle was exported for "
                          f"{dev.sensor_size[0]}x{dev.sensor_size[1]}")
    middle, client = _localize_middle(transport, dev, server, token, server_bundle)
    filtered = sensor_filter or bool(dev.manifest.get("sensor_filter"))
    block, network = query_windows(dev.manifest, filtered, unroll)
    rec = Reconstructor(dev, middle, sensor_filter_on=sensor_filter or None, unroll=block,
                        network_windows=network, window_events=window_events)
    sink = sys.stdout if out is None or str(out) == "-" else open(out, "w")  # noqa: SIM115
    previous = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, lambda *_: stop.set())  # Ctrl-C: finish the tick, then stop
    try:
        with client:
            summary = live_localize(rec, client, rec.step.windows(chunks), rate_hz=rate,
                                    write=json_lines(sink), query=query.value,
                                    duration_s=duration, stop=stop)
    finally:
        signal.signal(signal.SIGINT, previous)
        if sink is not sys.stdout:
            sink.close()
    typer.echo(f"live: {summary.describe()}", err=True)


audit_app = typer.Typer(help="Privacy audits: the paper's attacks and face blurring.",
                        no_args_is_help=True)
app.add_typer(audit_app, name="audit")


def _print_rows(title: str, columns: list[str], rows: list[list[str]]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title)
    for c in columns:
        t.add_column(c)
    for r in rows:
        t.add_row(*r)
    Console(width=140).print(t)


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
    net = load_checkpoint(_shipped_base(model), allow_unsafe=unsafe_load)[0].eval()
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
    result = audit_query(train_images, held, steps=steps, attacks=attacks,
                         log=lambda m: log.info("%s", m))
    if figure_out is not None:
        cv2.imwrite(str(figure_out), (figure(result) * 255).astype("uint8"))
    result.pop("outputs")  # images: the figure's, not JSON
    if json_out is not None:
        json_out.write_text(json.dumps(result, indent=2))
    c = result["reference"]["constant image"]
    rows = [[name, f"{sc['mae']:.3f}", f"{sc['ssim']:.3f}", f"{sc['corr']:.2f}",
             result["verdicts"].get(name, "")]
            for name, sc in [*result["attacks"].items(), *result["reference"].items()]]
    _print_rows(f"feature inversion on {result['queries']} held-out queries ({result['train_images']} "
                f"public training images; constant image corr {c['corr']:.2f})",
                ["attack", "MAE", "SSIM", "corr", "verdict"], rows)


@audit_app.command("sensor")
def audit_sensor_cmd(
    scene: Annotated[Path, typer.Argument(
        help="Scene with face masks (simulator preset people), or a recording with --labels.")],
    model: BaseOpt = None,
    variant: Annotated[list[FilterVariant] | None, typer.Option(
        help="Filter variants to audit (repeatable; default: paper and reference-code).")] = None,
    all_variants: Annotated[bool, typer.Option(
        "--all-variants", help="Every row of Tables sensor_eval, A.2 and A.3.")] = False,
    map_scene: Annotated[Path | None, typer.Option(
        "--map-scene", help="Map from this recording of the room (e.g. without people).")] = None,
    no_localize: Annotated[bool, typer.Option("--no-localize", help="Skip the localization cost.")
                           ] = False,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the results as JSON.")] = None,
    figures: Annotated[Path | None, typer.Option(help="Save side-by-side face crops here.")] = None,
    mask_model: Annotated[Path | None, typer.Option(
        "--mask-model", help="Face mask ONNX for the face-mask rows (default: models/face-mask.onnx).")
                          ] = None,
    labels: Annotated[Path | None, typer.Option(
        help="Face boxes of a real recording: lines 'x0 y0 x1 y1' or 't0 t1 x0 y0 x1 y1' (seconds "
             "after the first event); the faces to score instead of a scene's masks.")] = None,
    unroll: Annotated[int, typer.Option(min=1, help="Windows per block (10; fewer for short "
                                                    "recordings).")] = 10,
    window_events: Annotated[int | None, typer.Option(
        "--window-events", min=1, help="Events per window (default: E2VID's 0.35·W·H).")] = None,
    gallery: Annotated[Path | None, typer.Option(
        help="A folder of photographs of the people in view: how often a recogniser "
             "re-identifies them in the filtered and unfiltered reconstructions.")] = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load")] = False,
) -> None:
    """Does the sensor filter blur faces, hide who they are, and keep localization? (paper
    Table sensor_eval, plus identity: dlib's face recogniser, the audit extra)."""
    from runtime.device.sensor_filter import FilterConfig
    from toolkit.audit.sensor import Variant, audit_sensor, default_variants, format_table, paper_variants

    net, _ = _load_model(_shipped_base(model), None, unsafe_load)
    fm = "" if mask_model is None else str(mask_model)
    if all_variants:
        rows = paper_variants(fm)
    elif variant:
        rows = [Variant("no filter", None)] + [Variant(v.value, FilterConfig.for_variant(v.value))
                                               for v in variant]
    else:
        rows = default_variants(fm)
    res = audit_sensor(scene, net, variants=rows, map_scene=map_scene, localize=not no_localize,
                       figures=figures, labels=labels, unroll=unroll, window_events=window_events,
                       gallery=gallery)
    if json_out is not None:
        json_out.write_text(json.dumps(res, indent=2, default=float))
    _print_rows(f"{scene}: {res['face_blocks']} of {res['blocks']} blocks with a face",
                ["variant", "accuracy (localized)", "t / R error", "face sharpness filt/unfilt",
                 "SSIM face / bg", "PSNR face / bg", "faces detected (on a face), sharpness",
                 "same person as unfiltered (median distance)"],
                format_table(res))
    strangers = (res.get("identity") or {}).get("strangers")
    if strangers:
        typer.echo(f"identity: dlib's recogniser calls two faces one person below distance "
                   f"{res['identity']['same_person_below']}; {strangers['pairs']} pairs of different "
                   f"people: {100 * strangers['same_share']:.0f}% 'the same' (median "
                   f"{strangers['distance_median']:.2f}), the floor a filter cannot go under; the "
                   f"unfiltered faces filled flat: {100 * res['identity']['faceless']['same_share']:.0f}% "
                   f"still 'the same person' (below that, 'same person' cannot be read)")


face_mask_app = typer.Typer(help="The sensor filter's learned face mask.", no_args_is_help=True)
app.add_typer(face_mask_app, name="face-mask")


@face_mask_app.command("train")
def face_mask_train_cmd(
    scenes: Annotated[list[Path], typer.Argument(
        help="Training scenes: people scenes (with face masks) and others (negatives).")],
    out: Annotated[Path, typer.Option("--out", help="ONNX file to write (and OUT.json).")],
    val: Annotated[list[Path] | None, typer.Option(help="Held-out scenes to score (repeatable).")
                   ] = None,
    steps: Annotated[int, typer.Option(min=1)] = 1500,
    seed: Annotated[int, typer.Option()] = 0,
) -> None:
    """Train the face mask on simulated scenes and export it for the device (onnxruntime)."""
    from toolkit.train.face_mask import train_face_mask

    rep = train_face_mask(scenes, out, steps=steps, seed=seed, val=val or [])
    for k, v in rep.items():
        if isinstance(v, dict):
            typer.echo(f"{k}: face pixels covered {v['face_cover']:.2f}, background {v['bg_cover']:.3f}, "
                       f"IoU {v['iou']:.2f}")
    typer.echo(f"wrote {out} ({rep['parameters']} parameters, {rep['minutes']} min)")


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

    base, _ = load_checkpoint(_shipped_base(model), allow_unsafe=unsafe_load)
    base.eval()
    for p in base.parameters():
        p.requires_grad_(False)
    over: dict[str, Any] = {}
    if splits:
        over["splits"] = tuple(_parse_split(x.strip()) for x in splits.split(";") if x.strip())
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
    extra = _audit_rows(audits or [], base, fcfg.windows)  # a bad JSON is refused before the run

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
    rows += [[f"{r['split'][0]},{r['split'][1]}", r["protection"], f"{100 * r['device_share']:.1f}%",
              f"{r['legitimate']['mae']:.3f} ({r['legitimate']['mae'] / c['mae']:.2f}x) / "
              f"{r['legitimate']['corr']:.2f}",
              f"{r['scores']['mae']:.3f} / {r['scores']['ssim']:.2f} / {r['scores']['corr']:.2f}",
              r["attack"], "yes" if recovers_view(r["scores"], r["constant"]) else "no"] for r in extra]
    _print_rows(f"the frontier on {scene} ({res['held_out_blocks']} held-out blocks; constant image "
                f"{c['mae']:.3f} / {c['ssim']:.2f} / {c['corr']:.2f})",
                ["k,j", "protection", "device", "legitimate MAE / corr", "strongest attack MAE / SSIM / corr",
                 "attack", "recovers the view"], rows)


def _audit_rows(paths: list[Path], model: Any, unroll: int, size: tuple[int, int] | None = None
                ) -> list[dict[str, Any]]:
    """The rows of ``audit network`` / ``audit frontier`` JSONs, with the device's share of the
    compute at their split for ``model`` at ``size`` (DAVIS240C's by default; for ``plan
    --audit`` and the frontier figure)."""
    from runtime.io import DAVIS240C_SIZE
    from toolkit.audit.frontier import device_share, leakage_rows

    rows = []
    for p in paths:
        if not p.is_file():
            raise EvtoolError(f"audit JSON not found: {p}")
        try:
            rows += leakage_rows(json.loads(p.read_text()))
        except (ValueError, KeyError, TypeError) as e:
            raise EvtoolError(f"{p}: not an audit JSON ({e})") from None
    if rows:
        share = device_share(model, *(size or DAVIS240C_SIZE), unroll)
        for r in rows:
            r["device_share"] = share.get(tuple(r["split"]), float("nan"))
    return rows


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
    cfg = attack_config(preset, **_given(seeds=seeds, attacks=chosen, attacker_noise=attacker_noise,
                                         inversion_steps=attack_steps, reverse_steps=attack_steps))
    res = audit_network(runs, public, base=base, cfg=cfg, figures=figures, allow_unsafe=unsafe_load,
                        save_attackers=save_attackers)
    if json_out is not None:
        json_out.write_text(json.dumps(res, indent=2))
    _print_rows(f"attacks on {res['scene']} ({res['held_out_blocks']} held-out blocks; MAE / "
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


def _parse_size(size: str, option: str = "--size") -> tuple[int, int]:
    from runtime.io import MAX_SENSOR_SIDE

    try:
        w, h = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise EvtoolError(f"{option} must look like {'240x180' if option == '--size' else '9x6'}, "
                          f"got {size[:40]!r}") from None
    if not (0 < w <= MAX_SENSOR_SIDE and 0 < h <= MAX_SENSOR_SIDE):
        raise EvtoolError(f"{option} {w}x{h}: each side must be 1..{MAX_SENSOR_SIDE}")
    return w, h


@app.command()
def simulate(
    out_dir: Annotated[Path, typer.Argument(help="Scene directory to write (ECD layout).")],
    preset: Annotated[SimPreset, typer.Option(help="Scene preset.")] = SimPreset.ROOM,
    seed: Annotated[int | None, typer.Option(help="Random seed (deterministic; 0).")] = None,
    duration: Annotated[float | None, typer.Option(help="Seconds of events (6).", min=0.01)] = None,
    size: Annotated[str | None, typer.Option(help="Sensor size WxH (240x180).")] = None,
    fps_render: Annotated[float | None, typer.Option(
        "--fps-render", help="Render rate (default: the preset's).")] = None,
    no_txt: Annotated[bool, typer.Option("--no-txt", help="Skip events.txt (keep .npz).")] = False,
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="Write into a non-empty directory that is not a simulated scene "
                            "(its files of the same names are replaced).")] = False,
    illumination: Annotated[float | None, typer.Option(
        help="The room's light as a fraction of full light, 0 < X <= 1, seen by both sensors "
             "(default: the preset's; dark 0.1; hdr 1, its lamp at full flux). A scene at "
             "another level than its preset's is its own condition in `eval table` "
             "(e.g. dark@0.01).")] = None,
    face_set: Annotated[str | None, typer.Option(
        "--face-set", help="The people's faces: drawn, real (real face photographs, "
                           "toolkit/simulator/faces/) or a folder of face images (default: the "
                           "preset's; people-real: real).")] = None,
) -> None:
    """Simulate an event camera in a textured room along a known trajectory."""
    from toolkit.simulator import preset_config, simulate_scene

    w, h = _parse_size(size) if size else (None, None)
    cfg = preset_config(preset.value, seed=seed, duration_s=duration, width=w, height=h,
                        fps_render=fps_render, illumination=illumination, face_set=face_set)
    path = simulate_scene(out_dir, cfg, txt=not no_txt, overwrite=overwrite)
    light = "" if cfg.illumination == 1.0 else f", {cfg.illumination:g} of full light"
    typer.echo(f"wrote {cfg.preset} scene ({cfg.duration_s:g} s, {cfg.width}x{cfg.height}, seed "
               f"{cfg.seed}{light}) to {path}")


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Output directory.")] = Path("demo-out"),
    duration: Annotated[float, typer.Option(help="Seconds of simulated events.")] = 8.0,
    verbose: Annotated[bool, typer.Option(
        "--verbose", help="Library logs (COLMAP, the server) on the terminal, not in OUT/logs.")] = False,
) -> None:
    """End-to-end demo on built-in synthetic data (grows with the pipeline)."""
    from toolkit.demo import run_demo

    run_demo(out=out, duration_s=duration, verbose=verbose)


def _plain(doc: str) -> str:
    """A docstring as ``--help`` shows it: reST roles and literals as plain text, each paragraph
    one line (the terminal wraps it), paragraphs kept apart."""
    import inspect
    import re

    text = re.sub(r":(?:class|func|mod|data|meth|attr):`~?([^`]+)`", r"\1", inspect.cleandoc(doc))
    text = re.sub(r"``([^`]+)``", r"'\1'", text)
    return "\n\n".join(" ".join(p.split()) for p in re.split(r"\n\s*\n", text))


def _tidy_help(group: typer.Typer) -> None:
    """Every command's help from its docstring through :func:`_plain`, in every group."""
    for info in group.registered_commands:
        doc = info.help or (info.callback.__doc__ if info.callback else None)
        if doc:
            info.help = _plain(doc)
            info.short_help = info.short_help or info.help.split("\n\n")[0]
    for sub in group.registered_groups:
        if sub.typer_instance is not None:
            _tidy_help(sub.typer_instance)


_tidy_help(app)


def main() -> None:
    """Console entry point: user errors become one line and exit code 2."""
    try:
        app()
    except EvtoolError as e:
        typer.echo(f"evtool: error: {e}", err=True)
        raise SystemExit(2) from None
    except OSError as e:  # the machine said no (disk full, permissions, a device): not a bug
        where = f"{e.filename}: " if e.filename else ""
        typer.echo(f"evtool: error: {where}{e.strerror or e}", err=True)
        raise SystemExit(2) from None
    except MemoryError:
        typer.echo("evtool: error: out of memory (the input is larger than this machine holds)",
                   err=True)
        raise SystemExit(2) from None
    except KeyboardInterrupt:
        typer.echo("evtool: interrupted", err=True)
        raise SystemExit(130) from None


if __name__ == "__main__":
    main()
