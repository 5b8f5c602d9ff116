from __future__ import annotations

import gzip
import json
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from runtime.errors import EventFileError
from runtime.io import (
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
    from runtime.device.denoise import measure_background  # what --denoise-ms auto decides by

    bg = measure_background([rec.events], 64, 48)
    assert d["background_activity"]["removed_hz_per_pixel"] == pytest.approx(bg.hz_per_pixel, abs=1e-3)
    assert d["background_activity"]["chosen_us"] == bg.auto_dt_us()
    bad = tmp_path / "bad.txt"
    bad.write_text("0.2 1 1 1\n0.1 1 1 1\n")
    r = subprocess.run([sys.executable, "-m", "toolkit.cli", "info", str(bad)],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "row 2" in lines[0] and "Traceback" not in r.stderr


RAW_SAMPLE = SHARED / "data" / "real" / "prophesee-gen41-sample.evt3.raw"
BAG_SAMPLE = SHARED / "data" / "real" / "event-camera-py-sample.bag"


def _raw_payload(path: Path) -> bytes:
    data = path.read_bytes()
    pos = 0
    while data[pos:pos + 1] == b"%":
        pos = data.index(b"\n", pos) + 1
    return data[pos:]


@pytest.mark.skipif(not RAW_SAMPLE.exists(), reason="../shared/data/real is absent")
def test_the_real_evt3_recording_streamed_in_pieces_decodes_as_the_whole_file(tmp_path: Path) -> None:
    """Issue 58's live source on a recording no one here wrote: the Gen4.1 RAW (no geometry
    line: its size from the plugin) read as `--live` reads a file still being written, in
    pieces that cut its header and its words anywhere, equals the file read whole."""
    pytest.importorskip("evt3")
    import threading

    from runtime.io.live import StreamDecoder, follow_bytes, live_chunks

    whole = open_events(RAW_SAMPLE).read().events
    data = RAW_SAMPLE.read_bytes()
    rng = np.random.default_rng(58)
    cuts = np.sort(rng.choice(np.arange(1, len(data)), 300, replace=False))
    dec = StreamDecoder(str(RAW_SAMPLE), "raw", None, None)
    got = [dec.feed(data[a:b]) for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True)]
    assert dec.size == (1280, 720)
    np.testing.assert_array_equal(np.concatenate([g for g in got if g is not None]), whole)
    stop = threading.Event()  # and through the file follower, ending when the file stops growing
    assert b"".join(follow_bytes(str(RAW_SAMPLE), stop, idle_exit_s=0.05)) == data
    dec2, chunks = live_chunks(str(RAW_SAMPLE), stop, idle_exit_s=0.05, expect=(1280, 720))
    np.testing.assert_array_equal(np.concatenate(list(chunks)), whole)
    with pytest.raises(EventFileError, match="bundle was exported for 240x180"):
        list(live_chunks(str(RAW_SAMPLE), threading.Event(), idle_exit_s=0.05, expect=(240, 180))[1])


def test_evt2_and_text_streams_in_pieces_decode_as_their_files(tmp_path: Path, rec: Recording) -> None:
    from runtime.io.live import StreamDecoder

    raw = tmp_path / "r.raw"
    raw.write_bytes(f"% evt 2.0\n% geometry {rec.width}x{rec.height}\n% end\n".encode()
                    + _evt2_bytes(rec.events))
    text = write_events(tmp_path / "e.txt", rec)
    for path, fmt in ((raw, "raw"), (text, "text")):
        data = path.read_bytes()
        size = rec.sensor_size if fmt == "text" else (None, None)
        dec = StreamDecoder(str(path), fmt, *size)
        got = [dec.feed(data[i:i + 997]) for i in range(0, len(data), 997)]  # lines and words cut
        np.testing.assert_array_equal(np.concatenate([g for g in got if g is not None]), rec.events)


@pytest.mark.skipif(not RAW_SAMPLE.exists(), reason="../shared/data/real is absent")
def test_prophesee_evt3_raw_real_recording() -> None:
    pytest.importorskip("evt3")
    from toolkit.reference import evt3_reference

    src = open_events(RAW_SAMPLE)
    assert (src.format, src.width, src.height) == ("raw", 1280, 720)  # Gen4.1, no geometry line
    r = src.read()
    t, x, y, p = evt3_reference(_raw_payload(RAW_SAMPLE))  # independent word-by-word decoder
    assert len(r) == len(t) == 219_596  # README of ../shared/data/real
    np.testing.assert_array_equal(r.events["t"], t)
    np.testing.assert_array_equal(r.events["x"], x)
    np.testing.assert_array_equal(r.events["y"], y)
    np.testing.assert_array_equal(r.events["p"], np.where(p == 1, 1, -1))
    # the README's end time (11,772,513 us) is beyond the file's largest EVT_TIME_HIGH word
    # (2863 << 12 | 4095 = 11,730,943): both decoders end at 11,727,457
    assert (r.t_start_us, r.t_end_us) == (11_718_656, 11_727_457)
    np.testing.assert_array_equal(np.concatenate(list(src.chunks(chunk_size=20_000))), r.events)


@pytest.mark.skipif(not BAG_SAMPLE.exists(), reason="../shared/data/real is absent")
def test_ros1_bag_with_evt3_event_packets() -> None:
    pytest.importorskip("evt3")
    highlevel = pytest.importorskip("rosbags.highlevel")
    from toolkit.reference import evt3_reference

    src = open_events(BAG_SAMPLE)
    assert (src.format, src.width, src.height) == ("bag", 640, 480)
    r = src.read()
    with highlevel.AnyReader([BAG_SAMPLE]) as reader:  # the packets' bytes, one stream
        payload = b"".join(reader.deserialize(raw, c.msgtype).events.tobytes()
                           for c, _, raw in reader.messages())
    t, x, y, _ = evt3_reference(payload)
    assert len(r) == len(t) == 343_474
    np.testing.assert_array_equal(r.events["t"], t)
    np.testing.assert_array_equal(r.events["x"], x)
    assert 2.0 < r.duration_s < 2.1


def test_ros1_bag_with_dvs_msgs(tmp_path: Path, rec: Recording) -> None:
    rosbag1 = pytest.importorskip("rosbags.rosbag1")
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)  # dvs_msgs from its .msg definitions (rpg_dvs_ros)
    store.register({**get_types_from_msg("uint16 x\nuint16 y\ntime ts\nbool polarity\n",
                                         "dvs_msgs/msg/Event"),
                    **get_types_from_msg("std_msgs/Header header\nuint32 height\nuint32 width\n"
                                         "dvs_msgs/Event[] events\n", "dvs_msgs/msg/EventArray")})
    event, array = store.types["dvs_msgs/msg/Event"], store.types["dvs_msgs/msg/EventArray"]
    header, stamp = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    ev = rec.events[:3000]
    path = tmp_path / "dvs.bag"
    with rosbag1.Writer(path) as w:
        w.add_connection("/camera/imu", "std_msgs/msg/String", typestore=store)  # another topic
        conn = w.add_connection("/dvs/events", "dvs_msgs/msg/EventArray", typestore=store)
        for i in range(0, len(ev), 700):
            part = ev[i:i + 700]
            msg = array(header=header(seq=i, stamp=stamp(sec=0, nanosec=0), frame_id="dvs"),
                        height=rec.height, width=rec.width,
                        events=[event(x=int(e["x"]), y=int(e["y"]),
                                      ts=stamp(sec=int(e["t"]) // 10 ** 6,
                                               nanosec=int(e["t"]) % 10 ** 6 * 1000),
                                      polarity=bool(e["p"] > 0)) for e in part])
            w.write(conn, int(part["t"][-1]) * 1000 + 1, store.serialize_ros1(msg, "dvs_msgs/msg/EventArray"))
    back = read_events(path)
    assert back.sensor_size == rec.sensor_size
    np.testing.assert_array_equal(back.events, ev)


