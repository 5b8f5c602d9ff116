"""The one block step (DESIGN §3): events -> (background-activity filter) -> windows -> voxel
grids -> sensor filter -> watermark -> block voxels ``[unroll, B, H, W]``.

Every consumer goes through :class:`BlockStep`: the device runtime, the map and the
localization evaluation, the retrain data, the reconstruction evaluation, the demo and the
benches, so for the same settings they see bit-identical voxels. The settings travel as a
:class:`BlockSpec`, which a bundle's manifest records (:meth:`BlockSpec.to_manifest`) and
restores (:meth:`BlockSpec.from_manifest`).

Order (the published code's, DESIGN §3): each window's voxel grid is normalised on its own
(E2VID), the sensor filter runs on the block's ``[unroll·B, H, W]`` volume, and the watermark
is added to every window's (filtered) grid last. The background-activity filter
(:mod:`runtime.device.denoise`, off unless ``denoise_us`` is set; not in the paper) runs on the event
stream before it is cut into windows, so a window still holds E2VID's number of events, now
fewer of them noise.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.device.denoise import denoise_chunks
from runtime.device.face_detect import DetectionMemory
from runtime.device.filter import FilterConfig, default_filter, filter_block, saved_filter
from runtime.device.voxel import DEFAULT_BINS, events_to_voxel, events_to_voxel_into
from runtime.device.watermark import apply_watermark, check_watermark
from runtime.device.windows import DEFAULT_UNROLL, WindowSpec, iter_blocks, iter_windows
from runtime.errors import EvtoolError


@dataclass(frozen=True)
class BlockSpec:
    """How events become block voxels: windows, bins, unroll, the sensor filter (None: off) and
    the background-activity filter's ``dt`` in µs (``denoise_us``; None: off)."""

    window: WindowSpec = WindowSpec()
    num_bins: int = DEFAULT_BINS
    unroll: int = DEFAULT_UNROLL
    sensor_filter: FilterConfig | None = None
    denoise_us: int | None = None

    def __post_init__(self) -> None:
        if self.num_bins < 1 or self.unroll < 1:
            raise EvtoolError(f"bins ({self.num_bins}) and unroll ({self.unroll}) must be >= 1")
        if self.denoise_us is not None and self.denoise_us <= 0:
            raise EvtoolError(f"the background-activity filter's dt must be positive, got "
                              f"{self.denoise_us} us")

    def resolved(self, width: int, height: int) -> BlockSpec:
        """This spec with E2VID's window size filled in for the sensor."""
        return dataclasses.replace(self, window=self.window.resolved(width, height))

    def with_filter(self, config: FilterConfig | None) -> BlockSpec:
        return dataclasses.replace(self, sensor_filter=config)

    def with_denoise(self, dt_us: int | None) -> BlockSpec:
        return dataclasses.replace(self, denoise_us=dt_us)

    def to_manifest(self) -> dict[str, Any]:
        """The manifest entries (DESIGN §4) that restore this spec. ``denoise`` is written only
        when the filter is on, so a spec without it has the manifest (and the content keys of
        ``evtool eval table``'s cache) it had before the filter existed."""
        w = self.window
        out: dict[str, Any] = {
            "window": {"events": w.num_events,
                       "ms": None if w.duration_us is None else w.duration_us / 1000.0},
            "voxel": {"num_bins": self.num_bins, "normalize": "e2vid"},
            "unroll": self.unroll,
            "sensor_filter": (None if self.sensor_filter is None
                              else dataclasses.asdict(self.sensor_filter))}
        if self.denoise_us is not None:
            out["denoise"] = {"background_activity_us": self.denoise_us}
        return out

    @classmethod
    def from_manifest(cls, manifest: dict[str, Any], sensor_filter_on: bool | None = None,
                      root: Path | None = None) -> BlockSpec:
        """The spec a bundle was exported with. ``sensor_filter_on``: None keeps the bundle's
        setting, False turns the filter off, True turns it on (the bundle's settings, else the
        default filter). ``root``: the bundle's directory, against which a relative face mask model
        (the filter's ``mask_model``) or face detector folder (``detect_model``) is found."""
        try:
            return cls._from_manifest(manifest, sensor_filter_on, root)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            where = f"{root}: " if root is not None else ""
            raise EvtoolError(f"{where}unreadable block settings in the manifest "
                              f"({' '.join(str(e).split())[:160]}); re-export") from None

    @classmethod
    def _from_manifest(cls, manifest: dict[str, Any], sensor_filter_on: bool | None,
                       root: Path | None) -> BlockSpec:
        w = manifest.get("window") or {}
        if w.get("ms"):
            window = WindowSpec(duration_us=int(round(float(w["ms"]) * 1000)))
        elif w.get("events"):
            window = WindowSpec(num_events=int(w["events"]))
        else:
            window = WindowSpec()
        saved = manifest.get("sensor_filter")
        if sensor_filter_on is False:
            filt = None
        elif saved:
            filt = saved_filter(saved, root)
        else:
            filt = default_filter() if sensor_filter_on else None
        denoise = manifest.get("denoise") or {}
        dt = denoise.get("background_activity_us")
        return cls(window=window, num_bins=int(manifest["voxel"]["num_bins"]),
                   unroll=int(manifest["unroll"]), sensor_filter=filt,
                   denoise_us=None if dt is None else int(dt))


