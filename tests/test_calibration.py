"""Intrinsics and distortion: the calibration file, undistortion, the simulator's lens and board,
view picking, and `evtool calibrate`'s refusals. The end-to-end calibration of a simulated board
recording runs in tests/test_your_camera.py; its accuracy on the full-length board is
bench/calibrate.py's."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.calibration import Calibration, Undistorter, distorted_rays, load_calibration
from runtime.errors import EvtoolError

LENS = Calibration(240, 180, 200.0, 201.0, 122.5, 87.5, (-0.2, 0.05, 0.0008, -0.0005, 0.0))


def test_distorted_rays_project_back_to_their_pixels() -> None:
    """OpenCV's forward model (projectPoints) is the independent reference."""
    rays = distorted_rays(LENS)
    proj, _ = cv2.projectPoints(rays.T.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), LENS.k, LENS.dist)
    u, v = np.meshgrid(np.arange(240.0), np.arange(180.0))
    assert np.abs(proj.reshape(-1, 2) - np.stack([u.ravel(), v.ravel()], 1)).max() < 1e-6
    assert np.allclose(distorted_rays(dataclasses.replace(LENS, distortion=(0.0,) * 5))[:2, 0],
                       [-122.5 / 200.0, -87.5 / 201.0])


def test_calibration_files_round_trip_and_refuse_bad_input(tmp_path: Path) -> None:
    cal = dataclasses.replace(LENS, info={"rms_px": 0.3})
    back = load_calibration(cal.write(tmp_path / "calib.yaml"))
    assert back == cal and back.info["rms_px"] == 0.3
    assert load_calibration(tmp_path) == cal  # a folder holding calib.yaml
    computed = Calibration(np.int64(240), 180, np.float64(200.0), np.float64(201.0), np.float64(122.5),  # type: ignore[arg-type]
                           np.float64(87.5), tuple(np.float64(v) for v in LENS.distortion))  # type: ignore[arg-type]
    assert load_calibration(computed.write(tmp_path / "numpy.yaml")) == LENS  # numpy scalars written plain
    (tmp_path / "c.txt").write_text("200 201 122.5 87.5 -0.2 0.05 0.0008 -0.0005 0\n")
    assert load_calibration(tmp_path / "c.txt", 240, 180) == cal
    (tmp_path / "p.txt").write_text("200 201 122.5 87.5\n")
    assert not load_calibration(tmp_path / "p.txt", 240, 180).distorted
    with pytest.raises(EvtoolError, match="no sensor size"):
        load_calibration(tmp_path / "c.txt")
    (tmp_path / "bad.txt").write_text("200 201\n")
    with pytest.raises(EvtoolError, match="2 values"):
        load_calibration(tmp_path / "bad.txt", 240, 180)
    (tmp_path / "bad.yaml").write_text("width: 240\nfx: 200\n")
    with pytest.raises(EvtoolError, match="not a calibration"):
        load_calibration(tmp_path / "bad.yaml")
    (tmp_path / "nan.yaml").write_text("width: 240\nheight: 180\nfx: .nan\nfy: 1\ncx: 1\ncy: 1\n")
    with pytest.raises(EvtoolError, match="finite"):
        load_calibration(tmp_path / "nan.yaml")
    with pytest.raises(EvtoolError, match="calibrate this camera"):
        cal.check_size(320, 240, "the recording")


def test_undistortion_recovers_the_pinhole_render() -> None:
    """The simulator renders the same view through the lens and through a pinhole: the
    undistorted lens image matches the pinhole one (independent: ray casting vs remap)."""
    from toolkit.simulator.scene import Room, pixel_rays

    room = Room(seed=4)
    r_wc = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # looking along +y
    c = np.array([3.0, 1.0, 1.5])
    r_cw, t_cw = r_wc.T, -r_wc.T @ c
    k = LENS.k
    lens, _ = room.render(r_cw, t_cw, k, 240, 180, distorted_rays(LENS).astype(np.float32))
    pin, _ = room.render(r_cw, t_cw, k, 240, 180, pixel_rays(k, 240, 180))
    und = Undistorter(LENS)(lens)
    inner = (slice(20, 160), slice(25, 215))
    err = np.abs(und - pin)[inner].mean()
    # measured: 0.0013 against 0.019 for the lens image as it is (the lens moves pixels)
    assert err < 0.004 and np.abs(lens - pin)[inner].mean() > 5 * err
    assert Undistorter(dataclasses.replace(LENS, distortion=(0.0,) * 5))(lens) is lens