def test_unsupported_raw_and_empty_bag_are_one_line_errors(tmp_path: Path) -> None:
    raw = tmp_path / "evt4.raw"
    raw.write_bytes(b"% evt 4.0\n% geometry 640x480\n% end\n" + bytes(64))
    with pytest.raises(EventFileError, match="EVT 4.0 is not supported"):
        open_events(raw)
    rosbag1 = pytest.importorskip("rosbags.rosbag1")
    from rosbags.typesys import Stores, get_typestore

    bag = tmp_path / "noevents.bag"
    with rosbag1.Writer(bag) as w:
        w.add_connection("/chatter", "std_msgs/msg/String", typestore=get_typestore(Stores.ROS1_NOETIC))
    with pytest.raises(EventFileError, match="no events topic"):
        open_events(bag)


@pytest.mark.skipif(not BAG_SAMPLE.exists(), reason="../shared/data/real is absent")
@pytest.mark.parametrize("sample", ["raw", "bag"])
@pytest.mark.parametrize("keep", [0.03, 0.5, 0.97])
def test_truncated_real_recordings_read_a_prefix_or_fail_in_one_line(tmp_path: Path, sample: str,
                                                                       keep: float) -> None:
    pytest.importorskip("evt3")
    pytest.importorskip("rosbags")
    src = RAW_SAMPLE if sample == "raw" else BAG_SAMPLE
    cut = tmp_path / src.name
    data = src.read_bytes()
    cut.write_bytes(data[:int(len(data) * keep)])
    full = read_events(src)
    try:
        r = read_events(cut)
    except EventFileError as e:
        assert "\n" not in str(e)
        return
    assert len(r) <= len(full)
    np.testing.assert_array_equal(r.events, full.events[:len(r)])  # a prefix, never garbage


