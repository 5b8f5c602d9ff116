"""The device pipeline: event stream -> block voxels (:class:`runtime.device.blocks.BlockStep`: windows,
voxel grids, sensor filter, watermark) -> split inference -> one image per block. Numpy +
onnxruntime only.

The event source is a file or any iterable of :data:`~runtime.io.EVENT_DTYPE` chunks (as a
camera SDK delivers them). Window size, bins, unroll and the sensor filter come from the
bundle's manifest (:meth:`BlockSpec.from_manifest`); the filter can be forced on or off.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.bundle import Bundle
from runtime.calibration import Calibration, Undistorter
from runtime.device.blocks import Block, BlockSpec, BlockStep, block_times
from runtime.device.windows import WindowSpec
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
    """Events in, images out, for one device bundle and one middle (local or remote).

    ``unroll`` and ``window_events`` override the bundle's windows per block and events per
    window (a short clip: the network is recurrent, so a block of 2 windows runs the same
    graphs; the server sees only more or fewer windows per block, block mode accepts any count
    up to its limit). Neither needs a re-export. ``network_windows``: only the last this many
    windows of each block go through the network (the block's others are context for the
    sensor filter, whose temporal median needs the block's length)."""

    def __init__(self, bundle: Bundle, middle: Middle, *, sensor_filter_on: bool | None = None,
                 threads: int = 1, unroll: int | None = None, window_events: int | None = None,
                 network_windows: int | None = None) -> None:
        self.bundle = bundle
        self.runtime = DeviceRuntime(bundle, threads)
        self.middle = middle
        w, h = bundle.sensor_size
        spec = BlockSpec.from_manifest(bundle.manifest, sensor_filter_on, bundle.root)
        if unroll is not None:
            spec = dataclasses.replace(spec, unroll=unroll)
        if window_events is not None:
            spec = dataclasses.replace(spec, window=WindowSpec(num_events=window_events))
        self.step = BlockStep(spec, w, h, bundle.watermark())
        if network_windows is not None and not 1 <= network_windows <= spec.unroll:
            raise EvtoolError(f"the network's windows ({network_windows}) must be 1..{spec.unroll}, "
                              f"the block's")
        self.network_windows = None if network_windows == spec.unroll else network_windows
        camera = bundle.manifest.get("camera")  # exported with --calib: images made pinhole
        if camera is not None and not isinstance(camera, dict):
            raise EvtoolError(f"{bundle.root}: the manifest's camera is not a calibration; re-export")
        self.undistort = Undistorter(Calibration.from_dict(camera, "the bundle's camera")) \
            if camera else None

    def iter_images(self, chunks: Iterable[np.ndarray]) -> Iterator[BlockImage]:
        for blk in self.step.blocks(chunks):
            yield self.image_of(blk)

    def image_of(self, blk: Block) -> BlockImage:
        """One block's image (split inference, then the undistortion the bundle asks for)."""
        vox = blk.voxels if self.network_windows is None else blk.voxels[-self.network_windows:]
        img = self.runtime.reconstruct_block(vox, self.middle)
        filtered = blk.filtered
        if self.undistort is not None:
            img = self.undistort(img)
            if filtered is not None:
                filtered = self.undistort(filtered.astype(np.uint8)) > 0
        return BlockImage(blk.index, blk.t_start_us, blk.t_end_us, img, filtered)

    def block_of(self, index: int, windows: list[np.ndarray]) -> Block:
        """Block ``index`` of a stream from its windows, as :meth:`BlockStep.blocks` makes it."""
        t0, t1 = block_times(windows)
        return Block(index, t0, t1, *self.step.with_mask(windows))

    def iter_file(self, path: str | Path, width: int | None = None, height: int | None = None
                  ) -> Iterator[BlockImage]:
        yield from self.iter_images(open_for_bundle(path, self.bundle, width, height).chunks())

    def count(self, path: str | Path, width: int | None = None, height: int | None = None
              ) -> tuple[int, int]:
        """(events, complete windows) of a recording as this reconstructor cuts it (after the
        background-activity filter, when the bundle runs one): one pass, nothing voxelised.
        The blocks it makes are ``windows // self.step.spec.unroll``."""
        from runtime.device.pipeline import count_windows

        return count_windows(open_for_bundle(path, self.bundle, width, height), self.step.windows)

    def too_short(self, path: str | Path, width: int | None = None, height: int | None = None) -> str:
        """Why a recording gave no block, and the option that would: the events it holds, the
        complete windows they make (after the background-activity filter, when the bundle runs
        one), what one block needs, and the ``--unroll`` (or ``--window-events``) that fits."""
        spec = self.step.spec
        count, windows = self.count(path, width, height)
        if spec.window.num_events is None:  # fixed-duration windows
            assert spec.window.duration_us is not None
            ms = spec.window.duration_us / 1000
            fix = f"reconstruct it with --unroll {windows}" if windows else "it is shorter than one window"
            return (f"{path}: {count:,} events in {windows} windows of {ms:g} ms, fewer than one block "
                    f"of {spec.unroll}; {fix}")
        n = spec.window.num_events
        fix = (f"reconstruct it with --unroll {windows} (windows per block; the bundle says "
               f"{spec.unroll}), "
               "or export the bundle with --unroll" if windows >= 2 else
               f"reconstruct it with --window-events {max(1, count // 2):,} --unroll 2 (windows smaller "
               "than the base was trained on: expect a weaker image)")
        return (f"{path}: {count:,} events ({windows} windows of {n:,}), fewer than one block needs "
                f"({spec.unroll} windows = {spec.unroll * n:,} events); {fix}")


IMAGES_LIST = "images.txt"
IMAGES_KIND = "images"  # the kind in an image directory's output marker (runtime.outputs)


def write_images(images: Iterable[BlockImage], out: str | Path, *,
                 inputs: Iterable[str | Path] = ()) -> int:
    """PNG per block plus ``images.txt`` (``t_end_seconds images/frame_XXXXXXXX.png``).

    Written into a temporary directory that replaces ``out`` only once every image is written:
    a failed run (server gone, bad events) leaves ``out`` as it was. ``out`` must be empty or an
    earlier image directory of evtool's (its marker, not an ``images.txt``: every ECD recording
    has one), and neither is nor holds one of ``inputs``."""
    import cv2

    from runtime.outputs import replace_on_success

    with replace_on_success(out, IMAGES_KIND, command="evtool client reconstruct",
                            what="image directory", inputs=inputs) as tmp:
        (tmp / "images").mkdir()
        lines = []
        for b in images:
            name = f"images/frame_{b.index:08d}.png"
            if not cv2.imwrite(str(tmp / name), np.clip(np.rint(b.image * 255), 0, 255).astype(np.uint8)):
                raise EvtoolError(f"{out}: could not write {name}")
            lines.append(f"{b.t_end_us / 1e6:.6f} {name}")
        (tmp / IMAGES_LIST).write_text("\n".join(lines) + ("\n" if lines else ""))
    return len(lines)
