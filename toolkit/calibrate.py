"""``evtool calibrate``: a frameless event camera's intrinsics and distortion from a recording of
a checkerboard (or a ChArUco board) moved before it.

The established practice for sensors without frames (Muglikar et al., "How to calibrate your
event camera", CVPRW 2021): reconstruct images from the events with an E2VID network (here the
shipped base, through the one block step, so the images are what the device would make), find
the board in them, and calibrate as for a frame camera (OpenCV's ``calibrateCamera``, the
radial-tangential model ``k1 k2 p1 p2``, ``k3`` held at 0 unless asked: a 240x180 sensor's
field of view does not constrain it).

Steps: every block (``unroll`` windows, a new one every ``stride`` windows) is reconstructed;
the board is searched in each (``findChessboardCornersSB``, sub-pixel accurate; ChArUco:
``CharucoDetector``); among the detections, views are picked greedily for *sharpness* (the
image's gradient energy on the board) and *variety* (where the board lies in the image, how
large and how tilted it is: farthest-point sampling in that space), so a long recording's many
similar views do not outweigh the few that constrain the distortion; then ``calibrateCamera``,
and views whose reprojection error is far above the rest are dropped once and the camera
calibrated again.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from runtime.calibration import Calibration
from runtime.errors import EvtoolError
from runtime.features import to_uint8
from runtime.outputs import check_output_file, written_on_success
from runtime.progress import progress

BOARDS = ("checkerboard", "charuco")
# the checkerboard is searched in the reconstruction upsampled 2x (bicubic): on the simulated
# board recording the corners came out 0.19 px (median) from their true projections instead of
# 0.22, more boards were found (105 vs 99 of 155 blocks) and the principal point moved 1.4 px
# closer to the truth (docs/your-camera.md)
DETECT_UPSAMPLE = 2


@dataclass(frozen=True)
class CalibrateConfig:
    """``board``: inner corners (columns, rows) of a checkerboard, or squares (columns, rows)
    of a ChArUco board; ``square_m``: a square's side in metres (the scale of the board's
    points; the intrinsics do not depend on it)."""

    board: tuple[int, int]
    square_m: float
    kind: str = "checkerboard"
    charuco_marker_m: float | None = None  # ChArUco: the markers' side (default 0.7 of a square)
    charuco_dictionary: str = "DICT_4X4_50"
    unroll: int = 10  # windows per block (the reconstruction's, as the device's default)
    stride: int = 5  # a new block every this many windows
    max_views: int = 40
    min_views: int = 8
    fix_k3: bool = True
    outlier_factor: float = 3.0  # drop views whose RMS is above this times the median, once

    def __post_init__(self) -> None:
        if self.kind not in BOARDS:
            raise EvtoolError(f"board kind must be one of {', '.join(BOARDS)}, got {self.kind!r}")
        lo = 2 if self.kind == "checkerboard" else 3
        if len(self.board) != 2 or min(self.board) < lo:
            raise EvtoolError(f"--board COLSxROWS: each at least {lo} ({self.kind}), got {self.board}")
        if not self.square_m > 0:
            raise EvtoolError(f"--square must be a positive length in metres, got {self.square_m}")
        if self.unroll < 1 or self.stride < 1 or self.min_views < 3 or self.max_views < self.min_views:
            raise EvtoolError("unroll and stride >= 1, min views >= 3, max views >= min views")


@dataclass
class View:
    """One detection of the board: the block's end time, its image points [N, 2] (OpenCV
    pixel centres) and the board points they belong to [N, 3] (metres, z = 0)."""

    t_us: int
    image_points: np.ndarray
    object_points: np.ndarray
    sharpness: float
    rms_px: float = float("nan")


@dataclass(frozen=True)
class CalibrationResult:
    calibration: Calibration
    rms_px: float
    views_used: int
    views_found: int
    blocks: int
    dropped: int

    def describe(self) -> str:
        c = self.calibration
        k1, k2, p1, p2, k3 = c.distortion
        return (f"{self.views_used} views (of {self.views_found} boards found in {self.blocks} "
                f"blocks, {self.dropped} dropped as outliers), reprojection RMS "
                f"{self.rms_px:.3f} px; fx {c.fx:.2f} fy {c.fy:.2f} cx {c.cx:.2f} cy {c.cy:.2f}; "
                f"k1 {k1:.4f} k2 {k2:.4f} p1 {p1:.5f} p2 {p2:.5f} k3 {k3:.4f}")


def board_points(cfg: CalibrateConfig) -> np.ndarray:
    """A checkerboard's inner corners in its own frame [cols·rows, 3], row by row (metres)."""
    cols, rows = cfg.board
    xs, ys = np.meshgrid(np.arange(cols), np.arange(rows))
    return np.stack([xs.ravel(), ys.ravel(), np.zeros(cols * rows)], 1).astype(np.float32) * cfg.square_m


