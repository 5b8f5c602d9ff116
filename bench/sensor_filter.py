"""Sensor-level filter speed on realistic 50x180x240 blocks, one thread.

    .venv/bin/python bench/sensor_filter.py [--repeat 30] [--detector-before DIR]

Blocks are 10 windows x 5 bins of events from the simulator's `people` preset: one with
E2VID's window rule (0.35*W*H = 15,120 events per window, ~1.5e5 per block) and one with
30,000 events per window (~3e5 per block, the issue's and the paper's anchor). Compares, in
this process: ours (sparse, numba + OpenCV) with a breakdown by stage, ours dense, a naive scipy
`generic_filter` implementation, and the brute-force loop reference (timed on a crop and scaled:
it needs minutes for a whole block). Checks that they agree. With `../shared` present, also
the first block of the real DVXplorer recording (320x240). Best and median of the repeats
are printed: this machine's timings vary by +-30% from run to run.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _timing import best_and_median  # noqa: E402

from runtime.device.blocks import BlockSpec, BlockStep  # noqa: E402
from runtime.device.filter import (  # noqa: E402
    FilterConfig,
    blend_mask,
    default_filter,
    filter_block,
    max_reflection,
    reference_code_filter,
    sensor_filter,
    temporal_median,
)
from runtime.device.windows import WindowSpec  # noqa: E402
from toolkit.reference import sensor_filter_loops  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared/data/real/dvxplorer-sample.aedat4"


def timings(fn: Callable[[], object], repeat: int) -> tuple[float, float]:
    """(best, median) in ms."""
    best, median = best_and_median(fn, repeat)
    return best * 1e3, median * 1e3


def scipy_naive(v: np.ndarray, median: int, reflect: int) -> np.ndarray:
    """The obvious scipy version, dense: median_filter for the median (its borders replicate
    instead of truncating, so only interior bins are compared) and generic_filter with a Python
    callback to locate each window's maximum."""
    from scipy import ndimage

    med = ndimage.median_filter(v, size=(median, 1, 1), mode="nearest")
    half = reflect // 2
    t, h, w = v.shape
    mm, nn = np.mgrid[0:h, 0:w]
    ref = np.empty_like(v)
    for l in range(t):
        # flat index of the first maximum of |E| in the window (raster order); -1 pads the border
        loc = ndimage.generic_filter(np.abs(v[l]), lambda win: float(np.argmax(win)),
                                     size=reflect, mode="constant", cval=-1.0)
        dm, dn = loc // reflect - half, loc % reflect - half
        rr = np.clip(mm + 2 * dm, 0, h - 1).astype(int)  # 2(m + dm) - m
        cc = np.clip(nn + 2 * dn, 0, w - 1).astype(int)
        ref[l] = v[l][rr, cc]
    u = blend_mask(v)[None]
    return np.where(u, 0.5 * (med + ref), v)


def published_style(v: np.ndarray, median: int = 5, reflect: int = 23, mean_size: int = 5,
                    mad_k: float = 1.0, dilation: int = 3) -> np.ndarray:
    """The published code's filter as DESIGN §3 describes it, written the direct way (scipy
    filters, an OpenCV dilation, a Python loop over the local maxima): the baseline the
    ``reference-code`` variant is timed against."""
    from scipy import ndimage

    e = v.astype(np.float64)
    pre = ndimage.uniform_filter(e, size=(1, mean_size, mean_size))
    es = np.abs(e).sum(0)
    nz = es[es != 0]
    med = np.median(nz)
    u = ndimage.binary_dilation(es > med + mad_k * np.median(np.abs(nz - med)),
                                np.ones((dilation, dilation), bool))
    ys, xs = np.nonzero(u)
    med_vox = pre.copy()
    med_vox[:, ys, xs] = ndimage.median_filter(pre[:, ys, xs], footprint=np.ones((median, 1), bool),
                                               mode="nearest")
    a = np.abs(pre)
    peak_of = np.transpose(cv2.dilate(np.ascontiguousarray(np.transpose(a, (1, 2, 0))),
                                      np.ones((reflect, reflect), np.uint8)), (2, 0, 1))
    peaks = (np.abs(peak_of - a) < 1e-6) & (peak_of > 1e-6) & u[None]
    ref_vox = pre.copy()
    t, h, w = e.shape
    r = reflect // 2
    for b, y, x in zip(*np.nonzero(peaks), strict=True):
        if r <= y < h - r and r <= x < w - r:
            patch = pre[b, y - r:y + r + 1, x - r:x + r + 1]
            ref_vox[b, y - r:y + r + 1, x - r:x + r + 1] = patch[::-1, ::-1]
    return np.where(u[None], 0.5 * ref_vox + 0.5 * med_vox, e)


