"""The server bundle's python-backend repository on the real Triton server (tritonserver 2.51
from the nvidia-pytriton wheel, `make triton`): our client and tritonclient against it, outputs
bitwise equal to the in-process middle, interleaved sequences kept apart, a lost sequence
restarted by the device."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export.bundle import ExportSettings, export_bundles  # noqa: E402
from runtime.bundle import load_bundle  # noqa: E402
from runtime.device.blocks import BlockSpec  # noqa: E402
from runtime.device.client import KServeClient, ServerError, StreamMiddle  # noqa: E402
from runtime.device.reconstructor import Reconstructor  # noqa: E402
from runtime.split_runtime import LocalMiddle  # noqa: E402
from tests.conftest import REPO, lose_answer, run_concurrently  # noqa: E402
from tests.test_serve import _free_port  # noqa: E402
from toolkit.models.e2vid import E2VIDConfig, E2VIDRecurrent  # noqa: E402
from toolkit.triton import triton_command, triton_home  # noqa: E402

pytestmark = pytest.mark.skipif(triton_home() is None, reason="no tritonserver (make triton)")
W, H = 64, 48


@pytest.fixture(scope="module")
def triton(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, object]]:
    tmp = tmp_path_factory.mktemp("triton")
    torch.manual_seed(0)
    model = E2VIDRecurrent(E2VIDConfig(base_num_channels=8)).eval()
    wm = np.random.default_rng(3).normal(0, 1, (5, H, W)).astype(np.float32)
    dev, srv = export_bundles(model, tmp / "dev", tmp / "srv",
                              ExportSettings(width=W, height=H, codec="fp16", blocks=BlockSpec(unroll=4),
                                             sequence_idle_s=2.0), watermark=wm)
    ports = [_free_port() for _ in range(3)]
    argv, env = triton_command(srv / "triton-python", http_port=ports[0], grpc_port=ports[1],
                               metrics_port=ports[2])
    argv.append("--exit-timeout-secs=5")  # at the end, not Triton's 30 s wait for live sequences
    log = open(tmp / "triton.log", "wb")  # noqa: SIM115 - lives with the process
    proc = subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT)
    log.close()
    url = f"http://127.0.0.1:{ports[0]}"
    try:
        client = KServeClient(url, None, retries=0)
        client.wait_ready(120)
        yield {"dev": dev, "srv": srv, "url": url, "tmp": tmp}
    finally:
        proc.terminate()
        proc.wait(60)


@pytest.mark.parametrize("transport", ["stream", "block"])
def test_evtool_client_reconstructs_through_triton_bitwise(triton: dict, transport: str) -> None:  # type: ignore[type-arg]
    import cv2

    from toolkit.simulator import preset_config, simulate_scene

    scene = triton["tmp"] / "scene"
    if not scene.exists():
        simulate_scene(scene, preset_config("room", duration_s=0.6, width=W, height=H, seed=4), txt=False)
    out = triton["tmp"] / f"out-{transport}"
    r = subprocess.run([sys.executable, "-m", "toolkit.cli", "client", "reconstruct", "--bundle",
                        str(triton["dev"]), "--events", str(scene), "--server", triton["url"],
                        "--transport", transport, "--out", str(out)], cwd=REPO, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    dev, srv = load_bundle(triton["dev"]), load_bundle(triton["srv"])
    local = [b.image for b in Reconstructor(dev, LocalMiddle(srv)).iter_file(scene)]
    names = [line.split()[1] for line in (out / "images.txt").read_text().splitlines()]
    assert len(names) == len(local) >= 2
    for name, ref in zip(names, local, strict=True):  # the same graph and states: the same PNGs
        img = cv2.imread(str(out / name), cv2.IMREAD_GRAYSCALE)
        np.testing.assert_array_equal(img, np.clip(np.rint(ref * 255), 0, 255).astype(np.uint8))


def test_eight_concurrent_sequences_keep_their_states_apart(triton: dict) -> None:  # type: ignore[type-arg]
    srv = load_bundle(triton["srv"])
    shape = srv.tensors("middle")["inputs"][0]["shape"]
    rng = np.random.default_rng(7)
    seqs = [[np.abs(rng.normal(0, 1, shape)).astype(np.float16) for _ in range(6)] for _ in range(8)]
    got = run_concurrently(lambda i: StreamMiddle(KServeClient(triton["url"])).run_block(seqs[i], True), 8)
    local = LocalMiddle(srv)
    for i in range(8):
        for a, b in zip(got[i], local.run_block(seqs[i], True), strict=True):
            np.testing.assert_array_equal(a, b)


def test_interleaved_sequences_and_a_lost_one(triton: dict) -> None:  # type: ignore[type-arg]
    srv = load_bundle(triton["srv"])
    shape = srv.tensors("middle")["inputs"][0]["shape"]
    rng = np.random.default_rng(1)
    a = [np.abs(rng.normal(0, 1, shape)).astype(np.float16) for _ in range(3)]
    b = [np.abs(rng.normal(0, 1, shape)).astype(np.float16) for _ in range(3)]
    client = KServeClient(triton["url"])
    outs: dict[int, list[np.ndarray]] = {11: [], 12: []}
    for t in range(3):  # two sequences, window by window in turn
        for sid, wires in ((11, a), (12, b)):
            o, _ = client.infer("middle", {"front_out": wires[t]},
                                {"sequence_id": sid, "sequence_start": t == 0, "sequence_end": t == 2})
            outs[sid].append(o["middle_out"])
    local = LocalMiddle(srv)
    for sid, wires in ((11, a), (12, b)):
        for got, ref in zip(outs[sid], local.run_block(wires, True), strict=True):
            np.testing.assert_array_equal(got, ref)
    from runtime.device.client import lost_sequence

    with pytest.raises(ServerError) as e:  # never started: the device is told to restart
        client.infer("middle", {"front_out": a[0]}, {"sequence_id": 999})
    assert lost_sequence(e.value)
    middle = StreamMiddle(client)
    real = client.infer
    calls = []

    def idle_once(*args, **kw):  # type: ignore[no-untyped-def]
        out = real(*args, **kw)
        if not calls:
            calls.append(1)
            time.sleep(2.5)  # beyond the 2 s idle timeout: the model drops the sequence
        return out

    client.infer = idle_once  # type: ignore[method-assign]
    got = middle.run_block(a, True)
    assert middle.restarts == 1
    for x, ref in zip(got, local.run_block(a, True), strict=True):
        np.testing.assert_array_equal(x, ref)


def test_a_lost_answer_is_answered_again_not_applied_twice(triton: dict,  # type: ignore[type-arg]
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """The python-backend middle takes sequence_index as evtool serve does (issue 42)."""
    srv = load_bundle(triton["srv"])
    shape = srv.tensors("middle")["inputs"][0]["shape"]
    rng = np.random.default_rng(5)
    wires = [np.abs(rng.normal(0, 1, shape)).astype(np.float16) for _ in range(4)]
    middle = StreamMiddle(KServeClient(triton["url"], backoff_s=0.01))
    calls = lose_answer(monkeypatch, 2)
    got = middle.run_block(wires, True)
    monkeypatch.undo()
    assert calls[0] == 5 and middle.restarts == 0
    for x, ref in zip(got, LocalMiddle(srv).run_block(wires, True), strict=True):
        np.testing.assert_array_equal(x, ref)


def test_the_device_checks_it_is_the_same_export(triton: dict) -> None:  # type: ignore[type-arg]
    from runtime.device.client import check_server
    from runtime.errors import EvtoolError

    client = KServeClient(triton["url"])
    check_server(client, load_bundle(triton["dev"]))  # from Triton's model configuration
    other, _ = export_bundles(E2VIDRecurrent(E2VIDConfig(base_num_channels=8)).eval(), triton["tmp"] / "d2",
                              triton["tmp"] / "s2", ExportSettings(width=W, height=H, codec="fp16"))
    with pytest.raises(EvtoolError, match="not exported together"):
        check_server(client, load_bundle(other))


def test_tritonclient_against_triton(triton: dict) -> None:  # type: ignore[type-arg]
    httpclient = pytest.importorskip("tritonclient.http")
    srv = load_bundle(triton["srv"])
    shape = srv.tensors("middle")["inputs"][0]["shape"]
    w = np.abs(np.random.default_rng(5).normal(0, 1, shape)).astype(np.float16)
    c = httpclient.InferenceServerClient(triton["url"].removeprefix("http://"))
    meta = c.get_model_metadata("middle")
    assert meta["inputs"][0]["name"] == "front_out" and meta["inputs"][0]["datatype"] == "FP16"
    inp = httpclient.InferInput("front_out", shape, "FP16")
    inp.set_data_from_numpy(w, binary_data=True)
    res = c.infer("middle", [inp], sequence_id=5, sequence_start=True, sequence_end=True)
    np.testing.assert_array_equal(res.as_numpy("middle_out"), LocalMiddle(srv).run_block([w], False)[0])


def test_triton_logs_no_model_errors(triton: dict) -> None:  # type: ignore[type-arg]
    log = Path(triton["tmp"] / "triton.log").read_text()
    assert "successfully loaded 'middle'" in log and "successfully loaded 'middle_block'" in log, log[-2000:]


def test_tritonserver_listens_on_this_machine_only_unless_told(triton: dict) -> None:  # type: ignore[type-arg]
    """Issue 57: tritonserver has no authentication, so `evtool triton` binds 127.0.0.1."""
    argv, _ = triton_command(triton["srv"] / "triton-python", http_port=1, grpc_port=2, metrics_port=3)
    assert {"--http-address=127.0.0.1", "--grpc-address=127.0.0.1"} <= set(argv)
    argv, _ = triton_command(triton["srv"] / "triton-python", http_port=1, grpc_port=2,
                             metrics_port=3, host="0.0.0.0")
    assert "--http-address=0.0.0.0" in argv
