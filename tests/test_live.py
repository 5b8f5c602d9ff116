"""Issue 58: the live device loop. A writer process appends a room's recording (Prophesee
EVT 3.0 RAW) at real-time speed; `evtool client localize --live` follows the file, localizes
the newest block twice a second and writes one JSON line per tick; its poses equal those
`client localize --events` gives the same blocks of the finished file (bench/live.py measures
the rate, latency and memory over 60 s)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from runtime.device.live import NO_NEW_BLOCK, SKIPPED, WAITING
from tests.conftest import REPO

pytest.importorskip("torch")
pytest.importorskip("pycolmap")
pytest.importorskip("evt3")

RAW_HEADER = b"% evt 3.0\n% geometry 240x180\n% end\n"

WRITER = """
import sys, time
import numpy as np
from toolkit.reference import evt3_encode
ev = np.load(sys.argv[1])
out, slice_us, slow = sys.argv[2], 50_000, float(sys.argv[3])  # slow: 2.0 = half real time
t = ev["t"]
with open(out, "ab", buffering=0) as f:
    start, t0 = time.monotonic(), int(t[0])
    for lo in range(int(t[0]), int(t[-1]) + 1, slice_us):
        i, j = np.searchsorted(t, [lo, lo + slice_us])
        if j > i:
            part = ev[i:j]
            f.write(evt3_encode(part["t"], part["x"], part["y"], (part["p"] > 0).astype(np.int64)))
        time.sleep(max(0.0, start + slow * (lo + slice_us - t0) / 1e6 - time.monotonic()))
"""


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, object]]:
    from export.bundle import export_source
    from runtime.io import read_events
    from tests.test_serve import TOKEN, _free_port, _start
    from toolkit.eval.reference_map import map_scene
    from toolkit.models.checkpoint import SHIPPED_BASE
    from toolkit.reference import evt3_encode
    from toolkit.simulator import preset_config, simulate_scene

    tmp = tmp_path_factory.mktemp("live")
    scene = simulate_scene(tmp / "room", preset_config("room", duration_s=6.0, seed=3), txt=False)
    dev, srv, _ = export_source(SHIPPED_BASE, tmp / "dev", tmp / "srv", size=(240, 180))
    map_scene(scene, srv / "map", from_frames=True, show_progress=False)
    ev = read_events(scene).events
    ev = ev[ev["t"] >= int(ev["t"][0]) + 3_000_000]  # the query part: the last 3 s
    np.save(tmp / "query.npy", ev)
    (tmp / "query.raw").write_bytes(RAW_HEADER + evt3_encode(ev["t"], ev["x"], ev["y"],
                                                              (ev["p"] > 0).astype(np.int64)))
    short = ev[ev["t"] < int(ev["t"][0]) + 1_000_000]  # its first second: enough blocks to compare
    (tmp / "query-1s.raw").write_bytes(RAW_HEADER + evt3_encode(short["t"], short["x"], short["y"],
                                                                 (short["p"] > 0).astype(np.int64)))
    port = _free_port()
    proc = _start(srv, port)
    try:
        yield {"tmp": tmp, "dev": dev, "srv": srv, "url": f"http://127.0.0.1:{port}", "token": TOKEN}
    finally:
        proc.terminate()
        proc.wait(10)


def _evtool(*args: str, timeout: float = 300, token: str = "") -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "toolkit.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, "EVTOOL_TOKEN": token})


def test_the_live_loop_follows_a_file_being_written(served: dict) -> None:  # type: ignore[type-arg]
    tmp = served["tmp"]
    live = tmp / "camera.raw"
    live.write_bytes(RAW_HEADER)  # the recorder has started: the header is there, events follow
    out = tmp / "live.jsonl"
    loop = subprocess.Popen([sys.executable, "-m", "toolkit.cli", "client", "localize", "--bundle",
                             str(served["dev"]), "--server", served["url"], "--live", str(live),
                             "--rate", "2", "--idle-exit", "2", "--out", str(out)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "EVTOOL_TOKEN": str(served["token"])})
    deadline = time.time() + 120
    while not (out.is_file() and out.read_text()) and time.time() < deadline:  # its first tick
        time.sleep(0.1)
    # at half real time (6 s of writing for the 3 s recorded): the suite shares the cores with
    # another test file, so a tick may take longer than its half second here and be skipped
    # (the rate and latency goals are bench/live.py's, on a core each)
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp / "query.npy"), str(live), "2"],
                              cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        _, err = loop.communicate(timeout=300)
    finally:
        writer.wait(60)
    assert loop.returncode == 0, err
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert "live:" in err and "ticks" in err  # the summary
    served_rows = [x for x in rows if "block" in x]
    last = max(x["tick"] for x in served_rows)
    during = [x for x in rows if 0 < x["tick"] <= last]  # while the writer wrote
    assert len(served_rows) >= 3, rows
    # every tick is said: served, skipped (the last one still running) or no new block yet
    assert all("block" in x or x["status"] in (SKIPPED, NO_NEW_BLOCK, WAITING) for x in during), rows
    assert all(x["latency_ms"] < 10_000 for x in served_rows)
    assert [x["block"] for x in served_rows] == sorted({x["block"] for x in served_rows})
    # the same blocks of the finished file, through `client localize --events`
    whole = _evtool("client", "localize", "--bundle", str(served["dev"]), "--server", served["url"],
                    "--events", str(tmp / "query.raw"), "--out", str(tmp / "poses"),
                    token=served["token"])
    assert whole.returncode in (0, 2), whole.stderr  # 2: none localized (then said so)
    by_block = {x["block"]: x for x in json.loads((tmp / "poses" / "poses.json").read_text())}
    ok = 0
    for x in served_rows:
        ref = by_block[x["block"]]
        assert (x["status"], x["t_us"], x["num_keypoints"]) == (ref["status"], ref["t_us"],
                                                                 ref["num_keypoints"]), (x, ref)
        if x["status"] == "ok":
            ok += 1
            np.testing.assert_allclose(x["qvec_cam_from_world"], ref["qvec_cam_from_world"], atol=1e-9)
            np.testing.assert_allclose(x["tvec_cam_from_world"], ref["tvec_cam_from_world"], atol=1e-9)
    assert ok >= 1, served_rows  # the comparison compared poses


def test_the_live_loop_reads_a_pipe_and_skips_ticks_it_cannot_serve(served: dict) -> None:  # type: ignore[type-arg]
    """Standard input (a camera SDK piping its RAW out): at 20 Hz the loop cannot keep up on
    this machine, so ticks are skipped and said, never queued; the stream's end stops it."""
    tmp = served["tmp"]
    data = (tmp / "query.raw").read_bytes()
    p = subprocess.Popen([sys.executable, "-m", "toolkit.cli", "client", "localize", "--bundle",
                          str(served["dev"]), "--server", served["url"], "--live", "-", "--format",
                          "raw", "--rate", "20"], cwd=REPO, stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         env={**os.environ, "EVTOOL_TOKEN": str(served["token"])})

    def feed() -> None:
        assert p.stdin is not None
        for i in range(0, len(data), 1 << 14):  # ~3 s at real time
            p.stdin.write(data[i:i + (1 << 14)])
            p.stdin.flush()
            time.sleep(3.0 * (1 << 14) / len(data))
        p.stdin.close()

    t = threading.Thread(target=feed)
    t.start()
    assert p.stdout is not None and p.stderr is not None
    with p.stdout, p.stderr:
        out = p.stdout.read()  # until the loop ends (the stream's end)
        err = p.stderr.read()
    p.wait(60)
    t.join()
    assert p.returncode == 0, err
    rows = [json.loads(line) for line in out.decode().splitlines()]
    statuses = {x["status"] for x in rows}
    assert "skipped" in statuses and any("block" in x for x in rows), statuses
    assert b"skipped" in err


