"""The KServe v2 / Open Inference Protocol over HTTP, with the binary tensor extension.

A request or response body is a JSON header, optionally followed by raw little-endian tensor
bytes; ``Inference-Header-Content-Length`` gives the JSON header's length. Each binary tensor
says its byte count in ``parameters.binary_data_size``, in the order of the JSON list.

Shared by the server (:mod:`runtime.server`) and the stdlib client (:mod:`runtime.client`);
``tritonclient`` speaks the same bytes (``tests/test_serve.py`` proves it).
"""

from __future__ import annotations

import json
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


def decode(body: bytes, header_length: int | None, key: str) -> tuple[dict[str, Any], list[Tensor]]:
    """Parse a body into its JSON header and the tensors listed under ``key``."""
    if header_length is None:
        head_bytes, rest = body, b""
    else:
        if header_length < 0 or header_length > len(body):
            raise ProtocolError(f"{HEADER} is {header_length} but the body has {len(body)} bytes")
        head_bytes, rest = body[:header_length], body[header_length:]
    try:
        head = json.loads(head_bytes)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ProtocolError(f"request header is not valid JSON ({err})") from None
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
        dt = DATATYPES.get(str(e.get("datatype")))
        if dt is None:
            raise ProtocolError(f"tensor {e['name']}: unsupported datatype {e.get('datatype')!r}")
        shape = e.get("shape")
        if not isinstance(shape, list) or not all(isinstance(d, int) and d >= 0 for d in shape):
            raise ProtocolError(f"tensor {e['name']}: shape must be a list of non-negative integers")
        count = int(np.prod(shape)) if shape else 1
        params = e.get("parameters") or {}
        if "binary_data_size" in params:
            size = params["binary_data_size"]
            if not isinstance(size, int) or size < 0:
                raise ProtocolError(f"tensor {e['name']}: bad binary_data_size")
            if size != count * dt.itemsize:
                raise ProtocolError(f"tensor {e['name']}: binary_data_size {size} does not match "
                                    f"shape {shape} x {dt.itemsize} bytes")
            if offset + size > len(rest):
                raise ProtocolError(f"tensor {e['name']}: body truncated ({len(rest) - offset} of "
                                    f"{size} bytes)")
            arr = np.frombuffer(rest, dtype=dt, count=count, offset=offset).reshape(shape)
            offset += size
        elif "data" in e:
            try:
                arr = np.asarray(e["data"], dtype=dt).reshape(shape)
            except (ValueError, TypeError):
                raise ProtocolError(f"tensor {e['name']}: 'data' does not fit shape {shape}") from None
        else:
            raise ProtocolError(f"tensor {e['name']}: neither binary data nor 'data'")
        tensors.append(Tensor(e["name"], arr))
    if offset != len(rest):
        raise ProtocolError(f"{len(rest) - offset} bytes of binary data are not claimed by any tensor")
    return head, tensors
