"""The live device loop against a camera writing its RAW file in real time (issue 58).

    .venv/bin/python bench/live.py [--seconds 60] [--rate 2] [--room-s 12]

A simulated room (``--room-s`` seconds, 240x180; frames mapped into the server bundle, the
shipped base exported) is the camera: its query part (after the map's reference part), looped
to ``--seconds`` with shifted times, is written as Prophesee EVT 3.0 to a file at real-time
speed by a writer process. ``evtool client localize --live FILE --rate HZ`` follows the file
(device pinned to core 0, ``taskset``) against ``evtool serve`` (pinned to core 1). Printed:
the ticks served / skipped / with no new block (goal: >= 95% served), the latency from a tick
to its pose p50 / p99 (goal: p50 <= 300 ms), the device process's RSS over the run (goal:
flat), and whether every served pose equals the one the same block gets from the finished
file in-process (the file path of ``client localize``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _timing import cpu, rss_mb

REPO = Path(__file__).resolve().parents[1]
TOKEN = "live-bench-token-0123456789"
HEADER = b"% evt 3.0\n% geometry 240x180\n% end\n"

WRITER = """
import sys, time
import numpy as np
data, offsets, times = open(sys.argv[1], "rb").read(), np.load(sys.argv[2]), np.load(sys.argv[3])
with open(sys.argv[4], "ab", buffering=0) as f:
    start = time.monotonic()
    for k in range(len(times)):
        time.sleep(max(0.0, start + times[k] / 1e6 - time.monotonic()))
        f.write(data[offsets[k]:offsets[k + 1]])
