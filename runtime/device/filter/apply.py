"""The filter on one block: its mask (:mod:`runtime.device.filter.masks`), then what goes inside
it: the variant's filter, or a fill that carries no identity."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from runtime.choices import FilterFill, FilterVariant
from runtime.device.face_detect import DetectionMemory
from runtime.device.filter.config import FilterConfig
from runtime.device.filter.kernels import (
    copy_abs_sum,
    max_reflection,
    median_at,
    scatter,
    scatter_mean,
    smooth3d,
)
from runtime.device.filter.masks import MaskInput, block_mask
from runtime.device.filter.reference_code import reference_code_filter
from runtime.device.voxel import DEFAULT_BINS
from runtime.errors import EvtoolError


@dataclass(frozen=True)
class Filtered:
    """A filtered block: the voxels ``[T, H, W]`` and the blend mask ``U`` ``[H, W]`` (the
    pixels whose voxels the filter may have replaced; elsewhere they are the input's)."""

    voxels: np.ndarray
    mask: np.ndarray


def sensor_filter(volume: np.ndarray, config: FilterConfig | None = None,
                  num_bins: int = DEFAULT_BINS) -> np.ndarray:
    """Apply the sensor-level privacy filter to one block volume ``[T, H, W]`` (windows of
    ``num_bins`` bins: the face mask summarises it per window).

    Returns a new float32 array; ``volume`` is not modified."""
    return filter_block(volume, config, num_bins).voxels


def filter_block(volume: np.ndarray, config: FilterConfig | None = None,
                 num_bins: int = DEFAULT_BINS, mask: np.ndarray | None = None,
                 memory: DetectionMemory | None = None, span: tuple[int, int] | None = None
                 ) -> Filtered:
    """:func:`sensor_filter` that also returns the blend mask (the device uses it to keep
    local features out of the filtered regions). ``mask`` [H, W] bool, when given, is where the
    filter acts instead of the configured mask (the audit's bound: the true face masks).
    ``memory`` and ``span`` (the block's first and last event time, µs): the detector's boxes of
    the stream's recent blocks also mask this one (``detect_memory``; without them the block is
    filtered on its own)."""
    cfg = config or FilterConfig()
    if volume.ndim != 3:
        raise EvtoolError(f"sensor filter expects a [T, H, W] block volume, got shape {volume.shape}")
    v = np.ascontiguousarray(volume, dtype=np.float32)
    t, h, w = v.shape
    if v.size == 0:
        return Filtered(v.copy(), np.zeros((h, w), bool))
    # one pass: the output copy and E_s, the temporal sum of |E| the masks are made from
    out = np.empty_like(v)
    es = np.zeros(h * w, np.float64)
    copy_abs_sum(v.reshape(t, h * w), out.reshape(t, h * w), es)
    if not np.isfinite(es).all():
        raise EvtoolError("sensor filter input contains NaN or infinite values")
    if mask is not None:
        if mask.shape != (h, w):
            raise EvtoolError(f"filter mask of shape {mask.shape} for a {h}x{w} block")
        mask = np.asarray(mask, bool)
    else:
        mask = block_mask(MaskInput(v, es.reshape(h, w), num_bins, memory, span), cfg)
    if cfg.fill != FilterFill.FILTER:
        return Filtered(fill_regions(out, mask, cfg.fill), mask)
    if cfg.variant == FilterVariant.REFERENCE_CODE:
        return Filtered(reference_code_filter(v, cfg, mask, out), mask)
    return Filtered(blend_filter(v, cfg, mask, out), mask)


def fill_regions(out: np.ndarray, mask: np.ndarray, fill: str) -> np.ndarray:
    """``out`` [T, H, W] (a copy of the block) with each connected region of ``mask`` replaced
    by what holds no face: its own mean over the region per bin (``mean``: the region's events
    spread evenly, so its overall brightness change survives and its structure does not), or
    zero (``drop``: as if no event fired there)."""
    if not mask.any():
        return out
    if fill == FilterFill.DROP:
        out[:, mask] = 0.0
        return out
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    t = out.shape[0]
    flat, lab = out.reshape(t, -1), np.asarray(labels, np.intp).reshape(-1)
    inside = np.flatnonzero(lab)
    ids = lab[inside]
    counts = np.bincount(ids, minlength=n).astype(np.float64)
    for b in range(t):  # per bin: the mean of each region, written back to its pixels
        sums = np.bincount(ids, weights=flat[b, inside], minlength=n)
        flat[b, inside] = (sums / np.maximum(counts, 1))[ids]
    return out


def blend_filter(v: np.ndarray, cfg: FilterConfig, mask: np.ndarray, out: np.ndarray) -> np.ndarray:
    """The paper's variants: averaged (or smoothed) voxels where ``mask``, ``out`` (a copy of the
    input) elsewhere."""
    t, h, w = v.shape
    sparse = cfg.sparse or cfg.variant == FilterVariant.NO_BLEND
    pix = np.flatnonzero(mask) if sparse else np.arange(h * w)
    if not len(pix):
        return out
    flat = out.reshape(t, h * w)
    src = v
    if cfg.variant in (FilterVariant.GAUSSIAN, FilterVariant.MEAN):
        avg = smooth3d(v, cfg.smooth, cfg.variant).reshape(t, h * w)[:, pix]
    else:
        med = (median_at(src.reshape(t, h * w), pix, cfg.median_window)
               if cfg.variant != FilterVariant.NO_MEDIAN else None)
        ref = max_reflection(src, cfg.reflect, pix) if cfg.variant != FilterVariant.NO_REFLECT else None
        if med is not None and ref is not None:
            if sparse:
                scatter_mean(med, ref, pix, flat)
                return out
            avg = np.float32(0.5) * (med + ref)
        else:
            avg = med if med is not None else ref  # type: ignore[assignment]
    if sparse:
        scatter(np.ascontiguousarray(avg, dtype=np.float32), pix, flat)
    else:  # dense: compute everywhere, then blend with U
        flat[:] = np.where(mask.reshape(1, -1), avg, flat)
    return out
