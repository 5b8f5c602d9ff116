"""The ``evtool`` command line: a thin typer layer over library functions.

Commands parse options and call one function; heavy imports (torch, onnx, pycolmap) happen
inside the commands that need them, so ``evtool --help`` and the device commands work without
torch. Errors a user can cause (:class:`runtime.errors.EvtoolError`) end as one line on stderr
and exit code 2, never a traceback.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Annotated

import typer

from runtime.errors import EvtoolError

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
FormatOpt = Annotated[str | None, typer.Option("--format", help="ecd|dat|h5|aedat4|npz (default: detect).")]


@app.callback()
def _main(verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False
          ) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def _size(width: int | None, height: int | None) -> dict[str, int | None]:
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
    """Format, event count, duration, rate, sensor size and polarity balance of an event file."""
    from runtime.events import open_events, summarize

    stats = summarize(open_events(file, format=format, **_size(width, height)))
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
        ("rate", f"{stats['rate_ev_per_s'] / 1e6:.3f} Mev/s"),
        ("polarity", f"{stats['positive_ratio']:.1%} positive"),
    ]
    for k, v in rows:
        table.add_row(k, v)
    Console().print(table)


@app.command()
def voxel(
    file: Annotated[Path, typer.Argument(help="Event file or scene directory.")],
    out: Annotated[Path, typer.Option("--out", help="Output .npy: [num_windows, B, H, W] float32.")],
    bins: Annotated[int, typer.Option("--bins", min=1, help="Temporal bins B per window.")] = 5,
    window_events: Annotated[int | None, typer.Option(
        "--window-events", min=1, help="Events per window (default 0.35*W*H).")] = None,
    window_ms: Annotated[float | None, typer.Option(
        "--window-ms", min=0.001, help="Fixed window duration in ms instead.")] = None,
    width: WidthOpt = None,
    height: HeightOpt = None,
    format: FormatOpt = None,
    no_normalize: Annotated[bool, typer.Option("--no-normalize", help="Skip E2VID normalisation.")] = False,
) -> None:
    """Cut events into windows and write their E2VID voxel grids."""
    from runtime.pipeline import write_voxels
    from runtime.windows import WindowSpec

    spec = WindowSpec(num_events=window_events,
                      duration_us=None if window_ms is None else int(round(window_ms * 1000)))
    n, shape = write_voxels(file, out, spec=spec, num_bins=bins, normalize=not no_normalize,
                            format=format, **_size(width, height))
    typer.echo(f"wrote {n} windows {shape} to {out}")


@app.command("filter")
def filter_cmd(
    file: Annotated[Path, typer.Argument(help="Event file or scene directory.")],
    out: Annotated[Path, typer.Option("--out", help="Output .npz: voxels [blocks, unroll*B, H, W].")],
    median: Annotated[int, typer.Option(help="Temporal median window (bins, odd).")] = 13,
    reflect: Annotated[int, typer.Option(help="Maximum-reflection window (pixels, odd).")] = 23,
    variant: Annotated[str, typer.Option(
        help="paper | no-blend | no-median | no-reflect | gaussian | mean | reference-code")] = "paper",
    bins: Annotated[int, typer.Option(min=1, help="Temporal bins B per window.")] = 5,
    unroll: Annotated[int, typer.Option(min=1, help="Windows per block.")] = 10,
    window_events: Annotated[int | None, typer.Option(
        "--window-events", min=1, help="Events per window (default 0.35*W*H).")] = None,
    width: WidthOpt = None,
    height: HeightOpt = None,
    format: FormatOpt = None,
) -> None:
    """Sensor-level privacy filter: write filtered block voxels (and the raw ones)."""
    from runtime.pipeline import write_filtered_blocks
    from runtime.sensor_filter import FilterConfig
    from runtime.windows import WindowSpec

    cfg = FilterConfig(variant=variant, median=median, reflect=reflect)
    n = write_filtered_blocks(file, out, cfg, spec=WindowSpec(num_events=window_events),
                              num_bins=bins, unroll=unroll, format=format, **_size(width, height))
    typer.echo(f"wrote {n} filtered blocks to {out}")


def _parse_split(split: str) -> tuple[int, int]:
    try:
        k, j = (int(v) for v in split.split(","))
    except ValueError:
        raise EvtoolError(f"--split must look like 2,2 (front layers, rear layers), got {split!r}") from None
    return k, j


def _load_model(source: Path | None, preset: str | None, unsafe: bool) -> tuple[object, dict]:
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
    preset: Annotated[str | None, typer.Option(help="tiny | small | e2vid (architecture only).")] = None,
    size: Annotated[str, typer.Option(help="Sensor size WxH.")] = "240x180",
    unroll: Annotated[int, typer.Option(min=1, help="Windows per block.")] = 10,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON rows.")] = False,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load", help="Allow full unpickling.")] = False,
) -> None:
    """Device/server MACs, wire bytes and state placement for every candidate split."""
    from export.plan import plan as plan_rows

    model, _ = _load_model(checkpoint, preset or ("e2vid" if checkpoint is None else None), unsafe_load)
    w, h = _parse_size(size)
    rows = plan_rows(model, w, h, unroll)  # type: ignore[arg-type]
    if as_json:
        typer.echo(json.dumps(rows))
        return
    from rich.console import Console
    from rich.table import Table

    full = rows[0]["full_macs_window"]
    t = Table(title=f"splits at {w}x{h}, {unroll} windows per block (MACs from the ONNX graphs)")
    for col in ("k,j", "device GMAC/window", "device GMAC/block", "% of full/block",
                "server GMAC/window", "up MB fp32/fp16/int8", "down MB fp32/fp16/int8",
                "device states", "server sees"):
        t.add_column(col)
    for r in rows:
        t.add_row(f"{r['k']},{r['j']}", f"{r['device_macs_window'] / 1e9:.2f}",
                  f"{r['device_macs_block'] / 1e9:.2f}",
                  f"{100 * r['device_macs_block'] / (unroll * full):.1f}%",  # type: ignore[operator]
                  f"{r['server_macs_window'] / 1e9:.2f}",
                  "/".join(f"{r[f'up_bytes_{c}'] / 1e6:.2f}" for c in ("fp32", "fp16", "int8")),
                  "/".join(f"{r[f'down_bytes_{c}'] / 1e6:.2f}" for c in ("fp32", "fp16", "int8")),
                  ", ".join(r["device_states"]) or "-", str(r["server_sees"]))  # type: ignore[arg-type]
    Console(width=200).print(t)


@app.command("export")
def export_cmd(
    source: Annotated[Path, typer.Argument(help="Checkpoint (.safetensors / E2VID .pth.tar) or run dir.")],
    device_bundle: Annotated[Path, typer.Option("--device-bundle", help="Device bundle directory.")],
    server_bundle: Annotated[Path, typer.Option("--server-bundle", help="Server bundle directory.")],
    split: Annotated[str | None, typer.Option(
        help="k,j: front and rear layer counts (default: the run's, else 2,2).")] = None,
    codec: Annotated[str, typer.Option(help="Wire codec: fp16 | fp32 | int8.")] = "fp16",
    size: Annotated[str, typer.Option(help="Sensor size WxH.")] = "240x180",
    scene_id: Annotated[str, typer.Option("--scene-id", help="Scene name recorded in manifests.")] = "scene",
    unroll: Annotated[int, typer.Option(min=1, help="Windows per block.")] = 10,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load", help="Allow full unpickling.")] = False,
) -> None:
    """Write the device bundle (front/rear ONNX + watermark) and the server bundle (middle ONNX +
    Triton repository)."""
    from export.bundle import ExportSettings, export_bundles
    from toolkit.models.checkpoint import load_run_watermark

    model, meta = _load_model(source, None, unsafe_load)
    w, h = _parse_size(size)
    wm = load_run_watermark(source) if source.is_dir() else None
    run_split = (meta.get("extra") or {}).get("split")  # type: ignore[union-attr]
    k_j = _parse_split(split) if split else (tuple(run_split) if run_split else (2, 2))
    settings = ExportSettings(width=w, height=h, split=k_j, codec=codec,  # type: ignore[arg-type]
                              num_bins=model.cfg.num_bins, unroll=unroll, scene_id=scene_id)  # type: ignore[attr-defined]
    dev, srv = export_bundles(model, device_bundle, server_bundle, settings,  # type: ignore[arg-type]
                              watermark=wm, source=str(source))
    typer.echo(f"device bundle: {dev}  (watermark: {'yes' if wm is not None else 'no'})")
    typer.echo(f"server bundle: {srv}")


@app.command()
def pretrain(
    out: Annotated[Path, typer.Option("--out", help="Run directory (model.safetensors, logs).")],
    preset: Annotated[str, typer.Option(help="tiny | small | e2vid")] = "small",
    steps: Annotated[int | None, typer.Option(min=1, help="Training steps.")] = None,
    minutes: Annotated[float | None, typer.Option(help="Stop after this many minutes.")] = None,
    seed: Annotated[int | None, typer.Option(help="Random seed.")] = None,
    device: Annotated[str, typer.Option(help="cpu | cuda")] = "cpu",
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out.")] = False,
) -> None:
    """Train the public base network on simulated sequences (E2VID's recipe)."""
    from toolkit.pretrain import pretrain as run
    from toolkit.pretrain import pretrain_config

    cfg = pretrain_config(preset, steps=steps, minutes=minutes, seed=seed, device=device)
    path = run(out, cfg, resume=resume)
    typer.echo(f"wrote {path}")


@app.command("eval-recon")
def eval_recon_cmd(
    scene: Annotated[Path, typer.Argument(help="Scene directory (ECD layout with frames).")],
    model: Annotated[Path | None, typer.Option("--model", help="Checkpoint or run dir.")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the results as JSON.")] = None,
    max_blocks: Annotated[int | None, typer.Option("--max-blocks", min=1)] = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load", help="Allow full unpickling.")] = False,
) -> None:
    """Reconstruction quality (MAE, SSIM) of a model and two classical baselines."""
    from toolkit.eval_recon import eval_recon

    net = _load_model(model, None, unsafe_load)[0] if model is not None else None
    res = eval_recon(scene, net, max_blocks=max_blocks)  # type: ignore[arg-type]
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

    from runtime.server import load_tokens

    return load_tokens(token, token_file, os.environ.get("EVTOOL_TOKENS"))


@app.command()
def serve(
    server_bundle: Annotated[Path, typer.Argument(help="Server bundle directory.")],
    host: Annotated[str, typer.Option(help="Address to bind.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port.")] = 8000,
    token: Annotated[list[str] | None, typer.Option(help="Accepted bearer token (repeatable).")] = None,
    token_file: Annotated[Path | None, typer.Option("--token-file", help="One token per line.")] = None,
    threads: Annotated[int, typer.Option(min=1, help="onnxruntime threads per request.")] = 1,
    max_sequences: Annotated[int, typer.Option("--max-sequences", min=1)] = 64,
    idle_timeout: Annotated[float, typer.Option("--idle-timeout", help="Seconds.")] = 60.0,
) -> None:
    """Serve the middle part (and the localizer, once mapped) over KServe v2 / HTTP."""
    from runtime.server import serve as run

    run(server_bundle, host=host, port=port, tokens=_tokens(token, token_file), threads=threads,
        max_sequences=max_sequences, idle_timeout_s=idle_timeout)


@client_app.command("reconstruct")
def client_reconstruct(
    bundle: Annotated[Path, typer.Option("--bundle", help="Device bundle directory.")],
    events: Annotated[Path, typer.Option("--events", help="Event file or scene directory.")],
    out: Annotated[Path, typer.Option("--out", help="Output directory (PNGs + images.txt).")],
    server: Annotated[str | None, typer.Option(help="Server URL, e.g. http://127.0.0.1:8000.")] = None,
    token: Annotated[str | None, typer.Option(help="Bearer token (or EVTOOL_TOKEN).")] = None,
    mode: Annotated[str, typer.Option(help="block | stream | local")] = "block",
    server_bundle: Annotated[Path | None, typer.Option(
        "--server-bundle", help="For --mode local: run the middle in-process.")] = None,
    sensor_filter: Annotated[bool, typer.Option("--sensor-filter", help="Apply the sensor filter.")] = False,
    threads: Annotated[int, typer.Option(min=1)] = 1,
) -> None:
    """Reconstruct images from events with split inference against a server."""
    import os

    from runtime.bundle import check_pair, load_bundle
    from runtime.device import Reconstructor, write_images
    from runtime.progress import progress

    dev = load_bundle(bundle, kind="device")
    if mode == "local":
        if server_bundle is None:
            raise EvtoolError("--mode local needs --server-bundle")
        from runtime.split_runtime import LocalMiddle

        srv = load_bundle(server_bundle, kind="server")
        check_pair(dev, srv)
        middle: object = LocalMiddle(srv, threads)
    elif mode in ("block", "stream"):
        if server is None:
            raise EvtoolError(f"--mode {mode} needs --server URL")
        from runtime.client import BlockMiddle, KServeClient, StreamMiddle

        client = KServeClient(server, token or os.environ.get("EVTOOL_TOKEN"))
        name = str(dev.manifest.get("model_name", "middle"))
        middle = BlockMiddle(client, name) if mode == "block" else StreamMiddle(client, name)
    else:
        raise EvtoolError(f"--mode must be block, stream or local, got {mode!r}")
    rec = Reconstructor(dev, middle, sensor_filter_on=sensor_filter or None, threads=threads)  # type: ignore[arg-type]

    def images():  # type: ignore[no-untyped-def]
        with progress("reconstructing", unit="blocks") as bar:
            for b in rec.iter_file(events):
                bar.advance(1)
                yield b

    try:
        n = write_images(images(), out)
    finally:
        if mode in ("block", "stream"):
            client.close()
    typer.echo(f"wrote {n} images to {out}")


@app.command()
def retrain(
    scene: Annotated[Path, typer.Option("--scene", help="Scene directory or event file of the room.")],
    base: Annotated[Path, typer.Option("--base", help="Public base checkpoint (Θ).")],
    out: Annotated[Path, typer.Option("--out", help="Run directory.")],
    preset: Annotated[str, typer.Option(help="paper | tiny")] = "paper",
    split: Annotated[str | None, typer.Option(help="k,j (default 2,2).")] = None,
    epochs: Annotated[int | None, typer.Option(min=1)] = None,
    lr: Annotated[float | None, typer.Option()] = None,
    batch_size: Annotated[int | None, typer.Option("--batch-size", min=1)] = None,
    adv_weight: Annotated[float | None, typer.Option("--adv-weight")] = None,
    distance: Annotated[str | None, typer.Option(help="l1ssim | lpips")] = None,
    no_adv: Annotated[bool, typer.Option("--no-adv", help="Ablation: no adversarial loss.")] = False,
    no_watermark: Annotated[bool, typer.Option("--no-watermark", help="Ablation: no watermark.")] = False,
    seed: Annotated[int | None, typer.Option(
        help="Seed (tests only: the watermark then is not secret).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out.")] = False,
    device: Annotated[str, typer.Option(help="cpu | cuda")] = "cpu",
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load", help="Allow full unpickling.")] = False,
) -> None:
    """Per-room private re-training with the adversarial loss and the noise watermark."""
    from toolkit.retrain import retrain as run
    from toolkit.retrain import retrain_config

    cfg = retrain_config(preset, split=_parse_split(split) if split else None, epochs=epochs, lr=lr,
                         batch_size=batch_size, adv_weight=adv_weight, distance=distance,
                         adv=False if no_adv else None, watermark=False if no_watermark else None,
                         seed=seed, device=device)
    path = run(scene, base, out, cfg, resume=resume, allow_unsafe=unsafe_load)
    typer.echo(f"wrote {path} (watermark: {out / 'watermark.npy'}, keep it on the device)")


eval_app = typer.Typer(help="Evaluations (localization).", no_args_is_help=True)
app.add_typer(eval_app, name="eval")


def _mode_model(model: Path | None, mode: str, unsafe: bool) -> tuple[object, object]:
    if model is None:
        return None, None
    from toolkit.models.checkpoint import load_run_watermark

    net = _load_model(model, None, unsafe)[0]
    wm = load_run_watermark(model) if model.is_dir() else None
    return net, wm


@app.command("map")
def map_cmd(
    scene: Annotated[Path, typer.Argument(help="Scene directory.")],
    out: Annotated[Path, typer.Option("--out", help="Map directory (e.g. SERVER_BUNDLE/map).")],
    model: Annotated[Path | None, typer.Option("--model", help="Checkpoint or retrain run.")] = None,
    mode: Annotated[str, typer.Option(help="none | sensor | network | joint")] = "none",
    from_frames: Annotated[bool, typer.Option("--from-frames", help="Map the intensity frames.")] = False,
    fraction: Annotated[float, typer.Option(help="Reference part of the sequence.")] = 0.7,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load")] = False,
) -> None:
    """Build the server's COLMAP map from a scene's reference part."""
    from toolkit.eval_localize import EventImages, frame_images, make_map

    if from_frames:
        ref, _ = frame_images(scene, fraction)
    else:
        net, wm = _mode_model(model, mode, unsafe_load)
        if net is None:
            raise EvtoolError("give --model (or --from-frames)")
        ref, _ = EventImages(net, mode, wm).split(scene, fraction, 3)  # type: ignore[arg-type]
    info = make_map(scene, ref, out)
    typer.echo(f"map {out}: {info.num_registered} of {info.num_images} reference images registered, "
               f"{info.num_points3D} points")


@eval_app.command("localize")
def eval_localize(
    scenes: Annotated[list[Path], typer.Argument(help="Scene directories.")],
    model: Annotated[Path | None, typer.Option("--model", help="Checkpoint or retrain run.")] = None,
    mode: Annotated[str, typer.Option(help="none | sensor | network | joint")] = "none",
    baseline: Annotated[str | None, typer.Option(help="intensity: localize the frames.")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the results as JSON.")] = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load")] = False,
) -> None:
    """The paper's localization table: median errors and accuracy (0.1 m, 5°) per scene."""
    from toolkit.eval_localize import evaluate

    net, wm = _mode_model(model, mode, unsafe_load)
    results = [evaluate(s, model=net, mode=mode, watermark=wm, baseline=baseline)  # type: ignore[arg-type]
               for s in scenes]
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


@client_app.command("localize")
def client_localize(
    bundle: Annotated[Path, typer.Option("--bundle", help="Device bundle directory.")],
    events: Annotated[Path, typer.Option("--events", help="Event file or scene directory.")],
    server: Annotated[str, typer.Option(help="Server URL.")],
    out: Annotated[Path, typer.Option("--out", help="Output directory (poses.txt TUM + poses.json).")],
    token: Annotated[str | None, typer.Option(help="Bearer token (or EVTOOL_TOKEN).")] = None,
    mode: Annotated[str, typer.Option(help="block | stream")] = "block",
    sensor_filter: Annotated[bool, typer.Option("--sensor-filter")] = False,
) -> None:
    """Reconstruct each block on the device, send only SIFT keypoints + descriptors, get poses."""
    import os

    from runtime.bundle import load_bundle
    from runtime.client import BlockMiddle, KServeClient, StreamMiddle
    from runtime.device import Reconstructor
    from runtime.localize_client import localize_stream, write_poses

    dev = load_bundle(bundle, kind="device")
    with KServeClient(server, token or os.environ.get("EVTOOL_TOKEN")) as client:
        name = str(dev.manifest.get("model_name", "middle"))
        middle = BlockMiddle(client, name) if mode == "block" else StreamMiddle(client, name)
        rec = Reconstructor(dev, middle, sensor_filter_on=sensor_filter or None)
        poses = list(localize_stream(rec.iter_file(events), client))
    write_poses(poses, out)
    ok = sum(p["status"] == "ok" for p in poses)
    typer.echo(f"localized {ok} of {len(poses)} blocks; poses in {out}")


def _parse_size(size: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise EvtoolError(f"--size must look like 240x180, got {size!r}") from None
    return w, h


@app.command()
def simulate(
    out_dir: Annotated[Path, typer.Argument(help="Scene directory to write (ECD layout).")],
    preset: Annotated[str, typer.Option(help="room | fast | dark | people")] = "room",
    seed: Annotated[int, typer.Option(help="Random seed (deterministic).")] = 0,
    duration: Annotated[float, typer.Option(help="Seconds of events.", min=0.01)] = 6.0,
    size: Annotated[str, typer.Option(help="Sensor size WxH.")] = "240x180",
    fps_render: Annotated[float | None, typer.Option(
        "--fps-render", help="Render rate (default: the preset's).")] = None,
    no_txt: Annotated[bool, typer.Option("--no-txt", help="Skip events.txt (keep .npz).")] = False,
) -> None:
    """Simulate an event camera in a textured room along a known trajectory."""
    from toolkit.simulator import preset_config, simulate_scene

    w, h = _parse_size(size)
    cfg = preset_config(preset, seed=seed, duration_s=duration, width=w, height=h,
                        fps_render=fps_render)
    path = simulate_scene(out_dir, cfg, txt=not no_txt)
    typer.echo(f"wrote {cfg.preset} scene ({duration:g} s, {w}x{h}, seed {seed}) to {path}")


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Output directory.")] = Path("demo-out"),
    duration: Annotated[float, typer.Option(help="Seconds of simulated events.")] = 8.0,
) -> None:
    """End-to-end demo on built-in synthetic data (grows with the pipeline)."""
    from toolkit.demo import run_demo

    run_demo(out=out, duration_s=duration)


def main() -> None:
    """Console entry point: user errors become one line and exit code 2."""
    try:
        app()
    except EvtoolError as e:
        typer.echo(f"evtool: error: {e}", err=True)
        raise SystemExit(2) from None
    except KeyboardInterrupt:
        typer.echo("evtool: interrupted", err=True)
        raise SystemExit(130) from None


if __name__ == "__main__":
    main()
