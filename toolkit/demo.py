"""The end-to-end demo on built-in synthetic data (``make demo``), a few minutes on 2 cores.

1. simulate a room (ground-truth poses, intensity frames) and a scene with people;
2. reconstruct with the shipped public base network and compare with two classical baselines;
3. export the paper's split (front/rear on the device, middle on the server), start
   ``evtool serve`` on loopback and reconstruct blocks through it from the device runtime;
4. build the map from the reference part's reconstructions and localize the queries
   (median errors and accuracy after Sim3 alignment, the paper's metrics);
5. the sensor-level audit on the people scene: face sharpness and SSIM faces vs background
   with the default filter (``evtool audit sensor``), and the filter's speed;
6. network-level protection: a short private re-training (tiny preset: far too short for good
   images, it shows the steps), its bundles and the privacy-invariant scan; then the private
   network shipped for this room (``models/demo-room-private``: the default recipe, trained once,
   with the reverse-engineering attacker its audit trained) on the room's held-out blocks: what
   the user gets, the weight swap and the server's own decoder, next to the constant image;
7. with ``../shared/data/real`` present: what the base makes of the real recordings there.

Everything lands in ``--out`` with a ``report.json`` and a ``report.html``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from runtime.errors import EvtoolError
from toolkit.audit.results import ImageScores
from toolkit.demo_report import (
    Attack,
    DemoReport,
    LinesQuery,
    Localization,
    Meta,
    NetworkProtection,
    Quality,
    RealRecording,
    RealRecordings,
    ReconstructionQuality,
    Scores,
    SensorFilter,
    ShippedProtection,
    Simulate,
    SplitInference,
)
from toolkit.models.checkpoint import SHIPPED_BASE
from toolkit.records import to_json

REPO = Path(__file__).resolve().parents[1]
BASE = SHIPPED_BASE
SHIPPED_RUN = REPO / "models" / "demo-room-private"  # the default recipe on the 8 s demo room
DEMO_SECONDS = 8.0


S = TypeVar("S")


def _step(name: str, t0: float, section: S) -> S:
    """``section`` with the step's seconds since ``t0``, said on stdout as it is."""
    done = dataclasses.replace(section, seconds=round(time.perf_counter() - t0, 1))  # type: ignore[type-var]
    print(f"[demo] {name}: {json.dumps(to_json(done))}", flush=True)
    return done


def _meta() -> Meta:
    """When and from what the report was made: the UTC date, evtool's version, the git commit
    (``unknown`` outside a git checkout)."""
    import datetime

    from runtime.outputs import evtool_version

    try:
        commit = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=REPO, capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip() or "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        commit += " (with uncommitted changes)" if dirty else ""
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return Meta(date=now, version=evtool_version(), commit=commit)