@dataclass(frozen=True)
class Block:
    """One block of a stream: its position, time span, voxels ``[unroll, B, H, W]`` and, when
    the sensor filter ran, its blend mask ``[H, W]`` (the pixels it may have changed)."""

    index: int
    t_start_us: int
    t_end_us: int
    voxels: np.ndarray
    filtered: np.ndarray | None = None


def block_times(windows: Sequence[np.ndarray]) -> tuple[int, int]:
    """First and last event time of a block (0 for empty windows, as duration windows can be)."""
    t0 = next((int(w["t"][0]) for w in windows if len(w)), 0)
    t1 = next((int(w["t"][-1]) for w in reversed(windows) if len(w)), t0)
    return t0, t1


class BlockStep:
    """Windows of one block -> voxels, for a ``width`` x ``height`` sensor.

    ``watermark`` ([B, H, W], the device's secret) is added last; None leaves it out (the
    public network, the teacher of the retraining, the sensor-only modes).

    A step is one stream's: with a filter whose detector remembers (``detect_memory``), the
    blocks made from windows (:meth:`blocks`, :meth:`with_mask`, calling the step) are masked
    also by the boxes of the blocks just before them; :meth:`blocks` starts each stream afresh,
    and a block from a bare volume (:meth:`from_volume_and_mask` without ``span``) stands alone."""

    def __init__(self, spec: BlockSpec, width: int, height: int,
                 watermark: np.ndarray | None = None) -> None:
        self.spec = spec.resolved(width, height)
        self.width, self.height = width, height
        if watermark is not None:
            check_watermark(watermark, (spec.num_bins, height, width))
        self.watermark = watermark
        f = self.spec.sensor_filter
        self.memory = (DetectionMemory(f.detect_memory, f.detect_sure, f.detect_track)
                       if f is not None and max(f.detect_memory, f.detect_track) and f.uses_detector
                       else None)

    @property
    def window(self) -> WindowSpec:
        return self.spec.window

    def window_voxels(self, window: np.ndarray) -> np.ndarray:
        """One window's normalised voxel grid [B, H, W] (no filter, no watermark)."""
        return events_to_voxel(window, self.spec.num_bins, self.width, self.height)

    def volume(self, windows: Sequence[np.ndarray]) -> np.ndarray:
        """The block's unfiltered volume ``[T·B, H, W]``: the windows' grids one after another."""
        b = self.spec.num_bins
        vol = np.zeros((len(windows) * b, self.height, self.width), np.float32)
        for i, w in enumerate(windows):
            events_to_voxel_into(w, vol[i * b:(i + 1) * b])
        return vol

    def from_volume_and_mask(self, volume: np.ndarray, span: tuple[int, int] | None = None
                             ) -> tuple[np.ndarray, np.ndarray | None]:
        """Sensor filter (if set) and watermark (if any) on a block volume -> ``[T, B, H, W]``,
        and the filter's blend mask (None without the filter). ``span``: the block's first and
        last event time (µs) in this step's stream, for the detector's memory."""
        b = self.spec.num_bins
        mask = None
        if self.spec.sensor_filter is not None and len(volume):
            res = filter_block(volume, self.spec.sensor_filter, self.spec.num_bins,
                               memory=self.memory, span=span)
            volume, mask = res.voxels, res.mask
        vox = volume.reshape(len(volume) // b, b, self.height, self.width)
        return (vox if self.watermark is None else apply_watermark(vox, self.watermark)), mask

    def from_volume(self, volume: np.ndarray) -> np.ndarray:
        """Sensor filter (if set) and watermark (if any) on a block volume -> ``[T, B, H, W]``."""
        return self.from_volume_and_mask(volume)[0]

    def __call__(self, windows: Sequence[np.ndarray]) -> np.ndarray:
        """``windows`` (event arrays) -> block voxels ``[T, B, H, W]`` float32."""
        return self.with_mask(windows)[0]

    def with_mask(self, windows: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray | None]:
        """Block voxels and the sensor filter's blend mask (None without the filter)."""
        return self.from_volume_and_mask(self.volume(windows), block_times(windows))

    def windows(self, chunks: Iterable[np.ndarray]) -> Iterator[np.ndarray]:
        """The complete windows of an event stream (after the background-activity filter, when
        the spec has one: one filter state per call, i.e. per stream)."""
        if self.spec.denoise_us is not None:
            chunks = denoise_chunks(chunks, self.width, self.height, self.spec.denoise_us)
        return iter_windows(chunks, self.spec.window)

    def blocks(self, chunks: Iterable[np.ndarray]) -> Iterator[Block]:
        """Consecutive, non-overlapping blocks of ``unroll`` windows of an event stream (a
        trailing incomplete block is dropped, as the device does)."""
        if self.memory is not None:
            self.memory.reset()
        for i, block in enumerate(iter_blocks(self.windows(chunks), self.spec.unroll)):
            t0, t1 = block_times(block)
            yield Block(i, t0, t1, *self.with_mask(block))
