"""``evtool map``: the server's COLMAP map of a room, from its reference images.

Reference = the first 70% of a sequence (paper, Appendix D); the rest are queries, which
:mod:`toolkit.eval.localize` scores. Images come from the events (blocks of ``unroll`` windows
through the chosen mode's network, via the one block step :class:`runtime.device.blocks.BlockStep`)
or, for the ``intensity`` baseline, from the scene's intensity frames. Reference blocks
overlap (a new block every ``stride`` windows) so the map gets enough views; query blocks do
not.

Modes (DESIGN §1): ``none`` (public network), ``sensor`` (sensor filter on the queries, public
network), ``network`` (private network of a retrain run, with its watermark), ``joint``
(both).

Matching is exhaustive over at most ``max_reference`` (80) evenly spaced reference images:
a sweep revisits its views, and sequential matching (no loop closure without a vocabulary
tree) fragmented such maps and let them drift here (81 of 113 frames registered, 4.7°
systematic error, against 56 of 56 and 1.5° exhaustive on the same scene).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from runtime.calibration import Calibration, Undistorter
from runtime.choices import ProtectionMode
from runtime.device.blocks import BlockSpec, BlockStep
from runtime.device.denoise import DEFAULT_DENOISE, resolve_denoise
from runtime.device.filter import default_filter
from runtime.errors import EvtoolError
from runtime.features import extract_sift
from runtime.io import open_events
from runtime.io.scene import load_scene
from runtime.outputs import check_replaceable
from runtime.progress import progress
from runtime.server.mapping import (
    DEFAULT_MATCHER,
    DEFAULT_MAX_REFERENCE,
    DEFAULT_MIN_INLIERS,
    MAP_KIND,
    MapInfo,
    build_map,
)
from toolkit.eval.baselines import Representation
from toolkit.eval.protocol import PROTOCOL
from toolkit.models.e2vid import E2VIDRecurrent

MODES = tuple(m.value for m in ProtectionMode)


@dataclass
class Images:
    names: list[str]
    times_us: list[int]
    images: list[np.ndarray]
    excluded: list[np.ndarray | None] | None = None  # per image: no local features there


def mode_settings(mode: str, spec: BlockSpec, watermark: np.ndarray | None
                  ) -> tuple[BlockSpec, np.ndarray | None]:
    """The block spec and watermark of a protection mode: the sensor filter for ``sensor`` and
    ``joint`` (the spec's filter settings, else the defaults), the watermark for ``network``
    and ``joint``."""
    if mode not in MODES:
        raise EvtoolError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if mode in ("network", "joint") and watermark is None:
        raise EvtoolError(f"mode {mode} needs a retrain run (private network + watermark)")
    filt = (spec.sensor_filter or default_filter()) if mode in ("sensor", "joint") else None
    return spec.with_filter(filt), (watermark if mode in ("network", "joint") else None)


class EventImages:
    """Blocks of windows -> images with the chosen mode, through the one block step (or, with
    ``representation``, a structure-based baseline image of each block's events, no network).

    The paper's protocol (its ``localize.py``): the sensor filter protects the device's live
    view, so it runs on the query blocks; the map is built from unfiltered reconstructions
    unless ``filter_reference``. The watermark (network modes) goes into both. With
    ``exclude_filtered`` the query features are kept out of the filter's blend mask (measured:
    the mask is scattered over textured pixels, so too few features remain; off by default)."""

    def __init__(self, model: E2VIDRecurrent | None, mode: str, watermark: np.ndarray | None = None,
                 spec: BlockSpec | None = None, *, filter_reference: bool = False,
                 exclude_filtered: bool = False, representation: Representation | None = None
                 ) -> None:
        if (model is None) == (representation is None):
            raise EvtoolError("give either a network or an event representation")
        base = spec or BlockSpec(num_bins=model.cfg.num_bins if model is not None else 5)
        self.model, self.mode, self.representation = model, mode, representation
        self.spec, self.watermark = mode_settings(mode, base, watermark)
        self.filter_reference = filter_reference
        self.exclude_filtered = exclude_filtered
        self._read: tuple[tuple[Path, float], tuple[list[np.ndarray], float, int, int]] | None = None

    def steps(self, width: int, height: int) -> tuple[BlockStep, BlockStep]:
        """The block steps of the reference and of the query blocks."""
        query = BlockStep(self.spec, width, height, self.watermark)
        ref = (query if self.filter_reference
               else BlockStep(self.spec.with_filter(None), width, height, self.watermark))
        return ref, query

    def reference_and_queries(self, scene: Path, fraction: float = PROTOCOL.reference_fraction,
                              stride: int = PROTOCOL.stride, max_reference: int | None = DEFAULT_MAX_REFERENCE
                              ) -> tuple[Images, Images]:
        """Reference blocks (a new one every ``stride`` windows) ending in the first
        ``fraction`` of the sequence, at most ``max_reference`` of them evenly spaced (the ones
        :func:`make_map` keeps; the others are never reconstructed), and non-overlapping query
        blocks after it."""
        return (self.references(scene, fraction, stride, max_reference),
                self.queries(scene, fraction))

    def _windows(self, scene: Path, fraction: float
                 ) -> tuple[list[np.ndarray], float, int, int]:
        """The scene's windows, its reference/query cut and sensor size (read once for the
        references and the queries of the same scene)."""
        key = (Path(scene).resolve(), fraction)
        if self._read is None or self._read[0] != key:
            src = open_events(scene)
            ev = src.read().events
            t_cut = ev["t"][0] + fraction * (ev["t"][-1] - ev["t"][0])
            _, query_step = self.steps(src.width, src.height)
            self._read = (key, (list(query_step.windows([ev])), t_cut, src.width, src.height))
        return self._read[1]

    def _image(self, step: BlockStep, wins: list[np.ndarray], width: int, height: int
               ) -> tuple[np.ndarray, np.ndarray | None]:
        if self.representation is not None:  # a structure-based baseline: no network
            return self.representation(np.concatenate(wins), width, height), None
        assert self.model is not None
        vox, mask = step.with_mask(wins)
        return self.model.reconstruct_block(torch.from_numpy(vox)).numpy(), mask

    def references(self, scene: Path, fraction: float = PROTOCOL.reference_fraction,
                   stride: int = PROTOCOL.stride,
                   max_reference: int | None = DEFAULT_MAX_REFERENCE) -> Images:
        """The reference part's images (see :meth:`reference_and_queries`)."""
        wins, t_cut, w, h = self._windows(scene, fraction)
        ref_step, _ = self.steps(w, h)
        u = self.spec.unroll
        starts = [i for i in range(0, len(wins) - u + 1, stride) if wins[i + u - 1]["t"][-1] <= t_cut]
        if max_reference is not None:
            starts = [starts[k] for k in evenly_spaced(len(starts), max_reference)]
        ref = Images([], [], [])
        for i in starts:
            ref.names.append(f"ref_{i:05d}.png")
            ref.times_us.append(int(wins[i + u - 1]["t"][-1]))
            ref.images.append(self._image(ref_step, wins[i:i + u], w, h)[0])
        return ref

    def queries(self, scene: Path, fraction: float) -> Images:
        """The query part's images, one per non-overlapping block (see
        :meth:`reference_and_queries`)."""
        wins, t_cut, w, h = self._windows(scene, fraction)
        _, query_step = self.steps(w, h)
        u = self.spec.unroll
        first_q = next((i for i, x in enumerate(wins) if x["t"][0] > t_cut), len(wins))
        qry = Images([], [], [], [])
        for i in range(first_q, len(wins) - u + 1, u):
            qry.names.append(f"query_{i:05d}.png")
            qry.times_us.append(int(wins[i + u - 1]["t"][-1]))
            img, mask = self._image(query_step, wins[i:i + u], w, h)
            qry.images.append(img)
            assert qry.excluded is not None
            qry.excluded.append(mask if self.exclude_filtered else None)
        return qry


