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

    .venv/bin/python bench/load.py --scenario cpu-flood [--flood-threads 32] [--flood-s 25]
    .venv/bin/python bench/load.py --scenario unread [--unread-clients 30] [--unread-s 60]

Issue 57's two: ``cpu-flood`` serves a room's map (a simulated room, its frames mapped) and the
tiny network at 240x180; token A streams windows alone, then again while token B sends
8192-feature localizer queries from ``--flood-threads`` threads for ``--flood-s`` seconds:
A's p50/p99 both times and their ratio (goal: p99 within 2x), B's answers. ``unread``: one
token opens ``--unread-clients`` sockets that each send a 9-window block request (3.1 MB) asking
every window's output as JSON (27.6 MB) and never read, for ``--unread-s`` seconds, twice:
the server's RSS at idle and at peak (goal: within +200 MB), what each socket was answered, and
whether the server closed it.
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
from _timing import cpu, rss_mb

from export.bundle import ExportSettings, export_bundles
from runtime.bundle import MIDDLE_MODEL, load_bundle
from runtime.device.blocks import BlockSpec
from runtime.device.client import KServeClient, ServerError
from runtime.split_runtime import LocalMiddle

TOKENS = ["load-token-a-0123456789abcdef", "load-token-b-0123456789abcdef"]
SLOW_TOKEN = "load-token-c-slow-0123456789abcdef"  # the misbehaving tenant
REPO = Path(__file__).resolve().parents[1]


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


def start_server(srv: Path, tokens: list[str], *extra: str) -> tuple[subprocess.Popen[bytes], str, Path]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = srv.parent / f"server-{port}.log"
    with open(log, "wb") as f:
        proc = subprocess.Popen([sys.executable, "-m", "toolkit.cli", "serve", str(srv), "--port",
                                 str(port), *extra], cwd=REPO, stdout=f, stderr=subprocess.STDOUT,
                                env={**os.environ, "EVTOOL_TOKENS": ",".join(tokens)})
    url = f"http://127.0.0.1:{port}"
    KServeClient(url, tokens[0]).wait_ready(120)
    return proc, url, log


def tiny_240(d: Path) -> Path:
    from toolkit.models.e2vid import PRESETS, E2VIDRecurrent

    torch.manual_seed(0)
    _, srv = export_bundles(E2VIDRecurrent(PRESETS["tiny"]).eval(), d / "dev", d / "srv",
                            ExportSettings(width=240, height=180, codec="fp16"))
    return srv


def cpu_flood(args: argparse.Namespace) -> None:
    """Token A's stream windows alone, then under token B's flood of localizer queries."""
    from toolkit.eval.reference_map import map_scene
    from toolkit.simulator import preset_config, simulate_scene

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        scene = simulate_scene(Path(d) / "room", preset_config("room", duration_s=6.0, seed=0), txt=False)
        srv = tiny_240(Path(d))
        map_scene(scene, srv / "map", from_frames=True, show_progress=False)
        print(f"{cpu()}; room simulated, exported and mapped in {time.perf_counter() - t0:.0f} s")
        shape = load_bundle(srv).tensors("middle")["inputs"][0]["shape"]
        rng = np.random.default_rng(0)
        wires = [np.abs(rng.normal(0, 1, shape)).astype(np.float16) for _ in range(args.windows)]
        kp = (rng.random((8192, 2)) * [240, 180]).astype(np.float32)
        desc = rng.integers(0, 256, (8192, 128)).astype(np.uint8)
        proc, url, log = start_server(srv, TOKENS)
        try:
            def stream(seq: int, until: threading.Event | None = None) -> list[float]:
                c = KServeClient(url, TOKENS[0], timeout_s=120)
                lat = []
                t = 0
                while t < args.windows if until is None else not until.is_set():
                    t1 = time.perf_counter()
                    c.infer(MIDDLE_MODEL, {"front_out": wires[t % len(wires)]},
                            {"sequence_id": seq, "sequence_start": t == 0})
                    lat.append(time.perf_counter() - t1)
                    t += 1
                c.close()
                return lat

            alone = stream(1)
            stop = threading.Event()
            answered: dict[str, int] = {}
            q_lat: list[float] = []
            lock = threading.Lock()

            def flood() -> None:
                c = KServeClient(url, TOKENS[1], timeout_s=120)
                while not stop.is_set():
                    t1 = time.perf_counter()
                    try:
                        c.infer("localizer", {"keypoints": kp, "descriptors": desc})
                        key = "200"
                    except ServerError as e:
                        key = str(e.status)
                    with lock:
                        answered[key] = answered.get(key, 0) + 1
                        q_lat.append(time.perf_counter() - t1)
                c.close()

            b = [threading.Thread(target=flood) for _ in range(args.flood_threads)]
            for t in b:
                t.start()
            time.sleep(2.0)  # the flood is up before A measures
            a_done = threading.Event()
            a_lat: list[float] = []
            ta = threading.Thread(target=lambda: a_lat.extend(stream(2, a_done)))
            ta.start()
            time.sleep(max(1.0, args.flood_s - 2.0))
            a_done.set()
            ta.join()
            stop.set()
            for t in b:
                t.join()
        finally:
            proc.terminate()
            proc.wait(30)
        print(f"token A, stream windows alone ({len(alone)}): p50 {pct(alone, 50):.1f} ms, "
              f"p99 {pct(alone, 99):.1f} ms")
        print(f"token A under token B's flood ({len(a_lat)} windows; B: {args.flood_threads} threads "
              f"of 8192-feature localizer queries for {args.flood_s:g} s): p50 {pct(a_lat, 50):.1f} ms, "
              f"p99 {pct(a_lat, 99):.1f} ms: p99 {pct(a_lat, 99) / pct(alone, 99):.2f}x alone "
              f"(goal <= 2x)")
        print(f"token B: answered {dict(sorted(answered.items()))}, p50 {pct(q_lat, 50):.0f} ms")