def test_the_board_preset_renders_its_lens(tmp_path: Path) -> None:
    """The simulator's board frames, calibrated by OpenCV, give back the lens it was told
    (frames, not events: this checks the simulator's geometry, not the reconstruction)."""
    from runtime.io.scene import load_scene
    from toolkit.calibrate import BoardFinder, CalibrateConfig, View, calibrate_views
    from toolkit.simulator import preset_config, simulate_scene

    cfg = preset_config("board", duration_s=6.0, seed=3, fps_render=100.0)
    scene = simulate_scene(tmp_path / "board", cfg, txt=False)
    assert np.allclose(np.loadtxt(scene / "calib.txt")[4:], cfg.distortion)
    sc = load_scene(scene)
    ccfg = CalibrateConfig(board=cfg.board, square_m=cfg.board_square_m)
    find = BoardFinder(ccfg)
    views = []
    for i in range(0, len(sc.frame_paths), 2):
        found = find(sc.frame(i))
        if found is not None:
            views.append(View(int(sc.frame_times_us[i]), found[0], found[1], 1.0))
    res = calibrate_views(views, len(sc.frame_paths), cfg.width, cfg.height, ccfg)
    true = cfg.calibration
    got = res.calibration
    assert res.rms_px < 0.3
    assert abs(got.fx / true.fx - 1) < 0.01 and abs(got.cx - true.cx) < 1.0
    assert abs(got.cy - true.cy) < 1.0 and abs(got.distortion[0] - true.distortion[0]) < 0.02


def test_view_picking_spreads_over_the_image() -> None:
    from toolkit.calibrate import View, pick_views

    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(np.arange(9), np.arange(6)), -1).reshape(-1, 2) * 8.0
    views = []
    for i in range(60):  # 50 views in the centre, 10 near the corners
        off = np.array([100.0, 70.0]) if i < 50 else rng.uniform([0, 0], [170, 130])
        views.append(View(i, grid + off + rng.normal(0, 0.5, (54, 2)), np.zeros((54, 3)), 1.0))
    picked = pick_views(views, 240, 180, 12)
    assert len(picked) == 12 and sum(v.t_us >= 50 for v in picked) >= 8


def test_too_few_board_views_is_one_line() -> None:
    from toolkit.calibrate import CalibrateConfig, View, calibrate_views

    cfg = CalibrateConfig(board=(9, 6), square_m=0.03)
    with pytest.raises(EvtoolError, match=r"in 2 of 40 blocks; calibration needs at least 8"):
        calibrate_views([View(0, np.zeros((54, 2)), np.zeros((54, 3)), 1.0)] * 2, 40, 240, 180, cfg)
    with pytest.raises(EvtoolError, match="--board"):
        CalibrateConfig(board=(1, 6), square_m=0.03)
    with pytest.raises(EvtoolError, match="--square"):
        CalibrateConfig(board=(9, 6), square_m=0.0)


def test_calibrate_refuses_to_overwrite_and_finds_no_board_in_a_room(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from toolkit.calibrate import CalibrateConfig, calibrate
    from toolkit.simulator import preset_config, simulate_scene

    scene = simulate_scene(tmp_path / "room", preset_config("room", duration_s=1.5, width=120,
                                                            height=90, seed=5), txt=False)
    (tmp_path / "calib.yaml").write_text("mine")
    cfg = CalibrateConfig(board=(9, 6), square_m=0.03, unroll=4, stride=4)
    with pytest.raises(EvtoolError, match="exists"):
        calibrate(scene, tmp_path / "calib.yaml", cfg, show_progress=False)
    assert (tmp_path / "calib.yaml").read_text() == "mine"
    with pytest.raises(EvtoolError, match=r"found the 9x6 checkerboard in 0 of \d+ blocks"):
        calibrate(scene, tmp_path / "new.yaml", cfg, show_progress=False)
    assert not (tmp_path / "new.yaml").exists()


def test_a_charuco_board_is_found_with_its_own_corner_ids() -> None:
    """OpenCV draws a ChArUco board; warped by a homography, the finder returns its corners
    where the homography puts them, each with its board point."""
    from toolkit.calibrate import BoardFinder, CalibrateConfig

    cfg = CalibrateConfig(board=(7, 5), square_m=0.04, kind="charuco")
    find = BoardFinder(cfg)
    board = find._charuco_board
    img = board.generateImage((700, 500), marginSize=40)
    h = np.array([[0.45, 0.05, 30.0], [-0.03, 0.42, 25.0], [0.0001, 0.00005, 1.0]])
    warped = cv2.warpPerspective(img, h, (400, 300), borderValue=255)
    found = find(warped)
    assert found is not None
    px, obj = found
    assert len(px) >= 20 and obj.shape == (len(px), 3)
    # board points (metres) -> the generated image's pixels -> the warp
    side = np.array([7, 5]) * 0.04
    scale = min((np.array([700, 500]) - 80) / side)  # the board fitted inside the margin, centred
    offset = (np.array([700, 500]) - side * scale) / 2
    src = np.c_[obj[:, :2] * scale + offset, np.ones(len(obj))] @ h.T
    assert np.abs(src[:, :2] / src[:, 2:] - px).max() < 1.0
