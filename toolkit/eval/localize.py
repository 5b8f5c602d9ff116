"""``evtool eval localize``: the paper's localization evaluation (Table loc_eval).

The map is built from the reference part (:mod:`toolkit.eval.reference_map`) and aligned to the
ground truth with a Sim3 between the registered reference cameras and the ground truth at
their times (rotation: chordal mean of the per-camera rotation offsets; scale and translation:
least squares on the centres; a positions-only Umeyama fit left a 3° tilt here because a
person's sweep keeps the camera centres almost coplanar); then each query's error is the
distance between camera centres (m) and the angle between rotations (degrees).
Accuracy = share of queries within 0.1 m and 5°; failed queries count as misses.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.device.blocks import BlockSpec
from runtime.device.query_lines import QUERIES, line_query
from runtime.errors import EvtoolError
from runtime.features import extract_sift
from runtime.geometry import align_sim3_with_rotations, invert_pose, pose_errors, qvec_wxyz_to_rotmat
from runtime.io.scene import load_scene
from runtime.server.localizer import Localizer
from runtime.server.mapping import DEFAULT_MATCHER, DEFAULT_MAX_REFERENCE, DEFAULT_MIN_INLIERS, MapInfo
from toolkit.eval.protocol import PROTOCOL
from toolkit.eval.reference_map import EventImages, Images, frame_images, make_map
from toolkit.eval.results import LocalizeResult, MapSummary
from toolkit.models.e2vid import E2VIDRecurrent
from toolkit.records import to_json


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


def aligned_centers(map_dir: Path, s: float, r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The map's reference camera centres in the ground truth's frame [N, 3]."""
    with np.load(map_dir / "localizer.npz", allow_pickle=False) as z:
        poses = z["cam_from_world"]
    out = []
    for p in poses:
        _, c = invert_pose(qvec_wxyz_to_rotmat(np.array([p[3], p[0], p[1], p[2]])), p[4:7])
        out.append(s * r @ c + t)
    return np.array(out).reshape(-1, 3)


def evaluate(scene: str | Path, *, model: E2VIDRecurrent | None = None, mode: str = "none",
             watermark: np.ndarray | None = None, spec: BlockSpec | None = None,
             baseline: str | None = None,
             out: str | Path | None = None, fraction: float = PROTOCOL.reference_fraction,
             stride: int = PROTOCOL.stride,
             matcher: str = DEFAULT_MATCHER, max_reference: int = DEFAULT_MAX_REFERENCE,
             guided: bool = True, query: str = "points", also: Sequence[str] = ()
             ) -> LocalizeResult:
    """Map the scene's reference part from ``model``'s images (or the frames: ``baseline``
    ``intensity``), localize its queries, score them; ``out/result.json`` holds the result."""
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
        ref, qry = EventImages(model, mode, watermark, spec).reference_and_queries(
            scene, fraction, stride, max_reference)
    t_images = time.perf_counter() - t0
    result = evaluate_images(scene, ref, qry, work, matcher=matcher,
                             max_reference=max_reference, guided=guided, query=query, also=also)
    result.update(mode=baseline or mode, seconds_images=round(t_images, 1),
                  seconds_total=round(time.perf_counter() - t0, 1))
    typed = LocalizeResult.from_json(result, str(scene))
    (work / "result.json").write_text(json.dumps(typed.to_json(), indent=2))
    return typed


@dataclass(frozen=True)
class AlignedMap:
    """A map built from reference images and its Sim3 to the ground truth (map -> world), with
    the reference cameras' own errors after it (how straight the map is)."""

    root: Path
    info: MapInfo
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    camera_t_err: np.ndarray
    camera_r_err: np.ndarray

    def errors(self, qvec: np.ndarray, tvec: np.ndarray, r_gt: np.ndarray, c_gt: np.ndarray
               ) -> tuple[float, float, np.ndarray]:
        """A pose solved in the map's frame (cam_from_world, qvec wxyz) against the ground truth
        (world_from_cam rotation, centre): (centre error m, rotation error degrees, the
        estimated centre in the ground truth's frame)."""
        r_wc_map, c_map = invert_pose(qvec_wxyz_to_rotmat(np.asarray(qvec)), np.asarray(tvec))
        c_w = self.scale * self.rotation @ c_map + self.translation
        t_err, r_err = pose_errors(self.rotation @ r_wc_map, c_w, r_gt, c_gt)
        return t_err, r_err, c_w

    def map_summary(self) -> MapSummary:
        t, r = self.camera_t_err, self.camera_r_err
        centers = aligned_centers(self.root, self.scale, self.rotation, self.translation)
        return MapSummary(num_reference=self.info.num_images, num_registered=self.info.num_registered,
                          num_points3D=self.info.num_points3D, sim3_scale=float(self.scale),
                          sim3_cameras=len(t), map_t_err_median_m=float(np.median(t)),
                          map_t_err_max_m=float(np.max(t)), map_r_err_median_deg=float(np.median(r)),
                          map_r_err_max_deg=float(np.max(r)),
                          reference_centers=np.round(centers, 4).tolist())

    def summary(self) -> dict[str, Any]:
        """:meth:`map_summary` as JSON values (the keys a scored cell's JSON holds)."""
        return to_json(self.map_summary())


