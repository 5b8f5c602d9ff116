"""Scene directories in the ECD / DAVIS240C layout, with poses and frames (what real datasets
and the simulator write)::

    events.*         the events (any format :func:`runtime.events.open_events` reads)
    images.txt       t images/frame_XXXXXXXX.png      (seconds, path)
    groundtruth.txt  t px py pz qx qy qz qw            (world_from_cam)
    calib.txt        fx fy cx cy [k1 k2 p1 p2 k3]      (OpenCV pixel centres)
    scene.yaml       optional: sensor size and other settings
    masks.txt        optional: t masks/mask_XXXXXXXX.png  (face masks, the simulator's people)

:func:`load_scene` reads one; evaluation (``evtool eval localize``, ``eval-recon``, the audit)
uses it for intrinsics, frames and ground-truth poses.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from runtime.errors import EvtoolError
from runtime.geometry import intrinsics_matrix, quat_to_rotmat


@dataclass(frozen=True)
class Scene:
    """A scene directory read back: events, frames, poses, intrinsics."""

    root: Path
    width: int
    height: int
    k: np.ndarray
    frame_times_us: np.ndarray
    frame_paths: list[Path]
    pose_times_us: np.ndarray
    positions: np.ndarray
    quats: np.ndarray
    meta: dict[str, Any]
    mask_times_us: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    mask_paths: list[Path] = field(default_factory=list)

    @property
    def has_masks(self) -> bool:
        return bool(self.mask_paths)

    def mask_at(self, t_us: float) -> np.ndarray:
        """The face mask [H, W] bool nearest in time to ``t_us``."""
        if not self.mask_paths:
            raise EvtoolError(f"{self.root}: the scene has no face masks (masks.txt)")
        i = int(np.argmin(np.abs(self.mask_times_us - t_us)))
        img = cv2.imread(str(self.mask_paths[i]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise EvtoolError(f"{self.mask_paths[i]}: cannot read mask")
        return img > 0

    def frame(self, i: int) -> np.ndarray:
        img = cv2.imread(str(self.frame_paths[i]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise EvtoolError(f"{self.frame_paths[i]}: cannot read image")
        return img

    def pose_at(self, t_us: float) -> tuple[np.ndarray, np.ndarray]:
        """world_from_cam (R_wc, c) at ``t_us`` (nearest ground-truth sample)."""
        i = int(np.argmin(np.abs(self.pose_times_us - t_us)))
        return quat_to_rotmat(self.quats[i]), self.positions[i]


def load_scene(root: str | Path) -> Scene:
    """Read an ECD-layout scene directory (ours or a real ECD sequence)."""
    root = Path(root)
    for name in ("images.txt", "groundtruth.txt", "calib.txt"):
        if not (root / name).is_file():
            raise EvtoolError(f"{root}: not a scene directory (missing {name})")
    import yaml

    meta = yaml.safe_load((root / "scene.yaml").read_text()) if (root / "scene.yaml").is_file() else {}
    cal = np.loadtxt(root / "calib.txt", ndmin=1)
    k = intrinsics_matrix(*cal[:4])
    times, paths = _timed_list(root / "images.txt")
    mask_times, mask_paths = (_timed_list(root / "masks.txt") if (root / "masks.txt").is_file()
                              else ([], []))
    gt = np.loadtxt(root / "groundtruth.txt", ndmin=2)
    if meta.get("width"):
        w, h = int(meta["width"]), int(meta["height"])
    else:
        first = cv2.imread(str(paths[0]), cv2.IMREAD_GRAYSCALE)
        if first is None:
            raise EvtoolError(f"{paths[0]}: cannot read image")
        h, w = first.shape
    return Scene(root, w, h, k, np.asarray(times, np.int64), paths,
                 np.rint(gt[:, 0] * 1e6).astype(np.int64), gt[:, 1:4], gt[:, 4:8], meta,
                 np.asarray(mask_times, np.int64), mask_paths)


def _timed_list(path: Path) -> tuple[list[int], list[Path]]:
    """``t relative/path`` lines (seconds) -> times in µs and paths."""
    times, paths = [], []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            t, p = line.split()[:2]
            times.append(int(round(float(t) * 1e6)))
            paths.append(path.parent / p)
    return times, paths
