"""Maps from events alone: references chosen by image motion, a map that fails leaves its
output as it was, outputs that hold an input are refused, and the CLI says what a bare
recording needs. The whole path (calibrate → map → localize) runs in tests/test_your_camera.py;
its accuracy against the ground-truth layout's map is bench/events_only_map.py's."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from runtime.errors import EvtoolError


def test_references_are_spaced_along_the_image_motion() -> None:
    from toolkit.eval.reference_map import pick_by_motion

    usable = np.ones(40, bool)
    still = np.zeros(40)  # the camera never moved: the first and last view only
    assert pick_by_motion(still, usable, 10) == [0, 39]
    motion = np.r_[0.0, np.full(19, 1.0), np.full(20, 10.0)]  # slow, then ten times faster
    picked = pick_by_motion(motion, usable, 12)
    assert len(picked) <= 12 and picked[0] == 0 and picked[-1] == 39
    assert sum(i >= 20 for i in picked) >= 3 * sum(0 < i < 20 for i in picked)  # more where it moved
    usable[5:10] = False  # blank views are never references
    assert not set(pick_by_motion(motion, usable, 40)) & set(range(5, 10))
    assert pick_by_motion(np.full(40, 1.0), np.ones(40, bool), 8, min_step_px=20.0) == [0, 20, 39]


def test_image_motion_is_the_median_shift_of_matched_features() -> None:
    from runtime.features import extract_sift
    from toolkit.eval.reference_map import image_motion
    from toolkit.simulator.scene import procedural_texture

    tex = procedural_texture(200, 260, np.random.default_rng(1))
    a = np.ascontiguousarray(tex[10:190, 10:250])
    b = np.ascontiguousarray(tex[10:190, 3:243])  # the view moved 7 px to the left
    fa, fb = extract_sift(a), extract_sift(b)
    assert image_motion(fa, fb, 240) == pytest.approx(7.0, abs=0.5)
    blank = extract_sift(np.full((180, 240), 0.5, np.float32))
    assert image_motion(fa, blank, 240) == 240.0  # no matches: a cut


def test_a_failed_map_leaves_the_old_one_and_user_folders_are_refused(tmp_path: Path) -> None:
    pytest.importorskip("pycolmap")
    from runtime.geometry import intrinsics_matrix
    from runtime.server.mapping import build_map

    k = intrinsics_matrix(200, 200, 119.5, 89.5)
    from runtime.outputs import OUTPUT_MARKER, mark_output

    old = tmp_path / "map"
    old.mkdir()
    for name, text in (("localizer.npz", "old"), ("map.yaml", "old: 1\n")):
        (old / name).write_text(text)
    blank = [(f"b{i}.png", np.full((180, 240), 0.5, np.float32)) for i in range(4)]
    with pytest.raises(EvtoolError, match="not an evtool map"):  # a localizer.npz is no proof
        build_map(blank, k, old)
    mark_output(old, "map", "evtool map")
    with pytest.raises(EvtoolError, match="registered no model"):
        build_map(blank, k, old)
    assert sorted(p.name for p in old.iterdir()) == [OUTPUT_MARKER, "localizer.npz", "map.yaml"]
    assert (old / "localizer.npz").read_text() == "old"
    assert not list(tmp_path.glob(".map.*"))  # no temporary left behind
    ws = tmp_path / "colmap-workspace"  # a user's COLMAP workspace is not ours to replace
    ws.mkdir()
    (ws / "database.db").write_text("theirs")
    with pytest.raises(EvtoolError, match="not an evtool map"):
        build_map(blank, k, ws)
    assert (ws / "database.db").read_text() == "theirs"


def test_map_refuses_an_output_that_holds_its_input(tmp_path: Path) -> None:
    from runtime.outputs import refuse_inputs_inside

    rec = tmp_path / "rec" / "events.npz"
    rec.parent.mkdir()
    rec.write_bytes(b"")
    for out in (tmp_path / "rec", tmp_path):
        with pytest.raises(EvtoolError, match="holds the input"):
            refuse_inputs_inside(out, [rec])
    refuse_inputs_inside(tmp_path / "rec" / "map", [rec])  # beside it is fine


def test_map_of_a_bare_recording_asks_for_a_calibration(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from runtime.io import random_recording, write_events
    from toolkit.cli import app

    (tmp_path / "rec").mkdir()
    write_events(tmp_path / "rec" / "events.npz", random_recording())
    r = CliRunner().invoke(app, ["map", str(tmp_path / "rec"), "--out", str(tmp_path / "m")])
    assert isinstance(r.exception, EvtoolError) and "give --calib calib.yaml" in str(r.exception)
    r = CliRunner().invoke(app, ["map", str(tmp_path / "rec"), "--out", str(tmp_path / "m"),
                                 "--calib", str(tmp_path / "missing.yaml")])
    assert isinstance(r.exception, EvtoolError) and "no such calibration file" in str(r.exception)
    assert not (tmp_path / "m").exists()


def test_a_folder_holding_one_recording_is_read_as_it(tmp_path: Path) -> None:
    from runtime.errors import EventFileError
    from runtime.io import open_events, random_recording, write_events

    rec = random_recording(seed=4)
    write_events(tmp_path / "dvx-2026-12-24.npz", rec)
    assert len(open_events(tmp_path).read()) == len(rec)
    write_events(tmp_path / "second.npz", rec)
    with pytest.raises(EventFileError, match="holds 2 event files"):
        open_events(tmp_path)
