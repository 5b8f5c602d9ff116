"""The device pipeline: event stream -> windows -> voxels -> (sensor filter) -> split inference
-> one image per block. Numpy + onnxruntime only.

The event source is a file or any iterable of :data:`~runtime.events.EVENT_DTYPE` chunks (as a
camera SDK delivers them). The window size and unroll come from the bundle's manifest
(E2VID's 0.35·W·H events by default); the sensor filter runs on each block's
``[unroll·B, H, W]`` volume when asked (or when the manifest sets it), before the watermark.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.bundle import Bundle
from runtime.events import open_events
from runtime.sensor_filter import FilterConfig, sensor_filter
from runtime.split_runtime import DeviceRuntime, Middle
from runtime.voxel import block_volume, events_to_voxel
from runtime.windows import WindowSpec, iter_blocks, iter_windows


@dataclass(frozen=True)
class BlockImage:
    index: int
    t_start_us: int
    t_end_us: int
    image: np.ndarray  # [H, W] float32 in [0, 1]


def window_spec(bundle: Bundle) -> WindowSpec:
    w = bundle.manifest.get("window") or {}
    if w.get("ms"):
        return WindowSpec(duration_us=int(round(float(w["ms"]) * 1000)))
    if w.get("events"):
        return WindowSpec(num_events=int(w["events"]))
    width, height = bundle.sensor_size
    return WindowSpec().resolved(width, height)


def filter_config(bundle: Bundle, sensor_filter_on: bool | None) -> FilterConfig | None:
    saved = bundle.manifest.get("sensor_filter")
    if sensor_filter_on is False:
        return None
    if saved:
        return FilterConfig(**saved)
    return FilterConfig() if sensor_filter_on else None


class Reconstructor:
    """Events in, images out, for one device bundle and one middle (local or remote)."""

    def __init__(self, bundle: Bundle, middle: Middle, *, sensor_filter_on: bool | None = None,
                 threads: int = 1) -> None:
        self.bundle = bundle
        self.runtime = DeviceRuntime(bundle, threads)
        self.middle = middle
        self.filter = filter_config(bundle, sensor_filter_on)
        self.spec = window_spec(bundle)

    def block_voxels(self, block: list[np.ndarray]) -> list[np.ndarray]:
        w, h = self.bundle.sensor_size
        b = self.bundle.num_bins
        voxels = [events_to_voxel(x, b, w, h) for x in block]
        if self.filter is None:
            return voxels
        vol = sensor_filter(block_volume(voxels), self.filter)
        return [vol[i * b:(i + 1) * b] for i in range(len(voxels))]

    def iter_images(self, chunks: Iterable[np.ndarray]) -> Iterator[BlockImage]:
        wins = iter_windows(chunks, self.spec)
        for i, block in enumerate(iter_blocks(wins, self.bundle.unroll)):
            img = self.runtime.reconstruct_block(self.block_voxels(block), self.middle)
            t0 = int(block[0]["t"][0]) if len(block[0]) else 0
            t1 = int(block[-1]["t"][-1]) if len(block[-1]) else t0
            yield BlockImage(i, t0, t1, img)

    def iter_file(self, path: str | Path) -> Iterator[BlockImage]:
        w, h = self.bundle.sensor_size
        src = open_events(path)
        if src.sensor_size != (w, h):
            from runtime.errors import EvtoolError

            raise EvtoolError(f"{path}: sensor {src.width}x{src.height}, the bundle was exported "
                              f"for {w}x{h}")
        yield from self.iter_images(src.chunks())


def write_images(images: Iterable[BlockImage], out: str | Path) -> int:
    """PNG per block plus ``images.txt`` (``t_end_seconds images/frame_XXXXXXXX.png``)."""
    import cv2

    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    lines = []
    n = 0
    for b in images:
        name = f"images/frame_{b.index:08d}.png"
        cv2.imwrite(str(out / name), np.clip(np.rint(b.image * 255), 0, 255).astype(np.uint8))
        lines.append(f"{b.t_end_us / 1e6:.6f} {name}")
        n += 1
    (out / "images.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
    return n
