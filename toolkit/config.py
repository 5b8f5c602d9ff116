"""Named presets of frozen dataclasses, with user overrides checked against their fields
(STYLE: never ``eval`` a string; an unknown key is an error, ``None`` means "keep")."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, TypeVar

from runtime.errors import EvtoolError

T = TypeVar("T")


def from_preset(presets: Mapping[str, T], name: str, overrides: Mapping[str, Any], what: str) -> T:
    """``presets[name]`` with the non-None ``overrides`` applied."""
    if name not in presets:
        raise EvtoolError(f"unknown preset {name!r} (expected one of {', '.join(presets)})")
    base = presets[name]
    names = {f.name for f in dataclasses.fields(base)}  # type: ignore[arg-type]
    bad = set(overrides) - names
    if bad:
        raise EvtoolError(f"unknown {what} settings: {', '.join(sorted(bad))}")
    return dataclasses.replace(base, **{k: v for k, v in overrides.items() if v is not None})  # type: ignore[type-var]


CLI_KEY = "cli"  # the field metadata key a setting's command-line option lives under


def cli_option(help: str, *, flag: str | None = None, min: float | None = None) -> dict[str, Any]:
    """Metadata for a config field that is also a command-line option
    (``field(default=..., metadata=cli_option(...))``): its help, its flag (default
    ``--name-with-dashes``) and a lower bound. The command derives the option from the field
    (:func:`toolkit.cli.common.config_options`), so a new setting is one field."""
    return {CLI_KEY: {"help": help, "flag": flag, "min": min}}
