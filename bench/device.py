"""Device compute per second of events, one core: voxel grids, sensor filter, fronts and rear.

    .venv/bin/python bench/device.py [--scene DIR] [--blocks 7] [--base models/base-small.safetensors]

Exports the base at 240x180 with the default split (2,2) and codec (fp16), reads a held-out
`fast` scene (simulated into a temporary directory when --scene is not given: seed 9002, 2 s)
and times, per block of 10 windows, the device's work in the order the device does it:
voxel grids of the 10 windows, the sensor filter on the 50-bin volume (default variant),
10 fronts and 1 rear (onnxruntime and numba single-threaded). The middle runs in-process and is
not counted. Prints the median over --blocks blocks and the compute per second of events
(sum of the medians / the block's median event time span), for each device-side variant
(the default export; its rear with the upsample-conv decoder not folded, i.e. before
toolkit/models/fold.py; int8 QDQ front and rear) measured in this process, with its
reconstruction error against the default graphs.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from _timing import cpu  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def quantize_int8(src: Path, dst: Path, feeds: list[dict[str, np.ndarray]]) -> None:
    """Static QDQ S8S8 per-channel quantization (onnxruntime's guidance for CNNs on x86)."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter(feeds)

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self.it, None)

    quantize_static(str(src), str(dst), Reader(), quant_format=QuantFormat.QDQ,
                    activation_type=QuantType.QInt8, weight_type=QuantType.QInt8, per_channel=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", type=Path, default=None)
    ap.add_argument("--blocks", type=int, default=7)
    ap.add_argument("--base", type=Path, default=REPO / "models" / "base-small.safetensors")
    args = ap.parse_args()
    import logging

    logging.getLogger().setLevel(logging.ERROR)  # onnxruntime.quantization's advice lines

    from export.bundle import ExportSettings, export_bundles
    from runtime.bundle import load_bundle
    from runtime.device.blocks import BlockSpec, BlockStep
    from runtime.device.filter import default_filter
    from runtime.device.voxel import events_to_voxel, normalize_voxel
    from runtime.device.windows import iter_blocks
    from runtime.io import open_events
    from runtime.split_runtime import DeviceRuntime, LocalMiddle, PartSession
    from toolkit.models.checkpoint import load_checkpoint

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        scene = args.scene
        if scene is None:
            scene = tmp / "fast"
            subprocess.run([sys.executable, "-m", "toolkit.cli", "simulate", str(scene), "--preset",
                            "fast", "--seed", "9002", "--duration", "2", "--no-txt"], cwd=REPO,
                           check=True, capture_output=True)
        src = open_events(scene)
        w, h = src.sensor_size
        model = load_checkpoint(args.base)[0].eval()
        spec = BlockSpec(sensor_filter=default_filter())  # what the device runs
        step = BlockStep(spec, w, h)
        every = list(iter_blocks(step.windows(src.chunks()), spec.unroll))
        # blocks spread over the whole recording: its event rate, not its first half second's
        pick = np.linspace(0, len(every) - 1, args.blocks + 1).round().astype(int)
        blocks = [every[i] for i in pick]
        calib = np.concatenate([step(b) for b in blocks[:1]])
        dev, srv = export_bundles(model, tmp / "dev", tmp / "srv",
                                  ExportSettings(width=w, height=h), calibration=calib)
        rt = DeviceRuntime(load_bundle(dev))
        middle = LocalMiddle(load_bundle(srv))
        blocks = blocks[1:]
        b = spec.num_bins

        def naive_volume(windows: list[np.ndarray]) -> np.ndarray:
            # before: a grid allocated per window, normalised over the whole grid, concatenated
            return np.concatenate([normalize_voxel(events_to_voxel(x, b, w, h, normalize=False))
                                   for x in windows])

        unfolded, _ = export_bundles(model, tmp / "dev-unfolded", tmp / "srv-unfolded",
                                     ExportSettings(width=w, height=h, fold_decoders=False),
                                     calibration=calib)
        sessions = {"fp32": (rt.front, rt.rear),
                    "fp32, rear not folded": (rt.front, DeviceRuntime(load_bundle(unfolded)).rear)}
        fronts = [{"voxel": rt.prepare(v)} for v in step(blocks[0])]
        q_front, q_rear = tmp / "front-int8.onnx", tmp / "rear-int8.onnx"
        quantize_int8(rt.front.path, q_front, fronts)
        fo, _ = rt.front.run(fronts[0], {})
        mids = [{"middle_out": middle.run_block([rt.front.run(f, {})[0]["front_out"] for f in fronts],
                                                False)[0], "skip.head": fo["skip.head"]}]
        quantize_int8(rt.rear.path, q_rear, mids)
        sessions["int8 QDQ"] = (PartSession(q_front), PartSession(q_rear))

        med = statistics.median
        spans = [(int(bl[-1]["t"][-1]) - int(bl[0]["t"][0])) / 1e6 for bl in blocks]
        n_ev = med([sum(len(x) for x in bl) for bl in blocks])
        span = med(spans)
        print(f"{cpu()}; onnxruntime and numba 1 thread")
        print(f"{scene.name}: {w}x{h}, block = 10 windows = {n_ev:,.0f} events over "
              f"{span * 1e3:.1f} ms ({n_ev / span / 1e6:.2f} Mev/s); median of {len(blocks)} "
              f"blocks spread over the recording")
        keys = ("naive voxel", "voxel", "filter", *(f"front {s}" for s in sessions),
                *(f"rear {s}" for s in sessions))
        t: dict[str, list[float]] = {k: [] for k in keys}
        err: dict[str, list[float]] = {s: [] for s in sessions}
        for bl in blocks:
            t0 = time.perf_counter()
            naive_volume(bl)
            t1 = time.perf_counter()
            vol = step.volume(bl)
            t2 = time.perf_counter()
            vox = step.from_volume(vol)
            t3 = time.perf_counter()
            t["naive voxel"].append(t1 - t0)
            t["voxel"].append(t2 - t1)
            t["filter"].append(t3 - t2)
            images = {}
            for name, (front, rear) in sessions.items():
                t0 = time.perf_counter()
                wires, skip = [], {}
                for v in vox:
                    fo, _ = front.run({"voxel": rt.prepare(v)}, {})
                    wires.append(fo["front_out"])
                    skip = {k: fo[k] for k in rt.skip_names}
                t1 = time.perf_counter()
                mid = middle.run_block(wires, False)
                t2 = time.perf_counter()
                ro, _ = rear.run({"middle_out": mid[-1], **skip}, {})
                t3 = time.perf_counter()
                t[f"front {name}"].append(t1 - t0)
                t[f"rear {name}"].append(t3 - t2)
                images[name] = rt.crop(ro["image"])
            for name in sessions:
                err[name].append(float(np.abs(images[name] - images["fp32"]).mean()))
        m = {k: med(v) for k, v in t.items()}
        print(f"  voxel grids (10 windows)   {m['voxel'] * 1e3:7.2f} ms   (one grid per window, "
              f"normalised whole: {m['naive voxel'] * 1e3:.2f} ms, "
              f"{m['naive voxel'] / m['voxel']:.1f}x)")
        print(f"  sensor filter              {m['filter'] * 1e3:7.2f} ms")
        for name in sessions:
            total = m["voxel"] + m["filter"] + m[f"front {name}"] + m[f"rear {name}"]
            print(f"  {name:21s} 10 x front {m[f'front {name}'] * 1e3:7.2f} ms, 1 x rear "
                  f"{m[f'rear {name}'] * 1e3:6.2f} ms -> device {total * 1e3:6.1f} ms per block = "
                  f"{total / span:.2f} s per second of events (image MAE vs fp32 "
                  f"{med(err[name]):.4f})")


if __name__ == "__main__":
    main()
