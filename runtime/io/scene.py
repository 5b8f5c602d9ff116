"""Scene directories in the ECD / DAVIS240C layout, with poses and frames (what real datasets
and the simulator write)::

    events.*         the events (any format :func:`runtime.io.open_events` reads)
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
from runtime.outputs import read_yaml_mapping

SCENE_MARKER = "scene.yaml"  # optional notes of a scene (`evtool simulate` writes its config there)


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

    def mask_during(self, t0_us: float, t1_us: float) -> np.ndarray:
        """Every pixel a face covered in ``[t0_us, t1_us]`` (the union of the masks inside it;
        the mask nearest ``t1_us`` when none is): what a block's filter has to cover."""
        inside = np.flatnonzero((self.mask_times_us >= t0_us) & (self.mask_times_us <= t1_us))
        if not len(inside):
            return self.mask_at(t1_us)
        out = np.zeros((self.height, self.width), bool)
        for i in inside:
            out |= self.mask_at(float(self.mask_times_us[i]))
        return out

    def frame(self, i: int) -> np.ndarray:
        img = cv2.imread(str(self.frame_paths[i]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise EvtoolError(f"{self.frame_paths[i]}: cannot read image")
        return img

    def pose_at(self, t_us: float) -> tuple[np.ndarray, np.ndarray]:
        """world_from_cam (R_wc, c) at ``t_us`` (nearest ground-truth sample)."""
        i = int(np.argmin(np.abs(self.pose_times_us - t_us)))
        return quat_to_rotmat(self.quats[i]), self.positions[i]


def is_scene_dir(root: str | Path) -> bool:
    """Whether ``root`` is a scene directory :func:`load_scene` reads (the ECD layout with
    frames, poses and intrinsics, or an MVSEC pair), not a recording of events alone."""
    root = Path(root)
    if not root.is_dir():
        return False
    return (all((root / n).is_file() for n in ("images.txt", "groundtruth.txt", "calib.txt"))
            or mvsec_pair(root) is not None)


def load_scene(root: str | Path) -> Scene:
    """Read a scene directory: the ECD layout (ours or a real ECD sequence), or an MVSEC pair
    (``*_data.hdf5`` + ``*_gt.hdf5`` with a ``calib.txt``, :func:`load_mvsec`)."""
    root = Path(root)
    if not (root / "images.txt").is_file() and mvsec_pair(root) is not None:
        return load_mvsec(root)
    for name in ("images.txt", "groundtruth.txt", "calib.txt"):
        if not (root / name).is_file():
            raise EvtoolError(f"{root}: not a scene directory (missing {name})")
    meta = (read_yaml_mapping(root / SCENE_MARKER, "", "scene description")
            if (root / SCENE_MARKER).is_file() else {})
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


# ---- MVSEC ---------------------------------------------------------------------------------

MVSEC_FRAMES = "mvsec-frames-left"  # the left DAVIS frames, extracted once next to the files


def mvsec_pair(root: Path) -> tuple[Path, Path] | None:
    data, gt = sorted(root.glob("*_data.hdf5")), sorted(root.glob("*_gt.hdf5"))
    return (data[0], gt[0]) if data and gt else None


def load_mvsec(root: Path) -> Scene:
    """An MVSEC sequence as downloaded: ``X_data.hdf5`` (``davis/left/events`` N x 4
    ``[x, y, t_s, p]``, ``davis/left/image_raw`` [N, H, W] + ``image_raw_ts``) and ``X_gt.hdf5``
    (``davis/left/pose`` [N, 4, 4] world_from_cam + ``pose_ts``). MVSEC keeps the intrinsics in
    its camchain YAML, not in the HDF5: write ``fx fy cx cy`` of the left camera into
    ``calib.txt`` next to them (distortion is not modelled). The frames are written once as PNGs
    into ``mvsec-frames-left/`` (the frame baseline and the evaluation read frames from files)."""
    pair = mvsec_pair(root)
    if pair is None:
        raise EvtoolError(f"{root}: no *_data.hdf5 and *_gt.hdf5 pair")
    if not (root / "calib.txt").is_file():
        raise EvtoolError(f"{root}: MVSEC's HDF5 files hold no intrinsics; write 'fx fy cx cy' of the "
                          "left camera (from its camchain YAML) into calib.txt")
    try:
        import h5py
    except ImportError:  # pragma: no cover - depends on the install
        raise EvtoolError("reading MVSEC needs h5py: pip install 'evtool-privloc[io]'") from None
    data_path, gt_path = pair
    cal = np.loadtxt(root / "calib.txt", ndmin=1)
    frames_dir = root / MVSEC_FRAMES
    try:
        with h5py.File(data_path, "r") as f, h5py.File(gt_path, "r") as g:
            images, image_ts = f["davis/left/image_raw"], f["davis/left/image_raw_ts"][()]
            n, h, w = images.shape
            paths = [frames_dir / f"frame_{i:06d}.png" for i in range(n)]
            if not all(p.is_file() for p in paths):
                frames_dir.mkdir(exist_ok=True)
                for i, p in enumerate(paths):
                    cv2.imwrite(str(p), np.asarray(images[i], np.uint8))
            pose, pose_ts = g["davis/left/pose"][()], g["davis/left/pose_ts"][()]
    except (OSError, KeyError, ValueError) as e:
        raise EvtoolError(f"{root}: not an MVSEC pair ({e})") from None
    if pose.ndim != 3 or pose.shape[1:] != (4, 4) or len(pose) != len(pose_ts):
        raise EvtoolError(f"{gt_path}: davis/left/pose must be [N, 4, 4] with one pose_ts each")
    from runtime.geometry import rotmat_to_quat

    return Scene(root, int(w), int(h), intrinsics_matrix(*cal[:4]),
                 np.rint(np.asarray(image_ts) * 1e6).astype(np.int64), paths,
                 np.rint(np.asarray(pose_ts) * 1e6).astype(np.int64), pose[:, :3, 3].astype(np.float64),
                 rotmat_to_quat(pose[:, :3, :3]), {"width": int(w), "height": int(h), "layout": "mvsec"})
