"""Device-side commands (no torch): evtool client reconstruct, and the middle they talk to."""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from runtime.choices import (
    Transport,
)
from runtime.errors import EvtoolError

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator

    from runtime.bundle import Bundle
    from runtime.device.client import KServeClient
    from runtime.device.reconstructor import BlockImage, Reconstructor
    from runtime.split_runtime import Middle

from toolkit.cli.common import (
    HeightOpt,
    UnrollOpt,
    WidthOpt,
    WindowEventsOpt,
    app,
    size_options,
)

client_app = typer.Typer(help="Device-side commands (no torch needed).", no_args_is_help=True)


app.add_typer(client_app, name="client")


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


def localize_middle(transport: Transport, dev: Bundle, server: str, token: str | None,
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


def fit_short_clip(make: Callable[[int | None], Reconstructor], unroll: int | None, events: Path,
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
    size_options(width, height)
    inputs = [events, bundle] + ([server_bundle] if server_bundle is not None else [])
    check_replaceable(out, IMAGES_KIND, what="image directory", inputs=inputs)
    middle, client = _middle(transport, dev, server, token, server_bundle, threads)
    rec, planned = fit_short_clip(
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
