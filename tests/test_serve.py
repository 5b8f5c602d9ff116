"""Split inference across processes: `evtool serve` on loopback, our client and tritonclient."""

from __future__ import annotations

import json
import os
import shutil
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
from runtime.bundle import load_bundle  # noqa: E402
from runtime.device.blocks import BlockSpec, BlockStep  # noqa: E402
from runtime.device.client import BlockMiddle, KServeClient, ServerError, StreamMiddle  # noqa: E402
from runtime.device.filter import FilterConfig, default_filter  # noqa: E402
from runtime.device.reconstructor import Reconstructor  # noqa: E402
from runtime.device.voxel import events_to_voxel  # noqa: E402
from runtime.device.windows import WindowSpec, iter_blocks, iter_windows  # noqa: E402
from runtime.kserve import HEADER, Tensor, encode  # noqa: E402
from runtime.split_runtime import LocalMiddle  # noqa: E402
from tests.conftest import REPO, lose_answer, run_concurrently  # noqa: E402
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
    # a still camera: the people make the events, so the default filter's mask acts (its
    # still-camera half; the face detector finds nothing at 64x48)
    still = simulate_scene(tmp / "still", preset_config("people", duration_s=2.0, width=W, height=H,
                                                        seed=2, speed=0.0), txt=False)
    port = _free_port()
    proc = _start(srv, port, "--max-batch", "8")  # every test here goes through the batcher
    yield {"model": model, "wm": wm, "dev": dev, "srv": srv, "scene": scene, "still": still, "port": port,
           "url": f"http://127.0.0.1:{port}", "tmp": tmp}
    proc.terminate()
    proc.wait(10)


def _torch_images(setup: dict, filt: FilterConfig | None, scene: str = "scene"  # type: ignore[type-arg]
                  ) -> list[np.ndarray]:
    from runtime.device.face_detect import DetectionMemory
    from runtime.device.filter import filter_block
    from runtime.io import read_events

    rec = read_events(setup[scene])
    out = []
    memory = (None if filt is None
              else DetectionMemory(filt.detect_memory, filt.detect_sure, filt.detect_track))
    for block in iter_blocks(iter_windows([rec.events], WindowSpec().resolved(W, H)), 4):
        vox = [events_to_voxel(x, 5, W, H) for x in block]
        if filt is not None:  # independent of BlockStep: the filter, its memory over the stream
            span = (int(block[0]["t"][0]), int(block[-1]["t"][-1]))
            vol = filter_block(np.concatenate(vox), filt, 5, memory=memory, span=span).voxels
            vox = [vol[i * 5:(i + 1) * 5] for i in range(len(vox))]
        v = torch.from_numpy(np.stack(vox) + setup["wm"])
        out.append(setup["model"].reconstruct_block(v).numpy())
    return out


@pytest.mark.parametrize(("mode", "filt"), [("block", None), ("stream", None), ("stream", "paper"),
                                            ("stream", "default")])
