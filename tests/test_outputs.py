"""Issue 42: outputs are never destroyed without --overwrite, work is bounded before it
starts, and bad input of every kind is one line on stderr with exit code 2, never a traceback."""

from __future__ import annotations

import http.server
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from runtime.errors import EvtoolError
from tests.conftest import REPO


def _evtool(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "toolkit.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, "RUST_BACKTRACE": "1"})


def _one_line_error(r: subprocess.CompletedProcess[str], word: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and word in r.stderr, r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("evtool: error:")]
    assert len(errors) == 1 and len(r.stderr.strip().splitlines()) == 1, r.stderr


def _events(path: Path, n: int = 4000, w: int = 32, h: int = 24) -> Path:
    rng = np.random.default_rng(0)
    rows = np.column_stack([np.sort(rng.uniform(0, 1, n)), rng.integers(0, w, n), rng.integers(0, h, n),
                            rng.integers(0, 2, n)])
    np.savetxt(path, rows, fmt=["%.6f", "%d", "%d", "%d"])
    return path


def test_only_an_output_marked_as_ours_of_the_same_kind_is_replaced(tmp_path: Path) -> None:
    from runtime.outputs import OUTPUT_MARKER, mark_output, output_kind, replace_on_success

    def write(path: Path, kind: str = "images", **kw: object) -> None:
        with replace_on_success(path, kind, command="evtool test", **kw) as tmp:  # type: ignore[arg-type]
            (tmp / "new.txt").write_text("new")

    theirs = tmp_path / "ecd-recording"  # every ECD recording has an images.txt: no proof
    theirs.mkdir()
    for name in ("images.txt", "events.txt"):
        (theirs / name).write_text("theirs")
    forged = tmp_path / "forged"  # a marker evtool did not write
    forged.mkdir()
    (forged / OUTPUT_MARKER).write_text("kind: images\n")
    other = tmp_path / "a-map"  # ours, but of another kind
    other.mkdir()
    mark_output(other, "map", "evtool map")
    for d, why in ((theirs, "not an evtool"), (forged, "not an evtool"), (other, "holds an evtool map")):
        with pytest.raises(EvtoolError, match=why):
            write(d)
        assert not (d / "new.txt").exists()
    ours = tmp_path / "ours"
    write(ours)
    (ours / "stale.txt").write_text("from the earlier run")
    write(ours)  # replaced whole
    assert sorted(p.name for p in ours.iterdir()) == [OUTPUT_MARKER, "new.txt"]
    assert output_kind(ours) == "images"
    write(theirs, overwrite=True)  # the user said so
    assert not (theirs / "events.txt").exists()
    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / "events.txt").write_text("input")
    mark_output(rec, "images", "evtool test")
    for over in (False, True):  # never over an input, even with --overwrite
        for out in (rec, tmp_path):
            with pytest.raises(EvtoolError, match="holds the input"):
                write(out, inputs=[rec / "events.txt"], overwrite=over)
    assert (rec / "events.txt").read_text() == "input"