class BoardFinder:
    """Finds the board of ``cfg`` in an 8-bit image: (image points [N, 2], board points [N, 3])
    or None."""

    def __init__(self, cfg: CalibrateConfig) -> None:
        self.cfg = cfg
        self._points = board_points(cfg)
        self._charuco = None
        if cfg.kind == "charuco":
            aruco = cv2.aruco
            if not hasattr(aruco, cfg.charuco_dictionary):
                raise EvtoolError(f"unknown ArUco dictionary {cfg.charuco_dictionary!r}")
            dictionary = aruco.getPredefinedDictionary(getattr(aruco, cfg.charuco_dictionary))
            marker = cfg.charuco_marker_m or 0.7 * cfg.square_m
            board = aruco.CharucoBoard(tuple(cfg.board), cfg.square_m, marker, dictionary)
            self._charuco = aruco.CharucoDetector(board)
            self._charuco_board = board

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        if self._charuco is not None:
            corners, ids, _, _ = self._charuco.detectBoard(image)
            if ids is None or len(ids) < 6:
                return None
            obj = np.asarray(self._charuco_board.getChessboardCorners())[np.asarray(ids, np.int64).ravel()]
            return corners.reshape(-1, 2).astype(np.float64), np.asarray(obj, np.float32)
        flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
        up = DETECT_UPSAMPLE
        big = cv2.resize(image, None, fx=up, fy=up, interpolation=cv2.INTER_CUBIC)
        ok, corners = cv2.findChessboardCornersSB(big, tuple(self.cfg.board), flags=flags)
        if not ok:
            return None
        # back to the sensor's pixels (OpenCV centres: x = (x_up + 0.5) / up - 0.5)
        return (corners.reshape(-1, 2).astype(np.float64) + 0.5) / up - 0.5, self._points


def board_sharpness(image: np.ndarray, points: np.ndarray) -> float:
    """Mean gradient magnitude inside the board's hull, relative to the board's contrast: a
    blurred reconstruction of the board scores low."""
    hull = cv2.convexHull(points.astype(np.float32)).astype(np.int32)
    mask = np.zeros(image.shape, np.uint8)
    cv2.fillConvexPoly(mask, hull, 1)
    f = image.astype(np.float32)
    g = np.hypot(cv2.Sobel(f, cv2.CV_32F, 1, 0), cv2.Sobel(f, cv2.CV_32F, 0, 1))
    inside = mask.astype(bool)
    contrast = max(float(np.percentile(f[inside], 95) - np.percentile(f[inside], 5)), 1.0)
    return float(g[inside].mean() / contrast)


def view_features(view: View, width: int, height: int) -> np.ndarray:
    """Where the board lies (centre, as a share of the image), how large it is (the square root
    of its hull's share of the image) and how it is tilted (its hull's two aspect ratios):
    the space the views are spread over."""
    p = view.image_points
    hull = cv2.convexHull(p.astype(np.float32)).reshape(-1, 2)
    area = cv2.contourArea(hull)
    c = p.mean(0)
    ext = p.max(0) - p.min(0)
    tilt = ext[0] / max(ext[1], 1e-6)
    fill = area / max(ext[0] * ext[1], 1e-6)  # a tilted board's hull fills less of its box
    return np.array([c[0] / width, c[1] / height, np.sqrt(area / (width * height)),
                     0.3 * np.log(tilt), fill])


def pick_views(views: list[View], width: int, height: int, max_views: int) -> list[View]:
    """Up to ``max_views`` views: the sharpest first, then farthest-point sampling in
    :func:`view_features` weighted by sharpness (a blurred view far away loses to a sharp one
    a little nearer)."""
    if len(views) <= max_views:
        return list(views)
    feats = np.stack([view_features(v, width, height) for v in views])
    sharp = np.array([v.sharpness for v in views])
    weight = sharp / sharp.max()
    chosen = [int(np.argmax(sharp))]
    dist = np.linalg.norm(feats - feats[chosen[0]], axis=1)
    while len(chosen) < max_views:
        score = dist * weight
        score[chosen] = -1
        i = int(np.argmax(score))
        chosen.append(i)
        dist = np.minimum(dist, np.linalg.norm(feats - feats[i], axis=1))
    return [views[i] for i in sorted(chosen)]


def solve(views: list[View], width: int, height: int, fix_k3: bool
          ) -> tuple[float, np.ndarray, np.ndarray, list[float]]:
    """``cv2.calibrateCamera`` on ``views``: (RMS px, K, distortion [5], per-view RMS px)."""
    obj = [v.object_points.astype(np.float32) for v in views]
    img = [v.image_points.astype(np.float32).reshape(-1, 1, 2) for v in views]
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, k, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, (width, height), None, None,
                                                     flags=flags, criteria=crit)
    per_view = []
    for o, i, r, t in zip(obj, img, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, r, t, k, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj - i) ** 2, axis=2)))))
    d = np.zeros(5)
    d[:min(5, dist.size)] = dist.ravel()[:5]
    return float(rms), k, d, per_view


