"""One localization query, end to end: how long it takes, what it costs the device, how well it
localizes, for each way of cutting the query's block.

    .venv/bin/python bench/query.py [--work DIR] [--duration 12] [--seed 9450]
                                    [--configs 10x1,5x1,3x1,2x1,1x1,5x2,3x3,2x5] [--continuous]
                                    [--latency 10x1,2x1,10x1-int8,2x1-int8] [--queries 60]
                                    [--levers] [--sensor-filter] [--server-threads 1,2]

The configuration table of README.md (the four ways to run evtool, on one room):

    .venv/bin/python bench/query.py --presets room --configs 2x1 --queries 40 --server-threads 1 \
        --latency 2x1-server,2x1,2x1-int8,10x1-filter,2x1-local,2x1-local-lines

A query is what the device does when the user asks for a pose: it takes the last events it
holds (a ring buffer: the query's block is the last ``U·n`` events before the instant), cuts
them into ``U`` windows of ``n`` events, and reconstructs the block from fresh recurrent state
(the paper's protocol), then sends the image's SIFT features to the server's localizer. A
configuration ``UxK`` is ``U`` windows of ``K`` times E2VID's window (``0.35·W·H`` events,
15,120 at 240x180); ``10x1`` is today's block. Flags after dashes: ``int8`` (the server's
middle in int8), ``server`` (no protection: the whole network on the server, a ``k = j = 0``
bundle), ``local`` (everything on the device: the middle on the device's core, the server only
localizes), ``lines`` (line queries), ``filter`` (the default sensor filter on the device).

1. **Scenes**: held-out `room` and `fast` scenes (``--seed``, ``--duration`` s, simulated into
   ``--work`` unless there already). Each is mapped as ``evtool eval table`` maps it, in the
   table's own cache (``WORK/table``: ``evtool eval table WORK/room --tables b --work WORK/table``
   gives the events row on the very same maps): today's references (blocks of 10 windows
   through the base network, the background-activity filter as ``auto`` decides), 3 seeded map
   draws. The maps are the server's and do not change with the query's configuration.
2. **Accuracy** (in this process, torch, 2 threads): each configuration's image at the table's
   query instants (the end of every non-overlapping block of 10 windows after the map's part;
   an instant whose longest block would reach into the map's part is left out), localized
   against each map draw and scored as the table scores a cell: accuracy at 0.1 m / 5° with
   its 95% interval (hierarchical bootstrap over draws and queries), the median errors. The
   ``10x1`` images are the table's query images (``max_abs_diff_to_table_images``: 0 when they
   are), so its cell is the table's. ``--continuous`` adds the
   other protocol: the network's state carried over every earlier window of the stream (the
   image the network holds at the instant), which needs the device (and the server's middle)
   to run every window all the time.
3. **Latency** (``--latency`` configurations, on the real path): the bundles exported with the
   configuration's windows, the map in the server bundle, ``evtool serve`` in a subprocess on
   core 1 (1 onnxruntime thread), and the device in a subprocess on core 0 that imports no
   torch: voxel grids (and the sensor filter with ``--sensor-filter``), fronts, the middle over
   HTTP in block mode, rear, SIFT, the localizer over HTTP. Per query: the wall time of every
   phase, the device's CPU time, and the pose, scored against map draw 0 (the server's). Then
   again with the server on both cores (2 threads): the phases run one after another, so the
   device's core is idle while the server computes. Prints p50 / p95 over the queries and the
   device's share of one core at 1, 2 and 5 queries a second (CPU time per query × rate, the
   time it waits on the server left out) and the rate one query after another keeps up with
   (1000 / p50 ms).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
BASE = REPO / "models" / "base-small.safetensors"
TOKEN = "bench-query-" + "0" * 16


FLAGS = ("int8", "server", "local", "lines", "filter", "ctx10")


@dataclass(frozen=True)
class Config:
    """``unroll`` windows of ``scale`` times E2VID's window size, then flags after dashes:
    ``int8`` (the server's middle in int8, calibrated on the map's part of the recording),
    ``server`` (no protection: the whole network on the server, a ``k = j = 0`` bundle),
    ``local`` (everything on the device, ``--transport local``: the middle on the device's core,
    the server only localizes), ``lines`` (line queries), ``filter`` (the default sensor filter),
    ``ctx10`` (the filter over the last 10 windows, the network on the last ``unroll``).
    """

    unroll: int
    scale: float
    precision: str = "fp32"
    where: str = "split"  # split (the paper), server (no protection), local (all on the device)
    query: str = "points"
    sensor_filter: bool = False
    context: int | None = None  # the filter runs over this many windows, the network the last unroll

    @classmethod
    def parse(cls, text: str) -> Config:
        shape, *flags = text.lower().split("-")
        bad = [f for f in flags if f not in FLAGS]
        if bad or ("server" in flags and "local" in flags):
            raise SystemExit(f"bad configuration {text!r}: flags are {', '.join(FLAGS)} "
                             f"(server and local exclude each other)")
        u, k = shape.split("x")
        where = "server" if "server" in flags else "local" if "local" in flags else "split"
        return cls(int(u), float(k), "int8" if "int8" in flags else "fp32", where,
                   "lines" if "lines" in flags else "points", "filter" in flags or "ctx10" in flags,
                   10 if "ctx10" in flags else None)

    @property
    def name(self) -> str:
        flags = [f for f, on in (("int8", self.precision == "int8"), ("server", self.where == "server"),
                                 ("local", self.where == "local"), ("lines", self.query == "lines"),
                                 ("filter", self.sensor_filter and self.context is None),
                                 ("ctx10", self.context is not None)) if on]
        return "-".join([f"{self.unroll}x{self.scale:g}", *flags])

    @property
    def bundle_name(self) -> str:  # what the exported bundles depend on
        return "-".join([f"{self.unroll}x{self.scale:g}", *(["int8"] if self.precision == "int8" else []),
                         *(["server"] if self.where == "server" else [])])

    def window_events(self, n0: int) -> int:
        return int(round(self.scale * n0))

    def block_events(self, n0: int) -> int:  # the events a query holds (the filter's context too)
        return max(self.unroll, self.context or 0) * self.window_events(n0)


def query_ends(table_ends: list[int], first_query_event: int, longest: int, limit: int | None
               ) -> list[int]:
    """Query instants as event indices (exclusive ends): the table's (``Scene.table_ends``),
    each with the longest block of the run wholly after ``first_query_event``."""
    ends = [e for e in table_ends if e - longest >= first_query_event]
    return ends if limit is None else ends[:limit]


def block_windows(events: np.ndarray, end: int, cfg: Config, n0: int) -> list[np.ndarray]:
    """The query's block: the last ``U·n`` events before ``end``, as ``U`` windows (views)."""
    n = cfg.window_events(n0)
    start = end - cfg.unroll * n
    return [events[start + i * n:start + (i + 1) * n] for i in range(cfg.unroll)]


