"""``evtool serve``: the honest-but-curious server, speaking KServe v2 over HTTP.

FastAPI on uvicorn: an ASGI stack that is production-grade, small, and lets the onnxruntime
calls run in a thread pool while the event loop keeps accepting requests (onnxruntime
sessions are thread-safe and release the GIL). Endpoints (DESIGN §5):

- ``GET /v2/health/live``, ``GET /v2/health/ready`` (no token: for probes)
- ``GET /v2`` server metadata; ``GET /v2/models/{name}`` model metadata;
  ``GET /v2/models/{name}/ready``
- ``POST /v2/models/{name}/infer`` (also ``/versions/{v}/infer``)

Models plug into a :class:`ModelRegistry`; the middle of the split (:class:`MiddleModel`)
is one, the localizer of the mapping issue is another.

Middle, stream mode: one window per request with ``sequence_id`` / ``sequence_start`` /
``sequence_end``; the server keeps the middle's recurrent state per (client token, sequence)
with an idle timeout and a cap (least recently used evicted). A request for a sequence the
server does not hold (never started, expired, evicted, server restarted) gets HTTP 409 so the
device restarts its block. Block mode: no ``sequence_id``; ``front_out`` holds the block's
windows stacked ``[T, C, h, w]``; the state starts at zero and is dropped after the request;
the answer is the last window's ``middle_out`` (or every window's with parameter
``block_outputs: "all"``).

Security: every request but health needs ``Authorization: Bearer <token>`` (tokens from
``--token``, ``--token-file`` or ``EVTOOL_TOKENS``, compared in constant time); bodies are
size-limited; names, datatypes, shapes and byte counts are checked against the manifest.
Every malformed request gets a 4xx with ``{"error": ...}`` and the server keeps serving.
"""

# no `from __future__ import annotations`: FastAPI resolves the endpoints' annotations
# (Request) at definition time, inside create_app
import hmac
import logging
import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from runtime.bundle import Bundle, load_bundle
from runtime.errors import EvtoolError
from runtime.kserve import HEADER, ProtocolError, Tensor, datatype_of, decode, encode
from runtime.server_limits import DEFAULT_IDLE_TIMEOUT_S, DEFAULT_MAX_SEQUENCES
from runtime.split_runtime import PartSession, run_middle_block

log = logging.getLogger("evtool.server")

VERSION = "0.1.0"


class ServedModel(Protocol):
    name: str

    def metadata(self) -> dict[str, Any]: ...

    def ready(self) -> bool: ...

    def infer(self, inputs: dict[str, np.ndarray], params: dict[str, Any], client: str
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]: ...


@dataclass
class _Sequence:
    states: dict[str, np.ndarray]
    last_used: float
    lock: threading.Lock = field(default_factory=threading.Lock)