def test_end_to_end_equals_torch(setup: dict, mode: str, filt: str | None) -> None:  # type: ignore[type-arg]
    client = KServeClient(setup["url"], TOKEN)
    middle = BlockMiddle(client) if mode == "block" else StreamMiddle(client)
    # "default": the device's --sensor-filter on a bundle exported without one (default_filter(),
    # on the still-camera scene where its mask acts); "paper": the device filtering every block
    rec = Reconstructor(load_bundle(setup["dev"]), middle, sensor_filter_on=(filt == "default") or None)
    cfg = {None: None, "default": default_filter(), "paper": FilterConfig()}[filt]
    if filt == "paper":
        rec.step = BlockStep(rec.step.spec.with_filter(cfg), W, H, rec.step.watermark)
    assert rec.step.spec.sensor_filter is not None or filt is None
    scene = "still" if filt == "default" else "scene"
    blocks = list(rec.iter_file(setup[scene]))
    ours = [b.image for b in blocks]
    ref = _torch_images(setup, cfg, scene)
    assert len(ours) == len(ref) >= 2
    for a, b in zip(ours, ref, strict=True):
        np.testing.assert_allclose(a, b, atol=5e-3)  # fp16 wire
    if filt is not None:
        unfiltered = _torch_images(setup, None, scene)
        assert np.abs(ours[0] - unfiltered[0]).max() > 1e-3  # the filter did something
        assert all(b.filtered is not None and b.filtered.any() for b in blocks)  # where it acted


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
    ref = _torch_images(setup, None)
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
    from runtime.io import read_events

    events = read_events(setup["scene"]).events
    rng = np.random.default_rng(1)
    starts = sorted(rng.integers(0, len(events) // 2, 8))
    alone = [[b.image for b in rec0.iter_images([events[s:]])][:2] for s in starts]
    def work(i: int) -> list[np.ndarray]:
        rec = Reconstructor(dev, StreamMiddle(KServeClient(setup["url"], TOKEN)))
        return [b.image for b in rec.iter_images([events[starts[i]:]])][:2]

    results = run_concurrently(work, 8)
    for i in range(8):
        for a, b in zip(results[i], alone[i], strict=True):
            np.testing.assert_array_equal(a, b)  # batched on the server, bitwise all the same


def test_batched_windows_equal_unbatched_bitwise(setup: dict) -> None:  # type: ignore[type-arg]
    from runtime.server.batcher import WindowBatcher
    from runtime.server.middle import MiddleModel
    from runtime.server.server_limits import ServingLimits
    from runtime.split_runtime import PartSession

    srv = load_bundle(setup["srv"])
    part = PartSession(srv.path("middle.onnx"))
    shape = srv.tensors("middle")["inputs"][0]["shape"]
    wires = [[_wire(shape, seed=10 * s + t) for t in range(3)] for s in range(8)]
    serial = []
    for seq in wires:
        states, outs = part.zero_states(), []
        for w in seq:
            o, states = part.run({"front_out": w}, states)
            outs.append(o["middle_out"])
        serial.append(outs)
    # one batch of 8, deterministically: the windows wait in the queue before the runner starts
    batcher = WindowBatcher(part, "front_out", "middle_out", max_batch=8)
    pending = [batcher.submit(seq[0], part.zero_states()) for seq in wires]
    batcher.start()
    for p, want in zip(pending, serial, strict=True):
        np.testing.assert_array_equal(p.result(timeout=60)[0], want[0])
    assert batcher.batch_sizes == {8: 1}
    batcher.close()
    # the server's model: 8 stream sequences and 8 block requests at once, every answer bitwise
    model = MiddleModel(srv, limits=ServingLimits(max_batch=8, workers=1))

    def stream(i: int) -> list[np.ndarray]:
        out = []
        for t, w in enumerate(wires[i]):
            o, _ = model.infer({"front_out": w}, {"sequence_id": i + 1, "sequence_start": t == 0},
                               "tok")
            out.append(o["middle_out"])
        return out

    def block(i: int) -> np.ndarray:
        o, _ = model.infer({"front_out": np.concatenate(wires[i])}, {"block_outputs": "all"}, "tok")
        return o["middle_out"]

    got = run_concurrently(lambda i: stream(i) if i < 8 else block(i - 8), 16)
    for i in range(8):
        for a, b in zip(got[i], serial[i], strict=True):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(got[8 + i], np.concatenate(serial[i]))
    assert model.batcher is not None and sum(model.batcher.batch_sizes.values()) < 48
    model.batcher.close()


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


# ---- hostile clients (issue 16): each probe gets a specific 4xx, the server stays ready and
# the sequence it aimed at continues exactly as if the probe had never been sent


def _post(url: str, head: dict | bytes, blob: bytes = b"", token: str = TOKEN,  # type: ignore[type-arg]
          path: str = "/v2/models/middle/infer") -> tuple[int, dict]:  # type: ignore[type-arg]
    hb = head if isinstance(head, bytes) else json.dumps(head).encode()
    headers = {"Authorization": f"Bearer {token}"}
    if blob:
        headers[HEADER] = str(len(hb))
    return _raw(url, "POST", path, hb + blob, headers)


def _wire(shape: list[int], value: float | None = None, seed: int = 0) -> np.ndarray:
    if value is not None:
        return np.full(shape, value, np.float16)
    return np.abs(np.random.default_rng(seed).normal(0, 1, shape)).astype(np.float16)


def _entry(arr: np.ndarray) -> dict:  # type: ignore[type-arg]
    return {"name": "front_out", "datatype": "FP16", "shape": list(arr.shape),
            "parameters": {"binary_data_size": arr.nbytes}}


def test_hostile_requests_are_4xx_and_leave_the_sequence_untouched(setup: dict) -> None:  # type: ignore[type-arg]
    url = setup["url"]
    srv = load_bundle(setup["srv"])
    shape = srv.tensors("middle")["inputs"][0]["shape"]
    w0, w1 = _wire(shape, seed=1), _wire(shape, seed=2)
    seq = {"sequence_id": 4242}
    status, first = _post(url, {"parameters": {**seq, "sequence_start": True, "sequence_index": 0},
                                "inputs": [_entry(w0)]}, w0.tobytes())
    assert status == 200, first
    nan = w0.copy()
    nan[0, 0, 0, 0] = np.nan
    inf = w0.copy()
    inf[0, 0, 0, 1] = np.inf
    one = {"name": "front_out", "datatype": "FP16", "shape": [1]}
    probes: list[tuple[str, dict | bytes, bytes, int, str]] = [  # type: ignore[type-arg]
        ("nested 200k deep", b"[" * 200_000 + b"]" * 200_000, b"", 400, "nested"),
        ("INT8 out of range", {"inputs": [{**one, "datatype": "INT8", "data": [1000]}]}, b"", 400, "range"),
        ("FP16 1e400", b'{"inputs": [{"name": "front_out", "datatype": "FP16", "shape": [1], '
                       b'"data": [1e400]}]}', b"", 400, "non-finite"),
        ("FP16 beyond its range", {"inputs": [{**one, "data": [70000.0]}]}, b"", 400, "range"),
        ("NaN token", b'{"inputs": [{"name": "front_out", "datatype": "FP16", "shape": [1], '
                      b'"data": [NaN]}]}', b"", 400, "JSON"),
        ("shape product 2^64", {"inputs": [{**one, "shape": [2 ** 62, 4], "data": [1]}]}, b"", 400,
         "elements"),
        ("shape 2^32 x 2^32", {"inputs": [{**one, "shape": [2 ** 32, 2 ** 32, 1, 1],
                                            "parameters": {"binary_data_size": 0}}]}, b"", 400, "elements"),
        ("bool shape", {"inputs": [{**one, "shape": [True], "data": [1]}]}, b"", 400, "shape"),
        ("NaN binary, stream", {"parameters": seq, "inputs": [_entry(nan)]}, nan.tobytes(), 400,
         "non-finite"),
        ("Inf binary, JSON output", {"parameters": seq, "inputs": [_entry(inf)]}, inf.tobytes(), 400,
         "non-finite"),
        ("outputs: 5", {"parameters": seq, "inputs": [_entry(w1)], "outputs": 5}, w1.tobytes(), 400,
         "outputs"),
        ("output name a list", {"parameters": seq, "inputs": [_entry(w1)], "outputs": [{"name": ["a"]}]},
         w1.tobytes(), 400, "name"),
        ("output parameters a string", {"parameters": seq, "inputs": [_entry(w1)],
                                        "outputs": [{"name": "middle_out", "parameters": "x"}]},
         w1.tobytes(), 400, "parameters"),
        ("no output name", {"parameters": seq, "inputs": [_entry(w1)], "outputs": [{"parameters": "x"}]},
         w1.tobytes(), 400, "name"),
        ("unknown output, stream", {"parameters": seq, "inputs": [_entry(w1)], "outputs": [{"name": "x"}]},
         w1.tobytes(), 400, "unknown output"),
        ("parameters a list", {"parameters": [1], "inputs": [_entry(w1)]}, w1.tobytes(), 400, "parameters"),
        ("sequence_start a string", {"parameters": {**seq, "sequence_start": "yes"},
                                     "inputs": [_entry(w1)]}, w1.tobytes(), 400, "sequence_start"),
        ("sequence_id a float", {"parameters": {"sequence_id": 1.5}, "inputs": [_entry(w1)]},
         w1.tobytes(), 400, "sequence_id"),
        ("block_outputs bad", {"parameters": {"block_outputs": "some"}, "inputs": [_entry(w1)]},
         w1.tobytes(), 400, "block_outputs"),
        ("binary_data_output not a bool", {"parameters": {**seq, "binary_data_output": "yes"},
                                           "inputs": [_entry(w1)]}, w1.tobytes(), 400, "binary_data_output"),
        ("id not a string", {"id": {"a": 1}, "parameters": seq, "inputs": [_entry(w1)]}, w1.tobytes(), 400,
         "'id'"),
        ("input parameters a list", {"inputs": [{**_entry(w1), "parameters": [1]}]}, w1.tobytes(), 400,
         "parameters"),
        # issue 42: lax parsing and 500s
        ("data as strings", {"inputs": [{**one, "data": ["1"]}]}, b"", 400, "numbers"),
        ("data mixing strings", {"inputs": [{**one, "shape": [2], "data": [1, "2"]}]}, b"", 400,
         "numbers"),
        ("bools for FP16", {"inputs": [{**one, "data": [True]}]}, b"", 400, "numbers"),
        ("17 dimensions", {"inputs": [{**one, "shape": [1] * 17, "data": [1]}]}, b"", 400, "dimensions"),
        ("70 dimensions, binary", {"inputs": [{**one, "shape": [1] * 70,
                                                "parameters": {"binary_data_size": 2}}]}, b"\0\0", 400,
         "dimensions"),
        ("a huge dimension and a 0", {"inputs": [{**one, "shape": [10 ** 20, 0],
                                                  "parameters": {"binary_data_size": 0}}]}, b"", 400,
         "dimension"),
        ("block_outputs bad, stream", {"parameters": {**seq, "block_outputs": "some"},
                                       "inputs": [_entry(w1)]}, w1.tobytes(), 400, "block_outputs"),
        ("sequence_index a string", {"parameters": {**seq, "sequence_index": "1"},
                                     "inputs": [_entry(w1)]}, w1.tobytes(), 400, "sequence_index"),
        ("sequence_index ahead", {"parameters": {**seq, "sequence_index": 5},
                                  "inputs": [_entry(w1)]}, w1.tobytes(), 409, "out of order"),
        ("sequence_index 0 replayed with other data", {"parameters": {**seq, "sequence_index": 0},
                                                       "inputs": [_entry(w1)]}, w1.tobytes(), 409,
         "other data"),
        ("sequence_start without an id", {"parameters": {"sequence_start": True},
                                          "inputs": [_entry(w1)]}, w1.tobytes(), 400, "sequence_id"),
    ]
    for name, head, blob, want, word in probes:
        status, payload = _post(url, head, blob)
        assert status == want, (name, status, payload)
        assert word in payload.get("error", ""), (name, payload)
        assert _raw(url, "GET", "/v2/health/ready")[0] == 200, name
    status, payload = _post(url, {"parameters": seq, "inputs": [_entry(w1)]}, w1.tobytes(),
                            path="/v2/models/middle/versions/99/infer")
    assert status == 404 and "version" in payload["error"]
    # the sequence went on as if none of the probes had been sent
    status, last = _post(url, {"parameters": {**seq, "sequence_end": True}, "inputs": [_entry(w1)]},
                         w1.tobytes(), path="/v2/models/middle/versions/1/infer")
    assert status == 200, last
    expect = LocalMiddle(srv).run_block([w0, w1], True)
    for got, ref in zip((first, last), expect, strict=True):
        np.testing.assert_array_equal(np.asarray(got["outputs"][0]["data"], np.float32).reshape(ref.shape),
                                      ref)


def test_integer_and_string_sequence_ids_are_distinct(setup: dict) -> None:  # type: ignore[type-arg]
    client = KServeClient(setup["url"], TOKEN)
    srv = load_bundle(setup["srv"])
    shape = srv.tensors("middle")["inputs"][0]["shape"]
    a0, a1, b0 = _wire(shape, seed=5), _wire(shape, seed=6), _wire(shape, seed=7)
    client.infer("middle", {"front_out": a0}, {"sequence_id": 77, "sequence_start": True})
    client.infer("middle", {"front_out": b0}, {"sequence_id": "77", "sequence_start": True})
    o, _ = client.infer("middle", {"front_out": a1}, {"sequence_id": 77, "sequence_end": True})
    np.testing.assert_array_equal(o["middle_out"], LocalMiddle(srv).run_block([a0, a1], False)[0])
    with pytest.raises(ServerError) as e:  # ended: int 77 is gone, string "77" is still live
        client.infer("middle", {"front_out": a1}, {"sequence_id": 77})
    assert e.value.status == 409
    client.infer("middle", {"front_out": a1}, {"sequence_id": "77", "sequence_end": True})
    meta = client.model_metadata("middle")["parameters"]
    assert meta["export_id"] == srv.manifest["export_id"] and meta["max_sequences_per_token"] >= 1


def test_one_token_never_evicts_another_tokens_sequences(setup: dict) -> None:  # type: ignore[type-arg]
    port = _free_port()
    other = "other-token-0123456789abcdef"
    proc = _start(setup["srv"], port, "--max-sequences", "2", "--token", other)
    try:
        url = f"http://127.0.0.1:{port}"
        mine, theirs = KServeClient(url, TOKEN), KServeClient(url, other)
        shape = load_bundle(setup["srv"]).tensors("middle")["inputs"][0]["shape"]
        w = _wire(shape, seed=9)
        mine.infer("middle", {"front_out": w}, {"sequence_id": 1, "sequence_start": True})
        for s in range(1, 6):  # the other token opens 5 sequences: its own oldest go
            theirs.infer("middle", {"front_out": w}, {"sequence_id": s, "sequence_start": True})
        mine.infer("middle", {"front_out": w}, {"sequence_id": 1})  # still live
        with pytest.raises(ServerError) as e:
            theirs.infer("middle", {"front_out": w}, {"sequence_id": 1})
        assert e.value.status == 409 and "evicted" in e.value.message
        theirs.infer("middle", {"front_out": w}, {"sequence_id": 5})
    finally:
        proc.terminate()
        proc.wait(10)


def test_connection_cap_and_header_timeout(setup: dict) -> None:  # type: ignore[type-arg]
    port = _free_port()
    proc = _start(setup["srv"], port, "--max-connections", "8", "--header-timeout", "1")
    socks = []
    try:
        for _ in range(12):
            socks.append(socket.create_connection(("127.0.0.1", port)))
        time.sleep(0.3)
        closed = 0
        for s in socks:
            s.settimeout(0.2)
            try:
                closed += s.recv(1) == b""
            except TimeoutError:
                pass
        assert closed >= 4  # beyond the cap: closed at once
        time.sleep(1.5)  # the rest sent no request head within 1 s
        for s in socks:
            s.settimeout(1)
            assert s.recv(1) == b""
        with KServeClient(f"http://127.0.0.1:{port}", TOKEN, retries=0) as c:
            assert c.ready()
    finally:
        for s in socks:
            s.close()
        proc.terminate()
        proc.wait(10)
    log = (setup["tmp"] / f"server-{port}.log").read_text()
    assert log.count("open connections") == 1 and log.count("request head") == 1, log


def test_port_in_use_is_a_one_line_error(setup: dict) -> None:  # type: ignore[type-arg]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "toolkit.cli", "serve", str(setup["srv"]), "--port",
                            str(port)], cwd=REPO, capture_output=True, text=True, timeout=120,
                           env={**os.environ, "EVTOOL_TOKENS": TOKEN})
    assert r.returncode != 0
    assert "cannot listen" in r.stderr and "Traceback" not in r.stderr and "serving" not in r.stderr


@pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl to make a certificate")
def test_tls_with_a_self_signed_certificate(setup: dict) -> None:  # type: ignore[type-arg]
    tmp = setup["tmp"]
    cert, key = tmp / "cert.pem", tmp / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
                    "-subj", "/CN=localhost", "-addext", "subjectAltName=IP:127.0.0.1",
                    "-keyout", str(key), "-out", str(cert)], check=True, capture_output=True)
    port = _free_port()
    log = open(tmp / f"server-{port}.log", "wb")  # noqa: SIM115
    proc = subprocess.Popen([sys.executable, "-m", "toolkit.cli", "serve", str(setup["srv"]), "--port",
                             str(port), "--ssl-certfile", str(cert), "--ssl-keyfile", str(key)],
                            cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "EVTOOL_TOKENS": TOKEN})
    log.close()
    try:
        url = f"https://127.0.0.1:{port}"
        client = KServeClient(url, TOKEN, retries=12, backoff_s=0.2, ca_file=str(cert))
        shape = load_bundle(setup["srv"]).tensors("middle")["inputs"][0]["shape"]
        w = _wire(shape, seed=3)
        o, _ = client.infer("middle", {"front_out": w})
        np.testing.assert_array_equal(o["middle_out"], LocalMiddle(load_bundle(setup["srv"])).run_block(
            [w], False)[0])
        from runtime.errors import EvtoolError

        client.close()
        # what no retry fixes fails at once, with the fix (issue 57): 5 tries cost ~4 s before
        for bad, fix in ((url, "EVTOOL_CA_FILE"), (f"http://127.0.0.1:{port}", "https://"),
                         (setup["url"].replace("http://", "https://"), "http://")):
            wrong = KServeClient(bad, TOKEN, retries=4, backoff_s=1.0)
            t0 = time.perf_counter()
            with pytest.raises(EvtoolError, match=fix):  # without trusting the certificate: refused
                wrong.ready()
            assert time.perf_counter() - t0 < 0.9, bad
            wrong.close()
    finally:
        proc.terminate()
        proc.wait(30)


