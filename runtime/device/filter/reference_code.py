"""The published code's filter (``apply_voxel_weight``, DESIGN §3): a mean pre-filter, the temporal
median with replicated borders and patch flips around local maxima, averaged inside its mask."""

from __future__ import annotations

import cv2
import numpy as np

from runtime.device.filter.config import FilterConfig
from runtime.device.filter.kernels import box2d, gather, median_kernel, median_networks, scatter_mean


def _median_nearest(src: np.ndarray, pix: np.ndarray, window: int) -> np.ndarray:
    """Temporal median at ``pix`` with the border bins replicated (scipy's mode 'nearest'),
    the published code's rule: [T, P]. The full-window kernel runs on the padded sequence."""
    t = src.shape[0]
    half = window // 2
    flat = src.reshape(t, -1)
    x = np.empty((t + 2 * half, len(pix)), np.float32)
    gather(flat, pix, x[half:half + t])
    x[:half] = x[half]
    x[half + t:] = x[half + t - 1]
    out = np.empty_like(x)
    nets, offs, pair = median_networks(half)
    median_kernel(x, half, nets, offs, pair, out)
    return out[half:half + t]


def _patch_flips(src: np.ndarray, mask: np.ndarray, window: int) -> np.ndarray:
    """The published code's maximum reflection: around every local maximum of ``|src|`` (equal to
    its ``window`` x ``window`` dilation within 1e-6, and > 1e-6) that lies in ``mask`` and whose
    whole patch lies inside the sensor, the patch is replaced by itself flipped vertically and
    horizontally (values read from ``src``; maxima visited in raster order, later patches
    overwriting earlier ones). Returns a new [T, H, W] array.

    Vectorised: a pixel ends with the reflection about the raster-last such maximum whose patch
    covers it, ``src[2c - p]``; that maximum is a window maximum of the maxima's raster index
    (exact in float32 below 2^24 pixels)."""
    t, h, w = src.shape
    half = window // 2
    kernel = np.ones((window, window), np.uint8)
    out = src.copy()
    inside = np.zeros((h, w), bool)
    inside[half:h - half, half:w - half] = True  # the patch fits: h - half >= 0, h + half < H
    allowed = mask & inside
    if not allowed.any():
        return out
    raster = np.arange(h * w, dtype=np.float32).reshape(h, w)
    rows, cols = np.mgrid[0:h, 0:w]
    for l in range(t):
        a = np.abs(src[l])
        m = cv2.dilate(a, kernel)  # the border never wins (dilation pads with -inf)
        peak = (np.abs(m - a) < 1e-6) & (m > 1e-6) & allowed
        if not peak.any():
            continue
        last = cv2.dilate(np.where(peak, raster, -1.0).astype(np.float32), kernel,
                          borderType=cv2.BORDER_CONSTANT, borderValue=-1.0)
        hit = last >= 0
        c = last[hit].astype(np.int64)
        cy, cx = c // w, c % w
        out[l][hit] = src[l][2 * cy - rows[hit], 2 * cx - cols[hit]]
    return out


def reference_code_filter(volume: np.ndarray, cfg: FilterConfig, mask: np.ndarray,
                          out: np.ndarray, crop: bool = True) -> np.ndarray:
    """The published ``apply_voxel_weight`` (DESIGN §3) on a [T, H, W] volume, written into
    ``out`` (a copy of the volume): with ``mask`` its median/MAD mask (dilated), the temporal
    median with replicated borders and the patch flips around local maxima, both of the
    mean-pre-filtered input, averaged where the mask is set; the original voxels elsewhere.

    ``crop``: compute only on the mask's bounding box grown by the reach of the patches and the
    pre-filter (``reflect + prefilter`` pixels; the sensor's edges stay edges), the same result
    for a small mask (a face) at a fraction of the cost."""
    t, h, w = volume.shape
    pix = np.flatnonzero(mask)
    if not len(pix):
        return out
    if crop:
        ys, xs = np.divmod(pix, w)
        m = cfg.reflect + cfg.prefilter
        y0, y1 = max(0, int(ys.min()) - m), min(h, int(ys.max()) + m + 1)
        x0, x1 = max(0, int(xs.min()) - m), min(w, int(xs.max()) + m + 1)
        if (y1 - y0) * (x1 - x0) < 0.8 * h * w:
            box = (slice(None), slice(y0, y1), slice(x0, x1))
            out[box] = reference_code_filter(volume[box], cfg, mask[box[1:]],
                                             np.ascontiguousarray(out[box]), crop=False)
            return out
    src = box2d(volume, cfg.prefilter) if cfg.prefilter > 1 else np.ascontiguousarray(volume)
    med = _median_nearest(src, pix, cfg.median_window)
    ref = (_patch_flips(src, mask, cfg.reflect) if cfg.reflect > 1 else src).reshape(t, h * w)
    scatter_mean(med, np.ascontiguousarray(ref[:, pix]), pix, out.reshape(t, h * w))
    return out


# ---- the filter ----------------------------------------------------------------------------

