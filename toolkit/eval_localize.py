"""``evtool map`` and ``evtool eval localize``: the paper's localization evaluation.

Reference = the first 70% of a sequence, queries = the rest (paper, Appendix D). Images come
from the events (blocks of ``unroll`` windows through the chosen mode's network) or, for the
``intensity`` baseline, from the scene's intensity frames. Reference blocks overlap (a new
block every ``stride`` windows) so the map gets enough views; query blocks do not.

Modes (DESIGN §1): ``none`` (public network), ``sensor`` (sensor filter, public network),
``network`` (private network of a retrain run, with its watermark), ``joint`` (both).

The map is aligned to the ground truth with a Sim3 between the registered reference cameras
and the ground truth at their times (rotation: chordal mean of the per-camera rotation
offsets; scale and translation: least squares on the centres; a positions-only Umeyama fit
left a 3° tilt here because a person's sweep keeps the camera centres almost coplanar); then
each query's
error is the distance between camera centres (m) and the angle between rotations (degrees).
Accuracy = share of queries within 0.1 m and 5°; failed queries count as misses.

Matching is exhaustive over at most ``max_reference`` (80) evenly spaced reference images:
a sweep revisits its views, and sequential matching (no loop closure without a vocabulary
tree) fragmented such maps and let them drift here (81 of 113 frames registered, 4.7°
systematic error, against 56 of 56 and 1.5° exhaustive on the same scene).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from runtime.errors import EvtoolError
from runtime.events import open_events
from runtime.features import extract_sift
from runtime.geometry import align_sim3_with_rotations, invert_pose, pose_errors, qvec_wxyz_to_rotmat
from runtime.localizer import Localizer
from runtime.mapping import MapInfo, build_map
from runtime.sensor_filter import FilterConfig, sensor_filter
from runtime.voxel import block_volume, events_to_voxel
from runtime.windows import WindowSpec, iter_windows
from toolkit.models.e2vid import E2VIDRecurrent
from toolkit.simulator import load_scene

MODES = ("none", "sensor", "network", "joint")


@dataclass
class Images:
    names: list[str]
    times_us: list[int]
    images: list[np.ndarray]


class EventImages:
    """Blocks of windows -> images with the chosen mode."""

    def __init__(self, model: E2VIDRecurrent, mode: str, watermark: np.ndarray | None,
                 unroll: int = 10) -> None:
        if mode not in MODES:
            raise EvtoolError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if mode in ("network", "joint") and watermark is None:
            raise EvtoolError(f"mode {mode} needs a retrain run (private network + watermark)")
        self.model, self.mode, self.unroll = model, mode, unroll
        self.watermark = watermark if mode in ("network", "joint") else None
        self.filter = FilterConfig() if mode in ("sensor", "joint") else None

    def block_image(self, block: list[np.ndarray], w: int, h: int) -> np.ndarray:
        b = self.model.cfg.num_bins
        vox = [events_to_voxel(x, b, w, h) for x in block]
        if self.filter is not None:
            vol = sensor_filter(block_volume(vox), self.filter)
            vox = [vol[i * b:(i + 1) * b] for i in range(len(vox))]
        v = np.stack(vox)
        if self.watermark is not None:
            v = v + self.watermark
        return self.model.reconstruct_block(torch.from_numpy(v)).numpy()

    def split(self, scene: Path, fraction: float, stride: int) -> tuple[Images, Images]:
        src = open_events(scene)
        w, h = src.width, src.height
        ev = src.read().events
        t_cut = ev["t"][0] + fraction * (ev["t"][-1] - ev["t"][0])
        wins = list(iter_windows([ev], WindowSpec().resolved(w, h)))
        ref, qry = Images([], [], []), Images([], [], [])
        u = self.unroll
        for i in range(0, len(wins) - u + 1, stride):
            if wins[i + u - 1]["t"][-1] > t_cut:
                break
            ref.names.append(f"ref_{i:05d}.png")
            ref.times_us.append(int(wins[i + u - 1]["t"][-1]))
            ref.images.append(self.block_image(wins[i:i + u], w, h))
        first_q = next((i for i, x in enumerate(wins) if x["t"][0] > t_cut), len(wins))
        for i in range(first_q, len(wins) - u + 1, u):
            qry.names.append(f"query_{i:05d}.png")
            qry.times_us.append(int(wins[i + u - 1]["t"][-1]))
            qry.images.append(self.block_image(wins[i:i + u], w, h))
        return ref, qry


def frame_images(scene: Path, fraction: float, stride: int = 1) -> tuple[Images, Images]:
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


def make_map(scene: Path, ref: Images, out: str | Path, matcher: str = "exhaustive",
             max_reference: int = 80, guided: bool = True) -> MapInfo:
    """Map ``ref`` (subsampled to ``max_reference``) with the scene's intrinsics."""
    if len(ref.names) > max_reference:  # exhaustive matching is quadratic: subsample evenly
        keep = np.linspace(0, len(ref.names) - 1, max_reference).round().astype(int)
        ref.names[:] = [ref.names[i] for i in keep]
        ref.times_us[:] = [ref.times_us[i] for i in keep]
        ref.images[:] = [ref.images[i] for i in keep]
    sc = load_scene(scene)
    return build_map(list(zip(ref.names, ref.images, strict=True)), sc.k, out, matcher=matcher,
                     guided=guided)