def test_dsec_layout_with_its_compression_filter(tmp_path: Path, rec: Recording) -> None:
    h5py = pytest.importorskip("h5py")
    hdf5plugin = pytest.importorskip("hdf5plugin")
    ev = rec.events
    path = tmp_path / "events.h5"
    offset = 5_000_000
    with h5py.File(path, "w") as f:  # DSEC: events/{x,y,t,p}, t relative to t_offset, ms_to_idx
        for k, col in (("x", ev["x"]), ("y", ev["y"]), ("t", ev["t"] - ev["t"][0]), ("p", (ev["p"] > 0))):
            f.create_dataset(f"events/{k}", data=col.astype(np.uint32 if k == "t" else np.uint16
                                                             if k in "xy" else np.uint8),
                             **hdf5plugin.Blosc(cname="zstd"))
        f["t_offset"] = np.int64(offset + ev["t"][0])
        f["ms_to_idx"] = np.searchsorted(ev["t"] - ev["t"][0], np.arange(0, 100) * 1000).astype(np.uint64)
    with h5py.File(path) as f:  # really compressed with Blosc (filter id 32001)
        plist = f["events/x"].id.get_create_plist()
        assert [plist.get_filter(i)[0] for i in range(plist.get_nfilters())] == [32001]
    r = read_events(path, width=rec.width, height=rec.height)
    np.testing.assert_array_equal(r.events["t"], ev["t"] + offset)
    np.testing.assert_array_equal(r.events[["x", "y", "p"]], ev[["x", "y", "p"]])
    assert open_events(path).sensor_size == (640, 480)  # DSEC's cameras when the file says nothing


def test_mvsec_layout(tmp_path: Path, rec: Recording) -> None:
    h5py = pytest.importorskip("h5py")
    ev = rec.events
    path = tmp_path / "mvsec_data.hdf5"
    with h5py.File(path, "w") as f:
        f["davis/left/events"] = np.stack([ev["x"], ev["y"], ev["t"] / 1e6, ev["p"]], 1).astype(np.float64)
        f["davis/left/pose"] = np.zeros((3, 4, 4))
    src = open_events(path)
    assert src.sensor_size == (346, 260)
    r = read_events(path, width=rec.width, height=rec.height)
    np.testing.assert_array_equal(r.events, ev)


def _evt2_bytes(ev: np.ndarray) -> bytes:
    """EVT 2.0 words written one by one from the format's description (an independent encoder):
    a TIME_HIGH word whenever the time above the low 6 bits changes, then the CD word."""
    words, high = [], -1
    for e in ev.tolist():
        t, x, y, p = e
        if t >> 6 != high:
            high = t >> 6
            words.append((0x8 << 28) | (high & 0x0FFFFFFF))
        words.append(((1 if p > 0 else 0) << 28) | ((t & 0x3F) << 22) | (x << 11) | y)
        if len(words) % 97 == 0:
            words.append(0xA << 28)  # an external trigger: no CD event
    return np.asarray(words, "<u4").tobytes()


