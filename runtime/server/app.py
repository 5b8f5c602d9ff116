"""``evtool serve``: the honest-but-curious server, speaking KServe v2 over HTTP.

FastAPI on uvicorn: an ASGI stack that is production-grade, small, and lets the onnxruntime
calls run in a thread pool while the event loop keeps accepting requests (onnxruntime
sessions are thread-safe and release the GIL). Endpoints (DESIGN §5):

- ``GET /v2/health/live``, ``GET /v2/health/ready`` (no token: for probes)
- ``GET /v2`` server metadata; ``GET /v2/models/{name}`` model metadata;
  ``GET /v2/models/{name}/ready``
- ``POST /v2/models/{name}/infer`` (also ``/versions/{v}/infer``)

Models plug into a :class:`ModelRegistry`; the middle of the split (:class:`MiddleModel`)
is one, the localizer (:mod:`runtime.server.localizer`) another.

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
import hashlib
import hmac
import logging
import os
import socket
import struct
import sys
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from runtime.bundle import Bundle, load_bundle
from runtime.errors import EvtoolError
from runtime.kserve import HEADER, ProtocolError, Tensor, datatype_of, decode, encode, encode_json
from runtime.server.batcher import WindowBatcher
from runtime.server.fair_pool import FairPool
from runtime.server.server_limits import DEFAULT_LIMITS, ServingLimits
from runtime.split_runtime import PartSession, middle_window, run_middle_block

log = logging.getLogger("evtool.server")
ANSWER_PIECE = 1 << 20  # an answer is written a piece at a time (its unread part stays counted)
ANSWER_JSON_BYTES = 20  # a number's bytes in a JSON answer, for its size before it is encoded

VERSION = "0.1.0"
MODEL_VERSION = "1"


class LogOnce:
    """Log each named condition once (a flood of bad clients must not flood the log)."""

    def __init__(self) -> None:
        self.seen: set[str] = set()

    def __call__(self, key: str, message: str, *args: object) -> None:
        if key not in self.seen:
            self.seen.add(key)
            log.warning(message + " (logged once)", *args)


class ServedModel(Protocol):
    """What the KServe layer asks of a model: its metadata, readiness, one inference, the
    largest legal request body, a line for the log, and closing at shutdown."""

    name: str

    def metadata(self) -> dict[str, Any]: ...

    def ready(self) -> bool: ...

    def infer(self, inputs: dict[str, np.ndarray], params: dict[str, Any], client: str
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]: ...

    def max_request_bytes(self) -> int: ...

    def summary(self) -> str | None: ...

    def close(self) -> None: ...


def check_finite(name: str, x: np.ndarray) -> None:
    """Refuse NaN/Inf before a tensor touches any state."""
    if x.dtype.kind == "f" and not np.isfinite(x).all():
        raise ProtocolError(f"{name} holds non-finite values (NaN or Inf)")


def _flag(params: dict[str, Any], key: str) -> bool:
    v = params.get(key, False)
    if not isinstance(v, bool):
        raise ProtocolError(f"parameter {key!r} must be true or false")
    return v


def sequence_key(seq_id: Any) -> tuple[str, Any] | None:
    """Triton's sequence ids: an unsigned integer or a string, 1 and "1" distinct; 0 / "" /
    absent mean no sequence (block mode)."""
    if seq_id is None or seq_id == "" or (type(seq_id) is int and seq_id == 0):
        return None
    if type(seq_id) is int and 0 < seq_id < 2 ** 64:
        return ("int", seq_id)
    if isinstance(seq_id, str) and len(seq_id) <= 128:
        return ("str", seq_id)
    raise ProtocolError("sequence_id must be an integer in [1, 2^64) or a string of at most 128 "
                        "characters")


@dataclass
class _Sequence:
    """A live stream sequence: its recurrent state, and the last window's index, input digest
    and answer (a repeated window, e.g. resent after a response was lost, gets that answer
    again instead of advancing the state twice)."""

    states: dict[str, np.ndarray]
    last_used: float
    lock: threading.Lock = field(default_factory=threading.Lock)
    windows: int = 0  # windows applied so far; the last one's index is windows - 1
    last_digest: bytes = b""
    last_out: np.ndarray | None = None


def window_digest(x: np.ndarray) -> bytes:
    """What identifies a window's input: a repeat must carry the same bytes."""
    return hashlib.blake2b(np.ascontiguousarray(x).data, digest_size=16).digest()


