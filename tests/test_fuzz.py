"""Fuzzing what a hostile or careless party controls: the KServe request parser (every
malformed body is a ProtocolError, i.e. a 4xx) and the event readers (every bad file is one
EventFileError naming it, never a traceback or a silently wrong recording). Plus the
readers' problems reported in issue 16 as regressions."""

from __future__ import annotations

import gzip
import io
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime.errors import EventFileError
from runtime.io import MAX_SENSOR_SIDE, open_events, read_events
from runtime.kserve import DATATYPES, HEADER, ProtocolError, Tensor, decode, encode
from runtime.server.app import requested_outputs
from runtime.server.sequences import sequence_key
from tests.conftest import REPO

FUZZ = settings(max_examples=int(os.environ.get("EVTOOL_FUZZ_EXAMPLES", "150")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2 ** 70), 2 ** 70) | st.floats(allow_nan=False)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=20)

entries = st.fixed_dictionaries(
    {"name": st.one_of(st.just("front_out"), json_values)},
    optional={"datatype": st.one_of(st.sampled_from(sorted(DATATYPES)), json_values),
              "shape": st.one_of(st.lists(st.integers(-2, 2 ** 40), max_size=4), json_values),
              "data": json_values,
              "parameters": st.one_of(st.fixed_dictionaries({"binary_data_size": st.integers(-1, 64)}),
                                      json_values)})


def _decodes_or_refuses(body: bytes, header_length: int | None) -> None:
    try:
        head, tensors = decode(body, header_length, "inputs")
    except ProtocolError as e:
        assert 400 <= e.status < 500 and str(e)
        return
    assert isinstance(head, dict)
    for t in tensors:
        assert t.array.dtype in DATATYPES.values()
        if t.array.dtype.kind == "f":
            assert t.array.size == 0 or np.isfinite(t.array).all() or header_length is not None


@FUZZ
@given(inputs=st.lists(entries, max_size=3), blob=st.binary(max_size=64),
       extra=st.dictionaries(st.sampled_from(["parameters", "outputs", "id"]), json_values))
def test_fuzz_request_parser(inputs: list[dict[str, Any]], blob: bytes, extra: dict[str, Any]) -> None:
    head = json.dumps({"inputs": inputs, **extra}).encode()
    _decodes_or_refuses(head, None)
    _decodes_or_refuses(head + blob, len(head))


@FUZZ
@given(raw=st.binary(max_size=256), cut=st.integers(-5, 300))
def test_fuzz_request_parser_raw_bytes(raw: bytes, cut: int) -> None:
    _decodes_or_refuses(raw, None)
    _decodes_or_refuses(raw, cut)


@FUZZ
@given(head=st.dictionaries(st.sampled_from(["parameters", "outputs"]), json_values),
       seq=json_values)
def test_fuzz_request_parameters(head: dict[str, Any], seq: Any) -> None:
    class Meta:  # only what requested_outputs reads: the model's output names
        def metadata(self) -> dict[str, Any]:
            return {"outputs": [{"name": "middle_out"}]}

    for call in (lambda: requested_outputs(head, Meta()), lambda: sequence_key(seq)):  # type: ignore[arg-type]
        try:
            call()
        except ProtocolError as e:
            assert e.status == 400


def test_valid_round_trip_is_exact() -> None:  # the fuzzers' counterpart: valid bodies decode
    rng = np.random.default_rng(0)
    arrs = [rng.normal(size=(2, 3)).astype(np.float16), rng.integers(-5, 5, (4,)).astype(np.int8)]
    body, n = encode({"parameters": {}}, [Tensor(f"t{i}", a) for i, a in enumerate(arrs)], "inputs")
    _, tensors = decode(body, n, "inputs")
    for a, t in zip(arrs, tensors, strict=True):
        np.testing.assert_array_equal(a, t.array)
    _, tensors = decode(json.dumps({"inputs": [{"name": "x", "datatype": "INT8", "shape": [2, 2],
                                                "data": [[1, -2], [3, 127]]}]}).encode(), None, "inputs")
    np.testing.assert_array_equal(tensors[0].array, [[1, -2], [3, 127]])


# ---- event readers -------------------------------------------------------------------------

SUFFIXES = [".txt", ".txt.gz", ".zip", ".npz", ".dat", ".h5", ".aedat4", ".csv", ".raw", ".bag"]


def _reads_or_refuses(path: Path, **kw: Any) -> None:
    try:
        rec = read_events(path, **kw)
    except EventFileError as e:
        assert str(path) in str(e) or path.name in str(e)
        return
    ev = rec.events
    assert 0 < rec.width <= MAX_SENSOR_SIDE and 0 < rec.height <= MAX_SENSOR_SIDE
    assert (ev["x"] < rec.width).all() and (ev["y"] < rec.height).all()
    assert (ev["t"] >= 0).all() and (np.diff(ev["t"]) >= 0).all()
    assert set(np.unique(ev["p"])) <= {-1, 1}


