"""docs/your-camera.md, run as written: every ``evtool`` command of its bash blocks, in order,
on simulated recordings that hold only events (a board waved before a distorted lens, a room
cut in two: the map's part and the queries' part), so the guide cannot go stale.

Checked on the way: the calibration recovers the simulator's lens, the events-only map
registers its references and says its frame is arbitrary, and the client localizes the later
part of the room against it. The guide's metric step (``--scale-distance``) has its own file,
tests/test_metric_map.py."""

from __future__ import annotations

import json
import os
import re
import shlex
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

pytest.importorskip("torch")
pytest.importorskip("pycolmap")

from runtime.io import Recording, read_events, write_events  # noqa: E402
from tests.conftest import REPO  # noqa: E402

GUIDE = REPO / "docs" / "your-camera.md"
# the recordings' lengths, as short as the checks below allow: each second of board or room is
# about 10 blocks the calibration or the map reconstructs (the suite's longest step); a 6 s board
# put the principal point 4.0 px off
BOARD_SECONDS, ROOM_SECONDS = 8.0, 6.0
VARIABLES = {"BOARD", "ROOM", "QUERY", "SIZE", "SQUARE", "PORT"}


def guide_commands() -> tuple[list[str], list[str]]:
    """The guide's bash blocks: (the variables block's lines, every later line) in order."""
    blocks = re.findall(r"```bash\n(.*?)```", GUIDE.read_text(), re.S)
    lines = [[ln.split("#")[0].strip() for ln in b.splitlines()] for b in blocks]
    lines = [[ln for ln in b if ln] for b in lines]
    return lines[0], [ln for b in lines[1:] for ln in b]