def test_prophesee_evt2_raw(tmp_path: Path, rec: Recording) -> None:
    path = tmp_path / "rec.raw"
    path.write_bytes(f"% evt 2.0\n% geometry {rec.width}x{rec.height}\n% end\n".encode()
                     + _evt2_bytes(rec.events))
    src = open_events(path)
    assert (src.format, src.sensor_size) == ("raw", rec.sensor_size)
    np.testing.assert_array_equal(src.read().events, rec.events)
    np.testing.assert_array_equal(np.concatenate(list(src.chunks(chunk_size=333))), rec.events)


def test_prophesee_dat(tmp_path: Path, rec: Recording) -> None:
    ev = rec.events
    data = (ev["x"].astype(np.uint32) | (ev["y"].astype(np.uint32) << 14)
            | ((ev["p"] > 0).astype(np.uint32) << 28))
    body = np.empty(len(ev), [("t", "<u4"), ("data", "<u4")])
    body["t"], body["data"] = ev["t"], data
    path = tmp_path / "rec_td.dat"
    path.write_bytes(f"% Date 2020-01-01\n% Width {rec.width}\n% Height {rec.height}\n".encode()
                     + bytes([0x0C, 8]) + body.tobytes())
    src = open_events(path)
    assert (src.format, src.sensor_size) == ("dat", rec.sensor_size)
    np.testing.assert_array_equal(src.read().events, ev)
    path.write_bytes(path.read_bytes()[:-3])
    with pytest.raises(EventFileError, match="truncated"):
        open_events(path)