def run_demo(*, out: Path, duration_s: float = 8.0, verbose: bool = False) -> DemoReport:
    import torch

    from runtime.server.mapping import colmap_logs
    from toolkit.eval.recon import eval_recon
    from toolkit.models.checkpoint import load_checkpoint
    from toolkit.simulator import preset_config, simulate_scene

    if not BASE.is_file():
        raise EvtoolError(f"{BASE} is missing (see models/README.md)")
    out.mkdir(parents=True, exist_ok=True)
    logs = None if verbose else out / "logs"
    colmap_logs(logs)
    torch.set_num_threads(2)
    meta = _meta()
    t0 = time.perf_counter()
    room = simulate_scene(out / "scene-room", preset_config("room", duration_s=duration_s, seed=7))
    people = simulate_scene(out / "scene-people", preset_config("people-real", duration_s=2.0, seed=8),
                            txt=False)
    simulate = _step("simulate", t0, Simulate(room=str(room), people=str(people)))

    t0 = time.perf_counter()
    base, _ = load_checkpoint(BASE)
    rec = eval_recon(room, base, max_blocks=6)
    quality = {k: Quality(ssim=round(rec[k]["ssim"], 3), mae=round(rec[k]["mae"], 3))
               for k in ("network", "direct_integration", "leaky_integration")}
    recon = _step("reconstruction_quality", t0, ReconstructionQuality(
        blocks=rec["blocks"], network=quality["network"], direct_integration=quality["direct_integration"],
        leaky_integration=quality["leaky_integration"]))

    t0 = time.perf_counter()
    split = _step("split_inference", t0, _serve_and_reconstruct(base, room, out, logs))

    t0 = time.perf_counter()
    from toolkit.eval.localize import evaluate

    loc = evaluate(room, model=base, mode="none", out=out / "localize", also=("lines",))
    lines = loc.lines_query
    assert lines is not None  # also=("lines",)
    localization = _step("localization", t0, Localization(
        num_reference=loc.num_reference, num_registered=loc.num_registered, num_points3D=loc.num_points3D,
        num_queries=loc.num_queries, num_localized=loc.num_localized, t_err_median_m=loc.t_err_median_m,
        r_err_median_deg=loc.r_err_median_deg, accuracy=loc.accuracy,
        map_t_err_median_m=loc.map_t_err_median_m, map_r_err_median_deg=loc.map_r_err_median_deg,
        server_s_median=loc.server_s_median,
        lines_query=LinesQuery(num_localized=lines.num_localized, accuracy=lines.accuracy,
                               t_err_median_m=lines.t_err_median_m, r_err_median_deg=lines.r_err_median_deg,
                               server_s_median=lines.server_s_median)))

    t0 = time.perf_counter()
    sensor = _step("sensor_filter", t0, _filter_people(people, base, out))
    t0 = time.perf_counter()
    mechanics = _step("network_protection", t0, _private_mechanics(room, out))
    t0 = time.perf_counter()
    shipped = _step("shipped_protection", t0, _shipped_protection(room, out, duration_s))
    t0 = time.perf_counter()
    real = _step("real_recordings", t0, _real_recordings(base, out))
    report = DemoReport(meta=meta, simulate=simulate, reconstruction_quality=recon, split_inference=split,
                        localization=localization, sensor_filter=sensor, network_protection=mechanics,
                        shipped_protection=shipped, real_recordings=real)
    report.save(out / "report.json")
    try:
        from toolkit.report import write_demo_report

        page = write_demo_report(out)
        print(f"[demo] done: {out / 'report.json'}, {page}")
    except EvtoolError as e:  # matplotlib missing: the JSON still stands
        print(f"[demo] done: {out / 'report.json'} (no HTML report: {e})")
    return report


def _serve_and_reconstruct(base: Any, scene: Path, out: Path, logs: Path | None) -> SplitInference:
    import torch

    from export.bundle import ExportSettings, export_bundles
    from runtime.bundle import load_bundle
    from runtime.device.blocks import BlockSpec, BlockStep
    from runtime.device.client import KServeClient, StreamMiddle, check_server
    from runtime.device.reconstructor import Reconstructor, write_images
    from runtime.io import read_events

    dev, srv = export_bundles(base, out / "bundles" / "device", out / "bundles" / "server",
                              ExportSettings(width=240, height=180, codec="fp16"))
    token = "demo-token-" + "0" * 16
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "EVTOOL_TOKENS": token}  # not --token: that is visible in `ps`
    log = open(logs / "serve.log", "ab") if logs is not None else None  # noqa: SIM115 - the server's
    proc = subprocess.Popen([sys.executable, "-m", "toolkit.cli", "serve", str(srv), "--port", str(port)],
                            cwd=REPO, stdout=log, stderr=subprocess.STDOUT if log else None, env=env)
    if log is not None:
        log.close()  # the child holds its own descriptor
    try:
        with KServeClient(f"http://127.0.0.1:{port}", token) as client:
            client.wait_ready(120)
            device = load_bundle(dev)
            check_server(client, device)
            rec = Reconstructor(device, StreamMiddle(client))
            events = read_events(scene).events
            blocks = [b for _, b in zip(range(3), rec.iter_images([events]), strict=False)]
            write_images(blocks, out / "split-images")
            ref = []
            for _, blk in zip(range(3), BlockStep(BlockSpec(), 240, 180).blocks([events]), strict=False):
                ref.append(base.reconstruct_block(torch.from_numpy(blk.voxels)).numpy())
            err = max(float(np.abs(a.image - b).max()) for a, b in zip(blocks, ref, strict=True))
            return SplitInference(blocks=len(blocks), windows=len(blocks) * BlockSpec().unroll,
                                  max_abs_diff_vs_torch=err, bytes_up=client.bytes_sent,
                                  bytes_down=client.bytes_received, images=str(out / "split-images"))
    finally:
        proc.terminate()
        proc.wait(10)