def test_client_refuses_a_server_of_another_export(setup: dict) -> None:  # type: ignore[type-arg]
    from runtime.device.client import check_server
    from runtime.errors import EvtoolError

    tmp = setup["tmp"]
    dev2, _ = export_bundles(setup["model"], tmp / "dev2", tmp / "srv2",
                             ExportSettings(width=W, height=H, codec="fp16", blocks=BlockSpec(unroll=4)),
                             watermark=setup["wm"])
    client = KServeClient(setup["url"], TOKEN)
    check_server(client, load_bundle(setup["dev"]))
    with pytest.raises(EvtoolError, match="not exported together"):
        check_server(client, load_bundle(dev2))


def _asgi_post(app: object, path: str, body: bytes, headers: dict[str, str]
               ) -> tuple[int, dict[str, str], bytes]:
    """One request straight into the ASGI app (no network, no extra client library)."""
    import asyncio

    sent: list[dict] = []  # type: ignore[type-arg]
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
             "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "scheme": "http", "server": ("127.0.0.1", 80), "client": ("127.0.0.1", 1),
             "headers": [(k.lower().encode(), v.encode()) for k, v in
                         {**headers, "content-length": str(len(body))}.items()]}
    messages = [{"type": "http.request", "body": body, "more_body": False}]

    async def receive() -> dict:  # type: ignore[type-arg]
        return messages.pop(0) if messages else {"type": "http.disconnect"}

    async def send(message: dict) -> None:  # type: ignore[type-arg]
        sent.append(message)

    async def run() -> None:
        try:
            await app(scope, receive, send)  # type: ignore[operator]
        except RuntimeError:
            pass  # Starlette re-raises a bug after answering, for the server to log it

    asyncio.run(run())
    start = next(m for m in sent if m["type"] == "http.response.start")
    data = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return start["status"], {k.decode(): v.decode() for k, v in start["headers"]}, data