def compare_published(v: np.ndarray, repeat: int, detector_before: Path | None = None) -> None:
    cfg = FilterConfig.for_variant("reference-code")
    ours = timings(lambda: sensor_filter(v, cfg), repeat)
    t0 = time.perf_counter()
    theirs = published_style(v)
    t_pub = (time.perf_counter() - t0) * 1e3
    err = np.abs(sensor_filter(v, cfg) - theirs).max()
    print(f"  reference-code (ours)    {ours[0]:8.2f} / {ours[1]:6.2f}   (the published algorithm)")
    print(f"  published, direct scipy  {t_pub:8.0f}            ({t_pub / ours[0]:,.0f}x slower; "
          f"max |diff| {err:.1e})")
    from runtime.device.face_mask import DEFAULT_MODEL, face_masker

    if DEFAULT_MODEL.is_file():  # the published filter on the learned face mask
        masker = face_masker("", 0.5, 7)
        net = timings(lambda: masker(v, 5), repeat)
        on_faces = FilterConfig.for_variant("reference-code", mask="faces")
        both = timings(lambda: sensor_filter(v, on_faces), repeat)
        whole = timings(lambda: reference_code_filter(v, on_faces, masker(v, 5), v.copy(),
                                                      crop=False), repeat)
        print(f"  reference-code, face mask {both[0]:7.2f} / {both[1]:6.2f}   (the mask net "
              f"{net[0]:.2f} / {net[1]:.2f}; {masker(v, 5).mean():.1%} of pixels; whole-frame "
              f"computation {whole[0]:.2f} / {whole[1]:.2f})")
    from runtime.device.face_detect import detector_mask, integrated_image

    img = timings(lambda: integrated_image(v), repeat)
    det = timings(lambda: detector_mask(v), repeat)
    on_det = FilterConfig.for_variant("reference-code", mask="detector", prefilter=9)
    both = timings(lambda: sensor_filter(v, on_det), repeat)
    print(f"  reference-code, detector  {both[0]:7.2f} / {both[1]:6.2f}   (the mask: integrated "
          f"image {img[0]:.2f} / {img[1]:.2f}, MTCNN on it {det[0] - img[0]:.2f}; "
          f"{detector_mask(v).mean():.1%} of pixels)")
    dflt = timings(lambda: sensor_filter(v, default_filter()), repeat)
    print(f"  default                   {dflt[0]:7.2f} / {dflt[1]:6.2f}   ({default_filter().mask} mask, "
          f"pre-filter {default_filter().prefilter}, fill {default_filter().fill})")
    own = filter_block(v, default_filter()).mask
    alone = timings(lambda: filter_block(v, default_filter(), mask=own), repeat)
    print(f"  default on its mask, given {alone[0]:6.2f} / {alone[1]:6.2f}   (the filter alone: the "
          f"detector and its mask cost {dflt[0] - alone[0]:+.2f})")
    if detector_before is not None:  # the same cascade from other graph files, e.g. an older export
        other = dataclasses.replace(default_filter(), detect_model=str(detector_before))
        t = timings(lambda: sensor_filter(v, other), repeat)
        same = np.array_equal(sensor_filter(v, other), sensor_filter(v, default_filter()))
        print(f"  default, graphs of {detector_before}: {t[0]:.2f} / {t[1]:.2f} ({t[0] / dflt[0]:.2f}x "
              f"the shipped graphs' time; the same output: {same})")
    import runtime.device.face_detect as fd
    from toolkit.reference import nms_greedy_numpy

    d = default_filter()
    args = (d.detect_min_face, d.detect_threshold, d.detect_model, d.detect_mirror, d.detect_sure)
    fast = timings(lambda: fd.detector_boxes(v, *args), repeat)
    kept, fd.nms = fd.nms, nms_greedy_numpy  # the vectorised numpy form the numba loop replaced
    try:
        slow = timings(lambda: fd.detector_boxes(v, *args), repeat)
        same = fd.detector_boxes(v, *args).tobytes()
    finally:
        fd.nms = kept
    print(f"  the default's MTCNN        {fast[0]:6.2f} / {fast[1]:6.2f}   (NMS in numpy instead: "
          f"{slow[0]:.2f} / {slow[1]:.2f}; the same boxes: {same == fd.detector_boxes(v, *args).tobytes()})")
    flat = dataclasses.replace(default_filter(), detect_mirror=0)
    t = timings(lambda: sensor_filter(v, flat), repeat)
    print(f"  default, no border mirror {t[0]:7.2f} / {t[1]:6.2f}   (the mirror's cost: "
          f"{dflt[0] - t[0]:+.2f}; the memory's is a few boxes' overlaps)")
    for fill in ("filter", "mean"):  # the people mask with either fill, whatever the default is
        cfg_fill = dataclasses.replace(default_filter(), fill=fill)
        t = timings(lambda c=cfg_fill: sensor_filter(v, c), repeat)  # type: ignore[misc]
        print(f"  people mask, fill {fill:7s} {t[0]:7.2f} / {t[1]:6.2f}")


