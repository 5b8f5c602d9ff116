"""Split inference cost on onnxruntime, 1 thread, full E2VID size at 240x180.

    .venv/bin/python bench/split.py [--repeat 5] [--base 32]

Times per window: the full network (k = j = 0 middle), the paper's front (head + enc0.conv),
middle and rear (dec2 + pred); per block (front every window, rear once): device time vs
running the full network on the device for the block; bytes on the wire per window for each
codec; and each codec's reconstruction error against fp32 on random voxels.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import onnx
import torch
from _timing import best_of

from export.onnx_export import export_parts
from runtime.split_runtime import PartSession
from toolkit.models.e2vid import E2VIDConfig, E2VIDRecurrent, Padding
from toolkit.models.split import make_split


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--base", type=int, default=32)
    ap.add_argument("--unroll", type=int, default=10)
    args = ap.parse_args()
    torch.manual_seed(0)
    model = E2VIDRecurrent(E2VIDConfig(base_num_channels=args.base)).eval()
    w, h = 240, 180
    pad = Padding.for_size(w, h, model.cfg.pad_multiple)
    rng = np.random.default_rng(0)
    vox = rng.normal(0, 1, (1, 5, pad.padded_height, pad.padded_width)).astype(np.float32)
    vox[rng.random(vox.shape) > 0.15] = 0
    times: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as d:
        sess: dict[str, PartSession] = {}
        for name, (k, j) in (("full", (0, 0)), ("split", (2, 2))):
            parts = export_parts(model, make_split(model, k, j), w, h, codec="fp32")
            for p in ("front", "middle", "rear"):
                path = Path(d) / f"{name}-{p}.onnx"
                onnx.save(parts[p].model, str(path))
                sess[f"{name}-{p}"] = PartSession(path, threads=1)
        s_full = sess["full-middle"]
        times["full"] = best_of(lambda: s_full.run({"front_out": vox}, s_full.zero_states()),
                                args.repeat)
        front, middle, rear = sess["split-front"], sess["split-middle"], sess["split-rear"]
        fo, _ = front.run({"voxel": vox}, front.zero_states())
        mo, _ = middle.run({"front_out": fo["front_out"]}, middle.zero_states())
        feeds_rear = {"middle_out": mo["middle_out"], "skip.head": fo["skip.head"]}
        times["front"] = best_of(lambda: front.run({"voxel": vox}, front.zero_states()), args.repeat)
        times["middle"] = best_of(lambda: middle.run({"front_out": fo["front_out"]},
                                                     middle.zero_states()), args.repeat)
        times["rear"] = best_of(lambda: rear.run(feeds_rear, rear.zero_states()), args.repeat)
        wire = {"up": (int(fo["front_out"].size), 0), "down": (int(mo["middle_out"].size), 0)}
    u = args.unroll
    dev_block = u * times["front"] + times["rear"]
    full_block = u * times["full"]
    print(f"E2VID base {args.base} at {w}x{h} (padded {pad.padded_width}x{pad.padded_height}), "
          f"onnxruntime, 1 thread, best of {args.repeat}")
    for k in ("full", "front", "middle", "rear"):
        print(f"  {k:7s} {times[k] * 1e3:8.1f} ms / window")
    print(f"  device per block ({u} x front + 1 x rear): {dev_block * 1e3:.0f} ms = "
          f"{100 * dev_block / full_block:.1f}% of the full network on the device "
          f"({full_block * 1e3:.0f} ms)")
    for c, b in (("fp32", 4), ("fp16", 2), ("int8", 1)):
        up, down = wire["up"][0] * b / 1e6, wire["down"][0] * b / 1e6
        print(f"  wire {c}: up {up:.2f} MB, down {down:.2f} MB per window")
    # codec error on a block of random voxels (random weights)
    block = rng.normal(0, 1, (u, 5, h, w)).astype(np.float32)
    block[rng.random(block.shape) > 0.15] = 0
    from export.bundle import ExportSettings, export_bundles
    from runtime.bundle import load_bundle
    from runtime.split_runtime import DeviceRuntime, LocalMiddle

    imgs = {}
    with tempfile.TemporaryDirectory() as d:
        for c in ("fp32", "fp16", "int8"):
            dev, srv = export_bundles(model, Path(d) / f"d-{c}", Path(d) / f"s-{c}",
                                      ExportSettings(width=w, height=h, codec=c), calibration=block)
            imgs[c] = DeviceRuntime(load_bundle(dev)).reconstruct_block(
                list(block), LocalMiddle(load_bundle(srv)))
    for c in ("fp16", "int8"):
        e = np.abs(imgs[c] - imgs["fp32"])
        print(f"  {c} vs fp32 image: max |diff| {e.max():.2e}, mean {e.mean():.2e}")


if __name__ == "__main__":
    main()