"""


def pinned(core: int) -> list[str]:
    return ["taskset", "-c", str(core)] if shutil.which("taskset") and (os.cpu_count() or 1) > 1 else []


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=2.0)
    ap.add_argument("--room-s", type=float, default=12.0)
    args = ap.parse_args()
    from export.bundle import export_source
    from runtime.io import read_events
    from toolkit.eval.protocol import PROTOCOL
    from toolkit.eval.reference_map import map_scene
    from toolkit.models.checkpoint import SHIPPED_BASE
    from toolkit.reference import evt3_encode
    from toolkit.simulator import preset_config, simulate_scene

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        t0 = time.perf_counter()
        scene = simulate_scene(tmp / "room", preset_config("room", duration_s=args.room_s, seed=58),
                               txt=False)
        dev, srv, _ = export_source(SHIPPED_BASE, tmp / "dev", tmp / "srv", size=(240, 180))
        map_scene(scene, srv / "map", from_frames=True, show_progress=False)
        ev = read_events(scene).events
        start = int(ev["t"][0]) + int(PROTOCOL.reference_fraction * (int(ev["t"][-1]) - int(ev["t"][0])))
        q = ev[ev["t"] >= start]
        span = int(q["t"][-1]) - int(q["t"][0]) + 1
        loops = int(np.ceil(args.seconds * 1e6 / span))
        parts = []
        for k in range(loops):  # the query part again and again, later each time
            p = q.copy()
            p["t"] = p["t"] - int(q["t"][0]) + k * span
            parts.append(p)
        stream = np.concatenate(parts)
        stream = stream[stream["t"] < args.seconds * 1e6]
        slices, offsets, times = [], [0], []
        for lo in range(0, int(stream["t"][-1]) + 1, 20_000):  # 20 ms of events per write
            i, j = np.searchsorted(stream["t"], [lo, lo + 20_000])
            if j > i:
                s = stream[i:j]
                slices.append(evt3_encode(s["t"], s["x"], s["y"], (s["p"] > 0).astype(np.int64)))
                offsets.append(offsets[-1] + len(slices[-1]))
                times.append(lo + 20_000)
        (tmp / "payload.bin").write_bytes(b"".join(slices))
        np.save(tmp / "offsets.npy", np.asarray(offsets))
        np.save(tmp / "times.npy", np.asarray(times))
        whole = tmp / "whole.raw"
        whole.write_bytes(HEADER + b"".join(slices))
        print(f"{cpu()}; room of {args.room_s:g} s simulated, exported, mapped in "
              f"{time.perf_counter() - t0:.0f} s; the camera: {len(stream):,} events over "
              f"{args.seconds:g} s (the room's last 30% looped {loops}x)")
        port = 18000 + os.getpid() % 1000
        env = {**os.environ, "EVTOOL_TOKEN": TOKEN, "EVTOOL_TOKENS": TOKEN}
        with open(tmp / "server.log", "wb") as log:
            server = subprocess.Popen([*pinned(1), sys.executable, "-m", "toolkit.cli", "serve", str(srv),
                                       "--port", str(port)], cwd=REPO, stdout=log,
                                      stderr=subprocess.STDOUT, env=env)
        from runtime.device.client import KServeClient

        KServeClient(f"http://127.0.0.1:{port}", TOKEN).wait_ready(120)
        live = tmp / "camera.raw"
        live.write_bytes(HEADER)
        out = tmp / "live.jsonl"
        loop = subprocess.Popen([*pinned(0), sys.executable, "-m", "toolkit.cli", "client", "localize",
                                 "--bundle", str(dev), "--server", f"http://127.0.0.1:{port}", "--live",
                                 str(live), "--rate", str(args.rate), "--idle-exit", "2", "--out",
                                 str(out)], cwd=REPO, env=env, stderr=subprocess.PIPE, text=True)
        while not (out.is_file() and out.read_text()):
            time.sleep(0.05)
        writer = subprocess.Popen([*pinned(0), sys.executable, "-c", WRITER, str(tmp / "payload.bin"),
                                   str(tmp / "offsets.npy"), str(tmp / "times.npy"), str(live)])
        rss = []
        t_start = time.monotonic()
        while loop.poll() is None:
            rss.append((time.monotonic() - t_start, rss_mb(loop.pid)))
            time.sleep(1.0)
        err = loop.stderr.read() if loop.stderr else ""
        writer.wait(30)
        server.terminate()
        rows = [json.loads(line) for line in out.read_text().splitlines()]
        last = max((r["tick"] for r in rows if "block" in r), default=0)
        during = [r for r in rows if 0 < r["tick"] <= last]  # while the camera wrote
        served = [r for r in during if "block" in r]
        skipped = sum(r["status"] == "skipped" for r in during)
        idle = sum(r["status"] in ("no new block", "waiting for events") for r in during)
        lat = np.asarray([r["latency_ms"] for r in served])
        ok = sum(r["status"] == "ok" for r in served)
        print(f"ticks while the camera ran: {len(during)} at {args.rate:g} Hz: {len(served)} served "
              f"({100 * len(served) / max(1, len(during)):.1f}%; goal >= 95%), {skipped} skipped, "
              f"{idle} with no new block; {ok} localized")
        print(f"tick to pose: p50 {np.median(lat):.0f} ms, p99 {np.percentile(lat, 99):.0f} ms, "
              f"max {lat.max():.0f} ms (goal p50 <= 300 ms); the block's last event was "
              f"{np.median([r['behind_ms'] for r in served]):.0f} ms behind the newest (median)")
        live_rss = [m for t, m in rss if t > 5]
        print(f"device RSS: {rss[1][1] if len(rss) > 1 else float('nan'):.0f} MB after 1 s, "
              f"{live_rss[0] if live_rss else float('nan'):.0f} MB after 5 s, "
              f"{max(live_rss) if live_rss else float('nan'):.0f} MB max, "
              f"{live_rss[-1] if live_rss else float('nan'):.0f} MB at the end ({len(rss)} s)")
        print(f"loop's summary: {err.strip().splitlines()[-1] if err.strip() else '(none)'}")
        # the same blocks of the finished file, in-process as `client localize --events` runs them
        from runtime.bundle import load_bundle
        from runtime.device.client import KServeClient as Client
        from runtime.device.localize_client import localize_stream, query_windows
        from runtime.device.reconstructor import Reconstructor, open_for_bundle

        server = subprocess.Popen([sys.executable, "-m", "toolkit.cli", "serve", str(srv), "--port",
                                   str(port + 1)], cwd=REPO, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, env=env)
        try:
            client = Client(f"http://127.0.0.1:{port + 1}", TOKEN)
            client.wait_ready(120)
            bundle = load_bundle(dev)
            from runtime.device.client import BlockMiddle

            rec = Reconstructor(bundle, BlockMiddle(client, bundle.model_name),
                                unroll=query_windows(bundle.manifest)[0])
            want = {r["block"]: r for r in served}
            same = differ = 0
            for b in rec.step.blocks(open_for_bundle(whole, bundle).chunks()):
                if b.index in want:
                    ref = next(localize_stream([rec.image_of(b)], client))
                    r = want[b.index]
                    equal = ref["status"] == r["status"] and ref["t_us"] == r["t_us"] and (
                        r["status"] != "ok" or np.allclose(ref["tvec_cam_from_world"],
                                                           r["tvec_cam_from_world"], atol=1e-9))
                    same += equal
                    differ += not equal
                if b.index > max(want, default=-1):
                    break
            print(f"poses equal to the finished file's for the same blocks: {same} of {same + differ}")
        finally:
            server.terminate()


if __name__ == "__main__":
    main()
