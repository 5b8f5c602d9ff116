"""docs/your-camera.md's metric step: ``evtool map RECORDING --calib C --scale-distance T_A T_B M``
on events alone. The true distance between the camera at two instants makes every distance in the
map metric (checked on all reference pairs against the simulator's ground truth). The camera's
true lens is the calibration here: the guide's own calibration from a board is
tests/test_your_camera.py's."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("torch")
pytest.importorskip("pycolmap")

from tests.conftest import REPO  # noqa: E402
from tests.test_your_camera import BOARD_SECONDS, cut_room, room_config  # noqa: E402


def test_scale_distance_makes_an_events_only_map_metric(tmp_path: Path) -> None:
    from runtime.geometry import invert_pose, quat_to_rotmat
    from runtime.io import open_events
    from runtime.io.scene import load_scene
    from toolkit.simulator import preset_config, simulate_scene

    cfg = room_config(preset_config("board", duration_s=BOARD_SECONDS, seed=56001))
    scene = simulate_scene(tmp_path / "sim-room", cfg, txt=False)
    room, _ = cut_room(scene, tmp_path, map_s=2.0)  # 2 s of the room: metres enough, a third of its blocks
    cfg.calibration.write(tmp_path / "calib.yaml")
    sc = load_scene(scene)
    t0 = int(next(open_events(room).chunks())["t"][0])
    ta, tb = 0.3, 1.8  # in the map's part of the room
    metres = float(np.linalg.norm(sc.pose_at(t0 + ta * 1e6)[1] - sc.pose_at(t0 + tb * 1e6)[1]))
    p = subprocess.run([sys.executable, "-m", "toolkit.cli", "map", str(room), "--calib", "calib.yaml",
                        "--out", "metric", "--scale-distance", str(ta), str(tb), f"{metres:.4f}"],
                       cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True,
                       text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "cameras span" in p.stdout and "arbitrary" not in p.stdout
    meta = yaml.safe_load((tmp_path / "metric" / "map.yaml").read_text())
    assert meta["frame"]["kind"] == "metric" and meta["source"]["undistorted"] is True
    with np.load(tmp_path / "metric" / "localizer.npz") as z:
        names, poses = [str(n) for n in z["names"]], z["cam_from_world"]
    centres = np.array([invert_pose(quat_to_rotmat(q[:4]), q[4:7])[1] for q in poses])
    times = np.array([meta["reference_times_us"][n] for n in names], np.float64)
    order = np.argsort(times)

    def at(t_s: float) -> np.ndarray:  # the map's camera at an instant, between its references
        return np.array([np.interp(t0 + t_s * 1e6, times[order], centres[order, k]) for k in range(3)])

    assert float(np.linalg.norm(at(ta) - at(tb))) == pytest.approx(metres, rel=0.01)
    # every other distance in metres too, as far as the map is true to the room
    truth = np.array([sc.pose_at(meta["reference_times_us"][n])[1] for n in names])
    i, j = np.triu_indices(len(names), 1)
    far = np.linalg.norm(truth[i] - truth[j], axis=1) > 0.3  # pairs far enough apart to measure
    ratio = np.linalg.norm(centres[i] - centres[j], axis=1)[far] / np.linalg.norm(
        truth[i] - truth[j], axis=1)[far]
    print(f"distance ratios map / truth over {far.sum()} pairs: median {np.median(ratio):.3f}, "
          f"10-90% {np.percentile(ratio, 10):.3f} - {np.percentile(ratio, 90):.3f}")
    assert np.median(ratio) == pytest.approx(1.0, abs=0.1)