def build_aligned_map(scene: Path, ref: Images, out: Path, *, matcher: str = DEFAULT_MATCHER,
                      max_reference: int = DEFAULT_MAX_REFERENCE, guided: bool = True,
                      overwrite: bool = False, min_inliers: int = DEFAULT_MIN_INLIERS
                      ) -> AlignedMap:
    """Map ``ref`` (images of ``scene``'s reference part) and align it to the ground truth."""
    info = make_map(scene, ref, out, matcher, max_reference, guided, overwrite, min_inliers)
    return AlignedMap(out, info, *align_map(out, ref, scene))


def score_queries(amap: AlignedMap, scene: Path, qry: Images, query: str = "points"
                  ) -> dict[str, Any]:
    """Localize ``qry`` (images of ``scene``, whose ground truth shares the map's world frame)
    against the map; per-query errors and the paper's summary (failed queries count as misses).
    ``query``: ``points`` (keypoints and descriptors, the paper's) or ``lines`` (each keypoint
    lifted to a random line through it, :mod:`runtime.device.query_lines`; the random lines
    are seeded by the query's index here, so a table is reproducible)."""
    if query not in QUERIES:
        raise EvtoolError(f"unknown query {query!r} (expected one of {', '.join(QUERIES)})")
    sc = load_scene(scene)
    loc = Localizer(amap.root)
    rows = []
    excluded = qry.excluded or [None] * len(qry.names)
    for i, (name, t_us, img, ex) in enumerate(zip(qry.names, qry.times_us, qry.images, excluded,
                                                  strict=True)):
        kp, desc = extract_sift(img, exclude=ex)
        if query == "lines":
            lines, ldesc = line_query(kp, desc, np.random.default_rng(i))
            res = loc.localize_lines(lines, ldesc)
        else:
            res = loc.localize(kp, desc)
        r_gt, c_gt = sc.pose_at(t_us)
        row: dict[str, Any] = {"name": name, "t_us": t_us, "status": res.message,
                               "inliers": res.inliers, "server_s": sum(res.timings_s.values())}
        if res.ok:
            t_err, r_err, c_w = amap.errors(res.qvec, res.tvec, r_gt, c_gt)
            row.update(t_err_m=t_err, r_err_deg=r_err, center_est=np.round(c_w, 4).tolist())
        else:
            row.update(t_err_m=float("inf"), r_err_deg=float("inf"), center_est=None)
        row["center_gt"] = np.round(c_gt, 4).tolist()
        rows.append(row)
    te = np.array([x["t_err_m"] for x in rows])
    re = np.array([x["r_err_deg"] for x in rows])
    return {
        "scene": str(scene),
        "num_queries": len(rows), "num_localized": int(sum(x["status"] == "ok" for x in rows)),
        "t_err_median_m": float(np.median(te)) if len(te) else float("inf"),
        "r_err_median_deg": float(np.median(re)) if len(re) else float("inf"),
        "accuracy": PROTOCOL.accuracy(te, re),
        "query": query,
        "server_s_median": float(np.median([x["server_s"] for x in rows])) if rows else 0.0,
        "queries": rows,
    }


def evaluate_images(scene: Path, ref: Images, qry: Images, work: Path, *,
                    matcher: str = DEFAULT_MATCHER, max_reference: int = DEFAULT_MAX_REFERENCE,
                    guided: bool = True, min_inliers: int = DEFAULT_MIN_INLIERS,
                    query: str = "points", also: Sequence[str] = ()) -> dict[str, Any]:
    """Map ``ref``, localize ``qry``, and score both against the scene's ground truth.
    ``also``: other query kinds scored on the same map (their summaries under ``<kind>_query``)."""
    amap = build_aligned_map(scene, ref, work / "map", matcher=matcher,
                             max_reference=max_reference, guided=guided, overwrite=True,
                             min_inliers=min_inliers)
    scored = score_queries(amap, scene, qry, query)
    queries = scored.pop("queries")
    extra = {}
    for kind in also:
        other = score_queries(amap, scene, qry, kind)
        other.pop("queries")
        extra[f"{kind}_query"] = other
    return {**scored, **amap.summary(), **extra, "queries": queries}