def evenly_spaced(n: int, k: int) -> list[int]:
    """At most ``k`` of the indices ``0..n-1``, evenly spaced, first and last included."""
    if n <= k:
        return list(range(n))
    return [int(i) for i in np.linspace(0, n - 1, k).round().astype(int)]


def frame_images(scene: Path, fraction: float = PROTOCOL.reference_fraction, stride: int = 1
                 ) -> tuple[Images, Images]:
    """The intensity-camera baseline: frames of the first ``fraction`` as reference (every
    ``stride``-th), all later frames as queries."""
    sc = load_scene(scene)
    t = sc.frame_times_us
    t_cut = t[0] + fraction * (t[-1] - t[0])
    ref, qry = Images([], [], []), Images([], [], [])
    for i, ti in enumerate(t):
        if ti <= t_cut and i % stride == 0:
            ref.names.append(f"ref_{i:05d}.png")
            ref.times_us.append(int(ti))
            ref.images.append(sc.frame(i))
        elif ti > t_cut:
            qry.names.append(f"query_{i:05d}.png")
            qry.times_us.append(int(ti))
            qry.images.append(sc.frame(i))
    return ref, qry


def make_map(scene: Path, ref: Images, out: str | Path, matcher: str = DEFAULT_MATCHER,
             max_reference: int = DEFAULT_MAX_REFERENCE, guided: bool = True,
             overwrite: bool = False, min_inliers: int = DEFAULT_MIN_INLIERS,
             seed: int | None = None, logs_in_map: bool = False,
             show_progress: bool | None = False) -> MapInfo:
    """Map ``ref`` (subsampled to ``max_reference``) with the scene's intrinsics; ``seed``: one
    draw of the map (:func:`runtime.server.mapping.build_map`)."""
    if len(ref.names) > max_reference:  # exhaustive matching is quadratic: subsample evenly
        keep = evenly_spaced(len(ref.names), max_reference)
        ref.names[:] = [ref.names[i] for i in keep]
        ref.times_us[:] = [ref.times_us[i] for i in keep]
        ref.images[:] = [ref.images[i] for i in keep]
    sc = load_scene(scene)
    return build_map(list(zip(ref.names, ref.images, strict=True)), sc.k, out, matcher=matcher,
                     guided=guided, min_inliers=min_inliers, overwrite=overwrite, seed=seed,
                     logs_in_map=logs_in_map, show_progress=show_progress, inputs=[scene])