def test_a_server_bug_is_a_json_500_and_the_server_keeps_serving(setup: dict,  # type: ignore[type-arg]
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    from runtime.server.app import create_app
    from runtime.server.serve import build_registry

    reg = build_registry(setup["srv"])
    app = create_app(reg, [TOKEN])
    shape = load_bundle(setup["srv"]).tensors("middle")["inputs"][0]["shape"]
    w = _wire(shape, seed=4)
    body, n = encode({}, [Tensor("front_out", w)], "inputs")
    headers = {"Authorization": f"Bearer {TOKEN}", HEADER: str(n)}
    middle = reg.get("middle")

    def broken(*a: object, **k: object) -> None:
        raise RuntimeError("simulated bug")

    monkeypatch.setattr(middle.part, "run", broken)  # type: ignore[attr-defined]
    status, hdrs, data = _asgi_post(app, "/v2/models/middle/infer", body, headers)
    assert status == 500 and hdrs["content-type"].startswith("application/json")
    assert json.loads(data) == {"error": "internal server error (RuntimeError)"}  # no traceback leaks
    monkeypatch.undo()
    assert _asgi_post(app, "/v2/models/middle/infer", body, headers)[0] == 200


def _children(pid: int) -> set[int]:
    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("how", ["terminate", "kill"])
def test_the_json_worker_process_dies_with_the_server(setup: dict, how: str) -> None:  # type: ignore[type-arg]
    port = _free_port()
    proc = _start(setup["srv"], port)
    shape = load_bundle(setup["srv"]).tensors("middle")["inputs"][0]["shape"]
    w = _wire(shape, seed=8)
    head = {"inputs": [{"name": "front_out", "datatype": "FP16", "shape": shape,
                        "data": w.astype(np.float64).ravel().tolist()}]}
    status, _ = _post(f"http://127.0.0.1:{port}", json.dumps(head).encode() + b" " * (300 << 10))
    assert status == 200  # a JSON body over 256 KB: parsed in the worker process
    workers = _children(proc.pid)
    assert workers, "no worker process was started"
    proc.terminate() if how == "terminate" else proc.kill()
    proc.wait(30)
    for _ in range(100):
        if not any(Path(f"/proc/{p}").exists() for p in workers):
            break
        time.sleep(0.1)
    assert not any(Path(f"/proc/{p}").exists() for p in workers)


# ---- issue 42: correct or nothing, and one token cannot stall another


def test_start_and_end_on_a_live_id_ends_the_old_sequence(setup: dict) -> None:  # type: ignore[type-arg]
    client = KServeClient(setup["url"], TOKEN)
    shape = load_bundle(setup["srv"]).tensors("middle")["inputs"][0]["shape"]
    w = _wire(shape, seed=8)
    client.infer("middle", {"front_out": w}, {"sequence_id": 5150, "sequence_start": True})
    client.infer("middle", {"front_out": w}, {"sequence_id": 5150, "sequence_start": True,
                                              "sequence_end": True})
    with pytest.raises(ServerError) as e:  # the one-window sequence replaced and ended the old one
        client.infer("middle", {"front_out": w}, {"sequence_id": 5150})
    assert e.value.status == 409


def test_content_length_with_transfer_encoding_is_refused(setup: dict) -> None:  # type: ignore[type-arg]
    port = setup["port"]
    shape = load_bundle(setup["srv"]).tensors("middle")["inputs"][0]["shape"]
    body = json.dumps({"inputs": [{"name": "front_out", "datatype": "FP16", "shape": shape,
                                   "data": [0.5] * int(np.prod(shape))}]}).encode()  # a valid request
    chunked = f"{len(body):x}\r\n".encode() + body + b"\r\n0\r\n\r\n"
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(b"POST /v2/models/middle/infer HTTP/1.1\r\nHost: x\r\n"
                  b"Authorization: Bearer " + TOKEN.encode() + b"\r\n"
                  b"Content-Length: " + str(len(chunked)).encode() + b"\r\n"
                  b"Transfer-Encoding: chunked\r\n\r\n" + chunked)
        answer = b""
        while b"\r\n\r\n" not in answer:
            answer += s.recv(65536)
    assert answer.startswith(b"HTTP/1.1 400"), answer[:200]


def test_a_lost_answer_is_answered_again_not_applied_twice(setup: dict,  # type: ignore[type-arg]
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """A proxy drops the third answer after the server applied its window: the client resends
    the window, and the server answers it again instead of advancing the state twice."""
    client = KServeClient(setup["url"], TOKEN, backoff_s=0.01)
    middle = StreamMiddle(client)
    shape = load_bundle(setup["srv"]).tensors("middle")["inputs"][0]["shape"]
    wires = [_wire(shape, seed=20 + t) for t in range(5)]
    calls = lose_answer(monkeypatch, 3)
    outs = middle.run_block(wires, True)
    monkeypatch.undo()
    assert calls[0] == 6 and middle.restarts == 0  # 5 windows, one sent twice
    expect = LocalMiddle(load_bundle(setup["srv"])).run_block(wires, True)
    for got, ref in zip(outs, expect, strict=True):
        np.testing.assert_array_equal(got, ref)


def test_client_rechecks_the_export_when_it_reconnects(setup: dict) -> None:  # type: ignore[type-arg]
    """The server dies mid-run and comes back on another export: both transports stop with an
    error instead of writing images of the wrong network."""
    from runtime.device.client import check_server
    from runtime.errors import EvtoolError

    tmp = setup["tmp"]
    _, srv2 = export_bundles(setup["model"], tmp / "dev-other", tmp / "srv-other",
                             ExportSettings(width=W, height=H, codec="fp16", blocks=BlockSpec(unroll=4)),
                             watermark=setup["wm"])
    dev = load_bundle(setup["dev"])
    shape = dev.tensors("front")["outputs"][0]["shape"]
    wires = [_wire(shape, seed=30 + t) for t in range(3)]
    port = _free_port()
    proc = _start(setup["srv"], port)
    clients = [KServeClient(f"http://127.0.0.1:{port}", TOKEN, retries=8, backoff_s=0.2) for _ in range(2)]
    for c in clients:
        check_server(c, dev)
    stream, block = StreamMiddle(clients[0]), BlockMiddle(clients[1])
    stream.run_block(wires, True)
    block.run_block(wires, True)
    proc.terminate()
    proc.wait(10)
    proc = _start(srv2, port)
    try:
        for middle in (stream, block):
            with pytest.raises(EvtoolError, match="not exported together"):
                middle.run_block(wires, True)
    finally:
        proc.terminate()
        proc.wait(10)


def _slow_post(port: int, token: str, length: int = 100_000) -> socket.socket:
    """A request head and one byte of a ``length``-byte body (the rest never comes quickly)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=30)
    s.sendall(b"POST /v2/models/middle/infer HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer "
              + token.encode() + f"\r\nContent-Length: {length}\r\n\r\n{{".encode())
    return s


def test_a_token_sending_slow_bodies_does_not_stall_another(setup: dict) -> None:  # type: ignore[type-arg]
    other = "other-token-0123456789abcdef"
    port = _free_port()
    proc = _start(setup["srv"], port, "--token", other, "--max-pending", "8",
                  "--max-pending-per-token", "4", "--body-timeout", "3")
    shape = load_bundle(setup["srv"]).tensors("middle")["inputs"][0]["shape"]
    w = _wire(shape, seed=9)
    slow: list[socket.socket] = []
    try:
        t_sent = time.perf_counter()
        slow = [_slow_post(port, TOKEN) for _ in range(8)]  # as many as the server admits at once
        time.sleep(0.5)
        t0 = time.perf_counter()
        with KServeClient(f"http://127.0.0.1:{port}", other, retries=0) as b:
            b.infer("middle", {"front_out": w})  # token B is served while A's bodies trickle in
        assert time.perf_counter() - t0 < 2.0
        answers = []
        for s in slow:  # 4 refused at once (A's share), 4 cut off by the whole-body deadline
            s.settimeout(0.5)
            while time.perf_counter() - t_sent < 20:
                try:
                    data = s.recv(4096)
                except TimeoutError:
                    try:
                        s.sendall(b" ")  # a byte now and then never extends the deadline
                    except OSError:
                        pass
                    continue
                answers.append((data.split(b" ", 2)[1] if data else b"closed",
                                time.perf_counter() - t_sent))
                break
        codes = sorted(a for a, _ in answers)
        assert codes == [b"408"] * 4 + [b"503"] * 4, answers
        assert max(dt for _, dt in answers) < 6.0
    finally:
        for s in slow:
            s.close()
        proc.terminate()
        proc.wait(10)
