"""The filter's array kernels: the temporal median through pruned sorting networks, the maximum
reflection through packed 64-bit keys, the Table A.2 smoothing baselines, and the gathers and
scatters between a volume and its masked pixels. Each has a loop reference in
``toolkit/reference.py`` that the tests compare it with."""

from __future__ import annotations

import functools

import cv2
import numba
import numpy as np

from runtime.errors import EvtoolError


def _batcher_pairs(n: int) -> list[tuple[int, int]]:
    """Batcher's odd-even merge sorting network for ``n`` (a power of two) inputs."""
    pairs = []
    p = 1
    while p < n:
        k = p
        while k >= 1:
            for j in range(k % p, n - k, 2 * k):
                for i in range(min(k, n - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return pairs


def selection_network(n: int, ranks: tuple[int, ...]) -> np.ndarray:
    """Comparators ``[K, 2]`` (i < j: min to i, max to j) that put the elements of the given
    ``ranks`` of ``n`` inputs in place: Batcher's network for the next power of two with the
    comparators that touch the (+inf) padding dropped, then pruned backwards to those that can
    reach an output of interest."""
    size = 1
    while size < n:
        size *= 2
    pairs = [(i, j) for i, j in _batcher_pairs(size) if j < n]
    need = set(ranks)
    kept = []
    for i, j in reversed(pairs):
        if i in need or j in need:
            kept.append((i, j))
            need.update((i, j))
    kept.reverse()
    return np.array(kept, np.int64).reshape(-1, 2)


@functools.cache
def median_networks(half: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Networks for every truncated window size 1..2·half+1 (middle rank, or the two middle
    ranks when even), concatenated with offsets, and the pair network: ranks half-1 and half of
    the 2·half samples shared by two neighbouring full windows."""
    nets, offs = [], [0]
    for n in range(1, 2 * half + 2):
        net = selection_network(n, (n // 2,) if n % 2 else (n // 2 - 1, n // 2))
        nets.append(net)
        offs.append(offs[-1] + len(net))
    pair = selection_network(2 * half, (half - 1, half)) if half else np.zeros((0, 2), np.int64)
    return np.concatenate(nets), np.array(offs, np.int64), pair


# The kernels below work on 1-D row views with plain ``range`` indices so that LLVM vectorises
# them (an index that might be negative makes numba emit gathers).


@numba.njit(cache=True, nogil=True)
def _copy(src: np.ndarray, dst: np.ndarray) -> None:
    for i in range(dst.shape[0]):
        dst[i] = src[i]


@numba.njit(cache=True, nogil=True)
def _compare_exchange(a: np.ndarray, b: np.ndarray) -> None:
    for i in range(a.shape[0]):
        x = a[i]
        y = b[i]
        a[i] = x if x < y else y
        b[i] = y if x < y else x


@numba.njit(cache=True, nogil=True)
def _mean2(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    for i in range(out.shape[0]):
        out[i] = np.float32(0.5) * (a[i] + b[i])


@numba.njit(cache=True, nogil=True)
def _clamp(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, out: np.ndarray) -> None:
    for i in range(out.shape[0]):
        y = x[i] if x[i] > lo[i] else lo[i]
        out[i] = y if y < hi[i] else hi[i]


@numba.njit(cache=True, nogil=True)
def _apply(buf: np.ndarray, net: np.ndarray, c0: int, c1: int, nc: int) -> None:
    for c in range(c0, c1):
        _compare_exchange(buf[net[c, 0], :nc], buf[net[c, 1], :nc])


@numba.njit(cache=True, nogil=True)
def median_kernel(x: np.ndarray, half: int, nets: np.ndarray, offs: np.ndarray,
                   pair: np.ndarray, out: np.ndarray) -> None:
    """out[l, j] = median of x[l-half : l+half+1, j] (truncated at the ends), x is [T, P].

    Many pixels at once: one selection network applied to a chunk of pixels, so every
    compare-exchange is a vector min/max. Two neighbouring full windows share 2·half samples:
    with s the sorted shared samples, the medians are clamp(x[l-half], s[half-1], s[half]) and
    clamp(x[l+1+half], s[half-1], s[half])."""
    t_len, npix = x.shape
    chunk = 512
    buf = np.empty((2 * half + 1, chunk), np.float32)
    for p0 in range(0, npix, chunk):
        p1 = min(npix, p0 + chunk)
        nc = p1 - p0
        l = 0
        while l < t_len:
            if half > 0 and l >= half and l + 1 + half < t_len:  # l and l+1: full windows
                for k in range(2 * half):
                    _copy(x[l - half + 1 + k, p0:p1], buf[k, :nc])
                _apply(buf, pair, 0, pair.shape[0], nc)
                lo = buf[half - 1, :nc]
                hi = buf[half, :nc]
                _clamp(x[l - half, p0:p1], lo, hi, out[l, p0:p1])
                _clamp(x[l + 1 + half, p0:p1], lo, hi, out[l + 1, p0:p1])
                l += 2
                continue
            a = max(0, l - half)
            n = min(t_len - 1, l + half) - a + 1
            for k in range(n):
                _copy(x[a + k, p0:p1], buf[k, :nc])
            _apply(buf, nets, offs[n - 1], offs[n], nc)
            if n % 2 == 1:
                _copy(buf[n // 2, :nc], out[l, p0:p1])
            else:
                _mean2(buf[n // 2 - 1, :nc], buf[n // 2, :nc], out[l, p0:p1])
            l += 1


# ---- maximum reflection: separable argmax with packed keys -----------------------------------
#
# The raster-first argmax of |E| over a k x k window is a maximum over 64-bit keys
#   key = bits(|E|) << 32 | (2^31 - 1 - pos),  pos = row << 16 | col,
# because the bits of a non-negative float32 order like the floats, and among equal values the
# smallest pos (first row, then first column) has the largest key. Padding outside the sensor is
# key 0 and never wins. A window maximum of keys is separable (rows, then columns) and is built
# from windows of 2, 4 and 8 samples (each one vector max) and a few overlapping 8-windows
# (k = 23: offsets 0, 8, 15). Rows are streamed through ring buffers, B rows at a time, so the
# working set stays in cache; the column maximum is finished only at the masked pixels.


@numba.njit(cache=True, nogil=True)
def _kmax(x: np.ndarray, y: np.ndarray, out: np.ndarray) -> None:
    for i in range(out.shape[0]):
        a = x[i]
        b = y[i]
        out[i] = a if a > b else b


@numba.njit(cache=True, nogil=True)
def _kmax3(x: np.ndarray, y: np.ndarray, z: np.ndarray, out: np.ndarray) -> None:
    for i in range(out.shape[0]):
        a = x[i]
        b = y[i]
        c = z[i]
        a = a if a > b else b
        out[i] = a if a > c else c


@numba.njit(cache=True, nogil=True)
def _keys_pairs(bits: np.ndarray, out: np.ndarray, base: np.int64) -> None:
    """out[i] = max(key(i-1), key(i)) for i in 0..w, padding keys 0 (the 2-sample level)."""
    w = bits.shape[0]
    prev = np.int64(0)
    for c in range(w):
        cur = (np.int64(bits[c] & 0x7FFFFFFF) << 32) | (base - c)
        out[c] = cur if cur > prev else prev
        prev = cur
    out[w] = prev


@numba.njit(cache=True, nogil=True)
def _span_max(src: np.ndarray, dst: np.ndarray, offs: np.ndarray) -> None:
    """dst[i] = max over o in offs of src[i + o]."""
    n = dst.shape[0]
    if len(offs) == 3:
        _kmax3(src[offs[0]:offs[0] + n], src[offs[1]:offs[1] + n], src[offs[2]:offs[2] + n], dst)
    else:
        _kmax(src[offs[0]:offs[0] + n], src[offs[1]:offs[1] + n], dst)
        for q in range(2, len(offs)):
            _kmax(dst, src[offs[q]:offs[q] + n], dst)


@numba.njit(cache=True, nogil=True)
def _reflect_row(rows: np.ndarray, starts: np.ndarray, cols: np.ndarray, vl: np.ndarray, m: int,
                 out: np.ndarray) -> None:
    h, w = vl.shape
    nt = starts.shape[0]
    for j in range(cols.shape[0]):
        n = cols[j]
        key = rows[starts[0] + n]
        for q in range(1, nt):
            y = rows[starts[q] + n]
            key = key if key > y else y
        p = 0x7FFFFFFF - (key & 0xFFFFFFFF)
        rr = min(max(2 * (p >> 16) - m, 0), h - 1)
        cc = min(max(2 * (p & 0xFFFF) - n, 0), w - 1)
        out[j] = vl[rr, cc]


@numba.njit(cache=True, nogil=True)
def _reflect_kernel(v: np.ndarray, bits: np.ndarray, rowptr: np.ndarray, cols: np.ndarray,
                    half: int, out: np.ndarray) -> None:
    """out[l, j]: v at the reflection of the j-th masked pixel (row-major order; row m holds
    cols[rowptr[m]:rowptr[m+1]]) about the raster-first argmax of |v| in its window.
    ``half`` >= 1 (a 1-pixel window reflects every pixel onto itself)."""
    t_len, h, w = v.shape
    k = 2 * half + 1
    nlev = 0  # levels of 2, 4, 8 samples; k is odd, so at least two offsets below
    while (2 << nlev) <= k and nlev < 3:
        nlev += 1
    span = 1 << nlev
    nt = (k - 1) // span + 1
    offs = np.empty(nt, np.int64)
    for q in range(nt - 1):
        offs[q] = q * span
    offs[nt - 1] = k - span
    blk = 8  # rows per step
    wp = w + 2 * half  # padded row pitch
    hp = h + 2 * half
    rs = blk * ((blk + k + blk - 1) // blk)  # ring rows, a multiple of blk
    row_lv = np.zeros((nlev + 1, blk * wp + k + 1), np.int64)
    ring = np.zeros((nlev + 1, rs * wp + k + 1), np.int64)
    starts = np.empty(nt, np.int64)
    for l in range(t_len):
        vl = v[l]
        bl = bits[l]
        for R0 in range(0, hp, blk):  # padded rows R0..R1-1
            R1 = min(hp, R0 + blk)
            r0 = max(R0 - half, 0)
            r1 = min(R1 - half, h)
            base = (R0 % rs) * wp
            for R in range(R0, R1):
                if R < half or R >= half + h:  # padding rows
                    ring[0, (R % rs) * wp:(R % rs + 1) * wp] = 0
            if r1 > r0:  # row maxima of the sensor rows in this step
                for r in range(r0, r1):
                    o = (r - r0) * wp + half
                    _keys_pairs(bl[r], row_lv[1, o - 1:o + w], np.int64(0x7FFFFFFF - (r << 16)))
                n = (r1 - r0) * wp
                for j in range(2, nlev + 1):
                    s = 1 << (j - 1)
                    _kmax(row_lv[j - 1, :n], row_lv[j - 1, s:s + n], row_lv[j, :n])
                o = base + (r0 + half - R0) * wp
                _span_max(row_lv[nlev], ring[0, o:o + n], offs)
            for j in range(1, nlev + 1):  # column levels, lagging 2^j - 1 rows
                s = 1 << (j - 1)
                a = max(R0 - (2 * s - 1), 0)
                a1 = min(R1 - (2 * s - 1), hp - 2 * s + 1)
                while a < a1:
                    ia = a % rs
                    ib = (a + s) % rs
                    nrow = min(a1 - a, rs - ia, rs - ib)
                    _kmax(ring[j - 1, ia * wp:(ia + nrow) * wp],
                          ring[j - 1, ib * wp:(ib + nrow) * wp], ring[j, ia * wp:(ia + nrow) * wp])
                    a += nrow
            for m in range(max(R0 - k + 1, 0), min(R1 - k + 1, h)):  # finished sensor rows
                for q in range(nt):
                    starts[q] = ((m + offs[q]) % rs) * wp
                j0 = rowptr[m]
                j1 = rowptr[m + 1]
                if j1 > j0:
                    _reflect_row(ring[nlev], starts, cols[j0:j1], vl, m, out[l, j0:j1])


@numba.njit(cache=True, nogil=True)
def copy_abs_sum(v: np.ndarray, out: np.ndarray, es: np.ndarray) -> None:
    """out = v and es = sum over bins of |v| (float64, bin by bin like numpy's sum(axis=0))."""
    for l in range(v.shape[0]):
        src = v[l]
        dst = out[l]
        for i in range(es.shape[0]):
            x = src[i]
            dst[i] = x
            es[i] += abs(np.float64(x))


@numba.njit(cache=True, nogil=True)
def gather(v: np.ndarray, pix: np.ndarray, out: np.ndarray) -> None:
    for l in range(v.shape[0]):
        src = v[l]
        dst = out[l]
        for j in range(pix.shape[0]):
            dst[j] = src[pix[j]]


@numba.njit(cache=True, nogil=True)
def scatter(values: np.ndarray, pix: np.ndarray, out: np.ndarray) -> None:
    for l in range(out.shape[0]):
        src = values[l]
        dst = out[l]
        for j in range(pix.shape[0]):
            dst[pix[j]] = src[j]


@numba.njit(cache=True, nogil=True)
def scatter_mean(a: np.ndarray, b: np.ndarray, pix: np.ndarray, out: np.ndarray) -> None:
    for l in range(out.shape[0]):
        x = a[l]
        y = b[l]
        dst = out[l]
        for j in range(pix.shape[0]):
            dst[pix[j]] = np.float32(0.5) * (x[j] + y[j])


# ---- operators on masked pixels ----------------------------------------------------------


def _pixels(shape: tuple[int, int], pixels: np.ndarray | None) -> np.ndarray:
    h, w = shape
    if pixels is None:
        return np.arange(h * w, dtype=np.int64)
    pix = np.asarray(pixels, dtype=np.int64).ravel()
    if len(pix) and (pix.min() < 0 or pix.max() >= h * w):
        raise EvtoolError(f"pixel index outside the {h}x{w} sensor")
    return pix


def median_at(flat: np.ndarray, pix: np.ndarray, window: int) -> np.ndarray:
    x = np.empty((flat.shape[0], len(pix)), np.float32)
    gather(flat, pix, x)
    out = np.empty_like(x)
    nets, offs, pair = median_networks(window // 2)
    median_kernel(x, window // 2, nets, offs, pair, out)
    return out


def temporal_median(volume: np.ndarray, window: int, pixels: np.ndarray | None = None
                    ) -> np.ndarray:
    """Median over ``window`` bins at ``pixels`` (flat indices; all by default): [T, P]."""
    t, h, w = volume.shape
    flat = np.ascontiguousarray(volume, dtype=np.float32).reshape(t, h * w)
    return median_at(flat, _pixels((h, w), pixels), window)


def max_reflection(volume: np.ndarray, window: int, pixels: np.ndarray | None = None
                   ) -> np.ndarray:
    """Maximum-reflection values at ``pixels`` (flat indices; all by default): [T, P]."""
    v = np.ascontiguousarray(volume, dtype=np.float32)
    t, h, w = v.shape
    if h >= 1 << 15 or w >= (1 << 16) - 1:
        raise EvtoolError(f"sensor {w}x{h} too large for the reflection kernel "
                          "(at most 65534 x 32767)")
    pix = _pixels((h, w), pixels)
    if window == 1:  # the window is the pixel: it reflects onto itself
        return v.reshape(t, h * w)[:, pix]
    order = None
    if len(pix) > 1 and np.any(pix[1:] < pix[:-1]):  # the kernel walks pixels in raster order
        order = np.argsort(pix, kind="stable")
        pix = pix[order]
    rows = pix // w
    rowptr = np.searchsorted(rows, np.arange(h + 1)).astype(np.int64)
    out = np.empty((t, len(pix)), np.float32)
    _reflect_kernel(v, v.view(np.int32), rowptr, pix - rows * w, window // 2, out)
    if order is not None:
        unsorted = np.empty_like(out)
        unsorted[:, order] = out
        out = unsorted
    return out


def smooth3d(volume: np.ndarray, size: int, kind: str) -> np.ndarray:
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


def box2d(volume: np.ndarray, size: int) -> np.ndarray:
    """Per-bin ``size`` x ``size`` mean with mirrored borders (``dcba|abcd``), as
    ``scipy.ndimage.uniform_filter(E, size=(1, size, size))`` (mode 'reflect') computes it."""
    v = np.ascontiguousarray(volume, dtype=np.float32)
    out = np.empty_like(v)
    for l in range(v.shape[0]):
        cv2.blur(v[l], (size, size), dst=out[l], borderType=cv2.BORDER_REFLECT)
    return out
