"""Shared pieces of the command line: the app, common options, small parsers."""

from __future__ import annotations

import dataclasses
import inspect
import json
import logging
import sys
import typing
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

import typer

from runtime.choices import (
    QueryKind,
)
from runtime.errors import EvtoolError
from runtime.io.formats import FORMATS
from toolkit.config import CLI_KEY

if TYPE_CHECKING:
    from toolkit.audit.results import LeakageRow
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


F = TypeVar("F", bound=Callable[..., Any])


def config_options(config: type) -> Callable[[F], F]:
    """A command taking ``**settings`` gets one option per field of the dataclass ``config``
    that carries :func:`toolkit.config.cli_option` metadata: its flag, help and lower bound from
    the field, its type the field's (``X | None`` as ``X``; a bool's flag names both sides,
    ``--localize/--no-localize``), default None (the preset's). The
    command passes ``settings`` on as overrides, so a new setting is one field."""

    def add(command: F) -> F:
        hints = typing.get_type_hints(config)
        sig = inspect.signature(command)
        own = [p for p in sig.parameters.values() if p.kind is not inspect.Parameter.VAR_KEYWORD]
        derived = []
        for f in dataclasses.fields(config):
            meta = f.metadata.get(CLI_KEY)
            if meta is None:
                continue
            kinds = [t for t in typing.get_args(hints[f.name]) if t is not type(None)] or [hints[f.name]]
            if len(kinds) != 1 or kinds[0] not in (int, float, str, bool, Path):
                raise TypeError(f"{config.__name__}.{f.name}: an option needs one int, float, str, "
                                f"bool or Path type")
            flag = meta["flag"] or "--" + f.name.replace("_", "-")
            if kinds[0] is bool and "/" not in flag:
                raise TypeError(f"{config.__name__}.{f.name}: a bool option's flag is '--on/--off'")
            extra = {} if meta["min"] is None else {"min": meta["min"]}
            option = typer.Option(flag, help=meta["help"], **extra)
            derived.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=None,
                                             annotation=Annotated[kinds[0] | None, option]))
        clash = {p.name for p in own} & {p.name for p in derived}
        if clash:
            raise TypeError(f"{command.__name__}: {', '.join(sorted(clash))} both own and derived")
        command.__signature__ = sig.replace(parameters=[*own, *derived])  # type: ignore[attr-defined]
        return command

    return add


def given_options(**options: Any) -> dict[str, Any]:
    """The options the user gave (None = "keep the library's default")."""
    return {k: v for k, v in options.items() if v is not None}


def shipped_base(model: Path | None) -> Path:
    from toolkit.models.checkpoint import SHIPPED_BASE

    return SHIPPED_BASE if model is None else model


def parse_denoise(ms: str | None) -> int | str | None:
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


def size_options(width: int | None, height: int | None) -> dict[str, Any]:
    if (width is None) != (height is None):
        raise EvtoolError("give both --width and --height, or neither")
    return {"width": width, "height": height}


def parse_split(split: str) -> tuple[int, int]:
    try:
        k, j = (int(v) for v in split.split(","))
    except ValueError:
        raise EvtoolError(f"--split must look like 2,2 (front layers, rear layers), got {split!r}") from None
    return k, j


def load_model(source: Path | None, preset: str | None, unsafe: bool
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


def parse_size(size: str, option: str = "--size") -> tuple[int, int]:
    from runtime.io import MAX_SENSOR_SIDE

    try:
        w, h = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise EvtoolError(f"{option} must look like {'240x180' if option == '--size' else '9x6'}, "
                          f"got {size[:40]!r}") from None
    if not (0 < w <= MAX_SENSOR_SIDE and 0 < h <= MAX_SENSOR_SIDE):
        raise EvtoolError(f"{option} {w}x{h}: each side must be 1..{MAX_SENSOR_SIDE}")
    return w, h


def print_rows(title: str, columns: list[str], rows: list[list[str]]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title)
    for c in columns:
        t.add_column(c)
    for r in rows:
        t.add_row(*r)
    Console(width=140).print(t)


def audit_rows(paths: list[Path], model: Any, unroll: int, size: tuple[int, int] | None = None
                ) -> list[LeakageRow]:
    """The rows of ``audit network`` / ``audit frontier`` JSONs, with the device's share of the
    compute at their split for ``model`` at ``size`` (DAVIS240C's by default; for ``plan
    --audit`` and the frontier figure)."""
    from runtime.io import DAVIS240C_SIZE
    from toolkit.audit.frontier import device_share, leakage_rows

    rows: list[LeakageRow] = []
    for p in paths:
        if not p.is_file():
            raise EvtoolError(f"audit JSON not found: {p}")
        try:
            rows += leakage_rows(json.loads(p.read_text()))
        except (ValueError, KeyError, TypeError) as e:
            raise EvtoolError(f"{p}: not an audit JSON ({e})") from None
    if not rows:
        return rows
    share = device_share(model, *(size or DAVIS240C_SIZE), unroll)
    return [dataclasses.replace(r, device_share=share.get(r.split, float("nan"))) for r in rows]


def _plain(doc: str) -> str:
    """A docstring as ``--help`` shows it: reST roles and literals as plain text, each paragraph
    one line (the terminal wraps it), paragraphs kept apart."""
    import inspect
    import re

    text = re.sub(r":(?:class|func|mod|data|meth|attr):`~?([^`]+)`", r"\1", inspect.cleandoc(doc))
    text = re.sub(r"``([^`]+)``", r"'\1'", text)
    return "\n\n".join(" ".join(p.split()) for p in re.split(r"\n\s*\n", text))


def tidy_help(group: typer.Typer) -> None:
    """Every command's help from its docstring through :func:`_plain`, in every group."""
    for info in group.registered_commands:
        doc = info.help or (info.callback.__doc__ if info.callback else None)
        if doc:
            info.help = _plain(doc)
            info.short_help = info.short_help or info.help.split("\n\n")[0]
    for sub in group.registered_groups:
        if sub.typer_instance is not None:
            tidy_help(sub.typer_instance)