def test_prophesee_evt2_raw_takes_its_sensor_from_the_plugin_name(tmp_path: Path) -> None:
    """No '% geometry' line: the header's plugin names the sensor (OpenEB's table; Gen3 is
    640x480), as the EVT 3.0 path does; --width/--height still override; an unknown plugin is
    one line that says what to pass."""
    rec = random_recording(4000, width=640, height=480, seed=5)
    payload = _evt2_bytes(rec.events)
    path = tmp_path / "gen3.raw"
    path.write_bytes(b"% date 2020-09-14 09:03:25\n% plugin_name hal_plugin_gen3_fx3\n% system_ID 21\n"
                     b"% evt 2.0\n% end\n" + payload)
    src = open_events(path)
    assert (src.format, src.sensor_size) == ("raw", (640, 480))
    np.testing.assert_array_equal(src.read().events, rec.events)
    r = subprocess.run([sys.executable, "-m", "toolkit.cli", "info", str(path), "--json"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert (info["width"], info["height"], info["count"]) == (640, 480, len(rec))
    assert open_events(path, width=1280, height=720).sensor_size == (1280, 720)  # the override
    odd = tmp_path / "odd.raw"
    odd.write_bytes(b"% plugin_name hal_plugin_someone_else\n% evt 2.0\n% end\n" + payload)
    with pytest.raises(EventFileError, match="hal_plugin_someone_else.*--width/--height"):
        open_events(odd)


def _event_typestore() -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)  # the packages' .msg files (event_camera_msgs, dvs_msgs)
    store.register({
        **get_types_from_msg("std_msgs/Header header\nuint32 height\nuint32 width\nuint64 seq\n"
                             "uint64 time_base\nstring encoding\nbool is_bigendian\nuint8[] events\n",
                             "event_camera_msgs/msg/EventPacket"),
        **get_types_from_msg("uint16 x\nuint16 y\nbuiltin_interfaces/Time ts\nbool polarity\n",
                             "dvs_msgs/msg/Event"),
        **get_types_from_msg("std_msgs/Header header\nuint32 height\nuint32 width\n"
                             "dvs_msgs/Event[] events\n", "dvs_msgs/msg/EventArray")})
    return store


def _rosidl(package: str, name: str, fields: str, includes: tuple[str, ...] = ()) -> str:
    """A message's IDL as rosidl_adapter's msg.idl.em generates it (comments, #include lines,
    nested modules, @verbatim annotations)."""
    inc = "".join(f'#include "{i}"\n' for i in includes)
    return (f"// generated from rosidl_adapter/resource/msg.idl.em\n// with input from {package}/msg/"
            f"{name}.msg\n// generated code does not contain a copyright notice\n\n{inc}\n"
            f"module {package} {{\n  module msg {{\n    @verbatim (language=\"comment\", text=\n"
            f'      "{name}, as its package defines it." "\\n"\n      "(a second line)")\n'
            f"    struct {name} {{\n{fields}    }};\n  }};\n}};\n")


# the schema ROS2's recorder stores as `ros2idl`: every type the message needs, each after a
# separator line naming it (rosbag2's LocalMessageDefinitionSource)
EVENT_PACKET_IDL = "".join("=" * 80 + f"\nIDL: {t}\n{idl}" for t, idl in (
    ("event_camera_msgs/msg/EventPacket", _rosidl(
        "event_camera_msgs", "EventPacket",
        "      std_msgs::msg::Header header;\n\n      uint32 height;\n\n      uint32 width;\n\n"
        "      uint64 seq;\n\n      uint64 time_base;\n\n      string encoding;\n\n"
        "      boolean is_bigendian;\n\n      sequence<uint8> events;\n",
        ("std_msgs/msg/Header.idl",))),
    ("std_msgs/msg/Header", _rosidl("std_msgs", "Header",
                                    "      builtin_interfaces::msg::Time stamp;\n\n      string frame_id;\n",
                                    ("builtin_interfaces/msg/Time.idl",))),
    ("builtin_interfaces/msg/Time", _rosidl("builtin_interfaces", "Time",
                                            "      int32 sec;\n\n      uint32 nanosec;\n")),
))


def _write_ros2_bag(folder: Path, rec: Recording, storage: str, msgtype: str,
                    msgdef: str | None = None) -> Path:
    """A rosbag2 recording written by rosbags' own writer, as the ROS2 drivers record it: an
    IMU topic beside the events topic, the events in packets of ~700. ``msgdef``: the events
    topic's stored definition (default: the .msg text rosbags writes)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from toolkit.reference import evt3_encode

    store = _event_typestore()
    header, stamp = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    ev = rec.events
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    with Writer(folder, version=9, storage_plugin=plugin) as w:
        w.add_connection("/imu", "std_msgs/msg/String", typestore=store)
        conn = w.add_connection("/event_camera/events", msgtype, typestore=store, msgdef=msgdef,
                                rihs01="RIHS01_" + "0" * 64 if msgdef else None)
        for k, i in enumerate(range(0, len(ev), 700)):
            part = ev[i:i + 700]
            hdr = header(stamp=stamp(sec=0, nanosec=0), frame_id="camera")
            if msgtype.startswith("event_camera_msgs"):
                payload = evt3_encode(part["t"], part["x"], part["y"], (part["p"] > 0).astype(np.int64))
                msg = store.types[msgtype](header=hdr, height=rec.height, width=rec.width, seq=k, time_base=0,
                                           encoding="evt3", is_bigendian=False,
                                           events=np.frombuffer(payload, np.uint8))
            else:
                event = store.types["dvs_msgs/msg/Event"]
                msg = store.types[msgtype](header=hdr, height=rec.height, width=rec.width, events=[
                    event(x=int(e["x"]), y=int(e["y"]), ts=stamp(sec=int(e["t"]) // 10 ** 6,
                                                                   nanosec=int(e["t"]) % 10 ** 6 * 1000),
                          polarity=bool(e["p"] > 0)) for e in part])
            w.write(conn, int(part["t"][-1]) * 1000 + 1, store.serialize_cdr(msg, msgtype))
    return folder


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("msgtype", ["event_camera_msgs/msg/EventPacket", "dvs_msgs/msg/EventArray"])
def test_ros2_bag_directory_and_its_storage_file(tmp_path: Path, storage: str, msgtype: str) -> None:
    """A rosbag2 directory (metadata.yaml + .mcap or .db3) reads as a bag, so does its storage
    file alone, and `evtool info` says so; every event comes back as written."""
    pytest.importorskip("rosbags.rosbag2")
    if msgtype.startswith("event_camera_msgs"):
        pytest.importorskip("evt3")
    rec = random_recording(3000, width=320, height=240, seed=9, t_span_us=40_000_000)  # > a 24-bit wrap
    bag = _write_ros2_bag(tmp_path / "rec", rec, storage, msgtype)
    files = [p for p in bag.iterdir() if p.suffix in (".mcap", ".db3")]
    assert (bag / "metadata.yaml").is_file() and len(files) == 1
    for path in (bag, files[0]):
        src = open_events(path)
        assert (src.format, src.sensor_size) == ("bag", (320, 240)), path
        np.testing.assert_array_equal(src.read().events, rec.events)
        r = subprocess.run([sys.executable, "-m", "toolkit.cli", "info", str(path), "--json"], cwd=REPO,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["count"] == len(rec)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_ros2_bag_whose_definitions_are_idl_as_ros2_records_them(tmp_path: Path, storage: str) -> None:
    """Issue 58: ROS2's recorder stores some types' definitions as `ros2idl`: rosidl's IDL with
    #include lines, which rosbags' parser refuses ("Could not parse: '// generated from
    rosidl_adapter..."); read through `evtool info` and back event for event."""
    pytest.importorskip("rosbags.rosbag2")
    pytest.importorskip("evt3")
    from rosbags.rosbag2 import Reader

    rec = random_recording(2000, width=320, height=240, seed=5)
    bag = _write_ros2_bag(tmp_path / "rec", rec, storage, "event_camera_msgs/msg/EventPacket",
                          msgdef=EVENT_PACKET_IDL)
    with Reader(bag) as r:  # the bag holds what ROS2 records: an IDL schema
        conn = next(c for c in r.connections if c.topic == "/event_camera/events")
        assert conn.msgdef.format.name == "IDL" and "#include" in conn.msgdef.data
    np.testing.assert_array_equal(read_events(bag).events, rec.events)
    r2 = subprocess.run([sys.executable, "-m", "toolkit.cli", "info", str(bag), "--json"], cwd=REPO,
                        capture_output=True, text=True, timeout=120)
    assert r2.returncode == 0, r2.stderr
    assert json.loads(r2.stdout)["count"] == len(rec)


def test_ros2_metadata_without_a_storage_identifier(tmp_path: Path) -> None:
    """Some recorders leave storage_identifier empty: the directory is read through its storage
    files (rosbags alone refuses it)."""
    pytest.importorskip("rosbags.rosbag2")
    import yaml

    rec = random_recording(1500, width=64, height=48, seed=4)
    bag = _write_ros2_bag(tmp_path / "rec", rec, "mcap", "dvs_msgs/msg/EventArray")
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    meta["rosbag2_bagfile_information"]["storage_identifier"] = ""
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    np.testing.assert_array_equal(read_events(bag).events, rec.events)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [not, a, mapping]\n")
    with pytest.raises(EventFileError, match="metadata"):
        open_events(bag)


def test_evt3_raw_without_geometry_names_its_unknown_plugin(tmp_path: Path) -> None:
    """A RAW EVT 3.0 file whose header gives no size and names a plugin evtool does not know is
    refused, as EVT 2.0 is (the decoder would say 1280x720); --width/--height read it."""
    pytest.importorskip("evt3")
    from toolkit.reference import evt3_encode

    t = np.arange(0, 5000, 10, dtype=np.int64)
    x, y = (t // 10 % 300).astype(np.uint16), (t // 10 % 200).astype(np.uint16)
    p = (t // 10 % 2).astype(np.int8)
    body = evt3_encode(t, x, y, p)
    for plugin, named in ((b"% plugin_name hal_plugin_imx999_evk9\n", "hal_plugin_imx999_evk9"),
                          (b"", "names no plugin")):
        path = tmp_path / f"cam{len(plugin)}.raw"
        path.write_bytes(b"% evt 3.0\n" + plugin + b"% end\n" + body)
        with pytest.raises(EventFileError, match=named):
            open_events(path)
        r = open_events(path, width=320, height=240).read()
        assert (r.width, r.height, len(r)) == (320, 240, len(t))
