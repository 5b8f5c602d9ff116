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
