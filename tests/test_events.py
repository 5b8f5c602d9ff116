from __future__ import annotations

import gzip
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from runtime.errors import EventFileError
from runtime.events import (
    EVENT_DTYPE,
    EventValidator,
    Recording,
    open_events,
    read_events,
    summarize,
    write_events,
)
from tests.conftest import REPO, SHARED, random_recording

AEDAT_SAMPLE = SHARED / "data" / "real" / "dvxplorer-sample.aedat4"


def _same(a: Recording, b: Recording) -> None:
    assert (a.width, a.height) == (b.width, b.height)
    assert a.events.dtype == b.events.dtype == EVENT_DTYPE
    np.testing.assert_array_equal(a.events, b.events)


@pytest.mark.parametrize("suffix", [".txt", ".npz"])
def test_roundtrip(tmp_path: Path, rec: Recording, suffix: str) -> None:
    p = write_events(tmp_path / f"ev{suffix}", rec)
    back = read_events(p, width=rec.width, height=rec.height)
    _same(rec, back)


def test_ecd_text_exact_seconds(tmp_path: Path) -> None:
    p = tmp_path / "events.txt"
    p.write_text("0.000000 1 2 1\n1468940145.123457 239 179 0\n")
    r = read_events(p)
    assert (r.width, r.height) == (240, 180)  # DAVIS240C default
    assert r.events["t"].tolist() == [0, 1468940145123457]
    assert r.events["p"].tolist() == [1, -1]


def test_ecd_zip_and_gzip(tmp_path: Path, rec: Recording) -> None:
    txt = write_events(tmp_path / "events.txt", rec)
    with zipfile.ZipFile(tmp_path / "events.zip", "w") as z:
        z.write(txt, "events.txt")
    with open(txt, "rb") as f, gzip.open(tmp_path / "events.txt.gz", "wb") as g:
        g.write(f.read())
    for name in ("events.zip", "events.txt.gz"):
        _same(rec, read_events(tmp_path / name, width=rec.width, height=rec.height))


def test_streaming_chunks_equal_whole_read(tmp_path: Path) -> None:
    rec = random_recording(n=20_000)
    for suffix in (".txt", ".npz"):
        src = open_events(write_events(tmp_path / f"e{suffix}", rec), width=64, height=48)
        parts = list(src.chunks(chunk_size=777))
        assert len(parts) > 5
        np.testing.assert_array_equal(np.concatenate(parts), rec.events)


def test_dat_format(tmp_path: Path, rec: Recording) -> None:
    ev = rec.events
    rows = np.stack([ev["x"], ev["y"], ev["t"] * 1e-6, (ev["p"] > 0)], 1).astype("<f8")
    p = tmp_path / "events.dat"
    rows.tofile(p)
    r = read_events(p)
    np.testing.assert_array_equal(r.events, ev)
    assert r.width <= rec.width and r.height <= rec.height  # scanned from the coordinates
    r2 = read_events(p, width=64, height=48)
    assert (r2.width, r2.height) == (64, 48)
    # truncated
    p.write_bytes(rows.tobytes()[:-5])
    with pytest.raises(EventFileError, match="truncated"):
        read_events(p)


def test_h5_layouts(tmp_path: Path, rec: Recording) -> None:
    h5py = pytest.importorskip("h5py")
    ev = rec.events
    a = tmp_path / "a.h5"
    with h5py.File(a, "w") as f:
        g = f.create_group("events")
        g["t"], g["x"], g["y"], g["p"] = ev["t"], ev["x"], ev["y"], (ev["p"] > 0).astype(np.uint8)
        f.attrs["width"], f.attrs["height"] = 64, 48
    _same(rec, read_events(a))
    b = tmp_path / "b.h5"
    with h5py.File(b, "w") as f:
        f["ts"], f["xs"], f["ys"], f["ps"] = ev["t"] * 1e-6, ev["x"], ev["y"], ev["p"]
        f.attrs["sensor_resolution"] = (48, 64)  # (H, W) as event_utils writes it
    _same(rec, read_events(b))
    c = tmp_path / "c.h5"
    with h5py.File(c, "w") as f:
        f["ts"], f["xs"], f["ys"] = ev["t"], ev["x"], ev["y"]
        f["ps"] = ev["p"][:-3]
    with pytest.raises(EventFileError, match="truncated"):
        read_events(c, width=64, height=48)