class MiddleModel:
    """The middle part: stream mode (stateful sequences) and block mode (stateless)."""

    platform = "onnxruntime_onnx"

    def __init__(self, bundle: Bundle, *, threads: int = 1, max_sequences: int = DEFAULT_MAX_SEQUENCES,
                 idle_timeout_s: float = DEFAULT_IDLE_TIMEOUT_S, max_block: int = 64) -> None:

        self.bundle = bundle
        self.name = bundle.model_name
        self.part = PartSession(bundle.path("middle.onnx"), threads)
        spec = bundle.tensors("middle")
        self.input = next(t for t in spec["inputs"] if t["name"] == "front_out")
        self.output = next(t for t in spec["outputs"] if t["name"] == "middle_out")
        self.in_dtype = np.dtype(self.input["dtype"])
        self.max_sequences = max_sequences
        self.idle_timeout_s = idle_timeout_s
        self.max_block = max_block
        self._seqs: OrderedDict[tuple[str, str], _Sequence] = OrderedDict()
        self._gone: OrderedDict[tuple[str, str], str] = OrderedDict()  # why a sequence ended
        self._lock = threading.Lock()

    # -- metadata
    def metadata(self) -> dict[str, Any]:
        def entry(t: dict[str, Any]) -> dict[str, Any]:
            return {"name": t["name"], "datatype": datatype_of(np.zeros(0, t["dtype"])),
                    "shape": t["shape"]}

        return {"name": self.name, "versions": ["1"], "platform": self.platform,
                "inputs": [entry(self.input)], "outputs": [entry(self.output)]}

    def ready(self) -> bool:
        return True

    @property
    def live_sequences(self) -> int:
        return len(self._seqs)

    # -- state store
    def _forget(self, key: tuple[str, str], why: str) -> None:
        self._seqs.pop(key, None)
        self._gone[key] = why
        while len(self._gone) > 4 * self.max_sequences:
            self._gone.popitem(last=False)

    def _expire(self, now: float) -> None:
        for key in [k for k, s in self._seqs.items() if now - s.last_used > self.idle_timeout_s]:
            self._forget(key, f"expired after {self.idle_timeout_s:g} s idle")

    def _sequence(self, key: tuple[str, str], start: bool) -> "_Sequence":
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            if start:
                seq = _Sequence(self.part.zero_states(), now)
                self._seqs[key] = seq
                self._seqs.move_to_end(key)
                self._gone.pop(key, None)
                while len(self._seqs) > self.max_sequences:
                    old, _ = self._seqs.popitem(last=False)
                    self._forget(old, "evicted (too many live sequences)")
                return seq
            seq = self._seqs.get(key)  # type: ignore[assignment]
            if seq is None:
                why = self._gone.get(key, "unknown (never started, or the server restarted)")
                raise ProtocolError(f"sequence {key[1]} is {why}; restart it with "
                                    "sequence_start", 409)
            seq.last_used = now
            self._seqs.move_to_end(key)
            return seq

    # -- inference
    def _check(self, x: np.ndarray, block: bool) -> None:
        want = list(self.input["shape"])
        if x.dtype != self.in_dtype:
            raise ProtocolError(f"front_out must be {datatype_of(np.zeros(0, self.in_dtype))}, "
                                f"got {datatype_of(x)}")
        shape = list(x.shape)
        if block:
            if len(shape) != len(want) or shape[1:] != want[1:] or not 1 <= shape[0] <= self.max_block:
                raise ProtocolError(f"block mode: front_out must be [T, {', '.join(map(str, want[1:]))}]"
                                    f" with 1 <= T <= {self.max_block}, got {shape}")
        elif shape != want:
            raise ProtocolError(f"stream mode: front_out must be {want}, got {shape}")

    def infer(self, inputs: dict[str, np.ndarray], params: dict[str, Any], client: str
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        if set(inputs) != {"front_out"}:
            raise ProtocolError(f"model {self.name} takes exactly one input 'front_out', got "
                                f"{sorted(inputs)}")
        x = inputs["front_out"]
        seq_id = params.get("sequence_id")
        if seq_id in (None, 0, ""):
            self._check(x, block=True)
            every = params.get("block_outputs", "last") == "all"
            outs = run_middle_block(self.part, (x[t:t + 1] for t in range(x.shape[0])), every)
            return {"middle_out": np.concatenate(outs)}, {}
        self._check(x, block=False)
        start = bool(params.get("sequence_start", False))
        end = bool(params.get("sequence_end", False))
        key = (client, str(seq_id))
        seq = self._sequence(key, start)
        with seq.lock:
            o, seq.states = self.part.run({"front_out": x}, seq.states)
        if end:
            with self._lock:
                self._seqs.pop(key, None)
                self._gone[key] = "ended (sequence_end was sent)"
        return {"middle_out": o["middle_out"]}, {"sequence_id": seq_id}


class ModelRegistry:
    def __init__(self) -> None:
        self.models: dict[str, ServedModel] = {}

    def add(self, model: ServedModel) -> None:
        if model.name in self.models:
            raise EvtoolError(f"model {model.name!r} registered twice")
        self.models[model.name] = model

    def get(self, name: str) -> ServedModel:
        model = self.models.get(name)
        if model is None:
            raise ProtocolError(f"unknown model {name!r} (serving: {', '.join(self.models)})", 404)
        return model


def load_tokens(tokens: list[str] | None = None, token_file: Path | None = None,
                env: str | None = None) -> list[str]:
    out = [t for t in (tokens or []) if t]
    if token_file is not None:
        if not token_file.is_file():
            raise EvtoolError(f"{token_file}: no such token file")
        out += [line.strip() for line in token_file.read_text().splitlines()
                if line.strip() and not line.startswith("#")]
    if env:
        out += [t.strip() for t in env.split(",") if t.strip()]
    for t in out:
        if len(t) < 16:
            raise EvtoolError("tokens must be at least 16 characters")
    return out


def create_app(registry: ModelRegistry, tokens: list[str], *, max_body_bytes: int = 64 << 20
               ) -> Any:
    from fastapi import FastAPI, Request
    from fastapi.responses import JSONResponse, Response
    from starlette.concurrency import run_in_threadpool
    from starlette.exceptions import HTTPException as StarletteHTTPException

    if not tokens:
        raise EvtoolError("the server needs at least one bearer token (--token, --token-file "
                          "or EVTOOL_TOKENS)")
    token_bytes = [t.encode() for t in tokens]
    app = FastAPI(title="evtool", version=VERSION, docs_url=None, redoc_url=None,
                  openapi_url=None)

    def error(status: int, message: str) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
        return JSONResponse({"error": message}, status_code=status, headers=headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        return error(exc.status_code, str(exc.detail))

    @app.exception_handler(ProtocolError)
    async def _protocol_error(_: Request, exc: ProtocolError) -> JSONResponse:
        return error(exc.status, str(exc))

    def client_of(request: Request) -> str:
        auth = request.headers.get("authorization", "")
        if not auth.lower().startswith("bearer "):
            raise ProtocolError("missing bearer token (Authorization: Bearer ...)", 401)
        given = auth[7:].strip().encode()
        match = -1
        for i, t in enumerate(token_bytes):  # constant time per token, all tokens checked
            if hmac.compare_digest(given, t):
                match = i
        if match < 0:
            raise ProtocolError("invalid bearer token", 401)
        return f"client{match}"

    @app.get("/v2/health/live")
    async def live() -> dict[str, bool]:
        return {"live": True}

    @app.get("/v2/health/ready")
    async def ready() -> Response:
        ok = all(m.ready() for m in registry.models.values())
        return JSONResponse({"ready": ok}, status_code=200 if ok else 503)

    @app.get("/v2")
    async def server_metadata(request: Request) -> dict[str, Any]:
        client_of(request)
        return {"name": "evtool", "version": VERSION,
                "extensions": ["binary_tensor_data", "sequence"]}

    @app.get("/v2/models/{name}")
    @app.get("/v2/models/{name}/versions/{version}")
    async def model_metadata(name: str, request: Request, version: str = "1") -> dict[str, Any]:
        client_of(request)
        return registry.get(name).metadata()

    @app.get("/v2/models/{name}/ready")
    @app.get("/v2/models/{name}/versions/{version}/ready")
    async def model_ready(name: str, request: Request, version: str = "1") -> Response:
        client_of(request)
        ok = registry.get(name).ready()
        return JSONResponse({"name": name, "ready": ok}, status_code=200 if ok else 503)

    async def read_body(request: Request) -> bytes:
        length = request.headers.get("content-length")
        if length is not None:
            try:
                n = int(length)
            except ValueError:
                raise ProtocolError("bad Content-Length") from None
            if n > max_body_bytes:
                raise ProtocolError(f"body of {n} bytes exceeds the limit of {max_body_bytes}", 413)
        chunks, size = [], 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > max_body_bytes:
                raise ProtocolError(f"body exceeds the limit of {max_body_bytes} bytes", 413)
            chunks.append(chunk)
        return b"".join(chunks)

    @app.post("/v2/models/{name}/infer")
    @app.post("/v2/models/{name}/versions/{version}/infer")
    async def infer(name: str, request: Request, version: str = "1") -> Response:
        client = client_of(request)
        model = registry.get(name)
        body = await read_body(request)
        hl = request.headers.get(HEADER.lower())
        try:
            header_length = int(hl) if hl is not None else None
        except ValueError:
            raise ProtocolError(f"bad {HEADER}") from None
        head, tensors = decode(body, header_length, "inputs")
        params = head.get("parameters") or {}
        if not isinstance(params, dict):
            raise ProtocolError("'parameters' must be an object")
        inputs = {t.name: t.array for t in tensors}
        if len(inputs) != len(tensors):
            raise ProtocolError("an input is given twice")
        outputs, out_params = await run_in_threadpool(model.infer, inputs, params, client)
        requested = head.get("outputs") or []
        binary = bool(params.get("binary_data_output", False)) or any(
            (o.get("parameters") or {}).get("binary_data", False) for o in requested
            if isinstance(o, dict))
        names = [o["name"] for o in requested if isinstance(o, dict) and "name" in o] or list(outputs)
        unknown = [n for n in names if n not in outputs]
        if unknown:
            raise ProtocolError(f"unknown output {unknown[0]!r}")
        header = {"model_name": name, "model_version": "1", "id": head.get("id", uuid.uuid4().hex)}
        if out_params:
            header["parameters"] = out_params
        if binary:
            data, hlen = encode(header, [Tensor(n, outputs[n]) for n in names], "outputs")
            return Response(content=data, media_type="application/octet-stream",
                            headers={HEADER: str(hlen)})
        header["outputs"] = [{"name": n, "datatype": datatype_of(outputs[n]),
                              "shape": list(outputs[n].shape),
                              "data": outputs[n].astype(np.float64 if outputs[n].dtype.kind == "f"
                                                        else np.int64).ravel().tolist()}
                             for n in names]
        return JSONResponse(header)

    return app


def build_registry(server_bundle: str | Path, *, threads: int = 1, max_sequences: int = DEFAULT_MAX_SEQUENCES,
                   idle_timeout_s: float = DEFAULT_IDLE_TIMEOUT_S) -> ModelRegistry:
    bundle = load_bundle(server_bundle, kind="server")
    reg = ModelRegistry()
    reg.add(MiddleModel(bundle, threads=threads, max_sequences=max_sequences,
                        idle_timeout_s=idle_timeout_s))
    map_dir = Path(server_bundle) / "map"
    if (map_dir / "localizer.npz").is_file():  # written by `evtool map`
        from runtime.localizer import LocalizerModel

        reg.add(LocalizerModel(map_dir))
    return reg


def max_body_for(registry: ModelRegistry) -> int:
    """A body limit that fits the largest legal block request, with room for the header."""
    biggest = 1 << 20
    for m in registry.models.values():
        if isinstance(m, MiddleModel):
            per = int(np.prod(m.input["shape"])) * m.in_dtype.itemsize
            biggest = max(biggest, per * m.max_block + (1 << 16))
    return biggest


def serve(server_bundle: str | Path, *, host: str = "127.0.0.1", port: int = 8000,
          tokens: list[str], threads: int = 1, max_sequences: int = DEFAULT_MAX_SEQUENCES,
          idle_timeout_s: float = DEFAULT_IDLE_TIMEOUT_S) -> None:
    import uvicorn

    reg = build_registry(server_bundle, threads=threads, max_sequences=max_sequences,
                         idle_timeout_s=idle_timeout_s)
    app = create_app(reg, tokens, max_body_bytes=max_body_for(reg))
    log.info("serving %s on http://%s:%d", ", ".join(reg.models), host, port)
    uvicorn.run(app, host=host, port=port, log_level="warning", timeout_graceful_shutdown=10)
