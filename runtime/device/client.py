"""The device's HTTP client for the KServe v2 protocol: standard library only.

:class:`KServeClient` keeps one keep-alive connection, sends tensors with the binary
extension, retries with exponential backoff when the connection fails (refused, reset,
timed out), and raises :class:`ServerError` with the server's ``{"error": ...}`` for 4xx/5xx.

:class:`StreamMiddle` and :class:`BlockMiddle` plug the remote middle into
:class:`runtime.split_runtime.DeviceRuntime`; the stream one restarts the block under a new
sequence id when the server has lost the sequence (HTTP 409 from ``evtool serve``, Triton's
"must specify the START flag"; e.g. after a restart or an idle timeout).
"""

from __future__ import annotations

import http.client
import json
import logging
import os
import socket
import ssl
import time
import uuid
from collections.abc import Callable
from typing import Any
from urllib.parse import urlparse

import numpy as np

from runtime.bundle import MIDDLE_MODEL, Bundle
from runtime.errors import EvtoolError
from runtime.kserve import HEADER, ProtocolError, Tensor, decode, encode

log = logging.getLogger("evtool.client")


class ServerError(EvtoolError):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(f"server answered {status}: {message}")
        self.status = status
        self.message = message


def speaks_tls(host: str, port: int, timeout_s: float) -> bool:
    """Whether ``host:port`` answers a TLS handshake (certificate not checked: only to tell a
    user who wrote http:// for a TLS server what to write instead)."""
    ctx = ssl.create_default_context()
    ctx.check_hostname = False
    ctx.verify_mode = ssl.CERT_NONE
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as raw, \
                ctx.wrap_socket(raw, server_hostname=host):
            return True
    except (OSError, ValueError):
        return False


