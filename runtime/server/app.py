"""``evtool serve``: the honest-but-curious server, speaking KServe v2 over HTTP.

FastAPI on uvicorn: an ASGI stack that is production-grade, small, and lets the onnxruntime
calls run in a thread pool while the event loop keeps accepting requests (onnxruntime
sessions are thread-safe and release the GIL). Endpoints (DESIGN §5):

- ``GET /v2/health/live``, ``GET /v2/health/ready`` (no token: for probes)
- ``GET /v2`` server metadata; ``GET /v2/models/{name}`` model metadata;
  ``GET /v2/models/{name}/ready``
- ``POST /v2/models/{name}/infer`` (also ``/versions/{v}/infer``)

Models plug into a :class:`~runtime.server.served.ModelRegistry` behind the
:class:`~runtime.server.served.ServedModel` protocol; the middle of the split
(:mod:`runtime.server.middle`, its sequences in :mod:`runtime.server.sequences`) is one, the
localizer (:mod:`runtime.server.localizer`) another. :mod:`runtime.server.serve` runs this app
under uvicorn with its connection guards.

Middle, stream mode: one window per request with ``sequence_id`` / ``sequence_start`` /
``sequence_end``; the server keeps the middle's recurrent state per (client token, sequence)
with an idle timeout and a cap (least recently used evicted). A request for a sequence the
server does not hold (never started, expired, evicted, server restarted) gets HTTP 409 so the
device restarts its block. Block mode: no ``sequence_id``; ``front_out`` holds the block's
windows stacked ``[T, C, h, w]``; the state starts at zero and is dropped after the request;
the answer is the last window's ``middle_out`` (or every window's with parameter
``block_outputs: "all"``).

Security: every request but health needs ``Authorization: Bearer <token>`` (tokens from
``--token-file`` or ``EVTOOL_TOKENS``; ``--token`` works but is visible in ``ps``; compared in
constant time); bodies are size-limited; names, datatypes, shapes, byte counts, values
(finite, in range) and parameters are all checked before the model runs, so a refused request
leaves every sequence exactly as it was. Every malformed request gets a 4xx with
``{"error": ...}``; a bug is a 500 with the same JSON body; the server keeps serving.

Shared fate is bounded (:class:`runtime.server.server_limits.ServingLimits`): sequences are capped per
token, in count and in bytes of state, so one token never evicts another's; open
connections, the time to send a request head and each body piece, and the infer requests
admitted at once are bounded; large JSON bodies are parsed and JSON answers encoded in a
worker process, inference runs in a thread pool, so health answers while the server is
saturated (``bench/load.py``).

Batching (:mod:`runtime.server.batcher`): the windows of concurrent requests (stream windows of
different sequences, block windows of different requests) are stacked into one onnxruntime
call by ``--workers`` runners, at most ``--max-batch`` each; a lone request runs at once, and
results are bitwise those of unbatched runs.
"""

# no `from __future__ import annotations`: FastAPI resolves the endpoints' annotations
# (Request) at definition time, inside create_app
import asyncio
import hmac
import os
import sys
import threading
import uuid
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor
from pathlib import Path
from typing import Any

from runtime.errors import EvtoolError
from runtime.kserve import HEADER, ProtocolError, Tensor, decode, encode, encode_json
from runtime.server.fair_pool import FairPool
from runtime.server.served import MODEL_VERSION, LogOnce, ModelRegistry, ServedModel, flag
from runtime.server.server_limits import DEFAULT_LIMITS, ServingLimits

ANSWER_PIECE = 1 << 20  # an answer is written a piece at a time (its unread part stays counted)
ANSWER_JSON_BYTES = 20  # a number's bytes in a JSON answer, for its size before it is encoded

VERSION = "0.1.0"


def load_tokens(tokens: list[str] | None = None, token_file: Path | None = None,
                env: str | None = None) -> list[str]:
    out = [t for t in (tokens or []) if t]
    if token_file is not None:
        if not token_file.is_file():
            raise EvtoolError(f"{token_file}: no such token file")
        try:
            text = token_file.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise EvtoolError(f"{token_file}: not a token file (not UTF-8 text; one token per "
                              "line)") from None
        out += [line.strip() for line in text.splitlines()
                if line.strip() and not line.startswith("#")]
    if env:
        out += [t.strip() for t in env.split(",") if t.strip()]
    for t in out:
        if len(t) < 16:
            raise EvtoolError("tokens must be at least 16 characters")
        if len(t) > 4096 or not t.isprintable() or " " in t:
            raise EvtoolError("tokens must be at most 4096 printable characters without spaces")
    return out


