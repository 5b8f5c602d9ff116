"""Slow, literal implementations used as test oracles and benchmark baselines.

Each function here is written as directly as possible from the formula it implements, with
no regard for speed, so that the fast kernels elsewhere can be checked against it.
"""

from __future__ import annotations

import numpy as np


def events_to_voxel_addat(t: np.ndarray, x: np.ndarray, y: np.ndarray, p: np.ndarray,
                          num_bins: int, width: int, height: int,
                          normalize: bool = True) -> np.ndarray:
    """E2VID's ``events_to_voxel_grid`` + normalisation, in its ``np.add.at`` form.

    As in E2VID: float64 weights added into a float32 grid, left-bin weights first.
    """
    voxel = np.zeros(num_bins * height * width, dtype=np.float32)
    if len(t) == 0:
        return voxel.reshape(num_bins, height, width).astype(np.float32)
    t = t.astype(np.float64)
    span = t[-1] - t[0]
    ts = (num_bins - 1) * (t - t[0]) / (span if span > 0 else 1.0)
    if span == 0:
        ts = np.zeros_like(ts)
    tis = ts.astype(np.int64)
    dts = ts - tis
    pols = p.astype(np.float64)
    xs = x.astype(np.int64)
    ys = y.astype(np.int64)
    valid = tis < num_bins
    np.add.at(voxel, xs[valid] + ys[valid] * width + tis[valid] * width * height,
              pols[valid] * (1.0 - dts[valid]))
    valid = (tis + 1) < num_bins
    np.add.at(voxel, xs[valid] + ys[valid] * width + (tis[valid] + 1) * width * height,
              pols[valid] * dts[valid])
    grid = voxel.reshape(num_bins, height, width)
    voxel = grid  # type: ignore[assignment]  # [B, H, W] from here on
    if normalize:
        nz = voxel != 0
        nnz = nz.sum()
        if nnz > 0:
            mean = voxel.sum() / nnz
            std = np.sqrt(max((voxel ** 2).sum() / nnz - mean ** 2, 0.0))
            if std < 1e-12:
                std = 1.0
            voxel = nz * (voxel.astype(np.float64) - mean) / std
    return voxel.astype(np.float32)


def events_to_voxel_loops(t: np.ndarray, x: np.ndarray, y: np.ndarray, p: np.ndarray,
                          num_bins: int, width: int, height: int) -> np.ndarray:
    """The paper's eq. (voxel) with a loop over every bin and event (no normalisation)."""
    out = np.zeros((num_bins, height, width), dtype=np.float64)
    if len(t) == 0:
        return out
    span = float(t[-1] - t[0])
    for i in range(len(t)):
        ts = (num_bins - 1) * (float(t[i]) - float(t[0])) / span if span > 0 else 0.0
        for b in range(num_bins):
            out[b, int(y[i]), int(x[i])] += float(p[i]) * max(0.0, 1.0 - abs(b - ts))
    return out


# ---- sensor-level filter (paper §Sensor-Level, Appendix B), one voxel at a time -------------


def median_filter_loops(e: np.ndarray, window: int) -> np.ndarray:
    """E_med(l, m, n) = median(E[l-k : l+k+1, m, n]), window truncated at the ends."""
    t, h, w = e.shape
    k = window // 2
    out = np.zeros_like(e, dtype=np.float64)
    for l in range(t):
        for m in range(h):
            for n in range(w):
                out[l, m, n] = np.median(e[max(0, l - k): l + k + 1, m, n])
    return out


def max_reflection_loops(e: np.ndarray, window: int) -> np.ndarray:
    """E_ref(l, m, n) = E(l, 2m*-m, 2n*-n), (m*, n*) = first argmax of |E| in the window."""
    t, h, w = e.shape
    k = window // 2
    out = np.zeros_like(e, dtype=np.float64)
    for l in range(t):
        for m in range(h):
            for n in range(w):
                best, bm, bn = -1.0, m, n
                for mm in range(max(0, m - k), min(h, m + k + 1)):  # raster order
                    for nn in range(max(0, n - k), min(w, n + k + 1)):
                        if abs(e[l, mm, nn]) > best:
                            best, bm, bn = abs(e[l, mm, nn]), mm, nn
                rm = min(max(2 * bm - m, 0), h - 1)  # outside the sensor: clamp
                rn = min(max(2 * bn - n, 0), w - 1)
                out[l, m, n] = e[l, rm, rn]
    return out


