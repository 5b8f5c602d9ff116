"""Split inference across processes: `evtool serve` on loopback, our client and tritonclient."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export.bundle import ExportSettings, export_bundles  # noqa: E402
from runtime.blocks import BlockSpec  # noqa: E402
from runtime.bundle import load_bundle  # noqa: E402
from runtime.client import BlockMiddle, KServeClient, ServerError, StreamMiddle  # noqa: E402
from runtime.device import Reconstructor  # noqa: E402
from runtime.kserve import HEADER, Tensor, encode  # noqa: E402
from runtime.sensor_filter import FilterConfig, sensor_filter  # noqa: E402
from runtime.split_runtime import LocalMiddle  # noqa: E402
from runtime.voxel import events_to_voxel  # noqa: E402
from runtime.windows import WindowSpec, iter_blocks, iter_windows  # noqa: E402
from tests.conftest import REPO  # noqa: E402
from tests.test_dependency_rule import BLOCK_TORCH  # noqa: E402
from toolkit.models.e2vid import E2VIDConfig, E2VIDRecurrent  # noqa: E402

TOKEN = "test-token-0123456789abcdef"
W, H = 64, 48


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start(srv: Path, port: int, *extra: str) -> subprocess.Popen[bytes]:
    log = open(srv.parent / f"server-{port}.log", "wb")  # noqa: SIM115 - lives with the process
    p = subprocess.Popen([sys.executable, "-m", "toolkit.cli", "serve", str(srv), "--port", str(port),
                          "--token", TOKEN, *extra], cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    log.close()
    with KServeClient(f"http://127.0.0.1:{port}", TOKEN, retries=0) as client:
        for _ in range(300):
            try:
                if client.ready():
                    return p
            except Exception:
                time.sleep(0.1)
            if p.poll() is not None:
                raise RuntimeError((srv.parent / f"server-{port}.log").read_text())
    p.terminate()  # never leave a server behind
    p.wait(10)
    raise RuntimeError("server did not become ready")


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, object]]:
    tmp = tmp_path_factory.mktemp("serve")
    torch.manual_seed(0)
    model = E2VIDRecurrent(E2VIDConfig(base_num_channels=8)).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(1.5)
    wm = np.random.default_rng(3).normal(0, 1, (5, H, W)).astype(np.float32)
    dev, srv = export_bundles(model, tmp / "dev", tmp / "srv",
                              ExportSettings(width=W, height=H, codec="fp16", blocks=BlockSpec(unroll=4)),
                              watermark=wm)
    from toolkit.simulator import preset_config, simulate_scene

    scene = simulate_scene(tmp / "scene", preset_config("people", duration_s=0.8, width=W, height=H,
                                                        seed=2), txt=False)
    port = _free_port()
    proc = _start(srv, port)
    yield {"model": model, "wm": wm, "dev": dev, "srv": srv, "scene": scene, "port": port,
           "url": f"http://127.0.0.1:{port}", "tmp": tmp}
    proc.terminate()
    proc.wait(10)


def _torch_images(setup: dict, filt: bool) -> list[np.ndarray]:  # type: ignore[type-arg]
    from runtime.events import read_events

    rec = read_events(setup["scene"])
    out = []
    for block in iter_blocks(iter_windows([rec.events], WindowSpec().resolved(W, H)), 4):
        vox = [events_to_voxel(x, 5, W, H) for x in block]
        if filt:
            vol = sensor_filter(np.concatenate(vox), FilterConfig())  # independent of BlockStep
            vox = [vol[i * 5:(i + 1) * 5] for i in range(len(vox))]
        v = torch.from_numpy(np.stack(vox) + setup["wm"])
        out.append(setup["model"].reconstruct_block(v).numpy())
    return out


@pytest.mark.parametrize(("mode", "filt"), [("block", False), ("stream", False), ("stream", True)])
def test_end_to_end_equals_torch(setup: dict, mode: str, filt: bool) -> None:  # type: ignore[type-arg]
    client = KServeClient(setup["url"], TOKEN)
    middle = BlockMiddle(client) if mode == "block" else StreamMiddle(client)
    rec = Reconstructor(load_bundle(setup["dev"]), middle, sensor_filter_on=filt or None)
    ours = [b.image for b in rec.iter_file(setup["scene"])]
    ref = _torch_images(setup, filt)
    assert len(ours) == len(ref) >= 2
    for a, b in zip(ours, ref, strict=True):
        np.testing.assert_allclose(a, b, atol=5e-3)  # fp16 wire
    if filt:
        unfiltered = _torch_images(setup, False)
        assert np.abs(ours[0] - unfiltered[0]).max() > 1e-3  # the filter did something


def test_cli_client_without_torch(setup: dict) -> None:  # type: ignore[type-arg]
    out = setup["tmp"] / "cli-out"
    argv = ["evtool", "client", "reconstruct", "--bundle", str(setup["dev"]), "--events",
            str(setup["scene"]), "--server", setup["url"], "--token", TOKEN, "--transport", "stream",
            "--out", str(out)]
    code = BLOCK_TORCH + (
        f"import sys; sys.argv = {argv!r}\n"
        "from toolkit.cli import main\n"
        "try:\n    main()\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
        "assert not [m for m in sys.modules if m.split('.')[0] in ('torch', 'onnx')]\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr + r.stdout
    import cv2

    lines = (out / "images.txt").read_text().splitlines()
    ref = _torch_images(setup, False)
    assert len(lines) == len(ref)
    img = cv2.imread(str(out / lines[0].split()[1]), 0).astype(np.float32) / 255
    np.testing.assert_allclose(img, ref[0], atol=2.5 / 255)


def test_tritonclient_talks_to_our_server(setup: dict) -> None:  # type: ignore[type-arg]
    httpclient = pytest.importorskip("tritonclient.http")
    hdr = {"Authorization": f"Bearer {TOKEN}"}
    tc = httpclient.InferenceServerClient(f"127.0.0.1:{setup['port']}")
    assert tc.is_server_live() and tc.is_server_ready()
    assert tc.is_model_ready("middle", headers=hdr)
    meta = tc.get_model_metadata("middle", headers=hdr)
    assert meta["inputs"][0]["name"] == "front_out" and meta["inputs"][0]["datatype"] == "FP16"
    shape = meta["inputs"][0]["shape"]
    rng = np.random.default_rng(0)
    wires = [np.abs(rng.normal(0, 1, shape)).astype(np.float16) for _ in range(3)]
    expect = LocalMiddle(load_bundle(setup["srv"])).run_block(wires, True)
    for t, w in enumerate(wires):
        inp = httpclient.InferInput("front_out", shape, "FP16")
        inp.set_data_from_numpy(w, binary_data=True)
        res = tc.infer("middle", [inp], sequence_id=77, sequence_start=t == 0,
                       sequence_end=t == 2, headers=hdr,
                       outputs=[httpclient.InferRequestedOutput("middle_out", binary_data=True)])
        np.testing.assert_array_equal(res.as_numpy("middle_out"), expect[t])
    # our decoder reads tritonclient's request encoding; tritonclient reads our responses
    from runtime.kserve import decode

    inp = httpclient.InferInput("front_out", shape, "FP16")
    inp.set_data_from_numpy(wires[0], binary_data=True)
    body, json_size = httpclient.InferenceServerClient.generate_request_body(
        [inp], sequence_id=5, sequence_start=True)
    head, tensors = decode(body, json_size, "inputs")
    assert head["parameters"]["sequence_id"] == 5
    np.testing.assert_array_equal(tensors[0].array, wires[0])
    data, hlen = encode({"model_name": "middle", "id": "1"}, [Tensor("middle_out", expect[0])], "outputs")
    parsed = httpclient.InferenceServerClient.parse_response_body(data, header_length=hlen)
    np.testing.assert_array_equal(parsed.as_numpy("middle_out"), expect[0])


def test_concurrent_sequences_do_not_mix(setup: dict) -> None:  # type: ignore[type-arg]
    dev = load_bundle(setup["dev"])
    rec0 = Reconstructor(dev, LocalMiddle(load_bundle(setup["srv"])))
    from runtime.events import read_events

    events = read_events(setup["scene"]).events
    rng = np.random.default_rng(1)
    starts = sorted(rng.integers(0, len(events) // 2, 8))
    alone = [[b.image for b in rec0.iter_images([events[s:]])][:2] for s in starts]
    results: dict[int, list[np.ndarray]] = {}
    errors: list[BaseException] = []

    def work(i: int) -> None:
        try:
            rec = Reconstructor(dev, StreamMiddle(KServeClient(setup["url"], TOKEN)))
            results[i] = [b.image for b in rec.iter_images([events[starts[i]:]])][:2]
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    assert not errors, errors
    for i in range(8):
        for a, b in zip(results[i], alone[i], strict=True):
            np.testing.assert_allclose(a, b, atol=1e-5)


def _raw(url: str, method: str, path: str, body: bytes | None = None,
         headers: dict[str, str] | None = None) -> tuple[int, dict]:  # type: ignore[type-arg]
    c = KServeClient(url, None, retries=0)
    status, _, data = c.request(method, path, body, headers)
    c.close()
    return status, (json.loads(data) if data else {})


def test_bad_requests_get_specific_4xx_and_server_keeps_serving(setup: dict) -> None:  # type: ignore[type-arg]
    url = setup["url"]
    auth = {"Authorization": f"Bearer {TOKEN}"}
    shape = load_bundle(setup["srv"]).tensors("middle")["inputs"][0]["shape"]
    good = np.zeros(shape, np.float16)

    def req(arr: np.ndarray, params: dict | None = None, name: str = "front_out"  # type: ignore[type-arg]
            ) -> tuple[bytes, dict[str, str]]:
        data, n = encode({"parameters": params or {}}, [Tensor(name, arr)], "inputs")
        return data, {**auth, HEADER: str(n)}

    b, ok_headers = req(good)
    no_auth = {HEADER: ok_headers[HEADER]}
    bad_auth = {**no_auth, "Authorization": "Bearer nope-nope-nope-nope"}
    infer = "/v2/models/middle/infer"
    start = {"sequence_id": 1, "sequence_start": True}
    cases = [
        ("missing token", infer, b, no_auth, 401),
        ("wrong token", infer, b, bad_auth, 401),
        ("unknown model", "/v2/models/nope/infer", b, ok_headers, 404),
        ("wrong shape", infer, *req(np.zeros([1, 3, 4, 4], np.float16), start), 400),
        ("wrong dtype", infer, *req(good.astype(np.float32)), 400),
        ("truncated body", infer, b[:-10], ok_headers, 400),
        ("header length beyond body", infer, b, {**auth, HEADER: str(len(b) + 5)}, 400),
        ("garbage json", infer, b"{not json", auth, 400),
        ("wrong input name", infer, *req(good, name="x"), 400),
        ("unknown sequence mid-stream", infer, *req(good, {"sequence_id": 999}), 409),
        ("oversized body", infer, b"x" * (200 << 20), auth, 413),
    ]
    for name, path, data, headers, status in cases:
        got, payload = _raw(url, "POST", path, data, headers)
        assert got == status, (name, got, payload)
        assert "error" in payload and payload["error"], name
        # a valid request right after still succeeds
        got, _ = _raw(url, "POST", "/v2/models/middle/infer", b, ok_headers)
        assert got == 200, name


def test_stream_restarts_block_when_server_lost_sequence(setup: dict) -> None:  # type: ignore[type-arg]
    port = _free_port()
    proc = _start(setup["srv"], port, "--idle-timeout", "0.3")
    try:
        client = KServeClient(f"http://127.0.0.1:{port}", TOKEN)
        slept = []
        real = client.infer

        def slow_once(*a, **k):  # type: ignore[no-untyped-def]
            out = real(*a, **k)
            if not slept:
                slept.append(1)
                time.sleep(0.8)  # the server drops the idle sequence meanwhile
            return out

        client.infer = slow_once  # type: ignore[method-assign]
        middle = StreamMiddle(client)
        rng = np.random.default_rng(2)
        shape = load_bundle(setup["srv"]).tensors("middle")["inputs"][0]["shape"]
        wires = [np.abs(rng.normal(0, 1, shape)).astype(np.float16) for _ in range(3)]
        outs = middle.run_block(wires, True)
        assert middle.restarts == 1
        expect = LocalMiddle(load_bundle(setup["srv"])).run_block(wires, True)
        for a, b in zip(outs, expect, strict=True):
            np.testing.assert_array_equal(a, b)
        with pytest.raises(ServerError) as e:
            client.infer = real  # type: ignore[method-assign]
            client.infer("middle", {"front_out": wires[0]}, {"sequence_id": 12345})
        assert e.value.status == 409 and "restart" in e.value.message
    finally:
        proc.terminate()
        proc.wait(10)


def test_client_retries_until_server_is_up(setup: dict) -> None:  # type: ignore[type-arg]
    port = _free_port()
    holder: list[subprocess.Popen[bytes]] = []
    t = threading.Thread(target=lambda: (time.sleep(0.5), holder.append(_start(setup["srv"], port))))
    t.start()
    try:
        client = KServeClient(f"http://127.0.0.1:{port}", TOKEN, retries=8, backoff_s=0.2)
        assert client.model_metadata("middle")["name"] == "middle"
    finally:
        t.join(60)
        for p in holder:
            p.terminate()
            p.wait(10)


def test_server_refuses_to_start_without_token(setup: dict) -> None:  # type: ignore[type-arg]
    env = {k: v for k, v in os.environ.items() if k != "EVTOOL_TOKENS"}
    r = subprocess.run([sys.executable, "-m", "toolkit.cli", "serve", str(setup["srv"]), "--port",
                        str(_free_port())], cwd=REPO, capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and "token" in r.stderr