def effective_denoise(denoise: int | str | None, spec: BlockSpec | None) -> int | str | None:
    """The setting a network with block settings ``spec`` gets from ``denoise``: None leaves a
    run's own (None) and gives a checkpoint's (``spec`` None) the default, auto."""
    if denoise is None and spec is None:
        return DEFAULT_DENOISE
    return denoise


def denoised_spec(spec: BlockSpec | None, num_bins: int, denoise: int | str | None,
                  recording: str | Path | None = None) -> BlockSpec | None:
    """``spec`` (None: a checkpoint's, the defaults for ``num_bins``) with the
    background-activity filter set by ``denoise``: 0 turns it off, ``"auto"`` decides on
    ``recording`` (:func:`runtime.device.denoise.resolve_denoise`), a positive value is the dt
    in µs; None keeps a run's ``spec`` as it is (a run keeps the filter it was trained with) and
    gives a checkpoint :data:`~runtime.device.denoise.DEFAULT_DENOISE` (auto) on ``recording``."""
    if denoise is None and recording is None:  # nothing to decide the default on: as it is
        return spec
    denoise = effective_denoise(denoise, spec)
    if denoise is None:
        return spec
    dt = resolve_denoise(denoise, recording)
    if dt is None and spec is None:
        return None
    return (spec or BlockSpec(num_bins=num_bins)).with_denoise(dt)


def load_mode_model(source: Path | None, *, allow_unsafe: bool = False
                    ) -> tuple[E2VIDRecurrent | None, np.ndarray | None, BlockSpec | None]:
    """A checkpoint or retrain run for the protection modes: the network, the run's watermark
    (None for a checkpoint; zeros for a run trained without one, ``--no-watermark``, so that
    the network modes still know it is a private run) and the block settings it was trained
    with (a run's, else None for the defaults). ``None`` in, ``None`` out (the intensity
    baseline needs no network)."""
    if source is None:
        return None, None, None
    from toolkit.models.checkpoint import load_checkpoint, load_run, load_run_config, load_run_watermark

    if not source.is_dir():
        return load_checkpoint(source, allow_unsafe=allow_unsafe)[0], None, None
    model, _ = load_run(source, allow_unsafe=allow_unsafe)
    conf = load_run_config(source) if (source / "config.yaml").is_file() else {}
    blocks = conf.get("blocks")
    wm = load_run_watermark(source)
    if wm is None and conf.get("retrain", {}).get("watermark") is False:
        width, height = (int(v) for v in conf["sensor"])
        wm = np.zeros((model.cfg.num_bins, height, width), np.float32)
    return model, wm, BlockSpec.from_manifest(blocks) if blocks else None