def blend_mask_loops(e: np.ndarray) -> np.ndarray:
    t, h, w = e.shape
    es = np.zeros((h, w))
    for m in range(h):
        for n in range(w):
            es[m, n] = sum(abs(float(e[l, m, n])) for l in range(t))
    mu = es.mean()
    sigma = np.sqrt(((es - mu) ** 2).mean())
    return es > mu + sigma


def smooth3d_loops(e: np.ndarray, weights_1d: np.ndarray) -> np.ndarray:
    """Separable 3D filter with replicated borders, as a literal triple sum."""
    t, h, w = e.shape
    k = len(weights_1d) // 2
    out = np.zeros_like(e, dtype=np.float64)
    for l in range(t):
        for m in range(h):
            for n in range(w):
                acc = 0.0
                for a in range(-k, k + 1):
                    for b in range(-k, k + 1):
                        for c in range(-k, k + 1):
                            ll = min(max(l + a, 0), t - 1)
                            mm = min(max(m + b, 0), h - 1)
                            nn = min(max(n + c, 0), w - 1)
                            acc += (weights_1d[a + k] * weights_1d[b + k] * weights_1d[c + k]
                                    * e[ll, mm, nn])
                out[l, m, n] = acc
    return out


def mean2d_loops(e: np.ndarray, size: int) -> np.ndarray:
    """Per-bin spatial box mean with replicated borders."""
    t, h, w = e.shape
    k = size // 2
    out = np.zeros_like(e, dtype=np.float64)
    for l in range(t):
        for m in range(h):
            for n in range(w):
                acc = 0.0
                for b in range(-k, k + 1):
                    for c in range(-k, k + 1):
                        acc += e[l, min(max(m + b, 0), h - 1), min(max(n + c, 0), w - 1)]
                out[l, m, n] = acc / size ** 2
    return out


def reference_code_loops(e: np.ndarray, median: int = 5, reflect: int = 23, prefilter: int = 5,
                         mad_k: float = 1.0, dilate: int = 3) -> np.ndarray:
    """The published code's filter (``apply_voxel_weight``) as DESIGN §3 describes it, step by
    step with loops, in float64: the oracle of the ``reference-code`` variant."""
    e = e.astype(np.float64)
    t, h, w = e.shape

    def mirror(i: int, n: int) -> int:  # scipy mode 'reflect': d c b a | a b c d | d c b a
        i %= 2 * n
        return i if i < n else 2 * n - 1 - i

    # 1. mean pre-filter (1, k, k), mirrored borders
    k = prefilter // 2
    pre = np.empty_like(e)
    for l in range(t):
        for m in range(h):
            for n in range(w):
                pre[l, m, n] = np.mean([e[l, mirror(m + b, h), mirror(n + c, w)]
                                        for b in range(-k, k + 1) for c in range(-k, k + 1)])
    # 2. mask: E_s of the original voxels above median + k * MAD of its nonzero values, dilated
    es = np.abs(e).sum(0)
    nz = es[es != 0]
    med = np.median(nz)
    thres = es > med + mad_k * np.median(np.abs(nz - med))
    r = dilate // 2
    u = np.array([[thres[max(0, m - r): m + r + 1, max(0, n - r): n + r + 1].any()
                   for n in range(w)] for m in range(h)])
    # 3. temporal median of the pre-filtered voxels, window `median`, borders replicated
    hm = median // 2
    med_vox = pre.copy()
    for m, n in zip(*np.nonzero(u), strict=True):
        for l in range(t):
            med_vox[l, m, n] = np.median([pre[min(max(l + d, 0), t - 1), m, n]
                                          for d in range(-hm, hm + 1)])
    # 4. patch flips around local maxima of |pre| inside the mask, raster order
    hr = reflect // 2
    a = np.abs(pre)
    ref_vox = pre.copy()
    for l in range(t):
        for m in range(h):
            for n in range(w):
                if not u[m, n]:
                    continue
                win = a[l, max(0, m - hr): m + hr + 1, max(0, n - hr): n + hr + 1].max()
                if not (abs(win - a[l, m, n]) < 1e-6 and win > 1e-6):
                    continue
                if m - hr < 0 or m + hr + 1 > h or n - hr < 0 or n + hr + 1 > w:
                    continue
                patch = pre[l, m - hr: m + hr + 1, n - hr: n + hr + 1]
                ref_vox[l, m - hr: m + hr + 1, n - hr: n + hr + 1] = patch[::-1, ::-1]
    # 5. blend with the original voxels
    return np.where(u[None], 0.5 * ref_vox + 0.5 * med_vox, e)


