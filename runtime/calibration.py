"""A camera's intrinsics and lens distortion, read by every command that takes intrinsics.

Two files hold them:

- ``calib.yaml``, written by ``evtool calibrate``: the sensor size, ``fx fy cx cy`` (OpenCV:
  pixel centres at integer coordinates), the distortion ``k1 k2 p1 p2 k3`` (OpenCV's
  radial-tangential model) and how they were found (board, views, reprojection RMS);
- ``calib.txt`` of an ECD-layout scene: ``fx fy cx cy [k1 k2 p1 p2 k3]`` on one line.

Everything downstream of a reconstruction (SIFT on the device, the COLMAP map, the localizer,
line queries) works with a pinhole camera: where a calibration has distortion, the
reconstructed image is undistorted to the pinhole camera of the same ``fx fy cx cy`` first
(:class:`Undistorter`, one ``cv2.remap``), on the device and in ``evtool map`` alike.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from runtime.errors import EvtoolError
from runtime.geometry import intrinsics_matrix
from runtime.outputs import read_yaml_mapping

CALIB_VERSION = 1
NO_DISTORTION = (0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Calibration:
    """Pinhole intrinsics (OpenCV pixel centres) and radial-tangential distortion of one
    sensor. ``info``: how they were found (``evtool calibrate`` fills it; free-form)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float] = NO_DISTORTION
    info: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy, *self.distortion)
        if not all(math.isfinite(v) for v in values):
            raise EvtoolError("calibration: every intrinsic and distortion value must be finite")
        if self.width < 1 or self.height < 1 or self.fx <= 0 or self.fy <= 0:
            raise EvtoolError(f"calibration: sensor {self.width}x{self.height}, fx {self.fx:g}, "
                              f"fy {self.fy:g}: the size and focal lengths must be positive")
        if len(self.distortion) != 5:
            raise EvtoolError("calibration: distortion is k1 k2 p1 p2 k3 (5 values)")

    @property
    def k(self) -> np.ndarray:
        """The 3x3 intrinsics matrix (OpenCV)."""
        return intrinsics_matrix(self.fx, self.fy, self.cx, self.cy)

    @property
    def dist(self) -> np.ndarray:
        return np.asarray(self.distortion, np.float64)

    @property
    def distorted(self) -> bool:
        return any(abs(v) > 0 for v in self.distortion)

    def check_size(self, width: int, height: int, what: str) -> None:
        """Refuse a calibration of another sensor size than ``what``'s."""
        if (width, height) != (self.width, self.height):
            raise EvtoolError(f"the calibration is of a {self.width}x{self.height} sensor, {what} "
                              f"is {width}x{height}: calibrate this camera at its own size")

    def to_dict(self) -> dict[str, Any]:
        """Plain YAML / JSON values (numpy scalars, as a computed calibration may hold, cast)."""
        d = asdict(self)
        d.update(width=int(self.width), height=int(self.height), fx=float(self.fx), fy=float(self.fy),
                 cx=float(self.cx), cy=float(self.cy), distortion=[float(v) for v in self.distortion])
        return {"calib_version": CALIB_VERSION, **d}

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "calibration") -> Calibration:
        try:
            dist = tuple(float(v) for v in d.get("distortion", NO_DISTORTION))
            dist = (dist + NO_DISTORTION)[:5] if len(dist) in (4, 5) else dist
            return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                       float(d["cx"]), float(d["cy"]), dist,  # type: ignore[arg-type]
                       dict(d.get("info") or {}))
        except (KeyError, TypeError, ValueError) as e:
            raise EvtoolError(f"{where}: not a calibration ({type(e).__name__}: {e}); expected "
                              "width, height, fx, fy, cx, cy and distortion (k1 k2 p1 p2 k3)") from None

    def write(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))
        return path


def load_calibration(path: str | Path, width: int | None = None, height: int | None = None
                     ) -> Calibration:
    """A ``calib.yaml`` (``evtool calibrate``), or an ECD ``calib.txt`` (``fx fy cx cy [k1 k2 p1
    p2 k3]``; it holds no sensor size, so give ``width`` and ``height``), or a scene directory
    holding either."""
    path = Path(path)
    if path.is_dir():
        for name in ("calib.yaml", "calib.txt"):
            if (path / name).is_file():
                return load_calibration(path / name, width, height)
        raise EvtoolError(f"{path}: holds no calib.yaml or calib.txt; run evtool calibrate")
    if not path.is_file():
        raise EvtoolError(f"{path}: no such calibration file; run evtool calibrate")
    if path.suffix.lower() in (".yaml", ".yml"):
        return Calibration.from_dict(read_yaml_mapping(path, "", "calibration"), str(path))
    try:
        values = np.loadtxt(path, ndmin=1, dtype=np.float64)
    except ValueError as e:
        raise EvtoolError(f"{path}: not a calib.txt ({e}); expected 'fx fy cx cy [k1 k2 p1 p2 k3]'"
                          ) from None
    if values.ndim != 1 or len(values) not in (4, 8, 9):
        raise EvtoolError(f"{path}: expected one line 'fx fy cx cy [k1 k2 p1 p2 [k3]]', got "
                          f"{values.size} values")
    if width is None or height is None:
        raise EvtoolError(f"{path}: a calib.txt holds no sensor size; give the recording it belongs to")
    dist = (tuple(float(v) for v in values[4:]) + NO_DISTORTION)[:5]
    fx, fy, cx, cy = (float(v) for v in values[:4])
    return Calibration(int(width), int(height), fx, fy, cx, cy, dist)  # type: ignore[arg-type]


class Undistorter:
    """Undistort images of ``calib``'s sensor to its pinhole camera (same ``fx fy cx cy``): the
    remap tables are computed once, each image costs one bilinear ``cv2.remap``. With no
    distortion it returns its input unchanged."""

    def __init__(self, calib: Calibration) -> None:
        self.calib = calib
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        if calib.distorted:
            self._maps = cv2.initUndistortRectifyMap(calib.k, calib.dist, None, calib.k,
                                                     (calib.width, calib.height), cv2.CV_16SC2)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """``image`` [H, W] (any dtype OpenCV remaps) -> the pinhole view [H, W], same dtype."""
        if self._maps is None:
            return image
        if image.shape != (self.calib.height, self.calib.width):
            raise EvtoolError(f"image {image.shape[1]}x{image.shape[0]} is not of the calibrated "
                              f"{self.calib.width}x{self.calib.height} sensor")
        return cv2.remap(image, self._maps[0], self._maps[1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)


def distorted_rays(calib: Calibration) -> np.ndarray:
    """Camera-frame rays (z = 1) through every pixel centre of the *distorted* image,
    [3, H·W] float64, row-major: what a lens with ``calib``'s distortion sees at each pixel
    (the simulator renders through them)."""
    u, v = np.meshgrid(np.arange(calib.width, dtype=np.float64),
                       np.arange(calib.height, dtype=np.float64))
    xd, yd = (u.ravel() - calib.cx) / calib.fx, (v.ravel() - calib.cy) / calib.fy
    k1, k2, p1, p2, k3 = calib.distortion
    x, y = xd.copy(), yd.copy()
    for _ in range(200):  # OpenCV's fixed-point iteration, run to convergence
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        nx, ny = (xd - dx) / radial, (yd - dy) / radial
        step = max(float(np.abs(nx - x).max()), float(np.abs(ny - y).max()))
        x, y = nx, ny
        if step < 1e-13:
            break
    return np.stack([x, y, np.ones_like(x)])
