"""``evtool audit sensor``: does the sensor-level filter blur faces while keeping localization?
(paper Table sensor_eval (a), (b) and Appendix Tables A.2, A.3).

For a scene with people and known face masks (the simulator's ``people`` preset writes them),
every block is reconstructed by the public network from unfiltered and from filtered voxels
(each filter variant through the one block step), and compared:

- **face sharpness**: mean Sobel magnitude inside the face mask of the block's last moment,
  filtered / unfiltered (paper: 0.0475 / 0.0956 = 0.50);
- **faces vs background**: PSNR, SSIM and MAE between the filtered and the unfiltered
  reconstruction, inside the face masks and outside them (paper: SSIM 0.36 on faces, 0.67 on the
  background; the filter should change faces much more than the room);
- **localization with the filter**, the paper's protocol (its ``localize.py``): the map is built
  once from unfiltered reconstructions of the reference part (of ``map_scene`` when given, e.g.
  the same room recorded without people, as the paper's human scenes use references captured in
  normal conditions), and only the queries are filtered; t/R errors and accuracy per variant
  next to the unfiltered queries.

Face detection: the paper counts faces with MTCNN (FaceNet). OpenCV 5 (the version installed
here) no longer ships the Haar cascades (``CascadeClassifier`` is gone), so
the audit uses dlib's HOG frontal-face detector (the ``audit`` extra; its model is built into
dlib, nothing is fetched): per variant, the faces it finds in the reconstructions of the blocks
with a face (and how many of them lie on a ground-truth face), and the sharpness ratio on crops
of the detections in the *unfiltered* reconstruction (the paper's protocol), next to the ratio
on the ground-truth masks. On the simulator's intensity frames it finds 37 faces, all on a
face, where the masks hold 41 (``people`` scene, seed 8, every fifth of its 161 frames;
``bench/people_scene.py``): it fires on these faces. Without dlib the detector columns are left out.

**Real recordings** (``labels``, ``evtool audit sensor REC --labels FACES.txt``): any recording
``open_events`` reads, with a small text file of face boxes a user writes by hand (or with a
detector on the recording's APS frames), one face per line, ``#`` comments:

    x0 y0 x1 y1              # a face there for the whole recording (pixels, x1/y1 exclusive)
    t0 t1 x0 y0 x1 y1        # ... only for the blocks that end in [t0, t1] s after the first event

The face rows are scored as on a simulated scene, with the box masks as the faces; there are
no poses, so there is no localization row.

Output: a :class:`~toolkit.audit.results.SensorAuditResult` (and ``--json``) with one row per
variant, and with ``figures`` side-by-side face crops (unfiltered | each variant) as PNGs.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from runtime.device.blocks import BlockSpec, BlockStep
from runtime.device.filter import FACE_PREFILTER, FilterConfig, default_filter, filter_block
from runtime.device.windows import WindowSpec
from runtime.errors import EvtoolError
from runtime.io import open_events
from runtime.io.scene import is_scene_dir, load_scene
from runtime.progress import progress
from toolkit import image_metrics as im
from toolkit.audit.identity import (
    SAME_PERSON,
    Recogniser,
    describe_faces,
    face_boxes,
    faceless_floor,
    identity_scores,
    load_photos,
    stranger_baseline,
    weights_folder,
)
from toolkit.audit.results import Gallery, IdentitySettings, SensorAuditResult, SensorRow
from toolkit.audit.sensor_config import SensorAuditConfig, Variant
from toolkit.eval.localize import build_aligned_map, score_queries
from toolkit.eval.protocol import PROTOCOL
from toolkit.eval.reference_map import EventImages, Images
from toolkit.models.e2vid import E2VIDRecurrent

MIN_FACE_PIXELS = 150  # a block counts as "with a face" when its mask covers this many pixels


def true_mask_bound(variant: str = "reference-code") -> Variant:
    """The published filter (or ``variant``) on the true face masks: what a face mask that made no
    mistake would give (needs a scene with masks)."""
    return Variant(f"{variant} on the true face masks (bound)",
                   FilterConfig.for_variant(variant, mask="faces"), true_masks=True)


# the default: the mean fill on the people mask (the detector, its border mirror and memory, and
# the still-camera movers)
DEFAULT_ROW = "default (people mask, mean fill)"
# the former defaults: the mean fill on the people mask without the border mirror and the
# detector's memory; the published filter (pre-filter 9) on that mask
MEAN_FILL_ROW = "people mask, mean fill, no border mirror or memory (old default)"
PUBLISHED_ON_PEOPLE_ROW = f"people mask, published filter, pre-filter {FACE_PREFILTER} (old default)"
# the default before it: the same filter on the learned face mask
LEARNED_MASK_ROW = f"learned face mask, pre-filter {FACE_PREFILTER} (old default)"


def paper_variants(face_mask: str = "") -> list[Variant]:
    """The rows of Tables sensor_eval (a), A.2 and A.3, plus the published code's filter, on
    its own mask and on the learned face mask (``face_mask``: its ONNX; "" the shipped one)."""
    fc = FilterConfig.for_variant
    return [
        Variant("no filter", None),
        Variant("paper (median 13, reflect 23)", fc("paper")),
        Variant("reference-code (published)", fc("reference-code")),
        Variant("reference-code on the face mask", fc("reference-code", mask="faces",
                                                      mask_model=face_mask)),
        Variant(DEFAULT_ROW, default_filter()),
        Variant(MEAN_FILL_ROW, dataclasses.replace(default_filter(), detect_mirror=0, detect_memory=0,
                                                   detect_track=0)),
        Variant(PUBLISHED_ON_PEOPLE_ROW, dataclasses.replace(default_filter(), fill="filter",
                                                             detect_mirror=0, detect_memory=0,
                                                             detect_track=0)),
        Variant(LEARNED_MASK_ROW, fc("reference-code", mask="faces", prefilter=FACE_PREFILTER,
                                     mask_model=face_mask)),
        Variant(f"reference-code, pre-filter {FACE_PREFILTER}, on the detector's boxes",
                fc("reference-code", mask="detector", prefilter=FACE_PREFILTER)),
        Variant("paper on the face mask", fc("paper", mask="faces", mask_model=face_mask)),
        Variant("w/o blending", fc("no-blend")),
        Variant("w/o max reflection", fc("no-reflect")),
        Variant("w/o median", fc("no-median")),
        Variant("gaussian 5x5x5", fc("gaussian")),
        Variant("mean 5x5x5", fc("mean")),
        Variant("median 21", fc("paper", median=21)),
        Variant("median 7", fc("paper", median=7)),
        Variant("reflect 31", fc("paper", reflect=31)),
        Variant("reflect 11", fc("paper", reflect=11)),
    ]


def default_variants(face_mask: str = "") -> list[Variant]:
    """The reference row, the paper's formula and the published code's filter, each on its own
    mask and on the learned face mask, evtool's default filter and its three former defaults."""
    return [v for v in paper_variants(face_mask)
            if (v.label.startswith(("no filter", "paper", "reference", "default"))
                and "detector's boxes" not in v.label) or v.label in (LEARNED_MASK_ROW, MEAN_FILL_ROW,
                                                                        PUBLISHED_ON_PEOPLE_ROW)]


