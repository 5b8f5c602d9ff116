"""The device pipeline: event stream -> block voxels (:class:`runtime.device.blocks.BlockStep`: windows,
voxel grids, sensor filter, watermark) -> split inference -> one image per block. Numpy +
onnxruntime only.

The event source is a file or any iterable of :data:`~runtime.io.EVENT_DTYPE` chunks (as a
camera SDK delivers them). Window size, bins, unroll and the sensor filter come from the
bundle's manifest (:meth:`BlockSpec.from_manifest`); the filter can be forced on or off.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.bundle import Bundle
from runtime.device.blocks import BlockSpec, BlockStep
from runtime.errors import EvtoolError
from runtime.io import EventSource, open_events
from runtime.split_runtime import DeviceRuntime, Middle


@dataclass(frozen=True)
class BlockImage:
    index: int
    t_start_us: int
    t_end_us: int
    image: np.ndarray  # [H, W] float32 in [0, 1]
    filtered: np.ndarray | None = None  # [H, W] bool: the sensor filter's blend mask, if it ran


def open_for_bundle(path: str | Path, bundle: Bundle, width: int | None = None,
                    height: int | None = None) -> EventSource:
    """Open an event file for a bundle: a file that stores no sensor size (ECD text) takes the
    bundle's; any other size that differs from the bundle's is refused."""
    w, h = bundle.sensor_size
    src = open_events(path, width=width, height=height)
    if not src.size_known and width is None:
        src = open_events(path, width=w, height=h)
    if src.sensor_size != (w, h):
        raise EvtoolError(f"{path}: sensor {src.width}x{src.height}, the bundle was exported "
                          f"for {w}x{h}")
    return src


class Reconstructor:
    """Events in, images out, for one device bundle and one middle (local or remote)."""

    def __init__(self, bundle: Bundle, middle: Middle, *, sensor_filter_on: bool | None = None,
                 threads: int = 1) -> None:
        self.bundle = bundle
        self.runtime = DeviceRuntime(bundle, threads)
        self.middle = middle
        w, h = bundle.sensor_size
        self.step = BlockStep(BlockSpec.from_manifest(bundle.manifest, sensor_filter_on,
                                                       bundle.root), w, h,
                              bundle.watermark())

    def iter_images(self, chunks: Iterable[np.ndarray]) -> Iterator[BlockImage]:
        for blk in self.step.blocks(chunks):
            img = self.runtime.reconstruct_block(blk.voxels, self.middle)
            yield BlockImage(blk.index, blk.t_start_us, blk.t_end_us, img, blk.filtered)

    def iter_file(self, path: str | Path, width: int | None = None, height: int | None = None
                  ) -> Iterator[BlockImage]:
        yield from self.iter_images(open_for_bundle(path, self.bundle, width, height).chunks())


IMAGES_LIST = "images.txt"


def write_images(images: Iterable[BlockImage], out: str | Path) -> int:
    """PNG per block plus ``images.txt`` (``t_end_seconds images/frame_XXXXXXXX.png``).

    Written into a temporary directory that replaces ``out`` only once every image is written:
    a failed run (server gone, bad events) leaves ``out`` as it was."""
    import cv2

    from runtime.outputs import replace_on_success

    with replace_on_success(out, IMAGES_LIST, what="image directory") as tmp:
        (tmp / "images").mkdir()
        lines = []
        for b in images:
            name = f"images/frame_{b.index:08d}.png"
            if not cv2.imwrite(str(tmp / name), np.clip(np.rint(b.image * 255), 0, 255).astype(np.uint8)):
                raise EvtoolError(f"{out}: could not write {name}")
            lines.append(f"{b.t_end_us / 1e6:.6f} {name}")
        (tmp / IMAGES_LIST).write_text("\n".join(lines) + ("\n" if lines else ""))
    return len(lines)