def map_scene(scene: str | Path, out: str | Path, *, model: Path | None = None, mode: str = "none",
              from_frames: bool = False, fraction: float = PROTOCOL.reference_fraction,
              stride: int = PROTOCOL.stride,
              overwrite: bool = False, allow_unsafe: bool = False,
              denoise: int | str | None = None, logs_in_map: bool = False,
              show_progress: bool | None = None) -> MapInfo:
    """``evtool map``: the server's map of ``scene`` from its reference part, made of the
    intensity frames or of the chosen mode's reconstructions; returns what COLMAP registered."""
    scene = Path(scene)
    check_replaceable(out, MAP_KIND, what="map", overwrite=overwrite, inputs=[scene])
    if from_frames:
        ref, _ = frame_images(scene, fraction)
    else:
        net, wm, spec = load_mode_model(model, allow_unsafe=allow_unsafe)
        if net is None:
            raise EvtoolError("give --model (or --from-frames)")
        spec = denoised_spec(spec, net.cfg.num_bins, denoise, scene)
        ref, _ = EventImages(net, mode, wm, spec).reference_and_queries(scene, fraction, stride)
    return make_map(scene, ref, out, overwrite=overwrite, logs_in_map=logs_in_map,
                    show_progress=show_progress)


# ---- maps from events alone (a recording with no frames, no poses) -----------------------

MIN_REFERENCE_FEATURES = 100  # a candidate with fewer SIFT features (a still camera's noise) is skipped
REFERENCE_CANDIDATES = 4  # candidates reconstructed per reference kept, at most


def image_motion(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray],
                 width: int) -> float:
    """How far the view moved between two images' SIFT features (keypoints, descriptors): the
    median displacement (px) of their mutual ratio-test matches; a pair with too few matches
    (a cut, a blank view) counts as a move of the whole image width."""
    from runtime.server.localizer import mutual_ratio_matches

    m = mutual_ratio_matches(a[1], b[1])
    if len(m) < 20:
        return float(width)
    return float(np.median(np.linalg.norm(a[0][m[:, 0]] - b[0][m[:, 1]], axis=1)))


def pick_by_motion(motion: np.ndarray, usable: np.ndarray, max_reference: int,
                   min_step_px: float = 0.0) -> list[int]:
    """Indices of candidates spaced evenly along the accumulated image motion (``motion[i]``:
    the move from usable candidate i-1 to i, px), at most ``max_reference`` and at least
    ``min_step_px`` apart: a still camera adds no reference, a fast one more; the first and
    last usable candidates are kept."""
    idx = np.flatnonzero(usable)
    if len(idx) <= 2:
        return [int(i) for i in idx]
    travel = np.concatenate([[0.0], np.cumsum(motion[idx[1:]])])
    total = float(travel[-1])
    step = max(total / max(max_reference - 1, 1), min_step_px)
    if total <= 0:
        return [int(idx[0]), int(idx[-1])]
    targets = np.arange(0.0, total + 1e-9, step)
    chosen = sorted({int(idx[np.searchsorted(travel, t, side="left").clip(0, len(idx) - 1)])
                     for t in targets} | {int(idx[-1])})
    return chosen[:max_reference]


@dataclass(frozen=True)
class RecordingMap:
    """What ``evtool map RECORDING`` made: the map's counts and quality (map.yaml) and the
    reference instants chosen."""

    info: MapInfo
    meta: dict[str, Any]
    candidates: int
    reference_times_us: dict[str, int]

    def describe(self) -> str:
        m, i = self.meta, self.info
        frame = m["frame"]["kind"]
        ext = m["extent_cameras"]
        return (f"{i.num_registered} of {i.num_images} reference images registered "
                f"({i.num_registered / max(i.num_images, 1):.0%}; chosen by motion from "
                f"{self.candidates} candidate blocks), {i.num_points3D} points, mean reprojection "
                f"error {m['mean_reprojection_error_px']:.2f} px, mean track length "
                f"{m['mean_track_length']:.1f}, cameras span {ext[0]:.2f} x {ext[1]:.2f} x "
                f"{ext[2]:.2f} ({'m' if frame == 'metric' else 'map units: the scale is arbitrary'})")


