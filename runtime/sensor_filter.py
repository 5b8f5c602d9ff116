"""Sensor-level privacy filter (paper §Sensor-Level Privacy Protection, Appendix B).

Input: one block volume ``E`` [T, H, W] (``T = unroll·B``, 50 bins by default). Output: a new
array of the same shape; the input is never modified.

Definitions (``k_t``, ``k_s`` are *full* window sizes, odd; DESIGN §3 notes that the paper's
text calls 13 and 23 half-sizes while Table A.3 lists them as filter sizes: we read them as
full sizes, defaults 13 and 23):

- **Temporal median** ``E_med(l, m, n) = median(E[l-h_t : l+h_t+1, m, n])``, ``h_t = k_t // 2``.
  At the block's ends the window is truncated to the bins that exist (an even count takes
  the mean of the two middle values, as ``numpy.median``).
- **Maximum reflection** ``E_ref(l, m, n) = E(l, 2m*-m, 2n*-n)`` where ``(m*, n*)`` is the
  location of the largest ``|E(l, ·, ·)|`` in the ``k_s x k_s`` window around ``(m, n)``,
  clipped to the sensor. Ties go to the first location in raster order (smallest row, then
  smallest column). A reflected location outside the sensor is clamped to the nearest pixel
  (border replication).
- **Blend mask** ``U(m, n) = 1`` where ``E_s(m, n) = sum_l |E(l, m, n)| > mu + sigma``, with mu and
  sigma (population std) over all H·W pixels of ``E_s``.
- ``E_blend = U·(E_med + E_ref)/2 + (1 - U)·E``.

Variants (``FilterConfig.variant``), each reproducing a row of the paper's tables:

=================  =========================================================  ===========
variant            averaged voxels / blending                                  table
=================  =========================================================  ===========
``paper``          (E_med + E_ref)/2 where U, E elsewhere                      Ours
``no-blend``       (E_med + E_ref)/2 everywhere                                A.3 "w/o Voxel Blending"
``no-median``      E_ref where U                                               ablation
``no-reflect``     E_med where U                                               ablation
``gaussian``       5x5x5 Gaussian (OpenCV's sigma for 5 taps, 1.1) where U      A.2
``mean``           5x5x5 box mean where U                                      A.2
``reference-code``  the published code's variant as DESIGN §3 describes it:    (code)
                   3x3 mean pre-filter, median window 5, U from
                   E_s > median + 3·MAD dilated by 5x5, blended with E
=================  =========================================================  ===========

The ``reference-code`` row is our reading of DESIGN §3's description (the published code is
not available here); its parameters are options.

Speed: the paper's sparse acceleration (filter only where U = 1) is the default for the
blended variants, where it is exact. The median slides a sorted window per masked pixel
(numba); the maximum search uses OpenCV's separable dilation for the row and window maxima,
then a short scan to locate the first maximum. ``bench/sensor_filter.py`` measures it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

from runtime.errors import EvtoolError

VARIANTS = ("paper", "no-blend", "no-median", "no-reflect", "gaussian", "mean", "reference-code")


@dataclass(frozen=True)
class FilterConfig:
    variant: str = "paper"
    median: int = 13  # full temporal window (bins)
    reflect: int = 23  # full spatial window (pixels)
    smooth: int = 5  # gaussian / mean kernel size (Table A.2: 5x5x5)
    sparse: bool = True  # filter only where the blend mask is set (exact for blended variants)
    # reference-code variant
    prefilter: int = 3
    mad_k: float = 3.0
    dilate: int = 5

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise EvtoolError(f"unknown filter variant {self.variant!r} "
                              f"(expected one of {', '.join(VARIANTS)})")
        for name in ("median", "reflect", "smooth", "prefilter", "dilate"):
            v = getattr(self, name)
            if v < 1 or v % 2 == 0:
                raise EvtoolError(f"filter window {name}={v} must be a positive odd number")

    @classmethod
    def for_variant(cls, variant: str, **kw: object) -> FilterConfig:
        if variant == "reference-code":
            kw.setdefault("median", 5)
        return cls(variant=variant, **kw)  # type: ignore[arg-type]


# ---- kernels -------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True, inline="always")
def _insert(b: np.ndarray, n: int, x: np.float32) -> None:
    k = n
    while k > 0 and b[k - 1] > x:
        b[k] = b[k - 1]
        k -= 1
    b[k] = x


@numba.njit(cache=True, nogil=True, inline="always")
def _remove(b: np.ndarray, n: int, x: np.float32) -> None:
    k = 0
    while b[k] != x:
        k += 1
    while k < n - 1:
        b[k] = b[k + 1]
        k += 1


@numba.njit(cache=True, nogil=True)
def _sliding_median(v: np.ndarray, pix: np.ndarray, half: int, out: np.ndarray) -> None:
    """out[l, j] = median of v[l-half : l+half+1, pix[j]] (truncated at the ends).

    ``v`` is [T, P] (pixels flattened). Bin-major loop over a sorted buffer per pixel, so each
    step reads one plane at the masked pixels in order (cache friendly)."""
    t_len = v.shape[0]
    npix = pix.shape[0]
    size = 2 * half + 2  # one spare slot: a step inserts before it removes
    buf = np.empty((npix, size), np.float32)
    cnt = 0

    for i in range(min(half, t_len)):
        for j in range(npix):
            _insert(buf[j], cnt, v[i, pix[j]])
        cnt += 1
    for l in range(t_len):
        add = l + half
        if add < t_len:
            for j in range(npix):
                _insert(buf[j], cnt, v[add, pix[j]])
            cnt += 1
        drop = l - half - 1
        if drop >= 0:
            for j in range(npix):
                _remove(buf[j], cnt, v[drop, pix[j]])
            cnt -= 1
        mid = cnt // 2
        if cnt % 2 == 1:
            for j in range(npix):
                out[l, j] = buf[j, mid]
        else:
            for j in range(npix):
                out[l, j] = np.float32(0.5) * (buf[j, mid - 1] + buf[j, mid])


@numba.njit(cache=True, nogil=True)
def _reflect_values(v: np.ndarray, a: np.ndarray, rowmax: np.ndarray, winmax: np.ndarray,
                    pix: np.ndarray, half: int, out: np.ndarray) -> None:
    """out[l, j] = v at the reflection of pixel pix[j] about the first maximum of |v| (a).

    ``rowmax[l, r, n]`` = max of a[l, r, n-half : n+half+1]; ``winmax`` the same over rows too
    (both from separable dilation). A scan finds the first row holding the window maximum,
    then the first column in that row: the raster-first argmax."""
    t_len, h, w = v.shape
    for l in range(t_len):
        for j in range(pix.shape[0]):
            p = pix[j]
            m = p // w
            n = p - m * w
            target = winmax[l, m, n]
            r0 = max(0, m - half)
            r1 = min(h - 1, m + half)
            r = r0
            while r < r1 and rowmax[l, r, n] != target:
                r += 1
            c0 = max(0, n - half)
            c1 = min(w - 1, n + half)
            rv = rowmax[l, r, n]
            c = c0
            while c < c1 and a[l, r, c] != rv:
                c += 1
            rr = min(max(2 * r - m, 0), h - 1)
            cc = min(max(2 * c - n, 0), w - 1)
            out[l, j] = v[l, rr, cc]


# ---- pieces --------------------------------------------------------------------------------


def blend_mask(volume: np.ndarray) -> np.ndarray:
    """U [H, W] bool: temporal sum of |E| above its mean + one standard deviation."""
    es = np.abs(volume).sum(axis=0, dtype=np.float64)
    return es > es.mean() + es.std()


def _mad_mask(volume: np.ndarray, k: float, dilate: int) -> np.ndarray:
    es = np.abs(volume).sum(axis=0, dtype=np.float64)
    med = np.median(es)
    mad = np.median(np.abs(es - med))
    u = (es > med + k * mad).astype(np.uint8)
    if dilate > 1:
        u = cv2.dilate(u, np.ones((dilate, dilate), np.uint8))
    return u.astype(bool)


def temporal_median(volume: np.ndarray, window: int, pixels: np.ndarray | None = None
                    ) -> np.ndarray:
    """Median over ``window`` bins at ``pixels`` (flat indices; all by default): [T, P]."""
    t, h, w = volume.shape
    flat = np.ascontiguousarray(volume, dtype=np.float32).reshape(t, h * w)
    pix = np.arange(h * w, dtype=np.int64) if pixels is None else pixels.astype(np.int64)
    out = np.empty((t, len(pix)), np.float32)
    _sliding_median(flat, pix, window // 2, out)
    return out


def max_reflection(volume: np.ndarray, window: int, pixels: np.ndarray | None = None
                   ) -> np.ndarray:
    """Maximum-reflection values at ``pixels`` (flat indices; all by default): [T, P]."""
    v = np.ascontiguousarray(volume, dtype=np.float32)
    t, h, w = v.shape
    half = window // 2
    a = np.abs(v)
    k_row = np.ones((1, window), np.uint8)
    k_col = np.ones((window, 1), np.uint8)
    # rows are independent: one dilation over all bins stacked as [T*H, W]
    rowmax = cv2.dilate(a.reshape(t * h, w), k_row, borderType=cv2.BORDER_CONSTANT,
                        borderValue=-1.0).reshape(t, h, w)
    winmax = np.empty_like(rowmax)
    for l in range(t):
        winmax[l] = cv2.dilate(rowmax[l], k_col, borderType=cv2.BORDER_CONSTANT, borderValue=-1.0)
    pix = np.arange(h * w, dtype=np.int64) if pixels is None else pixels.astype(np.int64)
    out = np.empty((t, len(pix)), np.float32)
    _reflect_values(v, a, rowmax, winmax, pix, half, out)
    return out


def _smooth3d(volume: np.ndarray, size: int, kind: str) -> np.ndarray:
    """Separable 3D Gaussian or box filter with replicated borders (Table A.2 baselines)."""
    if kind == "gaussian":
        k1 = cv2.getGaussianKernel(size, 0).astype(np.float32).ravel()
    else:
        k1 = np.full(size, 1.0 / size, np.float32)
    v = np.ascontiguousarray(volume, dtype=np.float32)
    t, h, w = v.shape
    spatial = cv2.sepFilter2D(v.reshape(t * h, w), -1, k1, np.ones(1, np.float32),
                              borderType=cv2.BORDER_REPLICATE).reshape(t, h, w)
    out = np.empty_like(spatial)
    for l in range(t):
        out[l] = cv2.sepFilter2D(spatial[l], -1, np.ones(1, np.float32), k1,
                                 borderType=cv2.BORDER_REPLICATE)
    half = size // 2
    idx = np.clip(np.arange(-half, t + half), 0, t - 1)
    padded = out[idx]
    res = np.zeros_like(out)
    for i in range(size):
        res += k1[i] * padded[i:i + t]
    return res


def _box2d(volume: np.ndarray, size: int) -> np.ndarray:
    t, h, w = volume.shape
    v = np.ascontiguousarray(volume, dtype=np.float32)
    return np.stack([cv2.blur(v[l], (size, size), borderType=cv2.BORDER_REPLICATE)
                     for l in range(t)]) if t else v.copy()


# ---- the filter ----------------------------------------------------------------------------


def sensor_filter(volume: np.ndarray, config: FilterConfig | None = None) -> np.ndarray:
    """Apply the sensor-level privacy filter to one block volume ``[T, H, W]``.

    Returns a new float32 array; ``volume`` is not modified."""
    cfg = config or FilterConfig()
    if volume.ndim != 3:
        raise EvtoolError(f"sensor filter expects a [T, H, W] block volume, got shape {volume.shape}")
    v = np.ascontiguousarray(volume, dtype=np.float32)
    t, h, w = v.shape
    out = v.copy()
    if v.size == 0:
        return out
    src = _box2d(v, cfg.prefilter) if cfg.variant == "reference-code" else v
    if cfg.variant == "reference-code":
        mask = _mad_mask(v, cfg.mad_k, cfg.dilate)
    elif cfg.variant == "no-blend":
        mask = np.ones((h, w), bool)
    else:
        mask = blend_mask(v)
    pix = np.flatnonzero(mask) if cfg.sparse or cfg.variant == "no-blend" else np.arange(h * w)
    if not len(pix):
        return out
    if cfg.variant in ("gaussian", "mean"):
        avg = _smooth3d(v, cfg.smooth, cfg.variant).reshape(t, h * w)[:, pix]
    else:
        med = temporal_median(src, cfg.median, pix) if cfg.variant != "no-median" else None
        ref = max_reflection(src, cfg.reflect, pix) if cfg.variant != "no-reflect" else None
        if med is not None and ref is not None:
            avg = 0.5 * (med + ref)
        else:
            avg = med if med is not None else ref  # type: ignore[assignment]
    flat = out.reshape(t, h * w)
    if cfg.sparse or cfg.variant == "no-blend":
        flat[:, pix] = avg
    else:  # dense: compute everywhere, then blend with U
        flat[:] = np.where(mask.reshape(1, -1), avg, flat)
    return out