def score(rows: list[dict[str, Any]]) -> dict[str, Any]:
    from toolkit.eval.protocol import PROTOCOL

    te = np.array([r["t_err_m"] for r in rows])
    re = np.array([r["r_err_deg"] for r in rows])
    return {"queries": len(rows), "accuracy": PROTOCOL.accuracy(te, re),
            "t_med_m": float(np.median(te)), "r_med_deg": float(np.median(re))}


# --- the device, in its own process (no torch) -------------------------------------------------

def device_main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bundle", type=Path, required=True)
    ap.add_argument("--events", type=Path, required=True)
    ap.add_argument("--ends", required=True)
    ap.add_argument("--unroll", type=int, required=True)
    ap.add_argument("--window-events", type=int, required=True)
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--core", type=int, default=0)
    ap.add_argument("--sensor-filter", action="store_true")
    ap.add_argument("--local", type=Path, default=None, help="Run this server bundle's middle here.")
    ap.add_argument("--lines", action="store_true")
    ap.add_argument("--context", type=int, default=None, help="windows the filter sees")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    os.sched_setaffinity(0, {a.core})
    from runtime.bundle import load_bundle
    from runtime.device.blocks import BlockSpec, BlockStep
    from runtime.device.client import BlockMiddle, KServeClient, check_server
    from runtime.device.query_lines import line_query
    from runtime.features import extract_sift
    from runtime.io import read_events
    from runtime.split_runtime import DeviceRuntime, LocalMiddle

    assert "torch" not in sys.modules
    dev = load_bundle(a.bundle, kind="device")
    rt = DeviceRuntime(dev, 1)
    w, h = dev.sensor_size
    spec = BlockSpec.from_manifest(dev.manifest, True if a.sensor_filter else None, dev.root)
    step = BlockStep(spec, w, h, dev.watermark())
    assert spec.unroll == a.unroll and spec.window.num_events == a.window_events
    events = read_events(a.events).events
    ends = [int(x) for x in a.ends.split(",")]
    cfg = Config(a.unroll, 1.0)
    rows = []
    with KServeClient(f"http://127.0.0.1:{a.port}", TOKEN) as client:
        client.wait_ready(120)
        middle: BlockMiddle | LocalMiddle
        if a.local is None:
            check_server(client, dev)
            middle = BlockMiddle(client)
        else:
            middle = LocalMiddle(load_bundle(a.local, kind="server"), 1)
        for i, end in enumerate([ends[0], *ends]):  # the first query twice: warm-up, not counted
            c0, t0 = time.process_time(), time.perf_counter()
            if a.context is None:
                vox = step(block_windows(events, end, cfg, a.window_events))
            else:  # the filter over the context, the network on the query's last windows
                vox = step(block_windows(events, end, Config(a.context, 1.0), a.window_events))[-a.unroll:]
            t1 = time.perf_counter()
            wires, skips = rt.fronts(vox)
            t2 = time.perf_counter()
            c2 = time.process_time()
            outs = middle.run_block(wires, rt.rear_every_window)
            t3 = time.perf_counter()
            c3 = time.process_time()
            image = rt.rears(outs, skips)
            t4 = time.perf_counter()
            kp, desc = extract_sift(image)
            t5 = time.perf_counter()
            c5 = time.process_time()
            if a.lines:
                lines, ldesc = line_query(kp, desc)
                out, _ = client.infer("localizer", {"lines": lines, "descriptors": ldesc})
            else:
                out, _ = client.infer("localizer", {"keypoints": kp, "descriptors": desc})
            t6, c6 = time.perf_counter(), time.process_time()
            if i == 0:
                continue
            rows.append({"end": end, "t_us": int(events["t"][end - 1]),
                         "status": int(out["status"][0]), "qvec": out["qvec"].tolist(),
                         "tvec": out["tvec"].tolist(), "keypoints": len(kp),
                         "ms": {"voxel": 1e3 * (t1 - t0), "fronts": 1e3 * (t2 - t1),
                                "middle": 1e3 * (t3 - t2), "rear": 1e3 * (t4 - t3),
                                "sift": 1e3 * (t5 - t4), "localizer": 1e3 * (t6 - t5),
                                "total": 1e3 * (t6 - t0)},
                         "device_cpu_ms": 1e3 * (c6 - c0),
                         # CPU spent waiting on the server (the middle's only when it is there)
                         "device_cpu_waiting_ms": 1e3 * ((c3 - c2 if a.local is None else 0.0)
                                                         + (c6 - c5))})
    a.out.write_text(json.dumps(rows))