def map_recording(recording: str | Path, out: str | Path, calib: Calibration, *,
                  model: Path | None = None, fraction: float = 1.0, stride: int = 3,
                  max_reference: int = DEFAULT_MAX_REFERENCE, refine_intrinsics: bool = False,
                  scale_distance: tuple[float, float, float] | None = None,
                  overwrite: bool = False, allow_unsafe: bool = False,
                  denoise: int | str | None = None, show_progress: bool | None = None,
                  seed: int | None = None, logs_in_map: bool = False) -> RecordingMap:
    """``evtool map RECORDING --calib C``: the server's map of a recording that has only events
    (no frames, no poses). Reference blocks are candidates every ``stride`` windows in the
    first ``fraction`` of the recording (at most ``REFERENCE_CANDIDATES`` per reference), each
    reconstructed with the public network and undistorted to ``calib``'s pinhole camera; those
    kept are spaced evenly along the image motion between candidates (:func:`pick_by_motion`),
    then COLMAP maps them with the intrinsics fixed (``refine_intrinsics``: refined).
    ``scale_distance`` (t_a s, t_b s, metres; times from the recording's start): the map in
    metres, else its frame and scale are arbitrary (map.yaml says which)."""
    recording = Path(recording)
    check_replaceable(out, MAP_KIND, what="map", overwrite=overwrite, inputs=[recording])
    if not 0 < fraction <= 1:
        raise EvtoolError(f"the reference part must be in (0, 1] of the recording, got {fraction}")
    net, wm, spec = load_mode_model(model, allow_unsafe=allow_unsafe)
    if net is None:
        raise EvtoolError("give --model")
    src = open_events(recording)
    calib.check_size(src.width, src.height, str(recording))
    spec = denoised_spec(spec, net.cfg.num_bins, denoise, recording)
    images = EventImages(net, "none", None, spec)
    wins, t_cut, w, h = images._windows(recording, fraction)
    u = images.spec.unroll
    starts = [i for i in range(0, len(wins) - u + 1, stride) if wins[i + u - 1]["t"][-1] <= t_cut]
    if len(starts) < 3:
        raise EvtoolError(f"{recording}: {len(wins)} windows make {len(starts)} reference blocks "
                          f"of {u} windows; a map needs at least 3: record longer")
    starts = [starts[k] for k in evenly_spaced(len(starts), REFERENCE_CANDIDATES * max_reference)]
    ref_step, _ = images.steps(w, h)
    undistort = Undistorter(calib)
    t0_us = int(wins[0]["t"][0])
    cand: list[tuple[int, np.ndarray, tuple[np.ndarray, np.ndarray]]] = []
    with progress("map: reconstructing candidate references", total=len(starts), unit="blocks",
                  enabled=show_progress) as bar:
        for i in starts:
            img = undistort(images._image(ref_step, wins[i:i + u], w, h)[0])
            cand.append((int(wins[i + u - 1]["t"][-1]), img, extract_sift(img)))
            bar.advance(1)
    usable = np.array([len(f[0]) >= MIN_REFERENCE_FEATURES for _, _, f in cand])
    motion = np.zeros(len(cand))
    last = None
    for j, (_, _, f) in enumerate(cand):
        if not usable[j]:
            continue
        if last is not None:
            motion[j] = image_motion(cand[last][2], f, w)
        last = j
    keep = pick_by_motion(motion, usable, max_reference)
    if len(keep) < 3:
        raise EvtoolError(f"{recording}: {int(usable.sum())} of {len(cand)} candidate blocks have "
                          f"{MIN_REFERENCE_FEATURES}+ features; a map needs 3: record a textured, "
                          "moving view")
    names = [f"ref_{starts[j]:05d}.png" for j in keep]
    times = {n: cand[j][0] for n, j in zip(names, keep, strict=True)}
    scale_between = None
    if scale_distance is not None:
        ta, tb, metres = scale_distance
        scale_between = (t0_us + int(round(ta * 1e6)), t0_us + int(round(tb * 1e6)), float(metres))
    meta = {"source": {"recording": recording.name, "calibration": calib.to_dict(),
                       "undistorted": calib.distorted, "reference_fraction": fraction,
                       "candidates": len(cand), "t0_us": t0_us},
            "reference_times_us": times}
    info = build_map([(n, cand[j][1]) for n, j in zip(names, keep, strict=True)], calib.k, out,
                     refine_intrinsics=refine_intrinsics, scale_between=scale_between,
                     reference_times_us=times,
                     overwrite=overwrite, extra_meta=meta, seed=seed, logs_in_map=logs_in_map,
                     show_progress=show_progress, inputs=[recording],
                     features={n: cand[j][2] for n, j in zip(names, keep, strict=True)})
    return RecordingMap(info, yaml.safe_load((Path(out) / "map.yaml").read_text()), len(cand), times)