def test_client_reconstruct_never_deletes_its_recording(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    from export.bundle import ExportSettings, export_bundles
    from toolkit.models.e2vid import E2VIDConfig, E2VIDRecurrent
    from toolkit.simulator import preset_config, simulate_scene

    torch.manual_seed(0)
    export_bundles(E2VIDRecurrent(E2VIDConfig(base_num_channels=8)).eval(), tmp_path / "dev",
                   tmp_path / "srv", ExportSettings(width=32, height=24))
    scene = simulate_scene(tmp_path / "scene", preset_config("room", duration_s=0.3, width=32,
                                                             height=24, seed=1), txt=True)
    before = sorted(p.name for p in scene.iterdir())
    assert "images.txt" in before  # what the old check took as "an image directory"
    base = ["client", "reconstruct", "--bundle", str(tmp_path / "dev"), "--events", str(scene),
            "--transport", "local", "--server-bundle", str(tmp_path / "srv")]
    _one_line_error(_evtool(*base, "--out", str(scene)), "holds the input")
    _one_line_error(_evtool(*base, "--out", str(tmp_path)), "holds the input")
    assert sorted(p.name for p in scene.iterdir()) == before
    _one_line_error(_evtool(*base, "--out", str(tmp_path / "imgs"), "--window-events", "1",
                            "--unroll", "1", "--max-images", "1000"), "--max-images")
    assert not (tmp_path / "imgs").exists()
    r = _evtool(*base, "--out", str(tmp_path / "imgs"))
    assert r.returncode == 0 and "wrote" in r.stdout, r.stderr
    r = _evtool(*base, "--out", str(tmp_path / "imgs"))  # its own folder: replaced
    assert r.returncode == 0, r.stderr


def test_poses_and_runs_never_land_in_a_users_folder(tmp_path: Path) -> None:
    from runtime.device.localize_client import write_poses

    rows = [{"t_us": 1, "status": "ok", "qvec_cam_from_world": [1, 0, 0, 0],
             "tvec_cam_from_world": [0, 0, 1]}]
    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "poses.txt").write_text("my own poses\n")
    with pytest.raises(EvtoolError, match="not an evtool poses folder"):
        write_poses(rows, mine)
    assert (mine / "poses.txt").read_text() == "my own poses\n"
    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / "events.txt").write_text("0 1 1 1\n")
    with pytest.raises(EvtoolError, match="holds the input"):
        write_poses(rows, tmp_path, inputs=[rec / "events.txt"])
    write_poses(rows, tmp_path / "poses")
    write_poses(rows, tmp_path / "poses")  # its own: replaced
    assert len((tmp_path / "poses" / "poses.txt").read_text().splitlines()) == 1
    pytest.importorskip("torch")
    from toolkit.train.pretrain import pretrain, pretrain_config

    with pytest.raises(EvtoolError, match="not empty and not a run"):
        pretrain(mine, pretrain_config("tiny", steps=1), show_progress=False)
    assert sorted(p.name for p in mine.iterdir()) == ["poses.txt"]


def test_simulate_never_writes_over_a_users_recording(tmp_path: Path) -> None:
    mine = tmp_path / "my-recording"
    mine.mkdir()
    (mine / "events.txt").write_text("0.0 1 1 1\n")
    args = ["simulate", str(mine), "--duration", "0.05", "--size", "32x24"]
    _one_line_error(_evtool(*args), "--overwrite")
    assert (mine / "events.txt").read_text() == "0.0 1 1 1\n"
    ours = tmp_path / "sim"
    assert _evtool("simulate", str(ours), "--duration", "0.05", "--size", "32x24").returncode == 0
    (ours / "leftover.txt").write_text("from an earlier run of ours")
    r = _evtool("simulate", str(ours), "--duration", "0.05", "--size", "32x24", "--seed", "1")
    assert r.returncode == 0, r.stderr  # its own scene is replaced whole
    assert not (ours / "leftover.txt").exists()
    (mine / "scene.yaml").write_text("notes: my room, recorded at noon\n")  # a real scene's notes
    _one_line_error(_evtool(*args), "--overwrite")  # are not a simulated scene's marker
    assert (mine / "scene.yaml").read_text().startswith("notes: my room")
    r = _evtool(*args, "--overwrite")
    assert r.returncode == 0, r.stderr
    assert (mine / "events.txt").read_text() != "0.0 1 1 1\n"