def requested_outputs(head: dict[str, Any], model: ServedModel) -> tuple[list[str] | None, bool]:
    """The output names a request asks for (None: all) and whether any wants binary data,
    validated against the model before it runs."""
    params = head.get("parameters") or {}
    if not isinstance(params, dict):
        raise ProtocolError("'parameters' must be an object")
    binary = flag(params, "binary_data_output")
    requested = head.get("outputs")
    if requested is None:
        return None, binary
    if not isinstance(requested, list):
        raise ProtocolError("'outputs' must be a list of objects")
    known = {o["name"] for o in model.metadata()["outputs"]}
    names = []
    for o in requested:
        if not isinstance(o, dict) or not isinstance(o.get("name"), str):
            raise ProtocolError("each entry of 'outputs' must be an object with a string 'name'")
        if o["name"] not in known:
            raise ProtocolError(f"unknown output {o['name'][:64]!r} (outputs: {', '.join(sorted(known))})")
        op = o.get("parameters") or {}
        if not isinstance(op, dict):
            raise ProtocolError(f"output {o['name']}: 'parameters' must be an object")
        binary = flag(op, "binary_data") or binary
        names.append(o["name"])
    return names or None, binary


def parse_worker_init() -> None:
    """The JSON worker process: niced (JSON is the slow path; health and inference come
    first) and, on Linux, killed with the server however the server ends."""
    os.nice(10)
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except OSError:  # pragma: no cover - another libc
            pass
        if os.getppid() == 1:  # the server died before the line above ran
            os._exit(0)


def handle_infer(model: ServedModel, name: str, body: bytes, header_length: int | None,
                 client: str, parse: Callable[[], Executor] | None, json_offload_bytes: int,
                 reserve: Callable[[int], None] | None = None
                 ) -> tuple[bytes, str, dict[str, str]]:
    """Decode, validate, run and encode one infer request (in a worker thread); JSON of more
    than ``json_offload_bytes`` is parsed and written by ``parse()`` (a process pool), so the
    server's GIL is never held for long by one request. ``reserve(n)`` is told the answer's
    size (an estimate: 20 bytes a number in JSON) before it is encoded, and may refuse it."""
    json_len = len(body) if header_length is None else header_length
    if parse is not None and json_len > json_offload_bytes:
        head, tensors = parse().submit(decode, body, header_length, "inputs").result()
    else:
        head, tensors = decode(body, header_length, "inputs")
    params = head.get("parameters") or {}
    if not isinstance(params, dict):
        raise ProtocolError("'parameters' must be an object")
    inputs = {t.name: t.array for t in tensors}
    if len(inputs) != len(tensors):
        raise ProtocolError("an input is given twice")
    names, binary = requested_outputs(head, model)
    rid = head.get("id", uuid.uuid4().hex)
    if not isinstance(rid, str) or len(rid) > 256:
        raise ProtocolError("'id' must be a string of at most 256 characters")
    outputs, out_params = model.infer(inputs, params, client)
    header: dict[str, Any] = {"model_name": name, "model_version": MODEL_VERSION, "id": rid}
    if out_params:
        header["parameters"] = out_params
    out = [Tensor(n, outputs[n]) for n in (names or list(outputs))]
    if reserve is not None:
        reserve(sum(t.array.nbytes if binary else t.array.size * ANSWER_JSON_BYTES for t in out))
    if binary:
        data, hlen = encode(header, out, "outputs")
        return data, "application/octet-stream", {HEADER: str(hlen)}
    big = sum(t.array.size for t in out) * ANSWER_JSON_BYTES > json_offload_bytes
    data = (parse().submit(encode_json, header, out, "outputs").result() if parse is not None and big
            else encode_json(header, out, "outputs"))
    return data, "application/json", {}


