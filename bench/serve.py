"""Split inference over loopback: latency and throughput of `evtool serve` and of the real
Triton server on the same bundle (its python-backend repository, `make triton`).

    .venv/bin/python bench/serve.py [--size tiny|small|e2vid] [--blocks 4] [--concurrency 1,4,16]
                                    [--max-batch 1,16] [--no-triton]

Exports a random-weight model (timing does not depend on the weights), starts `evtool serve`
in a subprocess (1 onnxruntime thread per request), and drives it with our stdlib client:
per-window latency in stream mode, per-block latency in both modes, and windows per second
with N concurrent sequences (N client threads, each its own sequence). `evtool serve` runs once
per --max-batch value (1: no batching), so batching is compared in one run. The same client and
wires drive both servers, one after the other, in this process.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

from export.bundle import ExportSettings, export_bundles
from runtime.bundle import MIDDLE_MODEL, load_bundle
from runtime.device.blocks import BlockSpec
from runtime.device.client import BlockMiddle, KServeClient, StreamMiddle

TOKEN = "bench-token-0123456789abcdef"
REPO = Path(__file__).resolve().parents[1]


def measure(label: str, url: str, token: str | None, wires: list[np.ndarray], args: argparse.Namespace
            ) -> None:
    print(f"{label}:")
    c = KServeClient(url, token)
    lat = []
    for i in range(3 * args.unroll):
        t0 = time.perf_counter()
        c.infer(MIDDLE_MODEL, {"front_out": wires[0]}, {"sequence_id": i + 1, "sequence_start": True,
                                                    "sequence_end": True})
        lat.append(time.perf_counter() - t0)
    print(f"  stream, one window        p50 {np.median(lat) * 1e3:7.1f} ms")
    for name, mid in (("stream", StreamMiddle(c)), ("block", BlockMiddle(c))):
        ts = []
        for _ in range(args.blocks):
            t0 = time.perf_counter()
            mid.run_block(wires, False)
            ts.append(time.perf_counter() - t0)
        print(f"  {name:6s} block ({args.unroll} windows)  p50 {np.median(ts) * 1e3:7.1f} ms")
    for n in (int(x) for x in args.concurrency.split(",")):
        for name in ("stream", "block"):
            done: list[int] = []

            def work(mode: str, done: list[int]) -> None:
                cl = KServeClient(url, token)
                m = StreamMiddle(cl) if mode == "stream" else BlockMiddle(cl)
                for _ in range(args.blocks):
                    m.run_block(wires, False)
                done.append(args.blocks * args.unroll)

            threads = [threading.Thread(target=work, args=(name, done)) for _ in range(n)]
            t0 = time.perf_counter()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            dt = time.perf_counter() - t0
            print(f"  {n:2d} concurrent {name:6s} sequences: {sum(done) / dt:8.1f} windows/s "
                  f"({sum(done) / dt / args.unroll:6.1f} blocks/s)")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="tiny", choices=["tiny", "small", "e2vid"])
    ap.add_argument("--max-batch", default="1,16")
    ap.add_argument("--blocks", type=int, default=4)
    ap.add_argument("--concurrency", default="1,4,16")
    ap.add_argument("--unroll", type=int, default=10)
    ap.add_argument("--no-triton", action="store_true")
    args = ap.parse_args()
    from toolkit.models.e2vid import PRESETS, E2VIDRecurrent
    from toolkit.triton import triton_command, triton_home

    torch.manual_seed(0)
    model = E2VIDRecurrent(PRESETS[args.size]).eval()
    w, h = (64, 48) if args.size == "tiny" else (240, 180)
    with tempfile.TemporaryDirectory() as d:
        _, srv = export_bundles(model, Path(d) / "dev", Path(d) / "srv",
                                ExportSettings(width=w, height=h, codec="fp16",
                                               blocks=BlockSpec(unroll=args.unroll)))
        shape = load_bundle(srv).tensors("middle")["inputs"][0]["shape"]
        rng = np.random.default_rng(0)
        wires = [np.abs(rng.normal(0, 1, shape)).astype(np.float16) for _ in range(args.unroll)]
        print(f"{args.size} ({w}x{h}), fp16 wire {np.prod(shape) * 2 / 1e6:.2f} MB per window, "
              f"{args.unroll} windows per block, loopback, 1 onnxruntime thread per request")
        for mb in args.max_batch.split(","):
            port = _port()
            proc = subprocess.Popen([sys.executable, "-m", "toolkit.cli", "serve", str(srv), "--port",
                                     str(port), "--max-sequences", "64", "--max-batch", mb], cwd=REPO,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                    env={**os.environ, "EVTOOL_TOKENS": TOKEN})
            try:
                url = f"http://127.0.0.1:{port}"
                KServeClient(url, TOKEN).wait_ready(120)
                measure(f"evtool serve --max-batch {mb}", url, TOKEN, wires, args)
            finally:
                proc.terminate()
                proc.wait(30)
        if args.no_triton:
            return
        if triton_home() is None:
            print("Triton: skipped (no tritonserver: make triton)")
            return
        ports = [_port() for _ in range(3)]
        argv, env = triton_command(srv / "triton-python", http_port=ports[0], grpc_port=ports[1],
                                   metrics_port=ports[2])
        proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            url = f"http://127.0.0.1:{ports[0]}"
            KServeClient(url, None).wait_ready(120)
            measure("tritonserver 2.51, python backend (one model instance)", url, None, wires, args)
        finally:
            proc.terminate()
            proc.wait(60)


if __name__ == "__main__":
    main()
