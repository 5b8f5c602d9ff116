"""Server side: localize a query from its keypoints and descriptors against a map.

The paper's structure-based pipeline: retrieval of the top-K (3) reference images by a global
descriptor (VLAD over the map's SIFT vocabulary: NetVLAD weights cannot be fetched here),
mutual-nearest-neighbour matching with Lowe's ratio test against each candidate (vectorised),
the candidate with the most matches (paper) or all top-K (``use_all_topk``), its keypoints'
3D points, and PnP-RANSAC with refinement (pycolmap, intrinsics fixed). A query that cannot
be localized gets a status, never an exception.

Pose: ``cam_from_world`` in the map frame, quaternion (qw, qx, qy, qz) and translation,
COLMAP's convention.
"""

from __future__ import annotations

import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from runtime.errors import EvtoolError
from runtime.localize_protocol import LOCALIZER_MODEL, LocalizeStatus
from runtime.server.retrieval import vlad


@dataclass(frozen=True)
class LocalizeResult:
    status: int
    qvec: np.ndarray  # (qw, qx, qy, qz), cam_from_world
    tvec: np.ndarray
    inliers: int
    matches: int
    references: list[int]
    timings_s: dict[str, float] = field(default_factory=dict)  # retrieval, matching, pnp
    # a line query's inliers: their rows in the query and the pixels (OpenCV convention) their
    # map points project to under the pose: what the server learns of where they were
    pinned_index: np.ndarray | None = None
    pinned_px: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return self.status == LocalizeStatus.OK

    @property
    def message(self) -> str:
        return LocalizeStatus(self.status).message


def mutual_ratio_matches(q: np.ndarray, r: np.ndarray, ratio: float = 0.8) -> np.ndarray:
    """Pairs [M x 2] (query index, reference index): mutual nearest neighbours (L2) that pass
    the ratio test on the query side."""
    if len(q) < 2 or len(r) < 2:
        return np.zeros((0, 2), np.int64)
    qf, rf = q.astype(np.float32), r.astype(np.float32)
    d2 = (qf ** 2).sum(1)[:, None] - 2 * qf @ rf.T + (rf ** 2).sum(1)[None]
    np.maximum(d2, 0, out=d2)
    two = np.argpartition(d2, 1, axis=1)[:, :2]
    rows = np.arange(len(q))
    a, b = d2[rows, two[:, 0]], d2[rows, two[:, 1]]
    best = np.where(a <= b, two[:, 0], two[:, 1])
    first, second = np.minimum(a, b), np.maximum(a, b)
    ok = first < (ratio ** 2) * second
    back = d2.argmin(0)
    ok &= back[best] == rows
    return np.stack([rows[ok], best[ok]], 1)


def map_problem(data: dict[str, np.ndarray], meta: Any) -> str | None:
    """What makes a map's arrays unusable (None: nothing): shapes that disagree, indices out of
    range, non-finite numbers. Checked once at load, so a corrupt map is refused at ``serve``
    rather than answering every query with a 500."""
    if not isinstance(meta, dict):
        return "map.yaml is not a mapping"
    try:
        w, h = int(meta["width"]), int(meta["height"])
        intr = np.asarray(meta["intrinsics_opencv"], float)
    except (KeyError, TypeError, ValueError) as e:
        return f"map.yaml: bad width, height or intrinsics_opencv ({type(e).__name__})"
    if not (0 < w <= 1 << 14 and 0 < h <= 1 << 14) or intr.shape != (4,) \
            or not np.isfinite(intr).all() or (intr[:2] <= 0).any():
        return "map.yaml: bad width, height or intrinsics_opencv"
    names, offsets, desc = data["names"], data["offsets"], data["descriptors"]
    p3i, pts, vocab, glob = (data["point3D_index"], data["points3D"], data["vocabulary"],
                             data["global_descriptors"])
    r = len(names)
    if names.ndim != 1 or r == 0:
        return "no reference image names"
    if offsets.ndim != 1 or len(offsets) != r + 1 or not np.issubdtype(offsets.dtype, np.integer) \
            or offsets[0] != 0 or (np.diff(offsets) < 0).any() or offsets[-1] != len(desc):
        return f"offsets do not cut the {len(desc)} descriptors into {r} images"
    if desc.ndim != 2 or desc.shape[1] != 128:
        return f"descriptors are {list(desc.shape)}, not [N, 128]"
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        return "points3D are not finite [P, 3]"
    if p3i.shape != (len(desc),) or not np.issubdtype(p3i.dtype, np.integer) \
            or (len(p3i) and (p3i.min() < -1 or p3i.max() >= len(pts))):
        return f"point3D_index is not one index in [-1, {len(pts)}) per descriptor"
    if vocab.ndim != 2 or vocab.shape[1] != 128 or not len(vocab) or not np.isfinite(vocab).all():
        return "vocabulary is not finite [K, 128]"
    if glob.shape != (r, vocab.size) or not np.isfinite(glob).all():
        return f"global_descriptors are {list(glob.shape)}, not [{r}, {vocab.size}]"
    cfw = data.get("cam_from_world")
    if cfw is not None and (cfw.shape != (r, 7) or not np.isfinite(cfw).all()):
        return f"cam_from_world is {list(cfw.shape)}, not finite [{r}, 7]"
    return None


