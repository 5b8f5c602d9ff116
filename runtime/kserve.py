"""The KServe v2 / Open Inference Protocol over HTTP, with the binary tensor extension.

A request or response body is a JSON header, optionally followed by raw little-endian tensor
bytes; ``Inference-Header-Content-Length`` gives the JSON header's length. Each binary tensor
says its byte count in ``parameters.binary_data_size``, in the order of the JSON list.

Shared by the server (:mod:`runtime.server.app`) and the stdlib client (:mod:`runtime.device.client`);
``tritonclient`` speaks the same bytes (``tests/test_serve.py`` proves it).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

HEADER = "Inference-Header-Content-Length"

DATATYPES: dict[str, np.dtype[Any]] = {
    "FP32": np.dtype("<f4"), "FP16": np.dtype("<f2"), "FP64": np.dtype("<f8"),
    "INT8": np.dtype("i1"), "UINT8": np.dtype("u1"), "INT16": np.dtype("<i2"),
    "INT32": np.dtype("<i4"), "INT64": np.dtype("<i8"), "BOOL": np.dtype("?")}
_BY_DTYPE = {v.name: k for k, v in DATATYPES.items()}


class ProtocolError(ValueError):
    """A malformed request or response: ``status`` is the HTTP status to answer with."""

    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.status = status


def datatype_of(arr: np.ndarray) -> str:
    try:
        return _BY_DTYPE[arr.dtype.name]
    except KeyError:
        raise ProtocolError(f"unsupported tensor dtype {arr.dtype}") from None


@dataclass
class Tensor:
    name: str
    array: np.ndarray


def encode_json(header: dict[str, Any], tensors: list[Tensor], key: str) -> bytes:
    """Body with ``tensors`` as JSON ``data`` under ``header[key]`` (strict JSON: a non-finite
    value is a ValueError)."""
    entries = []
    for t in tensors:
        a = t.array
        flat = (a.astype(np.float64) if a.dtype.kind == "f" else a if a.dtype.kind == "b"
                else a.astype(np.int64)).ravel().tolist()
        entries.append({"name": t.name, "datatype": datatype_of(a), "shape": list(a.shape),
                        "data": flat})
    return json.dumps({**header, key: entries}, allow_nan=False).encode()


def encode(header: dict[str, Any], tensors: list[Tensor], key: str) -> tuple[bytes, int]:
    """Body with ``tensors`` as binary data under ``header[key]``; returns (body, json length)."""
    entries = []
    blobs = []
    for t in tensors:
        arr = np.ascontiguousarray(t.array)
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        blob = arr.tobytes()
        entries.append({"name": t.name, "datatype": datatype_of(arr), "shape": list(arr.shape),
                        "parameters": {"binary_data_size": len(blob)}})
        blobs.append(blob)
    head = json.dumps({**header, key: entries}).encode()
    return head + b"".join(blobs), len(head)


MAX_ELEMENTS = 1 << 31  # per tensor; larger shapes are refused before any allocation
MAX_DIMS = 16  # numpy holds at most 64; no model here takes more than 5


def _no_constants(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def parse_json(data: bytes | bytearray, what: str = "request header") -> Any:
    """Strict JSON: no NaN/Infinity tokens, bounded nesting (a RecursionError is a 400)."""
    try:
        return json.loads(data, parse_constant=_no_constants)
    except (ValueError, UnicodeDecodeError) as err:  # JSONDecodeError is a ValueError
        raise ProtocolError(f"{what} is not valid JSON ({str(err)[:200]})") from None
    except RecursionError:
        raise ProtocolError(f"{what} is nested too deeply") from None


def _shape(name: str, shape: Any) -> tuple[list[int], int]:
    if not isinstance(shape, list) or not all(type(d) is int and d >= 0 for d in shape):
        raise ProtocolError(f"tensor {name}: shape must be a list of non-negative integers")
    if len(shape) > MAX_DIMS:
        raise ProtocolError(f"tensor {name}: shape has {len(shape)} dimensions, at most {MAX_DIMS}")
    count = math.prod(shape)  # Python ints: no overflow
    if count > MAX_ELEMENTS:
        raise ProtocolError(f"tensor {name}: shape {shape} has more than {MAX_ELEMENTS} elements")
    if any(d > MAX_ELEMENTS for d in shape):  # [10**20, 0] holds no element but no array has it
        raise ProtocolError(f"tensor {name}: shape {shape[:MAX_DIMS]} has a dimension above "
                            f"{MAX_ELEMENTS}")
    return shape, count


def _json_data(name: str, data: Any, dt: np.dtype[Any], shape: list[int], count: int) -> np.ndarray:
    """``data`` (flat or nested, row-major) as ``dt``, refusing values ``dt`` cannot hold."""
    try:
        raw = np.asarray(data)  # JSON numbers only: "1" or [1, "2"] is not a number
        allowed = "b" if dt.kind == "b" else "iu" if dt.kind in "iu" else "iuf"
        if raw.size and raw.dtype.kind not in allowed:
            what = "true/false" if dt.kind == "b" else "numbers"
            raise ProtocolError(f"tensor {name}: 'data' must be {what} of its datatype {dt.name}")
        if dt.kind == "f":
            arr = raw.astype(np.float64)
            if not np.isfinite(arr).all():
                raise ProtocolError(f"tensor {name}: 'data' holds non-finite values")
            if arr.size and np.abs(arr).max() > np.finfo(dt).max:
                raise ProtocolError(f"tensor {name}: 'data' exceeds the range of {dt.name}")
        else:
            arr = raw
            if dt.kind in "iu":
                info = np.iinfo(dt)
                if arr.size and (arr.min() < info.min or arr.max() > info.max):
                    raise ProtocolError(f"tensor {name}: 'data' exceeds the range of {dt.name}")
    except ProtocolError:
        raise
    except (ValueError, TypeError, OverflowError):
        raise ProtocolError(f"tensor {name}: 'data' must be numbers of its datatype") from None
    if arr.size != count:
        raise ProtocolError(f"tensor {name}: 'data' has {arr.size} values, shape {shape} needs {count}")
    return arr.astype(dt).reshape(shape)


def decode(body: bytes | bytearray, header_length: int | None, key: str
           ) -> tuple[dict[str, Any], list[Tensor]]:
    """Parse a body into its JSON header and the tensors listed under ``key``.

    Everything a client controls is checked: strict JSON, entry types, shapes (no overflow),
    byte counts, values that fit the datatype. Any problem is a :class:`ProtocolError` (400)."""
    if header_length is None:
        head_bytes, rest = body, memoryview(b"")
    else:
        if header_length < 0 or header_length > len(body):
            raise ProtocolError(f"{HEADER} is {header_length} but the body has {len(body)} bytes")
        head_bytes, rest = body[:header_length], memoryview(body)[header_length:]  # no copy
    head = parse_json(head_bytes)
    if not isinstance(head, dict):
        raise ProtocolError("request header must be a JSON object")
    entries = head.get(key, [])
    if not isinstance(entries, list):
        raise ProtocolError(f"'{key}' must be a list")
    tensors = []
    offset = 0
    for entry in entries:
        e: Any = entry
        if not isinstance(e, dict) or not isinstance(e.get("name"), str):
            raise ProtocolError(f"each entry of '{key}' needs a name")
        name = e["name"][:64]
        datatype = e.get("datatype")
        dt = DATATYPES.get(datatype) if isinstance(datatype, str) else None
        if dt is None:
            raise ProtocolError(f"tensor {name}: unsupported datatype {str(e.get('datatype'))[:32]!r}")
        shape, count = _shape(name, e.get("shape"))
        params = e.get("parameters") or {}
        if not isinstance(params, dict):
            raise ProtocolError(f"tensor {name}: 'parameters' must be an object")
        if "binary_data_size" in params:
            size = params["binary_data_size"]
            if type(size) is not int or size < 0:
                raise ProtocolError(f"tensor {name}: bad binary_data_size")
            if size != count * dt.itemsize:
                raise ProtocolError(f"tensor {name}: binary_data_size {size} does not match "
                                    f"shape {shape} x {dt.itemsize} bytes")
            if offset + size > len(rest):
                raise ProtocolError(f"tensor {name}: body truncated ({len(rest) - offset} of "
                                    f"{size} bytes)")
            arr = np.frombuffer(rest, dtype=dt, count=count, offset=offset).reshape(shape)
            offset += size
        elif "data" in e:
            arr = _json_data(name, e["data"], dt, shape, count)
        else:
            raise ProtocolError(f"tensor {name}: neither binary data nor 'data'")
        tensors.append(Tensor(e["name"], arr))
    if offset != len(rest):
        raise ProtocolError(f"{len(rest) - offset} bytes of binary data are not claimed by any tensor")
    return head, tensors
