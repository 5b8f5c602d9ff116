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
``reference-code``  the published ``apply_voxel_weight`` as DESIGN §3 describes  (code)
                   it: 5x5 mean pre-filter, temporal median 5 (replicated
                   borders), patch flips around local maxima, U from
                   E_s > median + 1·MAD of the nonzero E_s dilated by 3x3
=================  =========================================================  ===========

The ``reference-code`` row follows DESIGN §3's step-by-step description of the published code;
its parameters are options.

**Where the filter acts** (``mask``): ``events`` (default) is each variant's own mask from
event density (above); ``faces`` replaces it, for every variant but ``no-blend``, by the
learned face mask of :mod:`runtime.device.face_mask` (an onnxruntime model, ``mask_model``; the
shipped one when empty), thresholded at ``mask_threshold`` and dilated by ``mask_dilate``;
``detector`` by the boxes of :mod:`runtime.device.face_detect` (MTCNN, trained on real faces,
on the block's integrated events; ``detect_*``); ``people`` (what :func:`default_filter` uses)
by those boxes and, under a still camera (:func:`event_spread`), the density mask dilated by
``mover_dilate`` (:func:`still_camera_movers`). Under a moving camera event-density masks
select the room about as often as faces (docs/privacy.md): the filter then blurs both.

**What goes inside the mask** (``fill``): ``filter`` (the variant's median, reflection and
blend), ``mean`` (each connected region's own mean per bin: :func:`fill_regions`, what
:func:`default_filter` uses: a face recogniser no longer knows a face the mask covers) or
``drop`` (zeros: no events there).

Non-finite input (NaN, inf) is refused with an EvtoolError; sensors up to 65534 x 32767.

Speed (``bench/sensor_filter.py``, docs/notebook/sensor-filter.md): the paper's sparse acceleration
(filter only where U = 1) is the default for the blended variants, where it is exact. The
median runs many masked pixels at once through a pruned sorting network (vector min/max; two
neighbouring full windows share all but one sample each, so one network serves both). The
maximum search packs |E| and the raster position into one 64-bit key whose maximum is the
raster-first argmax, takes separable window maxima of keys with a few vector max passes over
rows streamed through ring buffers, and finishes the column maximum only at masked pixels.
About 8 ms per 50x180x240 block on one core here, identical to the loop reference.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from runtime.choices import FilterMask, FilterVariant
from runtime.device.face_detect import DetectionMemory, boxes_mask, detector_boxes
from runtime.device.face_mask import face_masker
from runtime.device.voxel import DEFAULT_BINS
from runtime.errors import EvtoolError

VARIANTS = tuple(v.value for v in FilterVariant)
MASKS = tuple(m.value for m in FilterMask)
FILLS = ("filter", "mean", "drop")


# the paper's Table A.3 sizes; the published code's EvHumans settings (DESIGN §3)
_DEFAULT_MEDIAN = {FilterVariant.REFERENCE_CODE.value: 5}
DEFAULT_MEDIAN, DEFAULT_REFLECT = 13, 23

# a detector box is "sure" at this probability: only a sure box may cross the left or right
# border of the image (a face entering or leaving the view, found on the mirrored image:
# detect_mirror) or be remembered for the next blocks (detect_memory). Weaker boxes are mostly
# the detector's false alarms (on real photographs under a panning camera its boxes on faces have
# median probability 0.85-0.90, those on the room 0.54; docs/notebook/privacy-sensor.md)
SURE = 0.6


@dataclass(frozen=True)
class FilterConfig:
    """One filter's settings. ``median`` left out (None) takes the variant's default: 13 bins
    (paper) or 5 (``reference-code``, the published code). ``FilterConfig()`` is the paper's
    formula with its Table A.3 sizes; what evtool applies when nothing is configured is
    :func:`default_filter`."""

    variant: str = "paper"
    median: int | None = None  # full temporal window (bins)
    reflect: int = DEFAULT_REFLECT  # full spatial window (pixels)
    smooth: int = 5  # gaussian / mean kernel size (Table A.2: 5x5x5)
    sparse: bool = True  # filter only where the blend mask is set (exact for blended variants)
    # reference-code variant (the published apply_voxel_weight, EvHumans settings)
    prefilter: int = 5  # mean pre-filter, spatial size
    mad_k: float = 1.0  # mask: E_s > median + mad_k * MAD (over the nonzero E_s)
    dilate: int = 3  # mask dilation, square size
    # where the filter acts: "events" (the variant's own mask) or "faces" (runtime/device/face_mask.py)
    mask: str = "events"
    mask_model: str = ""  # the face mask's ONNX file ("": the shipped models/face-mask.onnx)
    mask_threshold: float = 0.5
    mask_dilate: int = 7
    # mask "detector" (runtime/device/face_detect.py): MTCNN on the block's integrated image
    detect_min_face: int = 20  # pixels
    detect_threshold: float = 0.4  # every stage's face probability
    detect_grow: float = 0.3  # each box grown by this share of its width on every side
    detect_model: str = ""  # folder of the detector's three graphs ("": models/face-detector)
    # the image mirrored by this many pixels at its left and right borders, so half a face at
    # the border shows as a whole one (0: off); boxes crossing the border must be sure
    detect_mirror: int = 0
    # sure boxes also mask the next detect_memory blocks of the same stream, and a box the detector
    # found in two blocks the next detect_track blocks after it was last seen
    # (runtime/device/face_detect.py: DetectionMemory)
    detect_memory: int = 0
    detect_track: int = 0
    detect_sure: float = SURE  # a box's probability from which it is sure (SURE)
    # mask "people": the detector's boxes and, where the events cover less than still_share of
    # the sensor (event_spread; a still camera: what makes events is what moves), the published
    # density mask dilated by mover_dilate (still_camera_movers)
    still_share: float = 0.5
    mover_dilate: int = 9
    # what goes inside the mask: the variant's filter, or (FILLS) what carries no identity: each
    # connected region's own mean per bin ("mean": the events spread evenly over the region),
    # or nothing ("drop": no events there)
    fill: str = "filter"

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise EvtoolError(f"unknown filter variant {self.variant!r} "
                              f"(expected one of {', '.join(VARIANTS)})")
        if self.median is None:
            object.__setattr__(self, "median", _DEFAULT_MEDIAN.get(self.variant, DEFAULT_MEDIAN))
        if self.mask not in MASKS:
            raise EvtoolError(f"unknown filter mask {self.mask!r} (expected one of {', '.join(MASKS)})")
        if self.mask != FilterMask.EVENTS and self.variant == FilterVariant.NO_BLEND:
            raise EvtoolError("the no-blend variant filters every pixel: it takes no mask")
        if not 0.0 < self.mask_threshold < 1.0:
            raise EvtoolError(f"mask_threshold must be in (0, 1), got {self.mask_threshold}")
        if not 0.0 < self.detect_threshold < 1.0 or self.detect_min_face < 12 or self.detect_grow < 0:
            raise EvtoolError(f"detector settings: threshold {self.detect_threshold} must be in (0, 1), "
                              f"min_face {self.detect_min_face} >= 12 pixels, grow {self.detect_grow} >= 0")
        if min(self.detect_memory, self.detect_track, self.detect_mirror) < 0 or \
                not 0.0 < self.detect_sure < 1.0:
            raise EvtoolError(f"detector memory {self.detect_memory} / {self.detect_track} (blocks) and "
                              f"mirror {self.detect_mirror} (pixels) must be >= 0, detect_sure "
                              f"{self.detect_sure} in (0, 1)")
        if self.fill not in FILLS:
            raise EvtoolError(f"unknown filter fill {self.fill!r} (expected one of {', '.join(FILLS)})")
        if self.fill != "filter" and self.variant == FilterVariant.NO_BLEND:
            raise EvtoolError("the no-blend variant filters every pixel: a fill would erase the room")
        if not 0.0 <= self.still_share <= 1.0:
            raise EvtoolError(f"still_share must be in [0, 1], got {self.still_share}")
        for name in ("median", "reflect", "smooth", "prefilter", "dilate", "mask_dilate", "mover_dilate"):
            v = getattr(self, name)
            if v < 1 or v % 2 == 0:
                raise EvtoolError(f"filter window {name}={v} must be a positive odd number")

    @classmethod
    def for_variant(cls, variant: str, **kw: object) -> FilterConfig:
        return cls(variant=variant, **kw)  # type: ignore[arg-type]

    @property
    def uses_detector(self) -> bool:
        """Whether the mask is (or holds) the face detector's boxes."""
        return self.mask in (FilterMask.DETECTOR, FilterMask.PEOPLE)

    @property
    def median_window(self) -> int:
        assert self.median is not None  # set in __post_init__
        return self.median


# the default filter's mean pre-filter (the published code's is 5x5): on held-out `people`
# scenes the published sizes left faces at 0.60 / 0.65 of their sharpness, and so did the true
# face masks (0.60 / 0.63: the mask was not the limit); 9x9 gives 0.44 / 0.50 (docs/privacy.md)
FACE_PREFILTER = 9


# the default filter's smallest face for the detector (FilterConfig's own is 20): on real face
# photographs under a panning camera 16 px leaves 21% / 27% of the filtered faces the unfiltered
# person against 33% / 31% at 20 px, and touches less of a room without people (4.7% vs 7.0%);
# it costs ~9 ms more per block (bench/real_faces.py, docs/notebook/privacy-sensor.md)
DEFAULT_MIN_FACE = 16

# the default detector's border mirror (pixels) and memory (blocks for a box seen once, for one
# seen twice): on real photographs under a panning camera every face a recogniser still knew
# after the filter was one the mask had missed entirely (bench/face_misses.py): cut by the image
# border or missed for a block or two (these two help), or hardly moving in the image (never
# found: nothing here helps). With the mirror and both memories, 27% of 91
# filtered faces in four held-out scenes stay the unfiltered person against 41% without (12% /
# 12% / 26% / 64% against 21% / 27% / 58% / 64%), rooms without people at SSIM 0.966 / 0.984
# against 0.968 / 0.979 (bench/real_faces.py, docs/notebook/privacy-sensor.md)
DEFAULT_MIRROR, DEFAULT_MEMORY, DEFAULT_TRACK = 32, 1, 6


def default_filter() -> FilterConfig:
    """The filter evtool applies where none is configured (``--mode sensor|joint``, a device's
    ``--sensor-filter`` on a bundle exported without one, the demo): on the ``people`` mask,
    each region replaced by its own mean per bin (``fill="mean"``: no structure is left to
    recognise). The mask: the boxes of a face detector trained on real faces (MTCNN, every stage
    at 0.4, faces from 16 px, on the block's integrated events mirrored 32 px at its left and
    right borders so that faces cut by them are found; boxes grown 30%; the sure boxes of a
    stream's block also mask its next block, and those found in two blocks the next 6 after they
    were last seen) and, under a still camera (:func:`event_spread` < 0.5), whatever moves (the
    published density mask, dilated 9 px). Chosen on real faces by a face recogniser
    (docs/privacy.md, ``bench/real_faces.py``): on the true face masks the mean fill leaves 4-16%
    of faces the unfiltered person against 12-15% for the published filter; on the people mask
    27% of 91 in four scenes (41% without the border mirror and the memory), a room without
    people at SSIM 0.966-0.984. With ``fill="filter"`` it is the published filter with a 9x9
    pre-filter (:data:`FACE_PREFILTER`) on the same mask."""
    return FilterConfig(variant="reference-code", mask="people", prefilter=FACE_PREFILTER, fill="mean",
                        detect_min_face=DEFAULT_MIN_FACE, detect_mirror=DEFAULT_MIRROR,
                        detect_memory=DEFAULT_MEMORY, detect_track=DEFAULT_TRACK)


# ---- temporal median: selection networks, pixel-parallel -----------------------------------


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
def _median_networks(half: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
def _median_kernel(x: np.ndarray, half: int, nets: np.ndarray, offs: np.ndarray,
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
def _copy_abs_sum(v: np.ndarray, out: np.ndarray, es: np.ndarray) -> None:
    """out = v and es = sum over bins of |v| (float64, bin by bin like numpy's sum(axis=0))."""
    for l in range(v.shape[0]):
        src = v[l]
        dst = out[l]
        for i in range(es.shape[0]):
            x = src[i]
            dst[i] = x
            es[i] += abs(np.float64(x))


@numba.njit(cache=True, nogil=True)
def _gather(v: np.ndarray, pix: np.ndarray, out: np.ndarray) -> None:
    for l in range(v.shape[0]):
        src = v[l]
        dst = out[l]
        for j in range(pix.shape[0]):
            dst[j] = src[pix[j]]


@numba.njit(cache=True, nogil=True)
def _scatter(values: np.ndarray, pix: np.ndarray, out: np.ndarray) -> None:
    for l in range(out.shape[0]):
        src = values[l]
        dst = out[l]
        for j in range(pix.shape[0]):
            dst[pix[j]] = src[j]


@numba.njit(cache=True, nogil=True)
def _scatter_mean(a: np.ndarray, b: np.ndarray, pix: np.ndarray, out: np.ndarray) -> None:
    for l in range(out.shape[0]):
        x = a[l]
        y = b[l]
        dst = out[l]
        for j in range(pix.shape[0]):
            dst[pix[j]] = np.float32(0.5) * (x[j] + y[j])


# ---- pieces --------------------------------------------------------------------------------


def _threshold(es: np.ndarray) -> np.ndarray:
    return es > es.mean() + es.std()


def blend_mask(volume: np.ndarray) -> np.ndarray:
    """U [H, W] bool: temporal sum of |E| above its mean + one standard deviation."""
    es = np.abs(volume).sum(axis=0, dtype=np.float64)
    return _threshold(es)


def _mad_mask(es: np.ndarray, k: float, dilate: int) -> np.ndarray:
    """The published code's mask from E_s [H, W]: above median + k·MAD of the *nonzero* E_s,
    dilated by a ``dilate`` x ``dilate`` square (outside the sensor counts as unset)."""
    nz = es[es != 0]
    if not len(nz):
        return np.zeros(es.shape, bool)
    med = np.median(nz)
    mad = np.median(np.abs(nz - med))
    u = (es > med + k * mad).astype(np.uint8)
    if dilate > 1:
        u = cv2.dilate(u, np.ones((dilate, dilate), np.uint8), borderType=cv2.BORDER_CONSTANT,
                       borderValue=0)
    return u.astype(bool)


STILL_GRID = (16, 12)  # the cells (across, down) over which still_camera_movers judges the spread


def event_spread(es: np.ndarray) -> float:
    """How evenly a block's events cover the sensor, from E_s [H, W]: the share of the cells of
    a 16×12 grid whose share of pixels with an event is at least half the whole image's (0 when
    there is no event). A moving camera makes events wherever there is texture: 0.86–1.0 in the
    simulator's rooms, 0.66–0.70 on the real Prophesee street from a moving car; before a still
    camera only the movers do: 0.33–0.40 on the real recordings of a person and of a figure
    (docs/notebook/privacy-sensor.md)."""
    active = (es != 0).astype(np.float32)
    share = float(active.mean())
    if share == 0.0:
        return 0.0
    cells = cv2.resize(active, STILL_GRID, interpolation=cv2.INTER_AREA)
    return float((cells >= 0.5 * share).mean())


def still_camera_movers(es: np.ndarray, cfg: FilterConfig) -> np.ndarray:
    """The ``people`` mask's second half, from E_s [H, W]: when the events cover less than
    ``cfg.still_share`` of the sensor (:func:`event_spread`), the camera is still and what makes
    events is what moves (people): the published density mask (median + ``mad_k``·MAD), dilated
    by ``cfg.mover_dilate`` (a face's cheeks make few events; its outline and features many).
    Under a moving camera this is empty: the density mask would select the room's texture."""
    if event_spread(es) >= cfg.still_share:
        return np.zeros(es.shape, bool)
    return _mad_mask(es, cfg.mad_k, cfg.mover_dilate)


def _pixels(shape: tuple[int, int], pixels: np.ndarray | None) -> np.ndarray:
    h, w = shape
    if pixels is None:
        return np.arange(h * w, dtype=np.int64)
    pix = np.asarray(pixels, dtype=np.int64).ravel()
    if len(pix) and (pix.min() < 0 or pix.max() >= h * w):
        raise EvtoolError(f"pixel index outside the {h}x{w} sensor")
    return pix


def _median_at(flat: np.ndarray, pix: np.ndarray, window: int) -> np.ndarray:
    x = np.empty((flat.shape[0], len(pix)), np.float32)
    _gather(flat, pix, x)
    out = np.empty_like(x)
    nets, offs, pair = _median_networks(window // 2)
    _median_kernel(x, window // 2, nets, offs, pair, out)
    return out


def temporal_median(volume: np.ndarray, window: int, pixels: np.ndarray | None = None
                    ) -> np.ndarray:
    """Median over ``window`` bins at ``pixels`` (flat indices; all by default): [T, P]."""
    t, h, w = volume.shape
    flat = np.ascontiguousarray(volume, dtype=np.float32).reshape(t, h * w)
    return _median_at(flat, _pixels((h, w), pixels), window)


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
    """Per-bin ``size`` x ``size`` mean with mirrored borders (``dcba|abcd``), as
    ``scipy.ndimage.uniform_filter(E, size=(1, size, size))`` (mode 'reflect') computes it."""
    v = np.ascontiguousarray(volume, dtype=np.float32)
    out = np.empty_like(v)
    for l in range(v.shape[0]):
        cv2.blur(v[l], (size, size), dst=out[l], borderType=cv2.BORDER_REFLECT)
    return out


def _median_nearest(src: np.ndarray, pix: np.ndarray, window: int) -> np.ndarray:
    """Temporal median at ``pix`` with the border bins replicated (scipy's mode 'nearest'),
    the published code's rule: [T, P]. The full-window kernel runs on the padded sequence."""
    t = src.shape[0]
    half = window // 2
    flat = src.reshape(t, -1)
    x = np.empty((t + 2 * half, len(pix)), np.float32)
    _gather(flat, pix, x[half:half + t])
    x[:half] = x[half]
    x[half + t:] = x[half + t - 1]
    out = np.empty_like(x)
    nets, offs, pair = _median_networks(half)
    _median_kernel(x, half, nets, offs, pair, out)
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
    src = _box2d(volume, cfg.prefilter) if cfg.prefilter > 1 else np.ascontiguousarray(volume)
    med = _median_nearest(src, pix, cfg.median_window)
    ref = (_patch_flips(src, mask, cfg.reflect) if cfg.reflect > 1 else src).reshape(t, h * w)
    _scatter_mean(med, np.ascontiguousarray(ref[:, pix]), pix, out.reshape(t, h * w))
    return out


# ---- the filter ----------------------------------------------------------------------------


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
    _copy_abs_sum(v.reshape(t, h * w), out.reshape(t, h * w), es)
    if not np.isfinite(es).all():
        raise EvtoolError("sensor filter input contains NaN or infinite values")
    if mask is not None:
        if mask.shape != (h, w):
            raise EvtoolError(f"filter mask of shape {mask.shape} for a {h}x{w} block")
        mask = np.asarray(mask, bool)
    elif cfg.mask == FilterMask.FACES:
        mask = face_masker(cfg.mask_model, cfg.mask_threshold, cfg.mask_dilate)(v, num_bins)
    elif cfg.uses_detector:
        boxes = detector_boxes(v, cfg.detect_min_face, cfg.detect_threshold, cfg.detect_model,
                               cfg.detect_mirror, cfg.detect_sure)
        mask = (memory.mask(boxes, span, (h, w), cfg.detect_grow)
                if memory is not None and span is not None
                else boxes_mask(boxes, (h, w), cfg.detect_grow))
        if cfg.mask == FilterMask.PEOPLE:
            mask |= still_camera_movers(es.reshape(h, w), cfg)
    elif cfg.variant == FilterVariant.REFERENCE_CODE:
        mask = _mad_mask(es.reshape(h, w), cfg.mad_k, cfg.dilate)
    elif cfg.variant == FilterVariant.NO_BLEND:
        mask = np.ones((h, w), bool)
    else:
        mask = _threshold(es).reshape(h, w)
    if cfg.fill != "filter":
        return Filtered(fill_regions(out, mask, cfg.fill), mask)
    if cfg.variant == FilterVariant.REFERENCE_CODE:
        return Filtered(reference_code_filter(v, cfg, mask, out), mask)
    return Filtered(_blend_filter(v, cfg, mask, out), mask)


def fill_regions(out: np.ndarray, mask: np.ndarray, fill: str) -> np.ndarray:
    """``out`` [T, H, W] (a copy of the block) with each connected region of ``mask`` replaced
    by what holds no face: its own mean over the region per bin (``mean``: the region's events
    spread evenly, so its overall brightness change survives and its structure does not), or
    zero (``drop``: as if no event fired there)."""
    if not mask.any():
        return out
    if fill == "drop":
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


def _blend_filter(v: np.ndarray, cfg: FilterConfig, mask: np.ndarray, out: np.ndarray) -> np.ndarray:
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
        avg = _smooth3d(v, cfg.smooth, cfg.variant).reshape(t, h * w)[:, pix]
    else:
        med = (_median_at(src.reshape(t, h * w), pix, cfg.median_window)
               if cfg.variant != FilterVariant.NO_MEDIAN else None)
        ref = max_reflection(src, cfg.reflect, pix) if cfg.variant != FilterVariant.NO_REFLECT else None
        if med is not None and ref is not None:
            if sparse:
                _scatter_mean(med, ref, pix, flat)
                return out
            avg = np.float32(0.5) * (med + ref)
        else:
            avg = med if med is not None else ref  # type: ignore[assignment]
    if sparse:
        _scatter(np.ascontiguousarray(avg, dtype=np.float32), pix, flat)
    else:  # dense: compute everywhere, then blend with U
        flat[:] = np.where(mask.reshape(1, -1), avg, flat)
    return out