class KServeClient:
    def __init__(self, url: str, token: str | None = None, *, timeout_s: float = 30.0,
                 retries: int = 4, backoff_s: float = 0.25, ca_file: str | None = None) -> None:
        """``ca_file``: certificate(s) to trust for ``https`` (a self-signed server's PEM);
        default: the ``EVTOOL_CA_FILE`` variable, else the system's trust store."""
        try:
            u = urlparse(url)
            port = u.port  # a ValueError for port 99999 or a non-number
        except ValueError as e:
            raise EvtoolError(f"server URL {url[:200]!r} is not valid ({e})") from None
        if u.scheme not in ("http", "https") or not u.hostname:
            raise EvtoolError(f"server URL must look like http://host:port, got {url[:200]!r}")
        self.scheme, self.host = u.scheme, u.hostname
        self.port = port or (443 if u.scheme == "https" else 80)
        self.token = token
        self.timeout_s, self.retries, self.backoff_s = timeout_s, retries, backoff_s
        self.ca_file = ca_file or os.environ.get("EVTOOL_CA_FILE") or None
        self._conn: http.client.HTTPConnection | None = None
        # called on every new connection after the first (the server may have restarted, on
        # another export: :func:`check_server` is the usual hook); its own requests reuse it
        self.on_reconnect: Callable[[], None] | None = None
        self.connections = 0
        self._in_hook = False
        self.bytes_sent = 0
        self.bytes_received = 0

    def __enter__(self) -> KServeClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()

    def close(self) -> None:
        if getattr(self, "_conn", None) is not None:
            self._conn.close()  # type: ignore[union-attr]
            self._conn = None

    def _connection(self) -> http.client.HTTPConnection:
        if self._conn is None:
            self.connections += 1
            if self.connections > 1 and self.on_reconnect is not None and not self._in_hook:
                self._in_hook = True
                try:  # before the request that needed the new connection is sent
                    self.on_reconnect()
                finally:
                    self._in_hook = False
                if self._conn is not None:
                    return self._conn
            if self.scheme == "https":
                ctx = ssl.create_default_context(cafile=self.ca_file)  # verifies host and chain
                self._conn = http.client.HTTPSConnection(self.host, self.port, timeout=self.timeout_s,
                                                         context=ctx)
            else:
                self._conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout_s)
        return self._conn

    def request(self, method: str, path: str, body: bytes | None = None,
                headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
        hdrs = dict(headers or {})
        if self.token:
            hdrs["Authorization"] = f"Bearer {self.token}"
        delay = self.backoff_s
        for attempt in range(self.retries + 1):
            try:
                conn = self._connection()
                conn.request(method, path, body=body, headers=hdrs)
                resp = conn.getresponse()
                data = resp.read()
                self.bytes_sent += len(body or b"")
                self.bytes_received += len(data)
                return resp.status, {k.lower(): v for k, v in resp.getheaders()}, data
            except (TimeoutError, ConnectionError, http.client.HTTPException, OSError) as e:
                self.close()
                fatal = self._hopeless(e, attempt)
                if fatal is not None:  # retrying cannot fix it: say what does, at once
                    raise EvtoolError(f"{self.host}:{self.port}: {fatal}") from None
                if attempt == self.retries:
                    raise EvtoolError(f"cannot reach {self.host}:{self.port} after "
                                      f"{self.retries + 1} tries ({e})") from None
                log.warning("connection problem (%s); retrying in %.2f s", e, delay)
                time.sleep(delay)
                delay *= 2
        raise AssertionError("unreachable")

    def _hopeless(self, e: BaseException, attempt: int) -> str | None:
        """What to tell the user about a connection failure no retry can fix (a certificate
        not trusted, TLS against a plain server or plain HTTP against a TLS one), else None."""
        if isinstance(e, ssl.SSLCertVerificationError):
            return (f"its TLS certificate is not trusted ({e.verify_message or e}); trust it "
                    "with EVTOOL_CA_FILE=cert.pem (the server's --ssl-certfile)")
        if isinstance(e, ssl.SSLError) and not isinstance(e, (ssl.SSLEOFError,
                                                               ssl.SSLZeroReturnError)):
            return f"TLS failed ({e.reason or e}); if the server does not use TLS, give an http:// URL"
        if attempt == 0 and self.scheme == "http" and not isinstance(e, TimeoutError) \
                and speaks_tls(self.host, self.port, min(self.timeout_s, 5.0)):
            return "it speaks TLS: give an https:// URL (and EVTOOL_CA_FILE for a self-signed certificate)"
        return None

    def _json(self, method: str, path: str) -> dict[str, Any]:
        status, _, data = self.request(method, path)
        try:
            payload = json.loads(data or b"{}")
        except (json.JSONDecodeError, UnicodeDecodeError):
            payload = None
        if not isinstance(payload, dict):
            what = data[:120].decode(errors="replace")
            raise ServerError(status, f"not a KServe v2 answer ({what!r}); is this an evtool or "
                                      "Triton server?")
        if status >= 400:
            raise ServerError(status, str(payload.get("error", data[:200].decode(errors="replace"))))
        return payload

    def ready(self) -> bool:
        status, _, _ = self.request("GET", "/v2/health/ready")
        return status == 200

    def wait_ready(self, timeout_s: float = 60.0, interval_s: float = 0.1) -> None:
        """Poll health until the server answers ready (quietly: a server that is still
        starting is not a connection problem); EvtoolError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        retries, self.retries = self.retries, 0
        try:
            while True:
                try:
                    if self.ready():
                        return
                except EvtoolError:
                    pass
                if time.monotonic() > deadline:
                    raise EvtoolError(f"server at {self.host}:{self.port} not ready after {timeout_s:g} s")
                time.sleep(interval_s)
        finally:
            self.retries = retries

    def model_metadata(self, model: str) -> dict[str, Any]:
        return self._json("GET", f"/v2/models/{model}")

    def infer(self, model: str, inputs: dict[str, np.ndarray], params: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        header: dict[str, Any] = {"id": uuid.uuid4().hex[:12],
                                  "parameters": {**(params or {}), "binary_data_output": True}}
        body, hlen = encode(header, [Tensor(k, v) for k, v in inputs.items()], "inputs")
        status, hdrs, data = self.request("POST", f"/v2/models/{model}/infer", body,
                                          {HEADER: str(hlen),
                                           "Content-Type": "application/octet-stream"})
        if status >= 400:
            try:
                msg = json.loads(data).get("error", "")
            except (json.JSONDecodeError, AttributeError):
                msg = data[:200].decode(errors="replace")
            raise ServerError(status, msg)
        hl = hdrs.get(HEADER.lower())
        try:
            head, tensors = decode(data, int(hl) if hl is not None else None, "outputs")
        except (ProtocolError, ValueError) as e:
            raise ServerError(status, f"not a KServe v2 answer ({e})") from None
        return {t.name: t.array for t in tensors}, head.get("parameters") or {}


def check_server(client: KServeClient, device: Bundle) -> None:
    """Refuse a server that serves another export's middle than ``device`` was exported with
    (its model metadata carries the export id; the device's manifest is hash-checked), now and
    on every later connection: a server restarted on another export is refused too, before
    any window goes to it."""
    meta = client.model_metadata(device.model_name)
    theirs = (meta.get("parameters") or {}).get("export_id")
    if theirs is None:  # Triton: the model configuration's parameters carry it
        config = client._json("GET", f"/v2/models/{device.model_name}/config")
        theirs = ((config.get("parameters") or {}).get("export_id") or {}).get("string_value")
    if theirs != device.manifest.get("export_id"):
        raise EvtoolError(f"the server at {client.host}:{client.port} serves export {theirs!r}, the "
                          f"device bundle {device.root} is export {device.manifest.get('export_id')!r}: "
                          "they were not exported together")
    client.on_reconnect = lambda: check_server(client, device)


def lost_sequence(e: ServerError) -> bool:
    """The server no longer holds the sequence: ``evtool serve`` answers 409; Triton's sequence
    batcher (after its idle timeout, a restart) answers 400 asking for the START flag, and the
    python-backend middle asks for ``sequence_start``."""
    return e.status == 409 or (e.status == 400 and ("START flag" in e.message
                                                     or "sequence_start" in e.message))


class StreamMiddle:
    """Remote middle, one request per window (``sequence_*`` parameters)."""

    def __init__(self, client: KServeClient, model: str = MIDDLE_MODEL, max_restarts: int = 2) -> None:
        self.client, self.model, self.max_restarts = client, model, max_restarts
        self.restarts = 0

    def run_block(self, wires: list[np.ndarray], every_window: bool) -> list[np.ndarray]:
        for attempt in range(self.max_restarts + 1):
            seq = int(uuid.uuid4().int % (2 ** 62)) + 1
            outs = []
            try:
                for t, w in enumerate(wires):
                    # sequence_index: a window resent after its answer was lost is answered
                    # again, not applied twice
                    o, _ = self.client.infer(self.model, {"front_out": w}, {
                        "sequence_id": seq, "sequence_start": t == 0,
                        "sequence_end": t == len(wires) - 1, "sequence_index": t})
                    outs.append(o["middle_out"])
                return outs if every_window else outs[-1:]
            except ServerError as e:
                if not lost_sequence(e) or attempt == self.max_restarts:
                    raise
                self.restarts += 1
                log.warning("server lost sequence %d (%s); restarting the block", seq, e.message)
        raise AssertionError("unreachable")


class BlockMiddle:
    """Remote middle, one request per block (stateless server). On Triton, block mode is a model
    of its own (``<model>_block``, no sequence batcher): used when the server has it."""

    def __init__(self, client: KServeClient, model: str = MIDDLE_MODEL) -> None:
        self.client, self.model = client, model
        try:
            client.model_metadata(f"{model}_block")
            self.model = f"{model}_block"
        except ServerError as e:
            if e.status != 404:
                raise

    def run_block(self, wires: list[np.ndarray], every_window: bool) -> list[np.ndarray]:
        o, _ = self.client.infer(self.model, {"front_out": np.concatenate(wires)},
                                 {"block_outputs": "all" if every_window else "last"})
        out = o["middle_out"]
        return [out[i:i + 1] for i in range(out.shape[0])]