def map_extent(data: dict[str, np.ndarray]) -> tuple[np.ndarray, float]:
    """Centre and radius of a map: the median of its 3D points, and the farthest of its
    reference cameras and of its points (their 99th percentile) from it."""
    pts = data["points3D"]
    if not len(pts):
        return np.zeros(3), 0.0
    centre = np.median(pts, 0)
    radius = float(np.percentile(np.linalg.norm(pts - centre, axis=1), 99))
    cfw = data.get("cam_from_world")
    if cfw is not None and len(cfw):
        from runtime.geometry import quat_to_rotmat

        rot = quat_to_rotmat(cfw[:, :4])  # stored (x, y, z, w), t
        centres = -np.einsum("nji,nj->ni", rot, cfw[:, 4:7])
        radius = max(radius, float(np.linalg.norm(centres - centre, axis=1).max()))
    return centre, radius


def inlier_spread(px: np.ndarray) -> float:
    """The spread (standard deviation, pixels) of image points across their narrowest
    direction: 0 for points on one pixel or one line."""
    if len(px) < 3:
        return 0.0
    cov = np.cov(np.asarray(px, float).T)
    return float(np.sqrt(max(np.linalg.eigvalsh(cov)[0], 0.0)))


# A pose is refused as implausible when its camera is farther than this many map radii from the
# map's centre, or when its inliers do not spread over the image (their spread across the
# narrowest direction below this share of the image's shorter side): a query of identical
# keypoints or lines "fits" a camera at infinity.
MAX_DISTANCE_RADII = 3.0
MIN_INLIER_SPREAD = 0.02
MIN_LINE_TURN = 0.05  # a line query's inlier normals (a, b): their spread across directions
# A line match's inlier threshold, px (a point's distance to its line). A line constrains one
# direction, so an outlier lands within the threshold far more often than within a point's
# 2-D circle of the same radius (a share of about 2 t / L against pi t^2 / A), and those
# outliers pulled the pose: on a weak events map (8 s room, 11 queries x 3 map draws) lines
# localized 0.61 at 8 px, 0.73 at 2 or 4 px, 0.70 at 1 px, points 0.76 (bench/line_threshold.py)
MAX_LINE_ERROR_PX = 2.0