def make_block(events: np.ndarray, w: int, h: int, per_window: int) -> tuple[np.ndarray, int]:
    step = BlockStep(BlockSpec(window=WindowSpec(num_events=per_window)), w, h)
    wins = list(step.windows([events]))[:step.spec.unroll]
    if len(wins) < step.spec.unroll:
        raise SystemExit(f"simulation too short for 10 windows of {per_window} events")
    return step.volume(wins), sum(len(x) for x in wins)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--detector-before", type=Path, default=None,
                    help="a folder of face detector graphs to time against the shipped ones (e.g. "
                         "an earlier export: git show REV:models/face-detector/rnet.onnx > DIR/rnet.onnx)")
    ap.add_argument("--real", type=Path, default=REAL,
                    help="also time the first block of a real recording (skipped if absent)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from toolkit.simulator import preset_config, simulate

    res = simulate(preset_config("people", duration_s=2.0, seed=0), show_progress=False)
    w, h = res.config.width, res.config.height
    e2vid_rule = WindowSpec().resolved(w, h).num_events
    assert e2vid_rule is not None
    cfg = FilterConfig()
    print(f"sensor filter (median {cfg.median}, reflection {cfg.reflect}), 1 thread; "
          f"ms per block, best / median of {args.repeat}")
    for label, per_window in (("E2VID windows", e2vid_rule), ("3e5 events", 30_000)):
        v, n_events = make_block(res.events.events, w, h, per_window)
        ours = bench_block(v, n_events, label, cfg, args.repeat)
        if label == "E2VID windows":
            compare_naive(v, cfg, ours)
            compare_published(v, args.repeat, args.detector_before)
    if args.real.exists():
        from runtime.io import read_events

        rec = read_events(args.real)
        v, n_events = make_block(rec.events, rec.width, rec.height, 5000)
        bench_block(v, n_events, f"real: {args.real.name}, 5,000 events per window", cfg,
                    args.repeat)


def bench_block(v: np.ndarray, n_events: int, label: str, cfg: FilterConfig, repeat: int
                ) -> float:
    u = blend_mask(v)
    pix = np.flatnonzero(u)
    ours = timings(lambda: sensor_filter(v, cfg), repeat)
    med = timings(lambda: temporal_median(v, cfg.median, pix), repeat)
    ref = timings(lambda: max_reflection(v, cfg.reflect, pix), repeat)
    mask = timings(lambda: blend_mask(v), repeat)
    dense = timings(lambda: sensor_filter(v, FilterConfig(sparse=False)), 3)
    print(f"\nblock {v.shape} [{label}]: {n_events:,} events, {u.mean():.1%} of pixels in "
          f"the blend mask")
    print(f"  paper, sparse            {ours[0]:8.2f} / {ours[1]:6.2f}   (FilterConfig())")
    print(f"    temporal median        {med[0]:8.2f} / {med[1]:6.2f}   (masked pixels)")
    print(f"    maximum reflection     {ref[0]:8.2f} / {ref[1]:6.2f}   (masked pixels)")
    print(f"    blend mask (numpy)     {mask[0]:8.2f} / {mask[1]:6.2f}   (fused with the "
          "output copy in the filter)")
    print(f"  ours, dense              {dense[0]:8.2f} / {dense[1]:6.2f}")
    return ours[0]


def compare_naive(v: np.ndarray, cfg: FilterConfig, ours_ms: float) -> None:
    t0 = time.perf_counter()
    naive = scipy_naive(v, cfg.median, cfg.reflect)
    t_naive = (time.perf_counter() - t0) * 1e3
    crop = v[:, 60:84, 80:112]  # brute force on a crop, scaled by voxel count
    t0 = time.perf_counter()
    sensor_filter_loops(crop)
    t_loops = (time.perf_counter() - t0) * 1e3 * v.size / crop.size
    err = np.abs(sensor_filter(v, cfg) - naive)[6:-6].max()  # median borders differ
    print(f"  scipy generic_filter     {t_naive:8.0f}            "
          f"({t_naive / ours_ms:,.0f}x slower than ours)")
    print(f"  brute-force loops (est.) {t_loops:8.0f}            ({t_loops / ours_ms:,.0f}x slower)")
    print(f"  max |ours - scipy|       {err:.2e}  (bins 6..43)")

if __name__ == "__main__":
    main()