def _index(params: dict[str, Any]) -> int | None:
    """``sequence_index``: the window's position in its sequence (0 for ``sequence_start``)."""
    v = params.get("sequence_index")
    if v is None:
        return None
    if type(v) is not int or not 0 <= v < 2 ** 63:
        raise ProtocolError("parameter 'sequence_index' must be a non-negative integer")
    return v


@dataclass
class _TokenStore:
    """One token's live sequences (least recently used first) and why others ended."""

    seqs: OrderedDict[tuple[str, Any], _Sequence] = field(default_factory=OrderedDict)
    gone: OrderedDict[tuple[str, Any], str] = field(default_factory=OrderedDict)


class MiddleModel:
    """The middle part: stream mode (stateful sequences) and block mode (stateless)."""

    platform = "onnxruntime_onnx"

    def __init__(self, bundle: Bundle, *, threads: int = 1, limits: ServingLimits = DEFAULT_LIMITS,
                 once: LogOnce | None = None) -> None:
        self.bundle = bundle
        self.name = bundle.model_name
        self.part = PartSession.of(bundle, "middle", threads)
        # windows of concurrent sequences share onnxruntime calls (runtime/server/batcher.py)
        self.batcher = (WindowBatcher(self.part, "front_out", "middle_out",
                                      max_batch=limits.max_batch, runners=limits.workers)
                        if limits.max_batch > 1 else None)
        spec = bundle.tensors("middle")
        self.input = next(t for t in spec["inputs"] if t["name"] == "front_out")
        self.output = next(t for t in spec["outputs"] if t["name"] == "middle_out")
        self.in_dtype = np.dtype(self.input["dtype"])
        self.limits = limits
        # a live sequence holds its recurrent state and its last answer (for a repeated window)
        answer = int(np.prod([d if isinstance(d, int) else 1 for d in self.output["shape"]]))
        self.state_bytes = (sum(a.nbytes for a in self.part.zero_states().values())
                            + answer * np.dtype(self.output["dtype"]).itemsize)
        # per token: the count cap, lowered to what the byte budget holds
        self.max_sequences = max(1, min(limits.max_sequences,
                                        limits.max_state_bytes // max(self.state_bytes, 1)))
        self._tokens: dict[str, _TokenStore] = {}
        self._lock = threading.Lock()
        self._once = once or LogOnce()

    # -- metadata
    def metadata(self) -> dict[str, Any]:
        def entry(t: dict[str, Any]) -> dict[str, Any]:
            return {"name": t["name"], "datatype": datatype_of(np.zeros(0, t["dtype"])),
                    "shape": t["shape"]}

        return {"name": self.name, "versions": [MODEL_VERSION], "platform": self.platform,
                "inputs": [entry(self.input)], "outputs": [entry(self.output)],
                "parameters": {"export_id": self.bundle.manifest.get("export_id", ""),
                               "max_sequences_per_token": self.max_sequences,
                               "state_bytes_per_sequence": self.state_bytes,
                               "sequence_idle_timeout_s": self.limits.idle_timeout_s,
                               "max_block_windows": self.limits.max_block}}

    def ready(self) -> bool:
        return True

    def max_request_bytes(self) -> int:
        """The largest legal block request, with room for the header."""
        per = int(np.prod(self.input["shape"])) * self.in_dtype.itemsize
        return per * self.limits.max_block + (1 << 16)

    def summary(self) -> str | None:
        return (f"sequences: at most {self.max_sequences} per token, {self.state_bytes / 1e6:.1f} MB "
                f"of state each, {self.limits.idle_timeout_s:g} s idle timeout")

    def close(self) -> None:
        if self.batcher is not None:
            self.batcher.close()

    # -- state store (under self._lock)
    def _store(self, client: str) -> _TokenStore:
        return self._tokens.setdefault(client, _TokenStore())

    def _forget(self, store: _TokenStore, key: tuple[str, Any], why: str) -> None:
        store.seqs.pop(key, None)
        store.gone[key] = why
        while len(store.gone) > 4 * self.max_sequences:
            store.gone.popitem(last=False)

    def _expire(self, now: float) -> None:
        idle = self.limits.idle_timeout_s
        for store in self._tokens.values():
            for key in [k for k, s in store.seqs.items() if now - s.last_used > idle]:
                self._forget(store, key, f"expired after {idle:g} s idle")

    def _held(self, client: str, key: tuple[str, Any]) -> _Sequence:
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            store = self._store(client)
            seq = store.seqs.get(key)
            if seq is None:
                why = store.gone.get(key, "unknown (never started, or the server restarted)")
                raise ProtocolError(f"sequence {key[1]!r} is {why}; restart it with "
                                    "sequence_start", 409)
            seq.last_used = now
            store.seqs.move_to_end(key)
            return seq

    def _live(self, client: str, key: tuple[str, Any]) -> _Sequence | None:
        with self._lock:
            return self._store(client).seqs.get(key)

    def _begin(self, client: str, key: tuple[str, Any], seq: _Sequence) -> None:
        with self._lock:
            store = self._store(client)
            store.seqs[key] = seq
            store.seqs.move_to_end(key)
            store.gone.pop(key, None)
            while len(store.seqs) > self.max_sequences:
                old, _ = store.seqs.popitem(last=False)
                self._forget(store, old, f"evicted (this token holds at most {self.max_sequences} "
                                         "live sequences)")
                self._once(f"evict:{client}", "a token reached its cap of %d live sequences; its "
                           "least recently used are evicted", self.max_sequences)

    def _end(self, client: str, key: tuple[str, Any]) -> None:
        with self._lock:
            store = self._store(client)
            if key in store.seqs:
                self._forget(store, key, "ended (sequence_end was sent)")

    # -- inference
    def _window(self, x: np.ndarray, states: dict[str, np.ndarray]
                ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """One window: (wire [1, ...], states) -> (middle output, new states)."""
        if self.batcher is not None:
            return self.batcher.run(x, states)
        return middle_window(self.part, x, states)

    def _check(self, x: np.ndarray, block: bool) -> None:
        want = list(self.input["shape"])
        if x.dtype != self.in_dtype:
            raise ProtocolError(f"front_out must be {datatype_of(np.zeros(0, self.in_dtype))}, "
                                f"got {datatype_of(x)}")
        shape = list(x.shape)
        if block:
            if (len(shape) != len(want) or shape[1:] != want[1:]
                    or not 1 <= shape[0] <= self.limits.max_block):
                raise ProtocolError(f"block mode: front_out must be [T, {', '.join(map(str, want[1:]))}]"
                                    f" with 1 <= T <= {self.limits.max_block}, got {shape}")
        elif shape != want:
            raise ProtocolError(f"stream mode: front_out must be {want}, got {shape}")
        check_finite("front_out", x)

    def infer(self, inputs: dict[str, np.ndarray], params: dict[str, Any], client: str
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        # everything is validated before any state is read or written
        if set(inputs) != {"front_out"}:
            raise ProtocolError(f"model {self.name} takes exactly one input 'front_out', got "
                                f"{sorted(inputs)[:8]}")
        x = inputs["front_out"]
        seq_id = params.get("sequence_id")
        key = sequence_key(seq_id)
        outputs = params.get("block_outputs", "last")
        if outputs not in ("last", "all"):
            raise ProtocolError("parameter 'block_outputs' must be \"last\" or \"all\"")
        if key is None:
            if "sequence_index" in params or params.get("sequence_start") or params.get("sequence_end"):
                raise ProtocolError("sequence_index, sequence_start and sequence_end need a sequence_id")
            self._check(x, block=True)
            outs = run_middle_block(self.part, (x[t:t + 1] for t in range(x.shape[0])),
                                    outputs == "all", self._window)
            return {"middle_out": np.concatenate(outs)}, {}
        start, end = _flag(params, "sequence_start"), _flag(params, "sequence_end")
        index = _index(params)
        if start and index not in (None, 0):
            raise ProtocolError("sequence_start goes with sequence_index 0")
        self._check(x, block=False)
        digest = window_digest(x) if index is not None else b""
        if start:
            live = self._live(client, key)
            if live is not None and index == 0:
                with live.lock:  # the first window again (its answer was lost): the same answer
                    if live.windows == 1 and live.last_digest == digest and live.last_out is not None:
                        return {"middle_out": live.last_out}, {"sequence_id": seq_id}
            # the new sequence enters the store only once its first window ran; a live one
            # under the same id is replaced (or, with sequence_end, ended)
            seq = _Sequence(self.part.zero_states(), time.monotonic())
            out, seq.states = self._window(x, seq.states)
            seq.windows, seq.last_digest, seq.last_out = 1, digest, out
            if end:
                self._end(client, key)
            else:
                self._begin(client, key, seq)
        else:
            seq = self._held(client, key)
            with seq.lock:
                if index is not None and index == seq.windows - 1:
                    if digest != seq.last_digest or seq.last_out is None:
                        raise ProtocolError(f"window {index} of sequence {seq_id!r} was already "
                                            "applied with other data; restart the sequence", 409)
                    return {"middle_out": seq.last_out}, {"sequence_id": seq_id}
                if index is not None and index != seq.windows:
                    raise ProtocolError(f"window {index} of sequence {seq_id!r} is out of order "
                                        f"(the server expects window {seq.windows}); restart the "
                                        "sequence", 409)
                out, seq.states = self._window(x, seq.states)
                seq.windows, seq.last_digest, seq.last_out = seq.windows + 1, digest, out
            if end:
                self._end(client, key)
        return {"middle_out": out}, {"sequence_id": seq_id}


class ModelRegistry:
    def __init__(self) -> None:
        self.models: dict[str, ServedModel] = {}

    def add(self, model: ServedModel) -> None:
        if model.name in self.models:
            raise EvtoolError(f"model {model.name!r} registered twice")
        self.models[model.name] = model

    def get(self, name: str, version: str | None = None) -> ServedModel:
        model = self.models.get(name)
        if model is None:
            raise ProtocolError(f"unknown model {name[:64]!r} (serving: {', '.join(self.models)})", 404)
        if version is not None and version != MODEL_VERSION:
            raise ProtocolError(f"model {name} has no version {version[:16]!r} (versions: "
                                f"{MODEL_VERSION})", 404)
        return model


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
    binary = _flag(params, "binary_data_output")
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
        binary = _flag(op, "binary_data") or binary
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


def guarded_protocol(limits: ServingLimits, once: LogOnce) -> type:
    """uvicorn's h11 protocol with a cap on open connections, a deadline for each request head
    (uvicorn has neither: idle sockets would pile up until the file limit) and TCP_NODELAY."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class Guarded(H11Protocol):  # type: ignore[misc]
        _deadline: asyncio.TimerHandle | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            sock = transport.get_extra_info("socket")
            if sock is not None and sock.family in (socket.AF_INET, socket.AF_INET6):
                # h11 writes the head and the body apart: without this, Nagle holds the body
                # until the client's delayed ACK (40 ms per keep-alive request, measured)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if len(self.connections) > limits.max_connections:
                once("connections", "more than %d open connections; new ones are closed at once",
                     limits.max_connections)
                transport.close()
                return
            self._arm()

        def _arm(self) -> None:
            if self._deadline is not None:
                self._deadline.cancel()
            self._deadline = self.loop.call_later(limits.header_timeout_s, self._expired, self.cycle)

        def _expired(self, armed: object) -> None:
            if self.cycle is armed and not self.transport.is_closing():  # no new request head
                once("header", "closing connections that send no complete request head within "
                     "%g s", limits.header_timeout_s)
                self.transport.close()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._arm()

        _stalled_timer: asyncio.TimerHandle | None = None

        def pause_writing(self) -> None:  # the socket's buffer is full: the client is not reading
            super().pause_writing()
            if self._stalled_timer is None:
                self._stalled_timer = self.loop.call_later(limits.write_timeout_s, self._stalled)

        def resume_writing(self) -> None:
            super().resume_writing()
            if self._stalled_timer is not None:
                self._stalled_timer.cancel()
                self._stalled_timer = None

        def _stalled(self) -> None:
            self._stalled_timer = None
            if not self.transport.is_closing() or self.transport.get_write_buffer_size():
                once("write", "closing connections whose client reads no answer for %g s",
                     limits.write_timeout_s)
                sock = self.transport.get_extra_info("socket")
                if sock is not None:  # a reset, not a close that keeps sending what is queued
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                self.transport.abort()  # drops the unsent answer: its memory is free at once

        def connection_lost(self, exc: Exception | None) -> None:
            if self._deadline is not None:
                self._deadline.cancel()
            if self._stalled_timer is not None:
                self._stalled_timer.cancel()
                self._stalled_timer = None
            super().connection_lost(exc)

    return Guarded


def build_registry(server_bundle: str | Path, *, threads: int = 1,
                   limits: ServingLimits = DEFAULT_LIMITS, once: LogOnce | None = None
                   ) -> ModelRegistry:
    bundle = load_bundle(server_bundle, kind="server")
    reg = ModelRegistry()
    reg.add(MiddleModel(bundle, threads=threads, limits=limits, once=once))
    map_dir = Path(server_bundle) / "map"
    if (map_dir / "localizer.npz").is_file():  # written by `evtool map`
        from runtime.server.localizer import LocalizerModel

        loc = LocalizerModel(map_dir)
        size = (loc.localizer.width, loc.localizer.height)
        if size != bundle.sensor_size:  # a map copied in from another export, say
            raise EvtoolError(f"{map_dir}: a map of {size[0]}x{size[1]} images, the bundle is for "
                              f"{bundle.sensor_size[0]}x{bundle.sensor_size[1]}; map the room again "
                              "at the bundle's size (evtool map --out SERVER_BUNDLE/map)")
        reg.add(loc)
    return reg


def max_body_for(registry: ModelRegistry) -> int:
    """A body limit that fits the largest legal block request, with room for the header."""
    return max([1 << 20, *(m.max_request_bytes() for m in registry.models.values())])


def listen(host: str, port: int) -> socket.socket:
    """Bind before anything says "serving": a port in use is a one-line error."""
    if not 0 <= port <= 65535:
        raise EvtoolError(f"port {port} is not a TCP port (0..65535)")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except (OSError, OverflowError, UnicodeError) as e:
        sock.close()
        raise EvtoolError(f"cannot listen on {host[:100]}:{port}: "
                          f"{getattr(e, 'strerror', None) or e}") from None
    sock.set_inheritable(True)
    return sock


def return_large_buffers(threshold: int = 1 << 20) -> None:
    """Buffers of ``threshold`` bytes or more (request bodies, answers) get pages of their own
    that go back to the system when freed: glibc's default raises this threshold as large
    buffers are freed, after which they come from its heap, which keeps its peak. Measured
    (bench/load.py --scenario unread, one session, the body and answer budgets in place): the
    server's peak +298 MB over idle without it, +121 MB with it."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL("libc.so.6").mallopt(-3, threshold)  # M_MMAP_THRESHOLD; fixed from now on
    except (OSError, AttributeError):  # pragma: no cover - another libc (musl)
        pass


def serve(server_bundle: str | Path, *, host: str = "127.0.0.1", port: int = 8000,
          tokens: list[str], threads: int = 1, limits: ServingLimits = DEFAULT_LIMITS,
          ssl_certfile: Path | None = None, ssl_keyfile: Path | None = None) -> None:
    import uvicorn

    if (ssl_certfile is None) != (ssl_keyfile is None):
        raise EvtoolError("TLS needs both --ssl-certfile and --ssl-keyfile")
    for f in (ssl_certfile, ssl_keyfile):
        if f is not None and not Path(f).is_file():
            raise EvtoolError(f"{f}: no such file")
    if ssl_certfile is not None:  # a certificate uvicorn cannot load is a one-line error here
        import ssl

        try:
            ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(ssl_certfile,
                                                                               ssl_keyfile)
        except (ssl.SSLError, OSError, ValueError) as e:
            raise EvtoolError(f"{ssl_certfile}, {ssl_keyfile}: not a usable TLS certificate and key "
                              f"in PEM ({' '.join(str(e).split())[:200]})") from None
    once = LogOnce()
    # the event loop thread waits for the GIL behind the inference threads' Python parts: hand
    # it over every 1 ms instead of 5 ms so health and admission stay responsive (bench/load.py)
    sys.setswitchinterval(0.001)
    return_large_buffers()
    from threadpoolctl import threadpool_limits

    # numpy's BLAS (the localizer's matching) on ``threads`` threads per request, as onnxruntime:
    # concurrency comes from the requests, and one token's queries cannot take every core
    threadpool_limits(limits=threads, user_api="blas")
    reg = build_registry(server_bundle, threads=threads, limits=limits, once=once)
    app = create_app(reg, tokens, max_body_bytes=max_body_for(reg), limits=limits, once=once)
    sock = listen(host, port)
    config = uvicorn.Config(app, log_level="warning", timeout_graceful_shutdown=10,
                            http=guarded_protocol(limits, once),  # type: ignore[arg-type]
                            ssl_certfile=ssl_certfile, ssl_keyfile=ssl_keyfile)
    scheme = "https" if ssl_certfile else "http"
    for m in reg.models.values():
        if (line := m.summary()) is not None:
            log.info("%s", line)
    log.info("serving %s on %s://%s:%d", ", ".join(reg.models), scheme, host, port)
    uvicorn.Server(config).run(sockets=[sock])