def find_views(recording: str | Path, model: Any, cfg: CalibrateConfig, *,
               width: int | None = None, height: int | None = None,
               show_progress: bool | None = None) -> tuple[list[View], int, int, int]:
    """Reconstruct the recording's blocks and find the board: (views, blocks, width, height)."""
    import torch

    from runtime.device.blocks import BlockSpec, BlockStep
    from runtime.io import open_events

    src = open_events(recording, width=width, height=height)
    step = BlockStep(BlockSpec(num_bins=model.cfg.num_bins, unroll=cfg.unroll), src.width, src.height)
    find = BoardFinder(cfg)
    views: list[View] = []
    blocks = 0
    window: list[np.ndarray] = []
    with progress("calibrate: reconstructing and finding the board", unit="blocks",
                  enabled=show_progress) as bar, torch.no_grad():
        for i, win in enumerate(step.windows(src.chunks())):
            window.append(win)
            if len(window) > cfg.unroll:
                window.pop(0)
            if len(window) < cfg.unroll or (i + 1 - cfg.unroll) % cfg.stride:
                continue
            blocks += 1
            img = model.reconstruct_block(torch.from_numpy(step(window))).numpy()
            u8 = to_uint8(img)  # the 1-99 percentile stretch SIFT gets too
            found = find(u8)
            if found is not None:
                views.append(View(int(win["t"][-1]), found[0], found[1], board_sharpness(u8, found[0])))
            bar.advance(1)
            bar.update(info=f"{len(views)} boards")
    return views, blocks, src.width, src.height


def calibrate_views(views: list[View], blocks: int, width: int, height: int, cfg: CalibrateConfig
                    ) -> CalibrationResult:
    """Pick views, calibrate, drop outliers once, calibrate again."""
    if len(views) < cfg.min_views:
        raise EvtoolError(f"found the {cfg.board[0]}x{cfg.board[1]} {cfg.kind} in {len(views)} of "
                          f"{blocks} blocks; calibration needs at least {cfg.min_views}: record the "
                          "board longer, closer and from more angles (check --board: inner corners)")
    chosen = pick_views(views, width, height, cfg.max_views)
    rms, k, dist, per_view = solve(chosen, width, height, cfg.fix_k3)
    limit = cfg.outlier_factor * float(np.median(per_view))
    keep = [v for v, e in zip(chosen, per_view, strict=True) if e <= limit]
    dropped = len(chosen) - len(keep)
    if dropped and len(keep) >= cfg.min_views:
        rms, k, dist, per_view = solve(keep, width, height, cfg.fix_k3)
        chosen = keep
    else:
        dropped = 0
    for v, e in zip(chosen, per_view, strict=True):
        v.rms_px = e
    info = {"method": "E2VID reconstructions (the shipped base) + OpenCV calibrateCamera",
            "board": {"kind": cfg.kind, "size": list(cfg.board), "square_m": cfg.square_m},
            "rms_px": round(rms, 4), "views_used": len(chosen), "views_found": len(views),
            "blocks": blocks, "dropped_outliers": dropped, "k3_fixed": cfg.fix_k3,
            "view_times_us": [v.t_us for v in chosen]}
    calib = Calibration(width, height, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]),
                        tuple(float(v) for v in dist), info)  # type: ignore[arg-type]
    return CalibrationResult(calib, rms, len(chosen), len(views), blocks, dropped)


def calibrate(recording: str | Path, out: str | Path, cfg: CalibrateConfig, *, model: Any = None,
              width: int | None = None, height: int | None = None, overwrite: bool = False,
              show_progress: bool | None = None) -> CalibrationResult:
    """``evtool calibrate``: write ``out`` (calib.yaml) from a board recording; returns what
    was found. ``model``: the reconstruction network (default: the shipped base)."""
    out = check_output_file(Path(out), overwrite=overwrite, what="calibration")
    if model is None:
        from toolkit.models.checkpoint import SHIPPED_BASE, load_checkpoint

        model = load_checkpoint(SHIPPED_BASE)[0]
    views, blocks, w, h = find_views(recording, model, cfg, width=width, height=height,
                                     show_progress=show_progress)
    res = calibrate_views(views, blocks, w, h, cfg)
    res = dataclasses.replace(res, calibration=dataclasses.replace(
        res.calibration, info={**res.calibration.info, "recording": Path(recording).name}))
    with written_on_success(out) as tmp:
        res.calibration.write(tmp)
    return res