@FUZZ
@given(data=st.binary(max_size=512), suffix=st.sampled_from(SUFFIXES))
def test_fuzz_event_files_random_bytes(tmp_path: Path, data: bytes, suffix: str) -> None:
    path = tmp_path / f"fuzz{suffix}"
    path.write_bytes(data)
    _reads_or_refuses(path)


text_rows = st.lists(st.tuples(st.one_of(st.floats(-1e14, 1e14), st.integers(-5, 10 ** 7)),
                               st.integers(-3, 70000), st.integers(-3, 70000), st.integers(-2, 2)),
                     min_size=1, max_size=6)


@FUZZ
@given(rows=text_rows, container=st.sampled_from(["txt", "gz", "zip", "dat"]),
       sized=st.booleans())
def test_fuzz_event_rows(tmp_path: Path, rows: list[tuple[float, int, int, int]], container: str,
                         sized: bool) -> None:
    text = "".join(f"{t!r} {x} {y} {p}\n" for t, x, y, p in rows).encode()
    path = tmp_path / {"txt": "e.txt", "gz": "e.txt.gz", "zip": "e.zip", "dat": "e.dat"}[container]
    if container == "gz":
        path.write_bytes(gzip.compress(text))
    elif container == "zip":
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("events.txt", text)
    elif container == "dat":  # rows x y t p, float64
        np.asarray([[x, y, t, p] for t, x, y, p in rows], "<f8").tofile(path)
    else:
        path.write_bytes(text)
    _reads_or_refuses(path, **({"width": 240, "height": 180} if sized else {}))


@FUZZ
@given(cols=st.dictionaries(st.sampled_from(["t", "x", "y", "p", "width", "height"]),
                            st.sampled_from(["i8", "f8", "u2", "?", "U3", "2d", "scalar", "obj"]),
                            min_size=4))
def test_fuzz_npz_layouts(tmp_path: Path, cols: dict[str, str]) -> None:
    arrays: dict[str, Any] = {}
    for k, kind in cols.items():
        if kind == "2d":
            arrays[k] = np.ones((3, 2), np.int64)
        elif kind == "scalar":
            arrays[k] = np.int64(100)
        elif kind == "obj":
            arrays[k] = np.array([{"a": 1}, None], dtype=object)
        else:
            arrays[k] = np.array([0, 1, 1], dtype=kind)
    path = tmp_path / "e.npz"
    np.savez(path, **arrays)
    _reads_or_refuses(path)


def _ecd(tmp: Path, text: str, name: str = "e.txt") -> Path:
    p = tmp / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("case", ["truncated gz", "garbage gz", "garbage zip", "truncated zip",
                                  "npz object array", "npz width array", "h5 scalar", "h5 strings",
                                  "bad scene.yaml", "scene.yaml string size", "x 66000 dat",
                                  "x 1e9 dat", "t 1e13 s", "negative time", "huge sensor",
                                  # issue 42
                                  "aedat4 garbage body", "npz member not an array",
                                  "npz header claims 1e14 events", "npz header claims 1e9 events",
                                  "ecd 1_0", "raw 10 MB header line"])