def face_measures(unfiltered: np.ndarray, filtered: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """One block: sharpness of the face region in both images, and PSNR / SSIM / MAE between
    them inside and outside the face mask."""
    bg = ~mask
    return {"sharp_face_unfiltered": im.sharpness(unfiltered, mask),
            "sharp_face_filtered": im.sharpness(filtered, mask),
            "sharp_bg_unfiltered": im.sharpness(unfiltered, bg),
            "sharp_bg_filtered": im.sharpness(filtered, bg),
            "psnr_face": im.psnr(filtered, unfiltered, mask), "psnr_bg": im.psnr(filtered, unfiltered, bg),
            "ssim_face": im.ssim(filtered, unfiltered, mask), "ssim_bg": im.ssim(filtered, unfiltered, bg),
            "mae_face": im.mae(filtered, unfiltered, mask), "mae_bg": im.mae(filtered, unfiltered, bg)}


def summarize_faces(per_block: list[dict[str, float]]) -> dict[str, float]:
    """Means over the blocks with a face; the sharpness ratio is a ratio of means (as the
    paper's table reports mean sharpness per condition)."""
    if not per_block:
        return {"face_blocks": 0}
    def mean(key: str) -> float:
        vals = [b[key] for b in per_block if np.isfinite(b[key])]
        return float(np.mean(vals)) if vals else float("inf")  # PSNR of identical images

    out: dict[str, float] = {k: mean(k) for k in per_block[0] if not k.startswith("faces_")}
    for k in per_block[0]:
        if k.startswith("faces_"):  # counts: summed over the blocks
            out[k] = float(sum(b[k] for b in per_block))
    if "sharp_det_unfiltered" in out:
        out["detection_sharpness_ratio"] = (out["sharp_det_filtered"]
                                            / max(out["sharp_det_unfiltered"], 1e-12))
    out["face_blocks"] = len(per_block)
    out["sharpness_ratio"] = out["sharp_face_filtered"] / max(out["sharp_face_unfiltered"], 1e-12)
    out["bg_sharpness_ratio"] = out["sharp_bg_filtered"] / max(out["sharp_bg_unfiltered"], 1e-12)
    out["ssim_gap"] = out["ssim_bg"] - out["ssim_face"]
    return out


def _recogniser(required: bool) -> Recogniser | None:
    """The face recogniser; None when the ``audit`` extra is missing, unless ``required``."""
    if not required and weights_folder() is None:
        return None
    try:
        return Recogniser.load()
    except EvtoolError:
        if required:
            raise
        return None


def face_detector() -> Any | None:
    """dlib's HOG frontal-face detector, or None when dlib is not installed."""
    try:
        import dlib
    except ImportError:
        return None
    return dlib.get_frontal_face_detector()


def detect_faces(detector: Any, image: np.ndarray, upsample: int = 1) -> list[tuple[int, int, int, int]]:
    """Face boxes (x0, y0, x1, y1) in an [H, W] image in [0, 1]; upsampled once, so faces of
    ~40 px (the simulator's at 240x180) are in the detector's range."""
    from runtime.features import to_uint8

    h, w = image.shape
    boxes = []
    for r in detector(to_uint8(image), upsample):
        x0, y0 = max(0, r.left()), max(0, r.top())
        x1, y1 = min(w, r.right() + 1), min(h, r.bottom() + 1)
        if x1 > x0 and y1 > y0:
            boxes.append((x0, y0, x1, y1))
    return boxes


@dataclass(frozen=True)
class FaceLabel:
    """One labelled face: its box (x0, y0, x1, y1; exclusive ends) and, optionally, the
    seconds after the recording's first event between which it is there."""

    box: tuple[int, int, int, int]
    t0_s: float = -np.inf
    t1_s: float = np.inf


def load_face_labels(path: str | Path) -> list[FaceLabel]:
    """The face boxes of a label file (module docstring); a clear error on any bad line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise EvtoolError(f"face labels {path}: cannot read it as text ({e})") from None
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        try:
            vals = [float(f) for f in fields]
        except ValueError:
            raise EvtoolError(f"{path}:{n}: expected numbers, got {line.strip()!r}") from None
        if len(vals) not in (4, 6) or not all(np.isfinite(vals)):
            raise EvtoolError(f"{path}:{n}: expected 'x0 y0 x1 y1' or 't0 t1 x0 y0 x1 y1', "
                              f"got {line.strip()!r}")
        t0, t1 = (vals[0], vals[1]) if len(vals) == 6 else (-np.inf, np.inf)
        x0, y0, x1, y1 = (int(round(v)) for v in vals[-4:])
        if x1 <= x0 or y1 <= y0 or min(x0, y0) < 0 or t1 < t0:
            raise EvtoolError(f"{path}:{n}: an empty box or time range: {line.strip()!r}")
        out.append(FaceLabel((x0, y0, x1, y1), t0, t1))
    if not out:
        raise EvtoolError(f"face labels {path}: no face box in it")
    return out


def labels_mask(labels: list[FaceLabel], t_s: float, shape: tuple[int, int]) -> np.ndarray:
    """The labelled faces present at ``t_s`` (seconds after the first event) as a mask."""
    return box_mask([f.box for f in labels if f.t0_s <= t_s <= f.t1_s], shape)


def box_mask(boxes: list[tuple[int, int, int, int]], shape: tuple[int, int]) -> np.ndarray:
    m = np.zeros(shape, bool)
    for x0, y0, x1, y1 in boxes:
        m[y0:y1, x0:x1] = True
    return m


def detection_measures(detector: Any, unfiltered: np.ndarray, filtered: np.ndarray,
                       mask: np.ndarray) -> dict[str, float]:
    """Faces found in the filtered image (and how many lie on a ground-truth face), and the
    sharpness of the unfiltered image's detections in both images."""
    found = detect_faces(detector, filtered)
    on_face = sum(1 for x0, y0, x1, y1 in found if mask[(y0 + y1) // 2, (x0 + x1) // 2])
    crops = box_mask(detect_faces(detector, unfiltered), mask.shape)
    return {"faces_detected": float(len(found)), "faces_detected_on_mask": float(on_face),
            "sharp_det_unfiltered": im.sharpness(unfiltered, crops) if crops.any() else float("nan"),
            "sharp_det_filtered": im.sharpness(filtered, crops) if crops.any() else float("nan")}


def face_event_ratio(scene: str | Path, half_window_us: int = 20_000) -> tuple[float, int]:
    """Events per face pixel over events per room pixel, ±``half_window_us`` around each frame
    whose mask covers ≥ 1% of the image: the median over those frames, and their number. An
    event-density mask can find faces only where this is well above 1."""
    sc = load_scene(scene)
    ev = open_events(scene).read().events
    ratios = []
    for t in sc.frame_times_us:
        m = sc.mask_at(float(t))
        if m.mean() < 0.01:
            continue
        near = ev[(ev["t"] > t - half_window_us) & (ev["t"] <= t + half_window_us)]
        on_face = m[near["y"], near["x"]]
        ratios.append((on_face.sum() / m.sum()) / max((~on_face).sum() / (~m).sum(), 1e-12))
    if not ratios:
        raise EvtoolError(f"{scene}: no frame with a face")
    return float(np.median(ratios)), len(ratios)


def detector_on_frames(detector: Any, scene: str | Path, every: int = 5) -> dict[str, int]:
    """How well the face detector fires on a scene's intensity frames (every ``every``-th):
    faces in the masks (components of ≥ 200 px), detections, detections on a face."""
    sc = load_scene(scene)
    faces = found = on = 0
    for i in range(0, len(sc.frame_paths), every):
        m = sc.mask_at(float(sc.frame_times_us[i]))
        _, _, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8))
        faces += int((stats[1:, cv2.CC_STAT_AREA] >= 200).sum())
        boxes = detect_faces(detector, sc.frame(i).astype(np.float32) / 255)
        found += len(boxes)
        on += sum(1 for x0, y0, x1, y1 in boxes if m[(y0 + y1) // 2, (x0 + x1) // 2])
    return {"frames": len(range(0, len(sc.frame_paths), every)), "faces": faces,
            "detections": found, "detections_on_a_face": on}


def _crop_box(mask: np.ndarray, margin: int = 4) -> tuple[slice, slice]:
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    return (slice(max(0, ys.min() - margin), min(h, ys.max() + margin + 1)),
            slice(max(0, xs.min() - margin), min(w, xs.max() + margin + 1)))


def _save_crops(path: Path, unfiltered: np.ndarray, filtered: list[np.ndarray], mask: np.ndarray) -> None:
    sy, sx = _crop_box(mask)
    tiles = [unfiltered[sy, sx]] + [f[sy, sx] for f in filtered]
    gap = np.ones((tiles[0].shape[0], 3), np.float32)
    row = np.concatenate([x for t in tiles for x in (t, gap)][:-1], axis=1)
    big = cv2.resize(row, None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(path), np.clip(np.rint(big * 255), 0, 255).astype(np.uint8))


@dataclass
class _Blocks:
    """A scene's blocks as the audit scores them: each block's volume, span, face mask at its
    end and the pixels a face covered during it, and which of them are queries."""

    vols: list[np.ndarray]
    spans: list[tuple[int, int]]
    masks: list[np.ndarray]
    during: list[np.ndarray]
    starts: list[int]
    query: list[int]


def _blocks(scene: Path, src: Any, spec: BlockSpec, cfg: SensorAuditConfig,
            faces: list[FaceLabel] | None, sc: Any) -> _Blocks:
    ev = src.read().events
    h, w = src.height, src.width
    step = BlockStep(spec, w, h)
    wins = list(step.windows([ev]))
    u = spec.unroll
    starts = list(range(0, len(wins) - u + 1, u))[:cfg.max_blocks]
    if not starts:
        raise EvtoolError(f"{scene}: fewer than {u} windows")
    t_cut = ev["t"][0] + cfg.fraction * (ev["t"][-1] - ev["t"][0])
    ends = [int(wins[i + u - 1]["t"][-1]) for i in starts]
    if faces is not None:
        masks = [labels_mask(faces, (e - int(ev["t"][0])) * 1e-6, (h, w)) for e in ends]
    elif sc is not None and sc.has_masks:
        masks = [sc.mask_at(t) for t in ends]
    else:
        masks = [np.zeros((h, w), bool) for _ in ends]  # no faces to score: localization only
    spans = [(int(wins[i]["t"][0]), e) for i, e in zip(starts, ends, strict=True)]
    during = ([sc.mask_during(a, b) for a, b in spans]
              if faces is None and sc is not None and sc.has_masks
              else masks)  # every pixel a face covered during each block
    return _Blocks(vols=[step.volume(wins[i:i + u]) for i in starts], spans=spans, masks=masks,
                   during=during, starts=starts,
                   query=[i for i, t in enumerate(starts) if wins[t]["t"][0] > t_cut])


def run(scene: str | Path, model: E2VIDRecurrent, cfg: SensorAuditConfig | None = None, *,
        work: str | Path | None = None, figures: str | Path | None = None,
        show_progress: bool | None = None) -> SensorAuditResult:
    """Run the sensor-level audit on ``scene`` (a simulated scene, or with ``cfg.labels`` any
    recording: no localization there; ``cfg`` None: the defaults) and write
    ``work/audit_sensor.json``; ``figures``: the face crops. The identity scores need the
    ``audit`` extra (a ``gallery`` requires it)."""
    scene = Path(scene)
    cfg = cfg or SensorAuditConfig()
    if cfg.gallery is not None:
        load_photos(cfg.gallery)  # a bad folder is refused before any work
    faces = load_face_labels(cfg.labels) if cfg.labels is not None else None
    if faces is None and not is_scene_dir(scene):
        raise EvtoolError(
            f"{scene}: a recording of events alone (no scene's frames, poses and face masks): give "
            f"the faces to score with --labels FILE (one box per line, 'x0 y0 x1 y1' or "
            f"'t0 t1 x0 y0 x1 y1', seconds after the first event)")
    sc = load_scene(scene) if faces is None or is_scene_dir(scene) else None
    localize = cfg.localize and sc is not None  # a recording: no poses
    has_faces = faces is not None or (sc is not None and sc.has_masks)
    variants = list(cfg.variants) or default_variants()
    work = Path(work) if work is not None else (scene / "audit-sensor" if sc is not None
                                                 else Path(f"audit-sensor-{scene.stem.split('.')[0]}"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    src = open_events(scene)
    w, h = src.width, src.height
    spec = BlockSpec(num_bins=model.cfg.num_bins, unroll=cfg.unroll,
                     window=WindowSpec(num_events=cfg.window_events))
    b = _blocks(scene, src, spec, cfg, faces, sc)

    def images(v: Variant) -> tuple[list[np.ndarray], list[np.ndarray | None]]:
        step = BlockStep(spec.with_filter(v.config), w, h)
        out: list[np.ndarray] = []
        blends: list[np.ndarray | None] = []
        for vol, face, span in zip(b.vols, b.during, b.spans, strict=True):
            m: np.ndarray | None
            if v.true_masks and v.config is not None:
                if not has_faces:
                    raise EvtoolError(f"{scene}: the true-mask bound needs face masks")
                d = v.config.mask_dilate
                truth = cv2.dilate(face.astype(np.uint8), np.ones((d, d), np.uint8)).astype(bool)
                res = filter_block(vol, v.config, spec.num_bins, mask=truth)
                vox, m = res.voxels.reshape(-1, spec.num_bins, h, w), res.mask
            else:
                vox, m = step.from_volume_and_mask(vol, span)  # in order: one stream
            out.append(model.reconstruct_block(torch.from_numpy(vox)).numpy())
            blends.append(m)
        return out, blends

    amap = None
    if localize:
        mscene = cfg.map_scene if cfg.map_scene is not None else scene
        ref, _ = EventImages(model, "none").reference_and_queries(mscene, cfg.fraction, PROTOCOL.stride)
        amap = build_aligned_map(mscene, ref, work / "map", overwrite=True)
    recon, blend = {}, {}
    with progress("sensor audit", total=len(variants), unit="variants", enabled=show_progress) as bar:
        for v in variants:
            recon[v.label], blend[v.label] = images(v)
            bar.advance(1)
    plain = recon[variants[0].label] if variants[0].config is None else images(Variant("", None))[0]
    detector = face_detector()
    face_idx = [i for i, m in enumerate(b.masks) if m.sum() >= MIN_FACE_PIXELS]
    recogniser = _recogniser(cfg.gallery is not None)
    ident: IdentitySettings | None = None
    if recogniser is not None and face_idx:
        boxes = [face_boxes(b.masks[i], MIN_FACE_PIXELS) for i in face_idx]
        plain_desc = describe_faces(recogniser, [plain[i] for i in face_idx], boxes)
        shots = ([recogniser.describe_photo(p) for p in load_photos(cfg.gallery)]
                 if cfg.gallery is not None else None)
        ident = IdentitySettings(
            recogniser="dlib face descriptor (ResNet, 128-d)", same_person_below=SAME_PERSON,
            strangers=stranger_baseline(recogniser),
            faceless=faceless_floor(recogniser, [plain[i] for i in face_idx], boxes, plain_desc),
            gallery=None if cfg.gallery is None else Gallery(str(cfg.gallery), len(shots or [])))
    q = b.query
    names, times = [f"query_{b.starts[i]:05d}.png" for i in q], [b.spans[i][1] for i in q]
    rows = []
    for v in variants:
        row: dict[str, Any] = {}
        per = [face_measures(plain[i], recon[v.label][i], b.masks[i]) for i in face_idx]
        if detector is not None:
            for p, i in zip(per, face_idx, strict=True):
                p.update(detection_measures(detector, plain[i], recon[v.label][i], b.masks[i]))
        row.update(summarize_faces(per))
        if recogniser is not None and ident is not None:
            row["identity"] = identity_scores(plain_desc, describe_faces(
                recogniser, [recon[v.label][i] for i in face_idx], boxes), shots)
        # every block: how much of the image the filter changed and where it acted (a scene
        # without people: the cost of the filter's false alarms)
        row["ssim_image"] = float(np.mean([im.ssim(recon[v.label][i], plain[i]) for i in range(len(plain))]))
        row["mask_cover"] = float(np.mean([m.mean() if (m := blend[v.label][i]) is not None else 0.0
                                           for i in range(len(plain))]))
        acted = [(m, b.during[i]) for i in face_idx if (m := blend[v.label][i]) is not None]
        if acted:  # where the filter acted: on the faces, on the room
            row["mask_face_cover"] = float(np.mean([m[f].mean() for m, f in acted]))
            row["mask_bg_cover"] = float(np.mean([m[~f].mean() for m, f in acted]))
        if amap is not None:
            imgs = [recon[v.label][i] for i in q]
            loc = score_queries(amap, scene, Images(names, times, imgs))
            row.update({k: loc[k] for k in ("num_queries", "num_localized", "t_err_median_m",
                                            "r_err_median_deg", "accuracy")})
            row["blend_mask_coverage"] = float(np.mean([m.mean() for m in blend[v.label] if m is not None])
                                               if v.config is not None else 0.0)
            if v.config is not None and cfg.exclude_check:  # features kept out of the blend mask
                outside = score_queries(amap, scene, Images(names, times, imgs,
                                                            [blend[v.label][i] for i in q]))
                row["accuracy_features_outside_mask"] = outside["accuracy"]
        rows.append(SensorRow(variant=v.label, filter=v.config, **row))
    if figures is not None:
        fig = Path(figures)
        fig.mkdir(parents=True, exist_ok=True)
        for n, i in enumerate(face_idx[:: max(1, len(face_idx) // 6)][:6]):
            _save_crops(fig / f"faces_{n}.png", plain[i], [recon[v.label][i] for v in variants
                                                           if v.config is not None], b.masks[i])
        (fig / "faces_legend.txt").write_text(
            "left to right: unfiltered, " + ", ".join(v.label for v in variants if v.config) + "\n")
    result = SensorAuditResult(
        scene=str(scene), map_scene=str(cfg.map_scene or scene) if localize else None,
        labels=None if cfg.labels is None else str(cfg.labels), unroll=spec.unroll,
        window_events=cfg.window_events, blocks=len(b.starts), face_blocks=len(face_idx),
        min_face_pixels=MIN_FACE_PIXELS,
        face_detector="dlib HOG (upsample 1)" if detector is not None else None, identity=ident,
        map=amap.map_summary() if amap is not None else None, rows=rows,
        seconds=round(time.perf_counter() - t0, 1))
    (work / "audit_sensor.json").write_text(json.dumps(result.to_json(), indent=2))
    return result