def sensor_filter_loops(e: np.ndarray, variant: str = "paper", median: int | None = None,
                        reflect: int = 23, smooth: int = 5, prefilter: int = 5,
                        mad_k: float = 1.0, dilate: int = 3) -> np.ndarray:
    """The whole filter, variant by variant, from the loop implementations above."""
    import cv2

    if variant == "reference-code":
        return reference_code_loops(e, median or 5, reflect, prefilter, mad_k, dilate)
    median = median or 13
    e = e.astype(np.float64)
    if variant == "no-blend":
        u = np.ones(e.shape[1:], bool)
    else:
        u = blend_mask_loops(e)
    if variant in ("gaussian", "mean"):
        k1 = (cv2.getGaussianKernel(smooth, 0).ravel() if variant == "gaussian"
              else np.full(smooth, 1.0 / smooth))
        avg = smooth3d_loops(e, k1)
    elif variant == "no-median":
        avg = max_reflection_loops(e, reflect)
    elif variant == "no-reflect":
        avg = median_filter_loops(e, median)
    else:
        avg = 0.5 * (median_filter_loops(e, median) + max_reflection_loops(e, reflect))
    return np.where(u[None], avg, e)


def background_activity_brute(t: np.ndarray, x: np.ndarray, y: np.ndarray, dt_us: int
                              ) -> np.ndarray:
    """keep(i) = some earlier event j (j < i) at one of the 8 neighbours of (x_i, y_i), not the
    pixel itself, with t_i - t_j <= dt: every pair compared (O(N²); a few thousand events)."""
    t, x, y = (np.asarray(a, np.int64) for a in (t, x, y))
    n = len(t)
    keep = np.zeros(n, bool)
    for i in range(n):
        j = np.arange(i)
        near = (np.abs(x[j] - x[i]) <= 1) & (np.abs(y[j] - y[i]) <= 1) \
            & ((x[j] != x[i]) | (y[j] != y[i]))
        keep[i] = bool(np.any(near & (t[i] - t[j] <= dt_us)))
    return keep