def test_live_sources_are_checked_before_anything_runs(served: dict, tmp_path: Path) -> None:  # type: ignore[type-arg]
    base = ["client", "localize", "--bundle", str(served["dev"]), "--server", served["url"]]
    npz = tmp_path / "rec.npz"
    npz.write_bytes(b"PK")
    r = _evtool(*base, "--live", str(npz), token=served["token"])
    assert r.returncode == 2 and "--replay" in r.stderr and "Traceback" not in r.stderr
    other = tmp_path / "other.raw"  # another sensor than the bundle's
    other.write_bytes(b"% evt 3.0\n% geometry 640x480\n% end\n")
    r = _evtool(*base, "--live", str(other), "--idle-exit", "0.5", token=served["token"])
    assert r.returncode == 2 and "640x480" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_ctrl_c_stops_the_live_loop_cleanly_with_its_summary(served: dict) -> None:  # type: ignore[type-arg]
    import signal

    tmp = served["tmp"]
    live = tmp / "forever.raw"
    live.write_bytes((tmp / "query.raw").read_bytes())  # a camera that then stops writing
    out = tmp / "forever.jsonl"
    p = subprocess.Popen([sys.executable, "-m", "toolkit.cli", "client", "localize", "--bundle",
                          str(served["dev"]), "--server", served["url"], "--live", str(live),
                          "--out", str(out)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env={**os.environ, "EVTOOL_TOKEN": str(served["token"])})
    deadline = time.time() + 120
    while not (out.is_file() and len(out.read_text().splitlines()) >= 3) and time.time() < deadline:
        time.sleep(0.1)  # followed with no --idle-exit: it would run until told to stop
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 0 and "Traceback" not in err, err
    assert "live:" in err and "ticks" in err
    rows = [json.loads(line) for line in out.read_text().splitlines()]  # whole lines only
    assert len(rows) >= 3


def test_everything_on_the_device_sends_the_server_only_the_queries(served: dict) -> None:  # type: ignore[type-arg]
    """--transport local: the middle runs on the device from the server bundle, the server only
    localizes; the poses are those of the split run (the same images up to the fp16 wire)."""
    tmp = served["tmp"]
    common = ["client", "localize", "--bundle", str(served["dev"]), "--server", served["url"],
              "--events", str(tmp / "query-1s.raw"), "--query", "points"]
    split = _evtool(*common, "--out", str(tmp / "poses-split"), token=served["token"])
    local = _evtool(*common, "--transport", "local", "--server-bundle", str(served["srv"]),
                    "--out", str(tmp / "poses-local"), token=served["token"])
    assert split.returncode in (0, 2) and local.returncode in (0, 2), (split.stderr, local.stderr)
    a = json.loads((tmp / "poses-split" / "poses.json").read_text())
    b = json.loads((tmp / "poses-local" / "poses.json").read_text())
    assert [x["t_us"] for x in a] == [x["t_us"] for x in b] and len(a) >= 3
    both = [(x, y) for x, y in zip(a, b, strict=True) if x["status"] == y["status"] == "ok"]
    assert len(both) >= 0.6 * sum(x["status"] == "ok" for x in a) and both
    for x, y in both:
        np.testing.assert_allclose(x["tvec_cam_from_world"], y["tvec_cam_from_world"], atol=0.05)
    missing = _evtool(*common, "--transport", "local", "--out", str(tmp / "p3"), token=served["token"])
    assert missing.returncode == 2 and "--server-bundle" in missing.stderr
