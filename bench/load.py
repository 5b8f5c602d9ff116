"""`evtool serve` under hostile load on loopback (issue 16), bounded to a few minutes.

    .venv/bin/python bench/load.py [--sequences 32] [--windows 100] [--idle 150] [--json-clients 2]
                                   [--slow-bodies 64]

A random-weight tiny model (64x48, fp16 wire) is exported and served with three tokens. At
once: ``--sequences`` stream sequences of ``--windows`` windows each (half from token A, half
from token B, one client thread each), ``--idle`` idle sockets that never send a byte, one
slowloris client that sends its request head a byte every 0.5 s, ``--json-clients`` clients
(token A) sending 64-window block requests as JSON (the path that used to block the event
loop), a misbehaving tenant (token C) keeping ``--slow-bodies`` infer requests open that
announce 100,000 bytes and send one every 2 s (issue 42: such requests used to hold every
admission slot), and a prober asking ``/v2/health/ready`` every 20 ms. Printed: errors,
outputs that differ from the serial in-process run (must be 0: bitwise equal), infer latency
p50/p99 overall and token B's alone, what the slow tenant was answered, health latency
p50/p99/max, the server's RSS before and at peak, and what the guards did to the idle and
slow sockets.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _timing import cpu

from export.bundle import ExportSettings, export_bundles
from runtime.bundle import MIDDLE_MODEL, load_bundle
from runtime.device.blocks import BlockSpec
from runtime.device.client import KServeClient, ServerError
from runtime.split_runtime import LocalMiddle

TOKENS = ["load-token-a-0123456789abcdef", "load-token-b-0123456789abcdef"]
SLOW_TOKEN = "load-token-c-slow-0123456789abcdef"  # the misbehaving tenant
REPO = Path(__file__).resolve().parents[1]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q)) if xs else float("nan")


def prober(url: str, pid: int, stop: Any, out: Any) -> None:
    """Health probes from their own process (the load threads' GIL must not delay them)."""
    c = KServeClient(url, None, timeout_s=30)
    lat, peak, bad = [], 0.0, 0
    while not stop.is_set():
        t1 = time.perf_counter()
        bad += not c.ready()
        lat.append(time.perf_counter() - t1)
        peak = max(peak, rss_mb(pid))
        time.sleep(0.02)
    c.close()
    out.put((lat, peak, bad))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sequences", type=int, default=32)
    ap.add_argument("--windows", type=int, default=100)
    ap.add_argument("--idle", type=int, default=150)  # + 64 slow bodies + clients: under the 256 connections
    ap.add_argument("--json-clients", type=int, default=2)
    ap.add_argument("--slow-bodies", type=int, default=64)
    args = ap.parse_args()
    from toolkit.models.e2vid import PRESETS, E2VIDRecurrent

    torch.manual_seed(0)
    model = E2VIDRecurrent(PRESETS["tiny"]).eval()
    with tempfile.TemporaryDirectory() as d:
        _, srv = export_bundles(model, Path(d) / "dev", Path(d) / "srv",
                                ExportSettings(width=64, height=48, codec="fp16", blocks=BlockSpec()))
        bundle = load_bundle(srv)
        shape = bundle.tensors("middle")["inputs"][0]["shape"]
        rng = np.random.default_rng(0)
        wires = [[np.abs(rng.normal(0, 1, shape)).astype(np.float16) for _ in range(args.windows)]
                 for _ in range(args.sequences)]
        t0 = time.perf_counter()
        local = LocalMiddle(bundle)
        expect = [local.run_block(w, True) for w in wires]
        serial_s = time.perf_counter() - t0
        block_json = np.abs(rng.normal(0, 1, [64, *shape[1:]])).astype(np.float16)
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        log = Path(d) / "server.log"
        with open(log, "wb") as f:
            proc = subprocess.Popen([sys.executable, "-m", "toolkit.cli", "serve", str(srv), "--port",
                                     str(port), "--max-sequences", str(args.sequences)], cwd=REPO,
                                    stdout=f, stderr=subprocess.STDOUT,
                                    env={**os.environ, "EVTOOL_TOKENS": ",".join([*TOKENS, SLOW_TOKEN])})
        try:
            url = f"http://127.0.0.1:{port}"
            KServeClient(url, TOKENS[0]).wait_ready(120)
            rss0 = rss_mb(proc.pid)
            print(f"evtool serve, tiny 64x48 fp16, {args.sequences} sequences x {args.windows} windows "
                  f"from 2 tokens, {args.idle} idle sockets, 1 slowloris, {args.slow_bodies} slow "
                  f"bodies from a third token, {args.json_clients} JSON "
                  f"64-window block clients (about {len(json.dumps(block_json.ravel().tolist())) / 1e6:.1f}"
                  f" MB each), health every 20 ms")
            print(f"{cpu()}; serial in-process reference: {serial_s:.1f} s")
            idle = [socket.create_connection(("127.0.0.1", port)) for _ in range(args.idle)]
            done = threading.Event()
            lat: list[float] = []
            lat_b: list[float] = []  # token B's alone: it must not feel the slow tenant
            errors: list[str] = []
            mismatches = [0]
            peak = [rss0]
            lock = threading.Lock()

            def stream(i: int) -> None:
                c = KServeClient(url, TOKENS[i % 2], timeout_s=120)
                try:
                    for t, w in enumerate(wires[i]):
                        t1 = time.perf_counter()
                        o, _ = c.infer(MIDDLE_MODEL, {"front_out": w}, {
                            "sequence_id": i + 1, "sequence_start": t == 0,
                            "sequence_end": t == args.windows - 1})
                        dt = time.perf_counter() - t1
                        with lock:
                            lat.append(dt)
                            if i % 2:
                                lat_b.append(dt)
                            if not np.array_equal(o["middle_out"], expect[i][t]):
                                mismatches[0] += 1
                except (ServerError, Exception) as e:  # counted, not raised: the bench reports
                    with lock:
                        errors.append(f"stream {i}: {e}")
                finally:
                    c.close()

            json_lat: list[float] = []

            def json_client() -> None:
                c = KServeClient(url, TOKENS[0], timeout_s=120)
                body = json.dumps({"parameters": {"block_outputs": "last"}, "inputs": [
                    {"name": "front_out", "datatype": "FP16", "shape": list(block_json.shape),
                     "data": block_json.ravel().tolist()}]}).encode()
                want = local.run_block([block_json[t:t + 1] for t in range(64)], False)[0]
                try:
                    while not done.is_set():
                        t1 = time.perf_counter()
                        status, _, data = c.request("POST", f"/v2/models/{MIDDLE_MODEL}/infer", body,
                                                    {"Content-Type": "application/json"})
                        json_lat.append(time.perf_counter() - t1)
                        if status != 200:
                            errors.append(f"json: {status} {data[:200]!r}")
                            return
                        out = json.loads(data)["outputs"][0]
                        got = np.asarray(out["data"], np.float32).reshape(out["shape"])
                        if not np.array_equal(got, want):
                            with lock:
                                mismatches[0] += 1
                finally:
                    c.close()

            probe_q: Any = mp.get_context("spawn").Queue()
            probe_stop = mp.get_context("spawn").Event()
            probe = mp.get_context("spawn").Process(target=prober, args=(url, proc.pid, probe_stop, probe_q))

            slow_closed_after = [float("nan")]

            def slowloris() -> None:
                s = socket.create_connection(("127.0.0.1", port))
                t1 = time.perf_counter()
                try:
                    for b in b"POST /v2/models/middle/infer HTTP/1.1\r\nHost: x\r\n" * 50:
                        s.send(bytes([b]))
                        time.sleep(0.5)
                        if done.is_set():
                            return
                except OSError:
                    slow_closed_after[0] = time.perf_counter() - t1
                finally:
                    s.close()

            slow_answers: dict[str, int] = {}

            def slow_tenant() -> None:
                """``--slow-bodies`` requests that announce 100,000 bytes and send one every 2 s;
                each answered (408, 503) or closed one is opened again until the load ends."""
                head = (b"POST /v2/models/middle/infer HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer "
                        + SLOW_TOKEN.encode() + b"\r\nContent-Length: 100000\r\n\r\n{")

                def opened() -> socket.socket:
                    s = socket.create_connection(("127.0.0.1", port))
                    s.sendall(head)
                    s.setblocking(False)
                    return s

                socks = [opened() for _ in range(args.slow_bodies)]
                while not done.is_set():
                    time.sleep(2.0)
                    for k, s in enumerate(socks):
                        try:
                            data = s.recv(4096)
                        except BlockingIOError:
                            data = None
                        except OSError:
                            data = b""
                        if data is None:
                            try:
                                s.send(b" ")
                                continue
                            except OSError:
                                data = b""
                        code = data.split(b" ", 2)[1].decode() if data.startswith(b"HTTP/") else "closed"
                        slow_answers[code] = slow_answers.get(code, 0) + 1
                        s.close()
                        socks[k] = opened()
                for s in socks:
                    s.close()

            probe.start()
            time.sleep(1.0)  # the prober's interpreter is up before the load starts
            side = [threading.Thread(target=slowloris, daemon=True)]
            if args.slow_bodies:
                side.append(threading.Thread(target=slow_tenant, daemon=True))
            side += [threading.Thread(target=json_client) for _ in range(args.json_clients)]
            for t in side:
                t.start()
            time.sleep(1.0)  # the slow tenant holds its requests open before the load starts
            t_start = time.perf_counter()
            workers = [threading.Thread(target=stream, args=(i,)) for i in range(args.sequences)]
            for t in workers:
                t.start()
            for t in workers:
                t.join()
            wall = time.perf_counter() - t_start
            done.set()
            probe_stop.set()
            health, peak_rss, not_ready = probe_q.get(timeout=60)
            probe.join(30)
            peak[0] = max(peak[0], peak_rss)
            if not_ready:
                errors.append(f"health not ready {not_ready} times")
            for t in side[1:]:
                t.join(60)
            idle_closed = 0
            for s in idle:
                s.settimeout(0.05)
                try:
                    idle_closed += s.recv(1) == b""
                except (TimeoutError, OSError):
                    pass
                s.close()
            n = args.sequences * args.windows
            print(f"stream: {len(lat)}/{n} windows in {wall:.1f} s ({len(lat) / wall:.0f} windows/s), "
                  f"errors {len(errors)}, outputs differing from the serial run {mismatches[0]}")
            print(f"infer latency p50 {pct(lat, 50):.1f} ms, p99 {pct(lat, 99):.1f} ms; token B alone "
                  f"p50 {pct(lat_b, 50):.1f} ms, p99 {pct(lat_b, 99):.1f} ms; JSON blocks "
                  f"{len(json_lat)} done, p50 {pct(json_lat, 50):.0f} ms")
            print(f"slow tenant ({args.slow_bodies} slow bodies at once): answered "
                  f"{dict(sorted(slow_answers.items())) or 'nothing yet'}")
            print(f"health ({len(health)} probes): p50 {pct(health, 50):.1f} ms, "
                  f"p99 {pct(health, 99):.1f} ms, "
                  f"max {max(health) * 1e3 if health else float('nan'):.1f} ms")
            print(f"server RSS: {rss0:.0f} MB at start, {peak[0]:.0f} MB at peak")
            print(f"idle sockets closed by the server: {idle_closed}/{args.idle}; slowloris closed after "
                  f"{slow_closed_after[0]:.1f} s")
            for e in errors[:5]:
                print("  error:", e)
        finally:
            proc.terminate()
            proc.wait(30)
        warnings = [line for line in log.read_text().splitlines() if "WARNING" in line or "ERROR" in line]
        print(f"server log: {len(log.read_text().splitlines())} lines, {len(warnings)} warnings/errors")
        for line in warnings[:8]:
            print("  ", line)


if __name__ == "__main__":
    main()
