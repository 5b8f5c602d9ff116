"""Commands on event files: info, voxel, filter; simulate; the demo."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated

import typer

from runtime.choices import (
    FilterMask,
    FilterVariant,
)
from toolkit.choices import SimPreset
from toolkit.cli.common import (
    FormatOpt,
    HeightOpt,
    MaxGbOpt,
    OverwriteFileOpt,
    WidthOpt,
    app,
    given_options,
    parse_size,
    size_options,
)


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

    src = open_events(file, format=format, **size_options(width, height))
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
                            **given_options(num_bins=bins), **size_options(width, height))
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
    from runtime.device.filter import FilterConfig, default_filter
    from runtime.device.pipeline import write_filtered_blocks
    from runtime.device.windows import WindowSpec

    given = given_options(median=median, reflect=reflect, prefilter=prefilter, fill=fill,
                   detect_memory=detect_memory, detect_mirror=detect_mirror,
                   mask=None if mask is None else mask.value,
                   mask_model=None if mask_model is None else str(mask_model))
    cfg = (dataclasses.replace(default_filter(), **given) if variant is None
           else FilterConfig.for_variant(variant.value, **given))
    n = write_filtered_blocks(file, out, cfg, spec=WindowSpec(num_events=window_events),
                              format=format, overwrite=overwrite, max_bytes=int(max_gb * 1e9),
                              **given_options(num_bins=bins, unroll=unroll),
                              **size_options(width, height))
    typer.echo(f"wrote {n} filtered blocks to {out}")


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

    w, h = parse_size(size) if size else (None, None)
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