def levers_main(argv: list[str]) -> None:
    """onnxruntime levers on one core (core 0), per run and per session load: graph
    optimisation levels, intra-op threads, a saved optimised model, the middle's precision (its
    speed, and its image against the fp32 middle's on held-out blocks, next to the constant
    image's error)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", type=Path, required=True)
    ap.add_argument("--server", type=Path, required=True)
    ap.add_argument("--server-int8", type=Path, required=True)
    ap.add_argument("--events", type=Path, required=True)
    ap.add_argument("--first-event", type=int, required=True)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    os.sched_setaffinity(0, {0})
    import tempfile

    import onnxruntime as ort

    from export.quantize import spaced_blocks
    from runtime.bundle import load_bundle
    from runtime.device.blocks import BlockSpec, BlockStep
    from runtime.io import read_events
    from runtime.split_runtime import DeviceRuntime, LocalMiddle

    types = {"tensor(float)": np.float32, "tensor(float16)": np.float16}
    rng = np.random.default_rng(0)
    level = ort.GraphOptimizationLevel

    def session(path: Path, threads: int = 1, opt: Any = level.ORT_ENABLE_ALL,
                save: Path | None = None) -> ort.InferenceSession:
        o = ort.SessionOptions()
        o.intra_op_num_threads, o.inter_op_num_threads = threads, 1
        o.graph_optimization_level = opt
        o.log_severity_level = 3
        if save is not None:
            o.optimized_model_filepath = str(save)
        return ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])

    def ms(sess: ort.InferenceSession, n: int = 15) -> float:
        feeds = {}
        for i in sess.get_inputs():
            x = rng.normal(0, 1, tuple(d if isinstance(d, int) else 1 for d in i.shape))
            if i.name == "voxel":
                x[rng.random(x.shape) > 0.2] = 0
            feeds[i.name] = x.astype(types[i.type])
        sess.run(None, feeds)
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            sess.run(None, feeds)
            times.append(time.perf_counter() - t0)
        return round(1e3 * float(np.median(times)), 2)

    def load_ms(path: Path, **kw: Any) -> float:
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            session(path, **kw)
            times.append(time.perf_counter() - t0)
        return round(1e3 * float(np.median(times)), 1)

    front, rear = a.device / "front.onnx", a.device / "rear.onnx"
    mid, mid8 = a.server / "middle.onnx", a.server_int8 / "middle.onnx"
    out: dict[str, Any] = {}
    for name, opt in (("basic", level.ORT_ENABLE_BASIC), ("extended", level.ORT_ENABLE_EXTENDED),
                      ("all (default)", level.ORT_ENABLE_ALL)):
        out[f"graph optimisation {name}"] = {"front": ms(session(front, opt=opt)),
                                             "rear": ms(session(rear, opt=opt)),
                                             "middle": ms(session(mid, opt=opt), 8)}
    out["2 intra-op threads on the one core"] = {"front": ms(session(front, threads=2)),
                                                 "rear": ms(session(rear, threads=2))}
    out["middle fp32 / int8, 1 thread"] = {"fp32": ms(session(mid), 8), "int8": ms(session(mid8), 8)}
    with tempfile.TemporaryDirectory() as d:
        saved = {p.stem: Path(d) / f"{p.stem}.ort" for p in (front, rear)}
        for p in (front, rear):
            session(p, save=saved[p.stem])
        out["session load ms (front + rear)"] = {
            "from .onnx": round(load_ms(front) + load_ms(rear), 1),
            "saved optimised .ort": round(load_ms(saved["front"], opt=level.ORT_DISABLE_ALL)
                                          + load_ms(saved["rear"], opt=level.ORT_DISABLE_ALL), 1),
            "saved .ort per run": {"front": ms(session(saved["front"], opt=level.ORT_DISABLE_ALL)),
                                   "rear": ms(session(saved["rear"], opt=level.ORT_DISABLE_ALL))}}
    # what the int8 middle does to the image: held-out blocks (the query part) through both
    dev = load_bundle(a.device, kind="device")
    rt = DeviceRuntime(dev)
    step = BlockStep(BlockSpec.from_manifest(dev.manifest), *dev.sensor_size)
    blocks = spaced_blocks(list(step.windows([read_events(a.events).events[a.first_event:]])), step)
    m32 = LocalMiddle(load_bundle(a.server, kind="server"))
    m8 = LocalMiddle(load_bundle(a.server_int8, kind="server"))
    err, const = [], []
    for b in blocks:
        ref = rt.reconstruct_block(b, m32)
        err.append(float(np.abs(rt.reconstruct_block(b, m8) - ref).mean()))
        const.append(float(np.abs(ref - ref.mean()).mean()))
    out["int8 middle image vs fp32"] = {"blocks": len(blocks), "mae": round(float(np.mean(err)), 4),
                                        "constant image mae": round(float(np.mean(const)), 4)}
    a.out.write_text(json.dumps(out))


# --- the bench -----------------------------------------------------------------------------------

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


class Scene:
    """A held-out scene, the maps ``evtool eval table`` builds of it, its events and query instants.

    The maps and the scoring are the table's (:class:`toolkit.eval.table.TableRunner`, cached in
    ``WORK/table``: ``evtool eval table SCENE --tables b --work WORK/table`` reuses them): the
    events row's reference images, its :data:`~toolkit.eval.table.DEFAULT_MAP_DRAWS` seeded map
    draws, the background-activity filter ``auto`` decides on the scene, and the table's query
    instants (one per non-overlapping block of 10 windows after the map's part). The latency
    queries go to draw 0, the server's map."""

    def __init__(self, work: Path, preset: str, seed: int, duration: float, base: Any) -> None:
        from runtime.device.blocks import BlockSpec
        from runtime.device.denoise import denoise_chunks
        from runtime.device.windows import WindowSpec
        from runtime.io import read_events
        from runtime.io.scene import load_scene
        from toolkit.eval.protocol import PROTOCOL
        from toolkit.eval.reference_map import denoised_spec
        from toolkit.eval.table import Network, TableRunner
        from toolkit.simulator import preset_config, simulate_scene

        self.preset = preset
        self.root = work / preset
        if not (self.root / "scene.yaml").is_file():
            simulate_scene(self.root, preset_config(preset, duration_s=duration, seed=seed), txt=False)
        self.scene = load_scene(self.root)
        raw = read_events(self.root).events
        self.spec = denoised_spec(None, base.cfg.num_bins, None, self.root) or BlockSpec(
            num_bins=base.cfg.num_bins)
        # the table's windows are cut from the filtered stream: so are the queries' blocks here
        self.events = raw if self.spec.denoise_us is None else np.concatenate(list(denoise_chunks(
            [raw], self.scene.width, self.scene.height, self.spec.denoise_us)))
        self.n0 = int(WindowSpec().resolved(self.scene.width, self.scene.height).num_events or 0)
        self.runner = TableRunner(work / "table", Network(base))
        ref, qry, ref_key, _ = self.runner.images(self.root, "none")
        self.maps = [self.runner.aligned_map(self.root, ref, ref_key, d)
                     for d in range(self.runner.map_draws)]
        self.amap = self.maps[0]
        # the table's query blocks: non-overlapping blocks of `unroll` windows, the first one
        # the first window after the map's part (t_cut on the unfiltered events, as the table)
        t = self.events["t"]
        t_cut = raw["t"][0] + PROTOCOL.reference_fraction * (raw["t"][-1] - raw["t"][0])
        u, n0 = self.spec.unroll, self.n0
        first_q = next(i for i in range(0, len(t), n0) if t[i] > t_cut) // n0
        self.first_query_event = first_q * n0
        self.table_ends = list(range((first_q + u) * n0, len(t) + 1, u * n0))[:len(qry.times_us)]
        got = [int(t[e - 1]) for e in self.table_ends]
        if got != list(qry.times_us):  # the instants must be the table's, or nothing compares
            raise SystemExit(f"{preset}: query instants differ from the table's ({got[:3]} vs "
                             f"{qry.times_us[:3]})")
        self.table_queries = qry

    def describe_maps(self) -> str:
        return "; ".join(f"draw {i}: {m.info.num_registered}/{m.info.num_images} registered, "
                         f"cameras {np.median(m.camera_t_err):.3f} m off (median)"
                         for i, m in enumerate(self.maps))

    def row(self, t_us: int, ok: bool, qvec: Any, tvec: Any) -> dict[str, Any]:
        r_gt, c_gt = self.scene.pose_at(t_us)
        if not ok:
            return {"t_err_m": float("inf"), "r_err_deg": float("inf")}
        t_err, r_err, _ = self.amap.errors(np.asarray(qvec), np.asarray(tvec), r_gt, c_gt)
        return {"t_err_m": t_err, "r_err_deg": r_err}

    def score_images(self, name: str, ends: list[int], images: list[np.ndarray]) -> dict[str, Any]:
        """Images at the query instants ``ends`` scored as the table scores a cell: against every
        map draw, accuracy with its hierarchical-bootstrap 95% interval."""
        from toolkit.eval.localize import score_queries
        from toolkit.eval.reference_map import Images
        from toolkit.eval.table import Cell

        t = self.events["t"]
        qry = Images([f"query_{e:09d}" for e in ends], [int(t[e - 1]) for e in ends], images)
        cell = Cell(name, self.preset, [self.root.name],
                    [[score_queries(m, self.root, qry)["queries"] for m in self.maps]])
        s = cell.summary()
        return {"queries": s["num_queries"], "draws": s["num_draws"],
                "accuracy": round(s["accuracy"], 3),
                "accuracy_95": [round(v, 3) for v in s["accuracy_95"]],
                "draw_accuracy": [round(v, 3) for v in s["draw_accuracy"]],
                "t_med_m": round(s["t_err_median_m"], 4), "r_med_deg": round(s["r_err_median_deg"], 2)}


def accuracy(sc: Scene, base: Any, configs: list[Config], ends: list[int], continuous: bool
             ) -> dict[str, dict[str, Any]]:
    import dataclasses

    import torch

    from runtime.device.blocks import BlockStep
    from runtime.device.windows import WindowSpec

    out: dict[str, dict[str, Any]] = {}
    h, w, n0 = sc.scene.height, sc.scene.width, sc.n0
    for cfg in configs:
        spec = dataclasses.replace(sc.spec, window=WindowSpec(num_events=cfg.window_events(n0)),
                                   unroll=cfg.unroll, denoise_us=None)  # the events are filtered
        step = BlockStep(spec, w, h)
        t0 = time.perf_counter()
        images = [base.reconstruct_block(torch.from_numpy(step(block_windows(sc.events, e, cfg, n0)))
                                         ).numpy() for e in ends]
        seconds = time.perf_counter() - t0
        out[cfg.name] = sc.score_images(cfg.name, ends, images)
        if cfg.unroll == sc.spec.unroll and cfg.scale == 1:  # the table's own query images
            same = {tq: img for tq, img in zip(sc.table_queries.times_us, sc.table_queries.images,
                                               strict=True)}
            t = sc.events["t"]
            out[cfg.name]["max_abs_diff_to_table_images"] = float(max(
                np.abs(img - same[int(t[e - 1])]).max() for e, img in zip(ends, images, strict=True)))
        out[cfg.name]["seconds"] = round(seconds, 1)
        print(f"  {sc.preset} {cfg.name}: {json.dumps(out[cfg.name])}", flush=True)
    if continuous:  # the state of every earlier window: run the whole stream
        from toolkit.models.e2vid import Padding

        step = BlockStep(dataclasses.replace(sc.spec, denoise_us=None), w, h)
        pad = Padding.for_size(w, h, base.cfg.pad_multiple)
        want = {e // n0 - 1: e for e in ends}  # window index -> query end
        states = None
        images_at: dict[int, np.ndarray] = {}
        t0 = time.perf_counter()
        with torch.no_grad():
            for k in range(max(want) + 1):
                vox = torch.from_numpy(step([sc.events[k * n0:(k + 1) * n0]]))
                img, st = base(pad.pad(vox), states)
                states = list(st)
                if k in want:
                    images_at[want[k]] = pad.crop(img)[0, 0].numpy()
        out["continuous"] = {**sc.score_images("continuous", ends, [images_at[e] for e in ends]),
                             "windows_run": max(want) + 1, "seconds": round(time.perf_counter() - t0, 1)}
        print(f"  {sc.preset} continuous: {json.dumps(out['continuous'])}", flush=True)
    return out


def latency(sc: Scene, base: Any, cfg: Config, ends: list[int], n0: int, work: Path,
            server_cores: str, server_threads: int, sensor_filter: bool) -> dict[str, Any]:
    from export.bundle import ExportSettings, export_bundles
    from export.quantize import spaced_blocks
    from runtime.device.blocks import BlockSpec, BlockStep
    from runtime.device.windows import WindowSpec
    from toolkit.choices import DEFAULT_SPLIT

    n = cfg.window_events(n0)
    dev, srv = work / f"bundle-{cfg.bundle_name}-device", work / f"bundle-{cfg.bundle_name}-server"
    if sc.spec.denoise_us is not None:
        raise SystemExit(f"{sc.preset}: the background-activity filter is on here (auto); the "
                         "latency device reads the unfiltered events: time a scene where it is off")
    stamp = {"scene": sc.preset, "map": sc.amap.root.name}  # the map draw the server holds
    if not (dev / "manifest.json").is_file() or not (srv / "map").is_dir() \
            or json.loads((srv / "map" / "scene.json").read_text() if (srv / "map" / "scene.json").is_file()
                          else "{}") != stamp:
        spec = BlockSpec(window=WindowSpec(num_events=n), unroll=cfg.unroll)
        calibration = None
        if cfg.precision == "int8":  # the user's recording of the room: here the map's part
            step = BlockStep(spec, sc.scene.width, sc.scene.height)
            calibration = spaced_blocks(list(step.windows([sc.events[:sc.first_query_event]])), step)
        export_bundles(base, dev, srv, ExportSettings(
            width=sc.scene.width, height=sc.scene.height, blocks=spec,
            middle_precision=cfg.precision, split=(0, 0) if cfg.where == "server" else DEFAULT_SPLIT),
            overwrite=True, middle_calibration=calibration)
        shutil.rmtree(srv / "map", ignore_errors=True)
        shutil.copytree(sc.amap.root, srv / "map")
        (srv / "map" / "scene.json").write_text(json.dumps(stamp))
    port = free_port()
    env = {**os.environ, "EVTOOL_TOKENS": TOKEN, "OMP_NUM_THREADS": str(server_threads)}
    proc = subprocess.Popen(["taskset", "-c", server_cores, sys.executable, "-m", "toolkit.cli", "serve",
                             str(srv), "--port", str(port), "--threads", str(server_threads)],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    out = work / f"latency-{sc.preset}-{cfg.name}-{server_threads}{'-filter' if sensor_filter else ''}.json"
    if cfg.where == "local" and server_threads > 1:
        return {"skipped": "the middle runs on the device: the server's cores do not matter"}
    try:
        cmd = [sys.executable, __file__, "_device", "--bundle", str(dev), "--events", str(sc.root),
               "--ends", ",".join(map(str, ends)), "--unroll", str(cfg.unroll), "--window-events",
               str(n), "--port", str(port), "--out", str(out)]
        if sensor_filter or cfg.sensor_filter:
            cmd.append("--sensor-filter")
        if cfg.where == "local":
            cmd += ["--local", str(srv)]
        if cfg.query == "lines":
            cmd.append("--lines")
        if cfg.context is not None:
            cmd += ["--context", str(cfg.context)]
        denv = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
        subprocess.run(cmd, check=True, env=denv, cwd=REPO)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    rows = json.loads(out.read_text())
    scored = score([sc.row(r["t_us"], r["status"] == 0, r["qvec"], r["tvec"]) for r in rows])
    phases = {k: round(percentile([r["ms"][k] for r in rows], 50), 1) for k in rows[0]["ms"]}
    cpu = [r["device_cpu_ms"] - r["device_cpu_waiting_ms"] for r in rows]
    total = [r["ms"]["total"] for r in rows]
    cpu50 = percentile(cpu, 50)
    # the device's share of its core at a query rate; one query after another keeps up with
    # 1000 / p50 queries a second (more need queries in flight together: the device is idle
    # while the server computes)
    duty = {f"{rate}/s": f"{cpu50 * rate / 10:.0f}%" for rate in (1, 2, 5)}
    return {**scored, "p50_ms": round(percentile(total, 50), 1), "p95_ms": round(percentile(total, 95), 1),
            "phases_p50_ms": phases, "device_cpu_ms_p50": round(cpu50, 1),
            "device_cpu_waiting_ms_p50": round(percentile([r["device_cpu_waiting_ms"] for r in rows], 50), 1),
            "device_share_of_one_core": duty,
            "queries_per_s_one_at_a_time": round(1e3 / percentile(total, 50), 1)}


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "_device":
        device_main(sys.argv[2:])
        return
    if len(sys.argv) > 1 and sys.argv[1] == "_levers":
        levers_main(sys.argv[2:])
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench-query"))
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--seed", type=int, default=9450)
    ap.add_argument("--presets", default="room,fast")
    ap.add_argument("--configs", default="10x1,5x1,3x1,2x1,1x1,5x2,3x3,2x5")
    ap.add_argument("--continuous", action="store_true")
    ap.add_argument("--latency", default="10x1,2x1,10x1-int8,2x1-int8")
    ap.add_argument("--sensor-filter", action="store_true", help="The filter on the latency queries.")
    ap.add_argument("--queries", type=int, default=None, help="At most this many per scene.")
    ap.add_argument("--server-threads", type=lambda v: [int(x) for x in v.split(",")], default=[1, 2],
                    help="1: the server on the other core; 2: on both (default 1,2).")
    ap.add_argument("--levers", action="store_true",
                    help="Also time onnxruntime's levers on one core (needs an fp32 and an int8 "
                    "--latency configuration).")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    import torch
    from _timing import cpu

    from toolkit.models.checkpoint import load_checkpoint

    torch.set_num_threads(2)
    args.work.mkdir(parents=True, exist_ok=True)
    base, _ = load_checkpoint(BASE)
    configs = [Config.parse(c) for c in args.configs.split(",") if c]
    lat = [Config.parse(c) for c in args.latency.split(",") if c]
    report: dict[str, Any] = {"cpu": cpu(), "configs": {}, "latency": {}}
    print(f"CPU: {report['cpu']}", flush=True)
    for preset in args.presets.split(","):
        sc = Scene(args.work, preset, args.seed, args.duration, base)
        n0 = sc.n0
        longest = max(c.block_events(n0) for c in [*configs, *lat])
        ends = query_ends(sc.table_ends, sc.first_query_event, longest, args.queries)
        left = len(sc.table_ends) - len(ends)
        why = f" ({left} left out: a block reaching into the map part, or --queries)" if left else ""
        print(f"{preset}: {len(ends)} of the table's {len(sc.table_ends)} query instants{why}; "
              f"maps {sc.describe_maps()}", flush=True)
        report["maps"] = report.get("maps", {}) | {preset: [m.summary() | {"reference_centers": None}
                                                            for m in sc.maps]}
        report["configs"][preset] = accuracy(sc, base, configs, ends, args.continuous)
        report["latency"][preset] = {}
        for cfg in lat:
            for cores, threads in [(("1", 1), ("0,1", 2))[t - 1] for t in args.server_threads]:
                key = f"{cfg.name} server {threads} core{'s' if threads > 1 else ''}"
                res = latency(sc, base, cfg, ends, n0, args.work, cores, threads, args.sensor_filter)
                report["latency"][preset][key] = res
                print(f"  {preset} {key}: {json.dumps(res)}", flush=True)
    if args.levers:
        fp32 = [c for c in lat if c.precision == "fp32"]
        int8 = [c for c in lat if c.precision == "int8"]
        if fp32 and int8:
            out = args.work / "levers.json"
            subprocess.run([sys.executable, __file__, "_levers", "--device",
                            str(args.work / f"bundle-{fp32[0].name}-device"), "--server",
                            str(args.work / f"bundle-{fp32[0].name}-server"), "--server-int8",
                            str(args.work / f"bundle-{int8[0].name}-server"), "--events",
                            str(sc.root), "--first-event", str(sc.first_query_event), "--out", str(out)],
                           check=True, cwd=REPO)
            report["levers_one_core"] = json.loads(out.read_text())
            print(f"levers: {json.dumps(report['levers_one_core'])}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
