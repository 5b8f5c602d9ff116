"""evtool client localize: poses from event files or a live stream."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from runtime.choices import (
    QueryKind,
    Transport,
)
from runtime.errors import EvtoolError

if TYPE_CHECKING:

    from runtime.bundle import Bundle
    from runtime.device.reconstructor import Reconstructor

from toolkit.cli.client import client_app, fit_short_clip, localize_middle
from toolkit.cli.common import (
    HeightOpt,
    QueryOpt,
    UnrollOpt,
    WidthOpt,
    WindowEventsOpt,
    size_options,
)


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
    size_options(width, height)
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
    middle, client = localize_middle(transport, dev, server, token, server_bundle)
    with client:
        filtered = sensor_filter or bool(dev.manifest.get("sensor_filter"))
        def query_reconstructor(u: int | None) -> Reconstructor:
            block, network = query_windows(dev.manifest, filtered, u)
            return Reconstructor(dev, middle, sensor_filter_on=sensor_filter or None, unroll=block,
                                 network_windows=network, window_events=window_events)

        rec, _ = fit_short_clip(query_reconstructor, unroll, events, width, height)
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
    middle, client = localize_middle(transport, dev, server, token, server_bundle)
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