@pytest.mark.skipif(not AEDAT_SAMPLE.exists(), reason="../shared/data/real is absent")
def test_aedat4_real_recording() -> None:
    pytest.importorskip("aedat")
    src = open_events(AEDAT_SAMPLE)
    assert (src.format, src.width, src.height) == ("aedat4", 320, 240)
    r = src.read()
    assert len(r) == 111_954  # README of ../shared/data/real
    assert 0.55 < r.duration_s < 0.62
    assert np.all(np.diff(r.events["t"]) >= 0)
    assert set(np.unique(r.events["p"]).tolist()) == {-1, 1}
    parts = list(src.chunks(chunk_size=10_000))
    np.testing.assert_array_equal(np.concatenate(parts), r.events)


def test_scene_directory(tmp_path: Path, rec: Recording) -> None:
    write_events(tmp_path / "events.txt", rec)
    (tmp_path / "scene.yaml").write_text("width: 64\nheight: 48\n")
    _same(rec, read_events(tmp_path))


BAD_TEXT = [
    ("0.1 1 1 1\n0.05 2 2 1\n", 2, "backwards"),
    ("0.1 1 1 1\nnan 2 2 1\n", 2, "NaN"),
    ("0.1 1 1 1\n0.2 240 2 1\n", 2, "outside the sensor"),
    ("0.1 1 1 1\n0.2 2 180 1\n", 2, "outside the sensor"),
    ("0.1 1 1 1\n0.2 2 2 3\n", 2, "bad polarity"),
    ("0.1 1 1 1\n0.2 2 2 0\n0.3 2 2 -1\n", 3, "mixes"),
    ("0.1 1 1 1\n0.2 2 2\n", 2, "4 columns"),
    ("0.1 1 1 1\n0.2 2 2 x\n", 2, "not a number"),
    ("0.1 1.5 1 1\n", 1, "integer"),
]


@pytest.mark.parametrize(("text", "row", "problem"), BAD_TEXT)
def test_bad_text_names_file_row_problem(tmp_path: Path, text: str, row: int, problem: str
                                         ) -> None:
    p = tmp_path / "events.txt"
    p.write_text(text)
    with pytest.raises(EventFileError) as e:
        read_events(p)
    assert e.value.row == row
    assert problem in e.value.problem
    assert str(p) in str(e.value) and f"row {row}" in str(e.value)


def test_backwards_across_chunks_is_caught() -> None:
    v = EventValidator("f", 10, 10)
    v(np.array([5, 6]), np.array([1, 1]), np.array([1, 1]), np.array([1, 1]))
    with pytest.raises(EventFileError) as e:
        v(np.array([4]), np.array([1]), np.array([1]), np.array([1]))
    assert e.value.row == 3


def test_empty_unknown_missing(tmp_path: Path) -> None:
    empty = tmp_path / "e.txt"
    empty.write_text("")
    with pytest.raises(EventFileError, match="no events"):
        read_events(empty)
    unk = tmp_path / "e.bin"
    unk.write_bytes(b"\x00\x01garbage")
    with pytest.raises(EventFileError, match="unknown event file format"):
        read_events(unk)
    with pytest.raises(EventFileError, match="no such file"):
        read_events(tmp_path / "missing.txt")
    bad_npz = tmp_path / "x.npz"
    np.savez(bad_npz, a=np.zeros(3))
    with pytest.raises(EventFileError, match="needs arrays"):
        read_events(bad_npz)


def test_input_arrays_not_modified() -> None:
    t, x = np.array([0.1, 0.2]), np.array([1.0, 2.0])
    y, p = np.array([1, 2]), np.array([0, 1])
    copies = [a.copy() for a in (t, x, y, p)]
    EventValidator("f", 10, 10, time_scale=1e6)(t, x, y, p)
    for a, c in zip((t, x, y, p), copies, strict=True):
        np.testing.assert_array_equal(a, c)


def test_summarize(tmp_path: Path, rec: Recording) -> None:
    s = summarize(open_events(write_events(tmp_path / "e.npz", rec)))
    assert s["count"] == len(rec)
    assert s["t_start_us"] == rec.t_start_us and s["t_end_us"] == rec.t_end_us
    assert s["positive"] == int((rec.events["p"] > 0).sum())


def test_cli_info_json_and_one_line_error(tmp_path: Path, rec: Recording) -> None:
    p = write_events(tmp_path / "e.npz", rec)
    r = subprocess.run([sys.executable, "-m", "toolkit.cli", "info", str(p), "--json"],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert (d["count"], d["width"], d["height"]) == (len(rec), 64, 48)
    bad = tmp_path / "bad.txt"
    bad.write_text("0.2 1 1 1\n0.1 1 1 1\n")
    r = subprocess.run([sys.executable, "-m", "toolkit.cli", "info", str(bad)],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "row 2" in lines[0] and "Traceback" not in r.stderr