def test_the_guide_shows_every_step_and_names_its_variables() -> None:
    first, commands = guide_commands()
    names = {ln.split("=")[0] for ln in first if "=" in ln and not ln.startswith("export")}
    assert names == VARIABLES
    steps = [shlex.split(c)[1] for c in commands]
    assert steps == ["info", "calibrate", "export", "map", "serve", "client", "client"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def room_config(board_cfg: Any) -> Any:
    """The guide's room, seen through the board's camera (its lens and principal point): one
    camera calibrated on the board and used in the room."""
    from toolkit.simulator import preset_config

    return preset_config("room", duration_s=ROOM_SECONDS, seed=56002, distortion=board_cfg.distortion,
                         principal_offset=board_cfg.principal_offset)


def cut_room(room: Path, tmp: Path, map_s: float | None = None) -> tuple[Path, Path]:
    """The room's events cut into its map part (the first 70%, or its first ``map_s`` seconds)
    and its query part (the rest)."""
    ev = read_events(room / "events.npz")
    t = ev.events["t"]
    cut = int(np.searchsorted(t, t[0] + 0.7 * (t[-1] - t[0])))
    end = cut if map_s is None else int(np.searchsorted(t, t[0] + map_s * 1e6))
    write_events(tmp / "room.npz", Recording(ev.events[:end], ev.width, ev.height))
    write_events(tmp / "query.npz", Recording(ev.events[cut:], ev.width, ev.height))
    return tmp / "room.npz", tmp / "query.npz"


def _recordings(tmp: Path) -> tuple[dict[str, str], dict[str, object]]:
    """A board recording and a room cut into its map part (first 70%) and query part."""
    from toolkit.simulator import preset_config, simulate_scene

    board_cfg = preset_config("board", duration_s=BOARD_SECONDS, seed=56001)
    board = simulate_scene(tmp / "sim-board", board_cfg, txt=False)
    room = simulate_scene(tmp / "sim-room", room_config(board_cfg), txt=False)
    room_part, query = cut_room(room, tmp)
    size = f"{board_cfg.width}x{board_cfg.height}"
    env = {"BOARD": str(board / "events.npz"), "ROOM": str(room_part), "QUERY": str(query),
           "SIZE": size, "SQUARE": str(board_cfg.board_square_m)}
    return env, {"calibration": board_cfg.calibration}


def test_the_guide_runs_on_recordings_of_events_alone(tmp_path: Path) -> None:
    env_vars, truth = _recordings(tmp_path)
    work = tmp_path / "user"
    work.mkdir()
    (work / "models").symlink_to(REPO / "models")
    port = _free_port()
    env = {**os.environ, **env_vars, "PORT": str(port), "EVTOOL_TOKENS": "guide-token-0123456789",
           "EVTOOL_TOKEN": "guide-token-0123456789",
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    _, commands = guide_commands()
    server = None
    outputs = []
    try:
        for line in commands:
            if line.endswith("&"):  # the server: started in the background, waited for
                log = open(work / "server.log", "wb")  # noqa: SIM115 - lives with the process
                server = subprocess.Popen(["bash", "-c", f"exec {line[:-1]}"], cwd=work, env=env,
                                          stdout=log, stderr=subprocess.STDOUT)
                log.close()
                _wait_ready(port, server, work / "server.log")
                continue
            p = subprocess.run(["bash", "-c", line], cwd=work, env=env, capture_output=True,
                               text=True, timeout=900)
            assert p.returncode == 0, f"{line}\n{p.stdout}\n{p.stderr[-3000:]}"
            outputs.append(p.stdout)
            if os.environ.get("EVTOOL_GUIDE_LOG"):  # what each step prints, for the page
                with open(os.environ["EVTOOL_GUIDE_LOG"], "a") as f:
                    said = "".join(x for x in p.stderr.splitlines(True) if x.startswith("live:"))
                    f.write(f"$ {line}\n{p.stdout}{said}\n")
    finally:
        if server is not None:
            server.terminate()
            server.wait(20)
    calib = yaml.safe_load((work / "calib.yaml").read_text())
    true = truth["calibration"]
    # an 8 s board: looser than the 20 s goals (bench/calibrate.py), tight enough to catch a lens
    # ignored or misread (k1 = -0.2)
    assert abs(calib["fx"] / true.fx - 1) < 0.03 and abs(calib["fy"] / true.fy - 1) < 0.03
    assert abs(calib["cx"] - true.cx) < 4 and abs(calib["cy"] - true.cy) < 4
    assert abs(calib["distortion"][0] - true.distortion[0]) < 0.05
    assert calib["info"]["views_used"] >= 8 and calib["info"]["rms_px"] < 1.0
    meta = yaml.safe_load((work / "srv" / "map" / "map.yaml").read_text())
    assert meta["frame"]["kind"] == "arbitrary"
    assert meta["num_registered"] >= 0.8 * meta["num_images"] >= 0.8 * 20
    assert meta["source"]["undistorted"] is True  # the lens is distorted: the map is pinhole
    manifest = yaml.safe_load((work / "dev" / "manifest.yaml").read_text())
    assert manifest["camera"]["fx"] == pytest.approx(calib["fx"])
    poses = json.loads((work / "poses" / "poses.json").read_text())
    ok = [p for p in poses if p["status"] == "ok"]
    assert len(ok) >= 0.5 * len(poses) and {p["frame"] for p in ok} == {"arbitrary"}
    assert "localized" in outputs[-2] and "reprojection RMS" in outputs[1]
    live = [json.loads(line) for line in (work / "live.jsonl").read_text().splitlines()]
    served = [r for r in live if "block" in r]  # the live step: the query part at 2 Hz
    assert len(served) >= 1 and sum(r["status"] == "ok" for r in served) >= 1, live  # shared cores
    by_block = {p["block"]: p for p in poses}
    for r in served:  # the same blocks as the file's, the same poses
        assert r["status"] == by_block[r["block"]]["status"]


def _wait_ready(port: int, proc: subprocess.Popen[bytes], log: Path) -> None:
    from runtime.device.client import KServeClient

    with KServeClient(f"http://127.0.0.1:{port}", "guide-token-0123456789", retries=0) as client:
        for _ in range(600):
            try:
                if client.ready():
                    return
            except Exception:
                time.sleep(0.1)
            if proc.poll() is not None:
                raise RuntimeError(log.read_text())
    raise RuntimeError("server did not become ready")