def align_map(map_dir: Path, ref: Images, scene: Path
              ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sim3 from the map frame to the ground-truth world frame: (s, R, t) and the reference
    cameras' own errors after it (m, degrees), which say how straight the map is."""
    sc = load_scene(scene)
    with np.load(map_dir / "localizer.npz", allow_pickle=False) as z:
        names, poses = [str(n) for n in z["names"]], z["cam_from_world"]
    times = dict(zip(ref.names, ref.times_us, strict=True))
    src, dst, r_src, r_dst = [], [], [], []
    for name, p in zip(names, poses, strict=True):
        r_wc, c = invert_pose(qvec_wxyz_to_rotmat(np.array([p[3], p[0], p[1], p[2]])), p[4:7])
        src.append(c)
        r_src.append(r_wc)
        r_gt, c_gt = sc.pose_at(times[name])
        dst.append(c_gt)
        r_dst.append(r_gt)
    s, r, t = align_sim3_with_rotations(np.array(src), np.array(r_src), np.array(dst),
                                        np.array(r_dst))
    errs = [pose_errors(r @ rs, s * r @ c + t, rd, cd)
            for c, rs, cd, rd in zip(src, r_src, dst, r_dst, strict=True)]
    return s, r, t, np.array([e[0] for e in errs]), np.array([e[1] for e in errs])


def evaluate(scene: str | Path, *, model: E2VIDRecurrent | None = None, mode: str = "none",
             watermark: np.ndarray | None = None, baseline: str | None = None,
             out: str | Path | None = None, fraction: float = 0.7, stride: int = 3,
             matcher: str = "exhaustive", max_reference: int = 80, guided: bool = True
             ) -> dict[str, Any]:
    scene = Path(scene)
    work = Path(out) if out is not None else scene / "eval-localize"
    t0 = time.perf_counter()
    if baseline == "intensity":
        ref, qry = frame_images(scene, fraction)
    elif baseline is not None:
        raise EvtoolError(f"unknown baseline {baseline!r} (intensity)")
    else:
        if model is None:
            raise EvtoolError("give a model (or --baseline intensity)")
        ref, qry = EventImages(model, mode, watermark).split(scene, fraction, stride)
    t_images = time.perf_counter() - t0
    result = evaluate_images(scene, ref, qry, work, matcher=matcher,
                             max_reference=max_reference, guided=guided)
    result.update(mode=baseline or mode, seconds_images=round(t_images, 1),
                  seconds_total=round(time.perf_counter() - t0, 1))
    (work / "result.json").write_text(json.dumps(result, indent=2))
    return result


def evaluate_images(scene: Path, ref: Images, qry: Images, work: Path, *,
                    matcher: str = "exhaustive", max_reference: int = 80, guided: bool = True
                    ) -> dict[str, Any]:
    """Map ``ref``, localize ``qry``, and score both against the scene's ground truth."""
    sc = load_scene(scene)
    info = make_map(scene, ref, work / "map", matcher, max_reference, guided)
    s, r_sim, t_sim, map_t, map_r = align_map(work / "map", ref, scene)
    loc = Localizer(work / "map")
    rows = []
    for name, t_us, img in zip(qry.names, qry.times_us, qry.images, strict=True):
        kp, desc = extract_sift(img)
        res = loc.localize(kp, desc)
        r_gt, c_gt = sc.pose_at(t_us)
        row: dict[str, Any] = {"name": name, "t_us": t_us, "status": res.message,
                               "inliers": res.inliers}
        if res.ok:
            r_cw = qvec_wxyz_to_rotmat(res.qvec)
            r_wc_map, c_map = invert_pose(r_cw, res.tvec)
            c_w = s * r_sim @ c_map + t_sim
            r_wc = r_sim @ r_wc_map
            t_err, r_err = pose_errors(r_wc, c_w, r_gt, c_gt)
            row.update(t_err_m=t_err, r_err_deg=r_err)
        else:
            row.update(t_err_m=float("inf"), r_err_deg=float("inf"))
        rows.append(row)
    te = np.array([x["t_err_m"] for x in rows])
    re = np.array([x["r_err_deg"] for x in rows])
    return {
        "scene": str(scene), "num_reference": info.num_images,
        "num_registered": info.num_registered, "num_points3D": info.num_points3D,
        "num_queries": len(rows), "num_localized": int(sum(x["status"] == "ok" for x in rows)),
        "t_err_median_m": float(np.median(te)) if len(te) else float("inf"),
        "r_err_median_deg": float(np.median(re)) if len(re) else float("inf"),
        "accuracy": float(np.mean((te < 0.1) & (re < 5.0))) if len(te) else 0.0,
        "sim3_scale": s, "sim3_cameras": len(map_t),
        "map_t_err_median_m": float(np.median(map_t)), "map_t_err_max_m": float(np.max(map_t)),
        "map_r_err_median_deg": float(np.median(map_r)), "map_r_err_max_deg": float(np.max(map_r)),
        "queries": rows,
    }