def evt3_reference(data: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Prophesee EVT 3.0, word by word from the format's specification (one 16-bit
    little-endian word at a time, type in the top 4 bits): t (µs), x, y, p of the CD events.

    EVT_ADDR_Y 0x0 sets y; EVT_ADDR_X 0x2 is one event at x (polarity bit 11); VECT_BASE_X 0x3
    sets the vector base x and polarity; VECT_12 0x4 / VECT_8 0x5 are events at base + each set
    bit, then base += 12 / 8; EVT_TIME_LOW 0x6 and EVT_TIME_HIGH 0x8 hold the 12 low and 12 high
    bits of a 24-bit µs time that wraps (a smaller high part than the last one is a wrap).
    Other types (triggers, continued, others) carry no CD event."""
    words = np.frombuffer(data[:len(data) // 2 * 2], "<u2")
    out: list[tuple[int, int, int, int]] = []  # (t, x, y, p)
    y = base_x = pol = 0
    t_high = t_low = wraps = 0
    last_high = -1
    for w in words.tolist():
        kind, v = w >> 12, w & 0xFFF
        if kind == 0x0:
            y = v & 0x7FF
        elif kind in (0x2, 0x4, 0x5):
            t = ((wraps << 24) | (t_high << 12)) | t_low
            if kind == 0x2:
                out.append((t, v & 0x7FF, y, (v >> 11) & 1))
            else:
                n = 12 if kind == 0x4 else 8
                for i in range(n):
                    if (v >> i) & 1:
                        out.append((t, base_x + i, y, pol))
                base_x += n
        elif kind == 0x3:
            base_x, pol = v & 0x7FF, (v >> 11) & 1
        elif kind == 0x6:
            t_low = v
        elif kind == 0x8:
            if v < last_high:
                wraps += 1
            t_high = last_high = v
    cols = np.asarray(out, np.int64).reshape(-1, 4)
    return cols[:, 0], cols[:, 1], cols[:, 2], cols[:, 3]


def evt3_encode(t: np.ndarray, x: np.ndarray, y: np.ndarray, p: np.ndarray) -> bytes:
    """CD events (t µs sorted, x, y, p in {0, 1}) as a Prophesee EVT 3.0 word stream, the plain
    way: an EVT_TIME_HIGH word whenever the 12 high bits change (and after a 24-bit wrap), then
    per event EVT_TIME_LOW, EVT_ADDR_Y and EVT_ADDR_X (no vectors). Test data for the readers that
    take EVT3 payloads (ROS ``EventPacket``); :func:`evt3_reference` decodes it back."""
    words: list[int] = []
    last_high = last_wrap = -1
    for ti, xi, yi, pi in zip(t.tolist(), x.tolist(), y.tolist(), p.tolist(), strict=True):
        wrap, high, low = ti >> 24, (ti >> 12) & 0xFFF, ti & 0xFFF
        if high != last_high or wrap != last_wrap:
            words.append(0x8000 | high)
            last_high, last_wrap = high, wrap
        words += [0x6000 | low, 0x0000 | (yi & 0x7FF), 0x2000 | ((pi & 1) << 11) | (xi & 0x7FF)]
    return np.asarray(words, "<u2").tobytes()


def ray_quad_hits_dense(rays: np.ndarray, o: np.ndarray, u: np.ndarray, v: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every quad against every ray at once (the simulator's render before its numba kernel,
    :func:`toolkit.simulator.scene._nearest_hits`): the nearest hit's quad, depth, ``s``, ``t``
    per ray ([3, N] rays, z = 1; quads ``o + s·u + t·v`` in the camera frame)."""
    rays = np.asarray(rays, np.float64)
    n = np.cross(u, v)
    den, ru, rv = n @ rays, u @ rays, v @ rays  # [Q, N]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.einsum("qi,qi->q", n, o)[:, None] / den
        s = (lam * ru - np.einsum("qi,qi->q", u, o)[:, None]) / np.einsum("qi,qi->q", u, u)[:, None]
        t = (lam * rv - np.einsum("qi,qi->q", v, o)[:, None]) / np.einsum("qi,qi->q", v, v)[:, None]
        valid = (lam > 1e-3) & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    lam = np.where(valid, lam, np.inf)
    best = np.argmin(lam, axis=0)
    cols = np.arange(lam.shape[1])
    return best, lam[best, cols], s[best, cols], t[best, cols]


def nms_greedy_numpy(boxes: np.ndarray, thr: float, mode: str = "union") -> np.ndarray:
    """The face detector's greedy non-maximum suppression, vectorised per kept box in numpy (its
    implementation until a numba loop replaced it; :func:`runtime.device.face_detect.nms` must
    keep the same indices): ``[K, >=5]`` boxes (score in column 4), the indices kept, best first;
    ``mode`` "union" (IoU) or "min" (intersection over the smaller box)."""
    if not len(boxes):
        return np.zeros(0, np.int64)
    x1, y1, x2, y2 = (boxes[:, i] for i in range(4))
    area = (x2 - x1 + 1) * (y2 - y1 + 1)
    order = np.argsort(-boxes[:, 4], kind="stable")
    keep = []
    while len(order):
        i, rest = order[0], order[1:]
        keep.append(i)
        iw = np.maximum(0.0, np.minimum(x2[i], x2[rest]) - np.maximum(x1[i], x1[rest]) + 1)
        ih = np.maximum(0.0, np.minimum(y2[i], y2[rest]) - np.maximum(y1[i], y1[rest]) + 1)
        inter = iw * ih
        den = np.minimum(area[i], area[rest]) if mode == "min" else area[i] + area[rest] - inter
        order = rest[inter / den <= thr]
    return np.asarray(keep, np.int64)