def create_app(registry: ModelRegistry, tokens: list[str], *, max_body_bytes: int = 64 << 20,
               limits: ServingLimits = DEFAULT_LIMITS, once: LogOnce | None = None) -> Any:
    import multiprocessing

    from fastapi import FastAPI, Request
    from fastapi.responses import JSONResponse, Response
    from starlette.exceptions import HTTPException as StarletteHTTPException
    from starlette.requests import ClientDisconnect

    if not tokens:
        raise EvtoolError("the server needs at least one bearer token (--token-file, "
                          "EVTOOL_TOKENS or --token)")
    token_bytes = [t.encode() for t in tokens]
    max_json_body_bytes = min(16 * max_body_bytes, 256 << 20)
    once = once or LogOnce()
    # a request thread waits while its windows are batched: enough for every runner's batch;
    # taken in turn by token, no token holding more than its share (runtime.server.fair_pool)
    pool = FairPool(limits.infer_threads, limits.max_running_per_token, name="infer")
    unread: dict[str, int] = {}  # bytes of each token's answers its clients have not read yet
    bodies: dict[str, int] = {}  # bytes of the bodies of each token's requests in progress
    unread_lock = threading.Lock()  # `unread` changes in worker threads too (reserve)
    parse_pool: list[ProcessPoolExecutor] = []  # started on the first large JSON body
    parse_lock = threading.Lock()
    busy = {"pending": 0}  # admitted infer requests, all tokens
    per_token: dict[str, int] = {}  # and per token

    def parser() -> ProcessPoolExecutor:
        with parse_lock:
            if parse_pool and getattr(parse_pool[0], "_broken", False):  # the worker died: a new one
                parse_pool.pop().shutdown(wait=False)
            if not parse_pool:
                parse_pool.append(ProcessPoolExecutor(
                    1, mp_context=multiprocessing.get_context("spawn"), initializer=parse_worker_init))
            return parse_pool[0]

    async def lifespan(_: Any) -> Any:
        yield
        pool.shutdown(cancel_futures=True)
        for m in registry.models.values():
            m.close()
        for p in parse_pool:
            p.shutdown(wait=True, cancel_futures=True)  # the worker must not outlive us

    app = FastAPI(title="evtool", version=VERSION, docs_url=None, redoc_url=None,
                  openapi_url=None, lifespan=lifespan)

    def error(status: int, message: str) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
        if status == 503:
            headers = {"Retry-After": "1"}
        return JSONResponse({"error": message}, status_code=status, headers=headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        return error(exc.status_code, str(exc.detail))

    @app.exception_handler(ProtocolError)
    async def _protocol_error(_: Request, exc: ProtocolError) -> JSONResponse:
        if exc.status == 503:  # over a limit: the answer waits (free here), so a client that
            await asyncio.sleep(limits.refusal_delay_s)  # retries at once cannot spin the server
        return error(exc.status, str(exc))

    @app.exception_handler(ClientDisconnect)
    async def _gone(_: Request, exc: ClientDisconnect) -> Response:
        return Response(status_code=400)  # nobody reads it; no traceback in the log

    @app.exception_handler(Exception)
    async def _bug(_: Request, exc: Exception) -> JSONResponse:
        # Starlette sends this, then re-raises for uvicorn to log the traceback (once)
        return error(500, f"internal server error ({type(exc).__name__})")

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
    async def model_metadata(name: str, request: Request, version: str | None = None) -> dict[str, Any]:
        client_of(request)
        return registry.get(name, version).metadata()

    @app.get("/v2/models/{name}/ready")
    @app.get("/v2/models/{name}/versions/{version}/ready")
    async def model_ready(name: str, request: Request, version: str | None = None) -> Response:
        client_of(request)
        ok = registry.get(name, version).ready()
        return JSONResponse({"name": name, "ready": ok}, status_code=200 if ok else 503)

    async def read_body(request: Request, limit: int, client: str, held: list[int]
                        ) -> bytes | bytearray:
        """The whole body within ``body_timeout_s`` of its head (not per piece: a client that
        trickles one byte at a time is cut off all the same), at most ``limit`` bytes, counted
        in ``client``'s body bytes (and in ``held[0]``, which the caller gives back when the
        request ends): one request always, more only within ``max_body_bytes_per_token``. A body of announced
        length is received straight into one buffer (no second copy of it)."""
        length = request.headers.get("content-length")
        if length is not None and "transfer-encoding" in request.headers:
            raise ProtocolError("a request gives both Content-Length and Transfer-Encoding")
        n = None
        if length is not None:
            try:
                n = int(length)
            except ValueError:
                raise ProtocolError("bad Content-Length") from None
            if n > limit or n < 0:
                raise ProtocolError(f"body of {n} bytes exceeds the limit of {limit}", 413)

        def hold(more: int) -> None:
            mine = bodies.get(client, 0)
            if mine and mine + more > limits.max_body_bytes_per_token:
                once(f"bodies:{client}", "a token's requests in progress hold more than %d MB of "
                     "bodies; its next ones get 503", limits.max_body_bytes_per_token >> 20)
                raise ProtocolError(f"this token's requests in progress hold {mine / 1e6:.0f} MB "
                                    "of bodies; retry", 503)
            bodies[client] = mine + more
            held[0] += more

        buf = bytearray(n) if n is not None else None
        chunks: list[bytes] = []
        size = 0
        if n is not None:
            hold(n)

        async def receive() -> None:
            nonlocal size
            async for chunk in request.stream():
                if size + len(chunk) > (limit if n is None else n):
                    raise ProtocolError(f"body exceeds the limit of {limit} bytes"
                                        if n is None else "body longer than its Content-Length", 413)
                if buf is not None:
                    buf[size:size + len(chunk)] = chunk
                else:
                    hold(len(chunk))
                    chunks.append(chunk)
                size += len(chunk)

        try:
            await asyncio.wait_for(receive(), limits.body_timeout_s)
        except asyncio.TimeoutError:
            once("body", "a client did not send its whole body within %g s; such requests get 408",
                 limits.body_timeout_s)
            raise ProtocolError(f"request body not received within {limits.body_timeout_s:g} s",
                                408) from None
        if buf is None:
            return b"".join(chunks)
        if size != n:
            raise ProtocolError(f"body of {size} bytes, its Content-Length says {n}")
        return buf

    class Unread(Response):
        """An answer counted in its token's unread bytes until the client has taken all but its
        last piece: sent in pieces of :data:`ANSWER_PIECE` bytes, each once the socket's buffer
        has drained (uvicorn waits before a write, not after), so an answer nobody reads stays
        here, counted, until the write deadline closes its connection."""

        def __init__(self, *a: Any, on_sent: Callable[[], None], **kw: Any) -> None:
            super().__init__(*a, **kw)
            self.on_sent = on_sent

        async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
            try:
                await send({"type": "http.response.start", "status": self.status_code,
                            "headers": self.raw_headers})
                body = memoryview(self.body)
                for i in range(0, max(len(body), 1), ANSWER_PIECE):
                    await send({"type": "http.response.body", "body": bytes(body[i:i + ANSWER_PIECE]),
                                "more_body": i + ANSWER_PIECE < len(body)})
            finally:
                self.on_sent()

    @app.post("/v2/models/{name}/infer")
    @app.post("/v2/models/{name}/versions/{version}/infer")
    async def infer(name: str, request: Request, version: str | None = None) -> Response:
        client = client_of(request)
        model = registry.get(name, version)
        hl = request.headers.get(HEADER.lower())
        try:
            header_length = int(hl) if hl is not None else None
        except ValueError:
            raise ProtocolError(f"bad {HEADER}") from None
        # a token's share bounds its requests in progress, bodies still arriving included (a
        # token trickling its bodies holds only its own share); the global cap bounds the
        # requests whose body is in, waiting for or in inference
        mine = per_token.get(client, 0)
        if mine >= limits.max_pending_per_token:
            once(f"pending:{client}", "a token has %d infer requests in progress; its next ones "
                 "get 503 (other tokens are still served)", limits.max_pending_per_token)
            raise ProtocolError(f"this token has {limits.max_pending_per_token} requests in "
                                "progress; retry", 503)
        if unread.get(client, 0) >= limits.max_unread_bytes_per_token:
            once(f"unread:{client}", "a token's clients leave %d MB of answers unread; its next "
                 "requests get 503", limits.max_unread_bytes_per_token >> 20)
            raise ProtocolError(f"this token's clients have not read {unread[client] / 1e6:.0f} MB "
                                "of answers; read them, then retry", 503)
        per_token[client] = mine + 1
        held = [0]  # bytes of body this request holds in its token's count
        try:
            # JSON-only bodies (no binary part) spell each number out: a larger limit
            body = await read_body(request, max_body_bytes if header_length is not None
                                   else max_json_body_bytes, client, held)
            if busy["pending"] >= limits.max_pending:
                once("pending", "more than %d infer requests at once; the rest get 503",
                     limits.max_pending)
                raise ProtocolError(f"server busy ({limits.max_pending} requests in progress); "
                                    "retry", 503)
            busy["pending"] += 1
            reserved = [0]  # this answer's bytes in its token's unread count, once it has a size

            def reserve(n: int) -> None:  # in the worker thread, before the answer is encoded
                with unread_lock:
                    mine = unread.get(client, 0)
                    if mine and mine + n > limits.max_unread_bytes_per_token:
                        raise ProtocolError(f"this token's clients have not read {mine / 1e6:.0f} "
                                            "MB of answers; read them, then retry", 503)
                    unread[client] = mine + n
                    reserved[0] = n

            try:
                data, media, headers = await asyncio.wrap_future(pool.submit(
                    client, handle_infer, model, name, body, header_length, client, parser,
                    limits.json_offload_bytes, reserve))
            except BaseException:
                with unread_lock:
                    unread[client] = unread.get(client, 0) - reserved[0]
                raise
            finally:
                busy["pending"] -= 1
        finally:
            per_token[client] -= 1
            bodies[client] -= held[0]
        with unread_lock:  # the estimate becomes the answer's size
            unread[client] = unread.get(client, 0) - reserved[0] + len(data)

        def sent() -> None:
            with unread_lock:
                unread[client] -= len(data)

        return Unread(content=data, media_type=media, headers=headers, on_sent=sent)


    return app
