"""Issue 57: one token cannot starve another, nor make the server hold answers nobody reads.

The thread pool's fairness against a plain executor, and the served server's unread-answer
budget and write deadline, on real sockets (bench/load.py --scenario cpu-flood / unread
measures both at full size)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from runtime.server.fair_pool import FairPool

Submit = Callable[[str, Callable[[], object]], Future]  # type: ignore[type-arg]


def _first_start_of_a_late_job(submit: Submit) -> float:
    """Seconds before tenant A's one job ends, behind tenant B's 16 jobs of 0.1 s."""
    def heavy() -> None:
        time.sleep(0.1)

    futs = [submit("B", heavy) for _ in range(16)]
    time.sleep(0.02)
    t0 = time.perf_counter()
    submit("A", lambda: None).result(10)
    waited = time.perf_counter() - t0
    for f in futs:
        f.result(10)
    return waited


def test_a_flooding_tenant_leaves_threads_for_the_others() -> None:
    fair = FairPool(4, 2)
    running = {"B": 0, "max": 0}
    lock = threading.Lock()

    def counted(fn: Callable[[], object]) -> Callable[[], None]:
        def run() -> None:
            with lock:
                running["B"] += 1
                running["max"] = max(running["max"], running["B"])
            try:
                fn()
            finally:
                with lock:
                    running["B"] -= 1
        return run

    waited = _first_start_of_a_late_job(
        lambda tenant, fn: fair.submit(tenant, counted(fn) if tenant == "B" else fn))
    assert waited < 0.15, waited  # a thread was free for A at once (FIFO: ~0.38 s)
    assert running["max"] <= 3  # B never held the last thread
    plain = ThreadPoolExecutor(4)  # the reference: first come, first served
    fifo_wait = _first_start_of_a_late_job(lambda tenant, fn: plain.submit(fn))
    assert fifo_wait > 0.3, fifo_wait  # A behind B's 16 jobs on 4 threads: 0.4 s
    plain.shutdown()
    # tenants are served in turn: with one thread, A, B, C alternate whatever B queued first
    one = FairPool(1, 1)
    order: list[str] = []
    gate = threading.Event()
    blocker = one.submit("B", gate.wait)
    jobs = [one.submit(t, order.append, t) for t in ("B", "B", "B", "A", "C")]
    gate.set()
    blocker.result(5)
    for j in jobs:
        j.result(5)
    assert order[:3] == ["A", "C", "B"], order
    alone = FairPool(4, cores=2, active_s=0.5)  # shares of the cores, not a fixed cap
    time.sleep(0.1)
    peak = {"now": 0, "max": 0}

    def busy() -> None:
        with lock:
            peak["now"] += 1
            peak["max"] = max(peak["max"], peak["now"])
        time.sleep(0.05)
        with lock:
            peak["now"] -= 1

    for f in [alone.submit("B", busy) for _ in range(12)]:
        f.result(10)
    assert peak["max"] == 3  # a tenant alone uses every thread but one (kept for a newcomer)
    flood = [alone.submit("B", busy) for _ in range(60)]
    time.sleep(0.12)  # B is at full width; A arrives and stays active
    seen = []
    for k in range(30):
        alone.submit("A", lambda: time.sleep(0.01)).result(5)
        if k >= 10:  # B's jobs started before A came have ended by now
            seen.append(peak["now"])
    for f in flood:
        f.result(20)
    assert max(seen) == 1, seen  # with A active, B holds its share: one of the two cores
    alone.shutdown()
    boom = one.submit("A", lambda: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        boom.result(5)
    fair.shutdown()
    one.shutdown()


def _raw_block_request(port: int, token: str, wires: np.ndarray) -> socket.socket:
    """A block request with binary input that asks every window's output as JSON; its answer
    is never read."""
    from runtime.kserve import HEADER, Tensor, encode

    header = {"parameters": {"block_outputs": "all"},
              "outputs": [{"name": "middle_out", "parameters": {"binary_data": False}}]}
    body, hlen = encode(header, [Tensor("front_out", wires)], "inputs")
    s = socket.create_connection(("127.0.0.1", port))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # small: the answer stays on the server
    s.sendall(f"POST /v2/models/middle/infer HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {token}\r\n"
              f"Content-Type: application/octet-stream\r\n{HEADER}: {hlen}\r\n"
              f"Content-Length: {len(body)}\r\n\r\n".encode() + body)
    return s


def test_answers_left_unread_are_bounded_and_their_sockets_closed(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    import torch

    from export.bundle import ExportSettings, export_bundles
    from runtime.bundle import load_bundle
    from runtime.device.client import KServeClient, ServerError
    from tests.test_serve import _free_port
    from toolkit.models.e2vid import E2VIDConfig, E2VIDRecurrent

    torch.manual_seed(0)
    _, srv = export_bundles(E2VIDRecurrent(E2VIDConfig(base_num_channels=8)).eval(), tmp_path / "dev",
                            tmp_path / "srv", ExportSettings(width=64, height=48))
    shape = load_bundle(srv).tensors("middle")["inputs"][0]["shape"]
    wires = np.abs(np.random.default_rng(0).normal(0, 1, [64, *shape[1:]])).astype(np.float16)
    port = _free_port()
    tokens = ["unread-token-a-0123456789", "unread-token-b-0123456789"]
    log = open(tmp_path / "server.log", "wb")  # noqa: SIM115 - lives with the process
    proc = subprocess.Popen([sys.executable, "-m", "toolkit.cli", "serve", str(srv), "--port", str(port),
                             "--max-unread-mb", "1", "--write-timeout", "3"],
                            stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "EVTOOL_TOKENS": ",".join(tokens)})
    log.close()
    try:
        a, b = (KServeClient(f"http://127.0.0.1:{port}", t) for t in tokens)
        a.wait_ready(120)
        one = {"front_out": wires[:1]}
        a.infer("middle", one)  # fine before
        stuck = _raw_block_request(port, tokens[0], wires)  # ~13 MB of JSON, never read
        deadline = time.time() + 20
        refused = None
        while time.time() < deadline and refused is None:
            try:
                a.infer("middle", one)
                time.sleep(0.1)
            except ServerError as e:
                refused = e
        assert refused is not None and refused.status == 503 and "not read" in refused.message
        b.infer("middle", one)  # another token is not held to A's unread answers
        time.sleep(4.0)  # past --write-timeout 3: the server drops the answer and the socket
        # reset within the socket's 10 s (a timeout is another error): nothing more of the answer
        # is sent, and the connection does not end as a normal close would (how soon depends on
        # how busy the machine is: the suite shares its cores)
        stuck.settimeout(10)
        with pytest.raises(ConnectionResetError):
            while stuck.recv(1 << 16):
                pass
        stuck.close()
        a.infer("middle", one)  # its budget is back once the server let go of the answer
        assert "reads no answer" in (tmp_path / "server.log").read_text()
    finally:
        proc.terminate()
        proc.wait(30)