class Localizer:
    def __init__(self, map_dir: str | Path, *, top_k: int = 3, ratio: float = 0.8,
                 use_all_topk: bool = False, min_inliers: int = 12, max_error_px: float = 8.0,
                 max_line_error_px: float = MAX_LINE_ERROR_PX) -> None:
        import pycolmap

        self.root = Path(map_dir)
        if not (self.root / "localizer.npz").is_file():
            raise EvtoolError(f"{self.root}: not a map (no localizer.npz; run evtool map)")
        try:
            with np.load(self.root / "localizer.npz", allow_pickle=False) as z:
                self.data = {k: z[k] for k in z.files}
            meta = yaml.safe_load((self.root / "map.yaml").read_text(encoding="utf-8"))
            fx, fy, cx, cy = (float(v) for v in meta["intrinsics_opencv"])
            # the frame poses come back in: "arbitrary" (COLMAP's scale) or "metric"
            self.frame = str((meta.get("frame") or {}).get("kind", "arbitrary"))
            self.camera = pycolmap.Camera(model="PINHOLE", width=int(meta["width"]),
                                          height=int(meta["height"]),
                                          params=[fx, fy, cx + 0.5, cy + 0.5])
            for key in ("names", "offsets", "vocabulary", "global_descriptors", "descriptors",
                        "point3D_index", "points3D"):
                if key not in self.data:
                    raise KeyError(key)
            problem = map_problem(self.data, meta)
        except (OSError, ValueError, TypeError, KeyError, EOFError, zipfile.BadZipFile,
                yaml.YAMLError) as e:
            problem = " ".join(f"{type(e).__name__}: {e}".split())[:200]
        if problem is not None:
            raise EvtoolError(f"{self.root}: not a readable map ({problem}); run evtool map "
                              "again")
        self.width, self.height = int(meta["width"]), int(meta["height"])
        self.centre, self.radius = map_extent(self.data)
        self.top_k, self.ratio, self.use_all = top_k, ratio, use_all_topk
        self.min_inliers, self.max_error_px = min_inliers, max_error_px
        self.max_line_error_px = max_line_error_px
        self.names = [str(n) for n in self.data["names"]]
        self.offsets = self.data["offsets"]

    def implausible(self, rotation: np.ndarray, translation: np.ndarray, inlier_px: np.ndarray
                    ) -> bool:
        """A pose no real view gives: a camera far outside the map (``MAX_DISTANCE_RADII``), or
        inliers with no spread over the image (``MIN_INLIER_SPREAD``)."""
        centre = -np.asarray(rotation, float).T @ np.asarray(translation, float)
        if not np.isfinite(centre).all() or \
                np.linalg.norm(centre - self.centre) > MAX_DISTANCE_RADII * max(self.radius, 1e-9):
            return True
        return inlier_spread(inlier_px) < MIN_INLIER_SPREAD * min(self.width, self.height)

    def retrieve(self, descriptors: np.ndarray) -> list[int]:
        g = vlad(descriptors, self.data["vocabulary"])
        sims = self.data["global_descriptors"] @ g
        return [int(i) for i in np.argsort(-sims)[: self.top_k]]

    def _matches(self, descriptors: np.ndarray, timings: dict[str, float],
                 use_all: bool | None = None) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """Retrieval, then mutual ratio matches against the retrieved images: (query feature
        index, 3D point index) pairs and the reference images used (the best one first).
        ``use_all``: the matches of every retrieved image (default: the localizer's setting)."""
        use_all = self.use_all if use_all is None else use_all
        t0 = time.perf_counter()
        refs = self.retrieve(descriptors)
        t1 = time.perf_counter()
        per_ref = []
        for r in refs:
            s, e = self.offsets[r], self.offsets[r + 1]
            m = mutual_ratio_matches(descriptors, self.data["descriptors"][s:e], self.ratio)
            p3 = self.data["point3D_index"][s:e][m[:, 1]] if len(m) else np.zeros(0, np.int64)
            keep = p3 >= 0
            per_ref.append((r, m[keep, 0], p3[keep]))
        per_ref.sort(key=lambda x: -len(x[1]))
        chosen = per_ref if use_all else per_ref[:1]
        q_idx = np.concatenate([c[1] for c in chosen])
        p_idx = np.concatenate([c[2] for c in chosen])
        if use_all and len(q_idx):  # one 3D point per query keypoint
            _, first = np.unique(q_idx, return_index=True)
            q_idx, p_idx = q_idx[first], p_idx[first]
        timings.update(retrieval=t1 - t0, matching=time.perf_counter() - t1)
        return q_idx, p_idx, [c[0] for c in chosen]

    def localize(self, keypoints: np.ndarray, descriptors: np.ndarray) -> LocalizeResult:
        """``keypoints`` [N x 2] (OpenCV pixel convention), ``descriptors`` [N x 128]."""
        import pycolmap

        fail = np.array([1.0, 0, 0, 0]), np.zeros(3)
        timings: dict[str, float] = {}
        if len(keypoints) < 4:
            return LocalizeResult(LocalizeStatus.NO_FEATURES, *fail, 0, 0, [], timings)
        q_idx, p_idx, used = self._matches(descriptors, timings)
        if len(q_idx) < max(6, self.min_inliers // 2):
            return LocalizeResult(LocalizeStatus.TOO_FEW_MATCHES, *fail, 0, int(len(q_idx)), used, timings)
        t2 = time.perf_counter()
        pts2d = keypoints[q_idx].astype(np.float64) + 0.5  # COLMAP pixel centres
        pts3d = self.data["points3D"][p_idx]
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = self.max_error_px
        est.ransac.random_seed = 0  # deterministic: the same query gives the same pose
        ref = pycolmap.AbsolutePoseRefinementOptions()
        ref.refine_focal_length = False
        ref.refine_extra_params = False
        res = pycolmap.estimate_and_refine_absolute_pose(pts2d, pts3d, self.camera, est, ref)
        timings["pnp"] = time.perf_counter() - t2
        if res is None or int(res["num_inliers"]) < self.min_inliers:
            n = 0 if res is None else int(res["num_inliers"])
            return LocalizeResult(LocalizeStatus.PNP_FAILED, *fail, n, int(len(q_idx)), used, timings)
        cfw = res["cam_from_world"]
        x, y, z, w = cfw.rotation.quat
        tvec = np.asarray(cfw.translation, float)
        inl = np.asarray(res["inlier_mask"], bool)
        if self.implausible(cfw.rotation.matrix(), tvec, pts2d[inl]):
            return LocalizeResult(LocalizeStatus.IMPLAUSIBLE_POSE, *fail, int(res["num_inliers"]),
                                  int(len(q_idx)), used, timings)
        return LocalizeResult(LocalizeStatus.OK, np.array([w, x, y, z]), tvec,
                              int(res["num_inliers"]), int(len(q_idx)), used, timings)

    def localize_lines(self, lines: np.ndarray, descriptors: np.ndarray) -> LocalizeResult:
        """A line query (:mod:`runtime.device.query_lines`): ``lines`` [N x 3] through the
        keypoints (OpenCV pixel convention, unit normals), ``descriptors`` [N x 128]; the pose
        from line - 3D point matches (:mod:`runtime.server.line_pose`)."""
        from runtime.geometry import quat_to_rotmat, rotmat_to_quat
        from runtime.server.line_pose import SAMPLE, estimate_line_pose

        fail = np.array([1.0, 0, 0, 0]), np.zeros(3)
        timings: dict[str, float] = {}
        if len(lines) < SAMPLE:
            return LocalizeResult(LocalizeStatus.NO_FEATURES, *fail, 0, 0, [], timings)
        # a line is one equation per match, a point two: the matches of every retrieved image
        # (the demo room's 9 queries: 0.67 -> 0.78 within 0.1 m / 5 deg)
        q_idx, p_idx, used = self._matches(descriptors, timings, use_all=True)
        if len(q_idx) < max(SAMPLE + 1, self.min_inliers // 2):
            return LocalizeResult(LocalizeStatus.TOO_FEW_MATCHES, *fail, 0, int(len(q_idx)), used, timings)
        t2 = time.perf_counter()
        ln = lines[q_idx].astype(np.float64)
        ln[:, 2] -= 0.5 * (ln[:, 0] + ln[:, 1])  # COLMAP pixel centres: x' = x + 0.5
        prior = None
        if "cam_from_world" in self.data and used:  # the best retrieved image's pose
            ref = self.data["cam_from_world"][used[0]]
            prior = (quat_to_rotmat(ref[:4]), ref[4:7])
        res = estimate_line_pose(ln, self.data["points3D"][p_idx], self.camera.calibration_matrix(),
                                 max_error_px=self.max_line_error_px, seed=0, prior=prior)
        timings["pnp"] = time.perf_counter() - t2
        if res is None or res.num_inliers < self.min_inliers:
            n = 0 if res is None else res.num_inliers
            return LocalizeResult(LocalizeStatus.PNP_FAILED, *fail, n, int(len(q_idx)), used, timings)
        x, y, z, w = rotmat_to_quat(res.rotation)
        cam = self.data["points3D"][p_idx[res.inliers]] @ res.rotation.T + res.translation
        pix = cam @ self.camera.calibration_matrix().T
        pinned = pix[:, :2] / pix[:, 2:] - 0.5
        if self.implausible(res.rotation, res.translation, pinned) or \
                inlier_spread(ln[res.inliers, :2]) < MIN_LINE_TURN:  # all the lines parallel
            return LocalizeResult(LocalizeStatus.IMPLAUSIBLE_POSE, *fail, res.num_inliers,
                                  int(len(q_idx)), used, timings)
        return LocalizeResult(LocalizeStatus.OK, np.array([w, x, y, z]), res.translation,
                              res.num_inliers, int(len(q_idx)), used, timings,
                              q_idx[res.inliers], pinned)


class LocalizerModel:
    """The ``localizer`` model of ``evtool serve``: keypoints + descriptors in, pose out."""

    platform = "evtool_localizer"

    def __init__(self, map_dir: str | Path, name: str = LOCALIZER_MODEL, max_keypoints: int = 8192,
                 **kw: Any) -> None:
        self.name = name
        self.localizer = Localizer(map_dir, **kw)
        self.max_keypoints = max_keypoints

    def metadata(self) -> dict[str, Any]:
        return {"name": self.name, "versions": ["1"], "platform": self.platform,
                "inputs": [{"name": "keypoints", "datatype": "FP32", "shape": [-1, 2]},
                           {"name": "descriptors", "datatype": "UINT8", "shape": [-1, 128]}],
                # a line query sends "lines" FP32 [-1, 3] instead of "keypoints"
                "parameters": {"queries": ["points", "lines"]},
                "outputs": [{"name": "qvec", "datatype": "FP64", "shape": [4]},
                            {"name": "tvec", "datatype": "FP64", "shape": [3]},
                            {"name": "inliers", "datatype": "INT32", "shape": [1]},
                            {"name": "status", "datatype": "INT32", "shape": [1]}]}

    def ready(self) -> bool:
        return True

    def max_request_bytes(self) -> int:
        return 0  # no limit of its own: the server's floor (1 MiB) and the middle's apply

    def summary(self) -> str | None:
        return None

    def close(self) -> None:
        pass

    def infer(self, inputs: dict[str, np.ndarray], params: dict[str, Any], client: str
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        from runtime.kserve import ProtocolError

        if set(inputs) not in ({"keypoints", "descriptors"}, {"lines", "descriptors"}):
            raise ProtocolError(f"model {self.name} takes 'keypoints' (or 'lines') and "
                                f"'descriptors', got {sorted(inputs)[:8]}")
        lines = "lines" in inputs
        kp, desc = inputs["lines" if lines else "keypoints"], inputs["descriptors"]
        cols = 3 if lines else 2
        name = "lines" if lines else "keypoints"
        if kp.ndim != 2 or kp.shape[1] != cols or kp.dtype != np.float32:
            raise ProtocolError(f"{name} must be FP32 [N, {cols}], got {kp.dtype} {list(kp.shape)}")
        if not np.isfinite(kp).all():
            raise ProtocolError(f"{name} hold non-finite values")
        if lines and kp.shape[0] and np.abs(np.hypot(kp[:, 0], kp[:, 1]) - 1).max() > 1e-3:
            raise ProtocolError("lines must be (a, b, c) with a^2 + b^2 = 1")
        w, h = self.localizer.width, self.localizer.height
        if lines and kp.shape[0] and np.abs(kp[:, 2]).max() > 2 * np.hypot(w, h):
            raise ProtocolError(f"lines must pass through the map's {w}x{h} image (|c| at most "
                                f"{2 * np.hypot(w, h):.0f})")
        if not lines and kp.shape[0] and ((kp < -0.5 * np.array([w, h])).any()
                                          or (kp > 1.5 * np.array([w, h])).any()):
            raise ProtocolError(f"keypoints lie far outside the map's {w}x{h} image")
        if desc.ndim != 2 or desc.shape != (kp.shape[0], 128) or desc.dtype != np.uint8:
            raise ProtocolError(f"descriptors must be UINT8 [N, 128] with N = {kp.shape[0]}, got "
                                f"{desc.dtype} {list(desc.shape)}")
        if kp.shape[0] > self.max_keypoints:
            raise ProtocolError(f"at most {self.max_keypoints} keypoints per query")
        r = (self.localizer.localize_lines if lines else self.localizer.localize)(kp, desc)
        return ({"qvec": r.qvec.astype(np.float64), "tvec": r.tvec.astype(np.float64),
                 "inliers": np.array([r.inliers], np.int32), "status": np.array([int(r.status)], np.int32)},
                {"status": r.message, "frame": self.localizer.frame})