def test_bad_event_files_are_one_line_errors(tmp_path: Path, case: str) -> None:
    rows = "".join(f"{i * 0.001:.6f} {i % 7} {i % 5} {i % 2}\n" for i in range(2000)).encode()
    kw: dict[str, Any] = {}
    if case == "truncated gz":
        path = tmp_path / "e.txt.gz"
        path.write_bytes(gzip.compress(rows)[:-200])
    elif case == "garbage gz":
        path = tmp_path / "e.txt.gz"
        path.write_bytes(b"\x1f\x8b" + bytes(range(256)) * 4)
    elif case == "garbage zip":
        path = tmp_path / "e.zip"
        path.write_bytes(b"PK\x03\x04" + bytes(range(256)))
    elif case == "truncated zip":
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("events.txt", rows)
        path = tmp_path / "e.zip"
        path.write_bytes(buf.getvalue()[:len(buf.getvalue()) // 2])
    elif case == "npz object array":
        path = tmp_path / "e.npz"
        np.savez(path, t=np.array([1, "a"], dtype=object), x=[0], y=[0], p=[1], width=10, height=10)
    elif case == "npz width array":
        path = tmp_path / "e.npz"
        np.savez(path, t=[0, 1], x=[0, 1], y=[0, 1], p=[1, 0], width=[10, 20], height=10)
    elif case in ("h5 scalar", "h5 strings"):
        h5py = pytest.importorskip("h5py")
        path = tmp_path / "e.h5"
        with h5py.File(path, "w") as f:
            for k in "txyp":
                f[f"events/{k}"] = 5 if case == "h5 scalar" else np.array([b"a", b"b"])
            f.attrs["width"], f.attrs["height"] = 10, 10
    elif case.startswith(("bad scene", "scene.yaml")):
        path = tmp_path / "scene"
        path.mkdir()
        _ecd(path, rows.decode(), "events.txt")
        (path / "scene.yaml").write_text("width: [1\n" if case.startswith("bad") else "width: a\nheight: 3\n")
    elif case.startswith("x "):
        path = tmp_path / "events.dat"
        x = 66000.0 if "66000" in case else 1e9
        np.asarray([[1, 1, 0.0, 1], [x, 2, 0.1, 0]], "<f8").tofile(path)
    elif case == "aedat4 garbage body":  # a valid magic, then bytes that panic the Rust decoder
        import random

        rnd = random.Random(18)
        path = tmp_path / "e.aedat4"
        path.write_bytes(b"#!AER-DAT4.0\r\n\x0c\t\x00\x00" + bytes(rnd.randrange(256) for _ in range(20000)))
    elif case == "npz member not an array":
        path = tmp_path / "e.npz"
        with zipfile.ZipFile(path, "w") as z:
            for k in "txyp":
                z.writestr(k, b"abc")  # np.load hands such members back as bytes
            for k in ("width", "height"):
                buf = io.BytesIO()
                np.save(buf, np.int64(10))
                z.writestr(f"{k}.npy", buf.getvalue())
    elif case.startswith("npz header claims"):
        n = 10 ** 14 if "1e14" in case else 10 ** 9
        path = tmp_path / "e.npz"
        with zipfile.ZipFile(path, "w") as z:
            for k in "txyp":
                buf = io.BytesIO()
                np.lib.format.write_array_header_1_0(buf, {"descr": "<i8", "fortran_order": False,
                                                           "shape": (n,)})
                z.writestr(f"{k}.npy", buf.getvalue())  # the header, none of the data
    elif case == "ecd 1_0":  # Python's float() reads "1_0" as 10
        path = _ecd(tmp_path, "1_0 1 2 1\n")
    elif case == "raw 10 MB header line":
        path = tmp_path / "e.raw"
        path.write_bytes(b"% evt " + b"a" * 10_000_000 + b"\n% end\n" + bytes(64))
    elif case == "t 1e13 s":
        path = _ecd(tmp_path, "0.0 1 1 1\n1e13 1 1 0\n")
    elif case == "negative time":
        path = _ecd(tmp_path, "-0.5 1 1 1\n0.1 1 1 0\n")
    else:
        path = _ecd(tmp_path, "0.0 1 1 1\n")
        kw = {"width": 10 ** 6, "height": 10 ** 6}
    with pytest.raises(EventFileError) as e:
        open_events(path, **kw).read()
    assert "\n" not in str(e.value) and len(str(e.value)) < 600
    if case in ("aedat4 garbage body", "npz header claims 1e14 events"):  # nothing else on stderr
        r = subprocess.run([sys.executable, "-m", "toolkit.cli", "info", str(path)], cwd=REPO,
                           capture_output=True, text=True, timeout=120,
                           env={**os.environ, "RUST_BACKTRACE": "1"})
        assert r.returncode == 2 and r.stderr.strip().count("\n") == 0, r.stderr[-2000:]
    if case == "huge sensor":  # the CLI too: one line, exit 2, no traceback
        r = subprocess.run([sys.executable, "-m", "toolkit.cli", "info", str(path), "--width", "1000000",
                            "--height", "1000000"], cwd=REPO, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and "Traceback" not in r.stderr
        assert r.stderr.strip().count("\n") == 0 and "sensor size" in r.stderr


def test_info_json_is_strict_json_for_one_instant(tmp_path: Path) -> None:
    path = _ecd(tmp_path, "0.5 1 1 1\n0.5 2 2 0\n")
    r = subprocess.run([sys.executable, "-m", "toolkit.cli", "info", str(path), "--json"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    stats = json.loads(r.stdout, parse_constant=lambda c: pytest.fail(f"{c} is not JSON"))
    assert stats["rate_ev_per_s"] is None and stats["count"] == 2


def test_header_constant_is_the_wire_name() -> None:  # guards the probe tests' raw requests
    assert HEADER == "Inference-Header-Content-Length"


@FUZZ
@given(payload=st.binary(max_size=400),
       header=st.sampled_from([b"% evt 2.0\n% geometry 64x48\n% end\n", b"% evt 3.0\n% end\n",
                               b"% Width 64\n% Height 48\n\x0c\x08", b"% Width 64\n% Height 48\n"]))
def test_fuzz_prophesee_payloads(tmp_path: Path, payload: bytes, header: bytes) -> None:
    suffix = ".raw" if b"evt" in header else ".dat"
    path = tmp_path / f"p{suffix}"
    path.write_bytes(header + payload)
    _reads_or_refuses(path)
