"""Maps and evaluations: evtool map, calibrate, eval localize, eval table."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated

import typer

from runtime.choices import (
    ProtectionMode,
    QueryKind,
)
from runtime.errors import EvtoolError
from toolkit.cli.common import (
    BaseOpt,
    DenoiseOpt,
    HeightOpt,
    OverwriteFileOpt,
    QueryOpt,
    WidthOpt,
    app,
    given_options,
    parse_denoise,
    parse_size,
    shipped_base,
    size_options,
)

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
                            model=shipped_base(model), refine_intrinsics=refine_intrinsics,
                            scale_distance=scale_distance, overwrite=overwrite,
                            allow_unsafe=unsafe_load, denoise=parse_denoise(denoise_ms),
                            logs_in_map=quiet, **given_options(fraction=fraction))
        typer.echo(f"map {out}: {res.describe()}")
        return
    if refine_intrinsics or scale_distance is not None:
        raise EvtoolError("--refine-intrinsics and --scale-distance go with --calib (a scene's map "
                          "uses its calib.txt and is aligned to its ground truth)")
    from toolkit.eval.reference_map import map_scene

    info = map_scene(scene, out, model=None if from_frames else shipped_base(model), mode=mode.value,
                     from_frames=from_frames,
                     overwrite=overwrite, allow_unsafe=unsafe_load, denoise=parse_denoise(denoise_ms),
                     logs_in_map=quiet, **given_options(fraction=fraction))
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

    cfg = CalibrateConfig(board=parse_size(board, "--board"), square_m=square,
                          kind="charuco" if charuco else "checkerboard", max_views=max_views,
                          min_views=min_views)
    size_options(width, height)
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
    from toolkit.eval.results import ROW_HEADER

    net, wm, spec = load_mode_model(None if baseline else shipped_base(model), allow_unsafe=unsafe_load)
    denoise = parse_denoise(denoise_ms)
    results = [evaluate(s, model=net, mode=mode.value, watermark=wm, baseline=baseline,
                        spec=denoised_spec(spec, net.cfg.num_bins, denoise, s) if net else spec,
                        query=query.value) for s in scenes]
    if json_out is not None:
        rows = [r.to_json() for r in results]
        json_out.write_text(json.dumps(rows if len(rows) > 1 else rows[0], indent=2))
    from rich.console import Console
    from rich.table import Table

    t = Table(title="localization (errors after Sim3 alignment to ground truth)")
    for c in ROW_HEADER:
        t.add_column(c)
    for r in results:
        t.add_row(*r.row())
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
    net, _, spec = load_mode_model(shipped_base(model), allow_unsafe=unsafe_load)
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

    runner = TableRunner(work, Network(net, None, spec), private, denoise=parse_denoise(denoise_ms),
                         query=query.value, map_draws=map_draws or DEFAULT_MAP_DRAWS)
    report = run_table(scenes, runner, [t.strip() for t in tables.split(",") if t.strip()])
    text = to_markdown(report)
    if json_out is not None:
        json_out.write_text(json.dumps(report, indent=2))
    if markdown is not None:
        markdown.write_text(text)
    typer.echo(text)