def _filter_people(scene: Path, base: Any, out: Path) -> SensorFilter:
    """The sensor-level audit on the scene with faces (no localization: 2 s are too short to
    map): face sharpness and SSIM faces vs background for the default filter, and its speed."""
    from runtime.device.blocks import BlockSpec, BlockStep
    from runtime.device.filter import default_filter
    from runtime.device.windows import iter_blocks
    from runtime.io import read_events
    from toolkit.audit.sensor import SensorAuditConfig, Variant, run

    filt = default_filter()
    cfg = SensorAuditConfig(variants=(Variant("no filter", None), Variant("default", filt)), localize=False)
    res = run(scene, base, cfg, work=out / "audit-sensor", figures=out / "audit-sensor" / "fig",
              show_progress=False)
    row = res.row("default")
    if row.sharpness_ratio is None or row.ssim_face is None or row.ssim_bg is None:
        raise EvtoolError(f"{scene}: no block with a face to score the filter on")
    ev = read_events(scene).events
    step = BlockStep(BlockSpec(sensor_filter=filt), 240, 180)
    times = []
    for block in iter_blocks(step.windows([ev]), step.spec.unroll):
        vol = step.volume(block)
        t0 = time.perf_counter()
        step.from_volume(vol)
        times.append(time.perf_counter() - t0)
    warm = times[1:] or times  # the first call also loads the compiled kernels
    return SensorFilter(filter=f"{filt.variant}, mask {filt.mask}, fill {filt.fill}",
                        face_blocks=row.face_blocks, face_sharpness_ratio=round(row.sharpness_ratio, 3),
                        ssim_faces=round(row.ssim_face, 3), ssim_background=round(row.ssim_bg, 3),
                        ms_per_block=round(1e3 * float(np.median(warm)), 2),
                        first_block_ms=round(1e3 * times[0], 1), figures=str(out / "audit-sensor" / "fig"))


