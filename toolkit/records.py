"""Typed results as JSON: a frozen dataclass to plain JSON values and back, checked against its
fields on the way in (an unknown key, a missing field without a default or a value of the wrong
type is an error naming where it is), so a writer and a reader sharing a type cannot drift apart."""

from __future__ import annotations

import copy
import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from runtime.errors import EvtoolError

T = TypeVar("T")
R = TypeVar("R", bound="Record")


class RecordError(ValueError):
    """A JSON value that does not fit its record type."""


OMIT_NONE = "omit_none"  # a record class's ClassVar: its unset optional fields are left out


def to_json(record: Any) -> Any:
    """Plain JSON values (dicts, lists, numbers, strings, None) of a dataclass instance. A
    record class with ``omit_none: ClassVar[bool] = True`` leaves out each of its fields whose
    value is None and whose default is None (a table row without localization columns has no
    such keys; :func:`from_json` reads them back as their default); every other None is written."""
    return _plain(record)


def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        omit = getattr(v, OMIT_NONE, False)
        out = {}
        for f in dataclasses.fields(v):
            x = getattr(v, f.name)
            if not (omit and x is None and f.default is None):
                out[f.name] = _plain(x)
        return out
    if isinstance(v, (list, tuple)):
        return type(v)(_plain(x) for x in v)
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return copy.deepcopy(v)


def from_json(cls: type[T], data: Any, where: str = "") -> T:
    """An instance of the dataclass ``cls`` from ``data`` (what :func:`to_json` wrote)."""
    where = where or cls.__name__
    if not isinstance(data, dict):
        raise RecordError(f"{where}: expected an object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise RecordError(f"{where}: unknown field(s) {', '.join(map(str, unknown[:5]))}")
    kw = {k: value_of(hints[k], v, f"{where}.{k}") for k, v in data.items()}
    try:
        return cls(**kw)
    except TypeError as e:  # a required field missing
        raise RecordError(f"{where}: {e}") from None


def value_of(tp: Any, v: Any, where: str) -> Any:
    """``v`` (a JSON or YAML value) as the type ``tp`` (a field's annotation), or RecordError."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return v
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        errors = []
        arms = [a for a in args if a is not type(None)]
        arms.sort(key=lambda a: a is not type(v))  # an arm of the value's own type first (2 stays an int)
        for a in arms:
            try:
                return value_of(a, v, where)
            except RecordError as e:
                errors.append(str(e))
        raise RecordError("; ".join(errors))
    if dataclasses.is_dataclass(tp):
        return from_json(tp, v, where)  # type: ignore[arg-type]
    if origin is list:
        if not isinstance(v, list):
            raise RecordError(f"{where}: expected a list, got {type(v).__name__}")
        return [value_of(args[0], x, f"{where}[{i}]") for i, x in enumerate(v)]
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:  # tuple[X, ...]
        if not isinstance(v, (list, tuple)):
            raise RecordError(f"{where}: expected a list, got {type(v).__name__}")
        return tuple(value_of(args[0], x, f"{where}[{i}]") for i, x in enumerate(v))
    if origin is tuple and args and args[-1] is not Ellipsis:
        if not isinstance(v, (list, tuple)) or len(v) != len(args):
            raise RecordError(f"{where}: expected {len(args)} values, got {v!r:.40}")
        return tuple(value_of(a, x, f"{where}[{i}]") for i, (a, x) in enumerate(zip(args, v, strict=True)))
    if origin is dict:
        if not isinstance(v, dict):
            raise RecordError(f"{where}: expected an object, got {type(v).__name__}")
        return {k: value_of(args[1], x, f"{where}.{k}") for k, x in v.items()}
    if tp is float and isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v)
    if tp in (int, str, bool) and isinstance(v, tp) and (tp is bool or not isinstance(v, bool)):
        return v
    raise RecordError(f"{where}: expected {getattr(tp, '__name__', tp)}, got {type(v).__name__} {v!r:.40}")


class Record:
    """A result type's JSON methods, for a frozen dataclass that subclasses it: :func:`to_json`,
    :func:`from_json` and :meth:`read` (a file it wrote, or an error naming the file and the
    field that does not fit)."""

    def to_json(self) -> Any:
        return to_json(self)

    @classmethod
    def from_json(cls: type[R], data: Any, where: str = "") -> R:
        return from_json(cls, data, where)

    @classmethod
    def read(cls: type[R], path: str | Path) -> R:
        path = Path(path)
        try:
            return from_json(cls, json.loads(path.read_text()), path.name)
        except (OSError, ValueError) as e:
            reason = str(e) if isinstance(e, RecordError) else f"not a {cls.__name__}'s JSON ({e})"
            raise EvtoolError(f"{path}: {reason}") from None