def test_voxel_and_filter_never_overwrite_and_are_bounded(tmp_path: Path) -> None:
    ev = _events(tmp_path / "e.txt")
    out = tmp_path / "v.npy"
    out.write_bytes(b"a user's file")
    size = ["--width", "32", "--height", "24"]
    _one_line_error(_evtool("voxel", str(ev), "--out", str(out), *size), "--overwrite")
    assert out.read_bytes() == b"a user's file"
    r = _evtool("voxel", str(ev), "--out", str(out), "--overwrite", *size)
    assert r.returncode == 0, r.stderr
    assert np.load(out).shape[1:] == (5, 24, 32)
    _one_line_error(_evtool("voxel", str(ev), "--out", str(tmp_path), *size), "directory")
    _one_line_error(_evtool("voxel", str(ev), "--out", str(tmp_path / "w.npy"), "--window-events",
                            "100000000", *size), "no complete window")
    big = tmp_path / "big.npy"  # 15 windows x 256 bins x 32 x 24 x 4 bytes = 11.8 MB
    _one_line_error(_evtool("voxel", str(ev), "--out", str(big), "--bins", "256", "--window-events",
                            "250", "--max-gb", "0.01", *size), "above the cap")
    assert not big.exists()  # refused before anything was written
    r = _evtool("voxel", str(ev), "--out", str(big), "--bins", "100000", *size)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "--bins" in r.stderr
    filt = tmp_path / "f.npz"
    filt.write_bytes(b"keep me")
    _one_line_error(_evtool("filter", str(ev), "--out", str(filt), "--variant", "paper", *size),
                    "--overwrite")
    assert filt.read_bytes() == b"keep me"


def test_a_killed_runs_temporary_directory_is_cleaned_next_time(tmp_path: Path) -> None:
    from runtime.outputs import replace_on_success

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".out.{dead.pid}.abc123"
    stale.mkdir()
    (stale / "half.png").write_bytes(b"x")
    live = tmp_path / f".out.{os.getpid()}.keep"  # a run still going (this process) is left alone
    live.mkdir()
    with replace_on_success(tmp_path / "out", "images", command="evtool test") as tmp:
        (tmp / "images.txt").write_text("")
    assert not stale.exists() and live.exists() and (tmp_path / "out" / "images.txt").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([".out." + live.name[5:], "out"])


def test_bad_command_lines_are_one_line_errors(tmp_path: Path) -> None:
    srv = tmp_path / "srv"
    srv.mkdir()
    (srv / "manifest.yaml").write_bytes(b"\xff\xfe kind: server\n")
    _one_line_error(_evtool("serve", str(srv), "--token", "t" * 20), "not UTF-8")
    _one_line_error(_evtool("export", "x.safetensors", "--device-bundle", str(tmp_path / "d"),
                            "--server-bundle", str(tmp_path / "s"), "--size", "0x0"), "--size")
    for url, word in (("http://[::1", "not valid"), ("http://127.0.0.1:99999", "not valid")):
        with pytest.raises(EvtoolError, match=word):
            from runtime.device.client import KServeClient

            KServeClient(url)
    r = _evtool("serve", str(srv), "--port", "99999", "--token", "t" * 20)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "65535" in r.stderr  # typer's usage error