def _save_views(private: Any, watermark: np.ndarray, scene: Path, folder: Path) -> None:
    """One held-out block through the public network, the private one (its watermark added)
    and the rear weight swap (the private front and middle, the public rear): the report's
    figure."""
    import torch

    from runtime.device.blocks import BlockSpec, BlockStep
    from runtime.device.watermark import apply_watermark
    from runtime.io import read_events
    from toolkit.audit.network import run_chain
    from toolkit.choices import DEFAULT_SPLIT
    from toolkit.models.checkpoint import load_checkpoint
    from toolkit.models.e2vid import Padding
    from toolkit.models.split import layers, make_split

    public, _ = load_checkpoint(BASE)
    rec = read_events(scene)
    blocks = list(BlockStep(BlockSpec(), rec.width, rec.height).blocks([rec.events]))
    vox = blocks[int(len(blocks) * 0.85)].voxels  # in the query part
    pad = Padding.for_size(rec.width, rec.height, public.cfg.pad_multiple)
    n = len(layers(public))
    _, m_end = make_split(public, *DEFAULT_SPLIT).bounds("middle")

    def chain(segments: list[Any], v: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = pad.pad(torch.from_numpy(v))[:, None]
            return pad.crop(run_chain(segments, x))[0, 0].numpy()

    noisy = apply_watermark(vox, watermark)
    folder.mkdir(parents=True, exist_ok=True)
    views: dict[str, Any] = {
        "public network": chain([(public.eval(), 0, n)], vox),
        "private network": chain([(private.eval(), 0, n)], noisy),
        "attack: public rear on the private middle": chain([(private, 0, m_end), (public, m_end, n)], noisy)}
    np.savez(folder / "views.npz", **views)


def _private_mechanics(scene: Path, out: Path) -> NetworkProtection:
    from export.bundle import ExportSettings, export_bundles, weights_of
    from toolkit.models.checkpoint import load_run, load_run_watermark
    from toolkit.train.config import retrain_config
    from toolkit.train.retrain import retrain

    run = out / "retrain-tiny"
    if run.exists():
        import shutil

        shutil.rmtree(run)
    retrain(scene, BASE, run, retrain_config("tiny", epochs=2), show_progress=False)
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    model, _ = load_run(run)
    wm = load_run_watermark(run)
    dev, srv = export_bundles(model, out / "bundles-private" / "device",
                              out / "bundles-private" / "server",
                              ExportSettings(width=240, height=180, codec="int8"), watermark=wm)
    assert wm is not None  # the tiny run trains with a watermark
    _save_views(model, wm, scene, out / "network-protection")
    secrets = weights_of(dev / "front.onnx") + weights_of(dev / "rear.onnx")
    blobs = [p.read_bytes() for p in srv.rglob("*") if p.is_file()]
    leaked = any(s in b for s in secrets for b in blobs) or any(wm.tobytes()[:256] in b for b in blobs)
    return NetworkProtection(epochs=len(log), last_epoch={k: round(v, 4) if isinstance(v, float) else v
                                                          for k, v in log[-1].items()},
                             server_bundle_holds_device_secrets=leaked, device_bundle=str(dev),
                             server_bundle=str(srv))


def _scores(d: ImageScores) -> Scores:
    return Scores(mae=round(d.mae, 3), ssim=round(d.ssim, 3), corr=round(d.corr, 3))


def _attack(d: ImageScores, recovers_view: bool, **which: str) -> Attack:
    """An attack's scores and verdict (``which``: its strongest cut or decoder)."""
    s = _scores(d)
    return Attack(mae=s.mae, ssim=s.ssim, corr=s.corr, recovers_view=recovers_view, **which)


GRID_TOLERANCE = 1e-4  # of the events moved between cells: a few events, not another room


def events_grid(scene: Path) -> np.ndarray:
    """The scene's event counts on an 8 (time) x 4 x 4 grid: the demo room's fingerprint that
    survives last-bit rounding changes in the simulator (its md5 does not: the render's numba
    kernel moved 4 of its 8.2 M events, as another CPU's BLAS would)."""
    from runtime.io import read_events

    rec = read_events(scene)
    ev = rec.events
    span = max(int(ev["t"][-1] - ev["t"][0]), 1)
    ti = np.minimum((ev["t"] - ev["t"][0]) * 8 // span, 7)
    xi, yi = ev["x"].astype(np.int64) * 4 // rec.width, ev["y"].astype(np.int64) * 4 // rec.height
    return np.bincount((ti * 4 + yi) * 4 + xi, minlength=128).astype(np.float64)


def _shipped_protection(room: Path, out: Path, duration_s: float) -> ShippedProtection:
    """The shipped private run of the demo room and its audit's reverse-engineering attacker on
    the room's held-out blocks (:func:`toolkit.audit.network.replay`): scores and the views."""
    import hashlib

    import yaml

    from toolkit.audit.network import replay

    if not (SHIPPED_RUN / "model.safetensors").is_file():
        return ShippedProtection(skipped=f"{SHIPPED_RUN.relative_to(REPO)} is missing")
    if duration_s != DEMO_SECONDS:
        return ShippedProtection(
            skipped=f"the shipped run is for the {DEMO_SECONDS:g} s demo room, not {duration_s:g} s")
    prov = yaml.safe_load((SHIPPED_RUN / "provenance.yaml").read_text())
    same = hashlib.md5((room / "events.npz").read_bytes()).hexdigest() == prov["scene_events_md5"]
    if not same and prov.get("scene_events_grid"):  # the same room up to last-bit rounding
        want = np.asarray(prov["scene_events_grid"], np.float64)
        same = bool(np.abs(events_grid(room) - want).sum() <= GRID_TOLERANCE * want.sum())
    res = replay(SHIPPED_RUN, SHIPPED_RUN / "attacker-reverse.safetensors", scene=room)
    folder = out / "network-protection"
    folder.mkdir(parents=True, exist_ok=True)
    views: dict[str, Any] = dict(res.views)
    np.savez(folder / "shipped-views.npz", **views)
    return ShippedProtection(
        run=str(SHIPPED_RUN.relative_to(REPO)), same_room_as_trained=same, held_out_blocks=res.blocks,
        constant_image=_scores(res.constant), legitimate=_scores(res.legitimate),
        weight_swap=_attack(res.swap, res.swap_recovers_view, cut=res.swap.best.removeprefix("swap@")),
        reverse_engineering=_attack(res.reverse, res.reverse_recovers_view, decoder=res.reverse.best),
        views=str(folder / "shipped-views.npz"))


def _real_recordings(base: Any, out: Path) -> RealRecordings:
    """What the public base makes of ``../shared/data/real`` (absent on a fresh clone)."""
    from toolkit.eval.real import gallery, save_pair

    rows = gallery(base)
    if not rows:
        return RealRecordings(skipped="no real recordings (../shared/data/real)")
    found = []
    for r in rows:
        name = save_pair(r, out / "real" / (r["file"].split(".")[0] + ".png"))
        ratios: dict[str, float] = {k: round(r[k], 3) for k in ("face_sharpness_ratio",
                                                                "rest_sharpness_ratio") if k in r}
        found.append(RealRecording(file=r["file"], what=r["what"], blocks=r["blocks"], image=str(name),
                                   **ratios))
    return RealRecordings(recordings=found)