def unread(args: argparse.Namespace) -> None:
    """Sockets of one token that send block requests with JSON answers and never read them."""
    from runtime.kserve import HEADER, Tensor, encode

    with tempfile.TemporaryDirectory() as d:
        srv = tiny_240(Path(d))
        shape = load_bundle(srv).tensors("middle")["inputs"][0]["shape"]
        wires = np.abs(np.random.default_rng(0).normal(0, 1, [9, *shape[1:]])).astype(np.float16)
        header = {"parameters": {"block_outputs": "all"},
                  "outputs": [{"name": "middle_out", "parameters": {"binary_data": False}}]}
        body, hlen = encode(header, [Tensor("front_out", wires)], "inputs")
        request = (f"POST /v2/models/middle/infer HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer "
                   f"{TOKENS[0]}\r\nContent-Type: application/octet-stream\r\n{HEADER}: {hlen}\r\n"
                   f"Content-Length: {len(body)}\r\n\r\n").encode() + body
        proc, url, log = start_server(srv, TOKENS)
        try:
            time.sleep(1.0)
            idle = rss_mb(proc.pid)
            print(f"{cpu()}; {args.unread_clients} sockets of one token, each a {len(body) / 1e6:.1f} MB "
                  f"block request of {len(wires)} windows asking JSON outputs, never read; "
                  f"{args.unread_s:g} s per round, 2 rounds")
            peak = idle
            answers: dict[str, int] = {}
            for rnd in range(2):
                socks = []
                for _ in range(args.unread_clients):
                    s = socket.create_connection(("127.0.0.1", port_of(url)))
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
                    s.sendall(request)
                    socks.append(s)
                t_end = time.time() + args.unread_s
                while time.time() < t_end:
                    peak = max(peak, rss_mb(proc.pid))
                    time.sleep(0.2)
                for s in socks:
                    s.settimeout(0.5)
                    try:
                        head = s.recv(64)
                        code = head.split(b" ", 2)[1].decode() if head.startswith(b"HTTP/") else "closed"
                    except ConnectionResetError:
                        code = "reset by the server"
                    except (TimeoutError, OSError):
                        code = "no answer yet"
                    answers[code] = answers.get(code, 0) + 1
                    s.close()
                print(f"round {rnd + 1}: RSS now {rss_mb(proc.pid):.0f} MB, peak so far {peak:.0f} MB")
            alive = KServeClient(url, TOKENS[0])
            alive.infer(MIDDLE_MODEL, {"front_out": wires[:1]})
            alive.close()
        finally:
            proc.terminate()
            proc.wait(30)
        print(f"server RSS: {idle:.0f} MB idle, {peak:.0f} MB at peak: +{peak - idle:.0f} MB "
              f"(goal <= +200 MB)")
        print(f"the sockets were answered: {dict(sorted(answers.items()))} (the status line of the "
              "answer each received; an unread answer's socket is reset after --write-timeout)")
        warnings = [line for line in log.read_text().splitlines() if "WARNING" in line]
        for line in warnings[:6]:
            print("  ", line)


def port_of(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", choices=["mixed", "cpu-flood", "unread"], default="mixed")
    ap.add_argument("--sequences", type=int, default=32)
    ap.add_argument("--windows", type=int, default=100)
    ap.add_argument("--idle", type=int, default=150)  # + 64 slow bodies + clients: under the 256 connections
    ap.add_argument("--json-clients", type=int, default=2)
    ap.add_argument("--slow-bodies", type=int, default=64)
    ap.add_argument("--flood-threads", type=int, default=32)
    ap.add_argument("--flood-s", type=float, default=25.0)
    ap.add_argument("--unread-clients", type=int, default=30)
    ap.add_argument("--unread-s", type=float, default=60.0)
    args = ap.parse_args()
    if args.scenario == "cpu-flood":
        return cpu_flood(args)
    if args.scenario == "unread":
        return unread(args)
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