def test_bad_serving_files_are_one_line_errors(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    from export.bundle import ExportSettings, export_bundles
    from toolkit.models.e2vid import E2VIDConfig, E2VIDRecurrent

    torch.manual_seed(0)
    _, srv = export_bundles(E2VIDRecurrent(E2VIDConfig(base_num_channels=8)).eval(), tmp_path / "dev",
                            tmp_path / "srv", ExportSettings(width=32, height=24))
    tokens = tmp_path / "tokens"
    tokens.write_bytes(b"\xff\xfe\x00\x81 not text")
    _one_line_error(_evtool("serve", str(srv), "--token-file", str(tokens)), "token file")
    cert = tmp_path / "cert.pem"
    cert.write_text("not a certificate\n")
    _one_line_error(_evtool("serve", str(srv), "--token", "t" * 20, "--ssl-certfile", str(cert),
                            "--ssl-keyfile", str(cert)), "PEM")
    (srv / "map").mkdir()
    (srv / "map" / "localizer.npz").write_bytes(b"PK\x03\x04 garbage")
    (srv / "map" / "map.yaml").write_text("width: 32\n")
    _one_line_error(_evtool("serve", str(srv), "--token", "t" * 20), "not a readable map")
    rng = np.random.default_rng(0)  # a well-formed map, but of 64x48 images (issue 57)
    np.savez(srv / "map" / "localizer.npz", names=np.array(["a.png"]), keypoints=rng.random((4, 2)),
             descriptors=rng.integers(0, 255, (4, 128)).astype(np.uint8),
             point3D_index=np.array([0, 1, -1, 0]), offsets=np.array([0, 4]),
             points3D=rng.random((2, 3)), vocabulary=rng.random((1, 128)).astype(np.float32),
             global_descriptors=rng.random((1, 128)).astype(np.float32),
             cam_from_world=np.array([[0, 0, 0, 1.0, 0, 0, 0]]))
    (srv / "map" / "map.yaml").write_text("width: 64\nheight: 48\nintrinsics_opencv: [50, 50, 32, 24]\n")
    from runtime.server.localizer import Localizer

    assert Localizer(srv / "map").width == 64  # the map itself is readable
    _one_line_error(_evtool("serve", str(srv), "--token", "t" * 20), "a map of 64x48 images")


def test_the_client_against_a_server_that_is_not_kserve(tmp_path: Path) -> None:
    from runtime.device.client import KServeClient, ServerError

    class Html(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - the stdlib's name
            body = b"<html>a web server</html>"
            self.send_response(200)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *a: object) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Html)
    t = threading.Thread(target=server.serve_forever, daemon=True)
    t.start()
    try:
        with KServeClient(f"http://127.0.0.1:{server.server_address[1]}", retries=0) as c, \
                pytest.raises(ServerError, match="not a KServe v2 answer"):
            c.model_metadata("middle")
    finally:
        server.shutdown()
        server.server_close()


def test_a_failed_overwrite_leaves_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from runtime.device import pipeline

    ev = _events(tmp_path / "e.txt")
    out = tmp_path / "v.npy"
    out.write_bytes(b"the previous voxels")
    calls = [0]
    real = pipeline.events_to_voxel

    def full_disk(*a: object, **k: object) -> np.ndarray:
        calls[0] += 1
        if calls[0] == 3:
            raise OSError(28, "No space left on device")
        return real(*a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(pipeline, "events_to_voxel", full_disk)
    with pytest.raises(EvtoolError, match="No space left"):
        pipeline.write_voxels(ev, out, width=32, height=24, overwrite=True)
    assert out.read_bytes() == b"the previous voxels"  # replaced only on success
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no partial file left
    monkeypatch.undo()
    n, _ = pipeline.write_voxels(ev, out, width=32, height=24, overwrite=True)
    assert n > 0 and np.load(out).shape[0] == n


def test_a_replaced_output_gets_a_plain_directory_mode(tmp_path: Path) -> None:
    from runtime.outputs import replace_on_success

    old = os.umask(0o022)
    try:
        with replace_on_success(tmp_path / "out", "images", command="evtool test") as tmp:
            (tmp / "images.txt").write_text("")
    finally:
        os.umask(old)
    assert (tmp_path / "out").stat().st_mode & 0o777 == 0o755


def test_help_lists_every_format_read_and_what_export_denoise_takes() -> None:
    """Issue 61: `--format` named 5 of the 7 formats read; `export --denoise-ms` offered auto,
    which export refuses."""
    from runtime.io.formats import FORMATS

    r = subprocess.run([sys.executable, "-m", "toolkit.cli", "info", "--help"], cwd=REPO,
                       capture_output=True, text=True, timeout=120, env={**os.environ, "COLUMNS": "200"})
    assert r.returncode == 0 and all(f in r.stdout for f in FORMATS), r.stdout
    r = subprocess.run([sys.executable, "-m", "toolkit.cli", "export", "--help"], cwd=REPO,
                       capture_output=True, text=True, timeout=120, env={**os.environ, "COLUMNS": "200"})
    assert "MS|off" in r.stdout and "MS|auto|off" not in r.stdout, r.stdout
