"""``evtool serve``: the models of a server bundle (:func:`build_registry`) behind the KServe
app (:mod:`runtime.server.app`) on uvicorn, with the guards uvicorn lacks (a cap on open
connections, deadlines for request heads and for answers nobody reads)."""

from __future__ import annotations

import asyncio
import socket
import struct
import sys
from pathlib import Path

from runtime.bundle import load_bundle
from runtime.errors import EvtoolError
from runtime.server.app import create_app
from runtime.server.middle import MiddleModel
from runtime.server.served import LogOnce, ModelRegistry, log
from runtime.server.server_limits import DEFAULT_LIMITS, ServingLimits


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
