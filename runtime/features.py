"""Local features on the device: OpenCV SIFT on reconstructed (or intensity) images.

Reconstructions from events have low contrast in places; a percentile contrast stretch
before SIFT finds more repeatable features (DESIGN §8). Keypoints use OpenCV's pixel
convention (centre of the top-left pixel at 0, 0); :mod:`runtime.server.mapping` adds COLMAP's +0.5.
Descriptors are SIFT's 128 values rounded to uint8 (COLMAP's database type).
"""

from __future__ import annotations

import cv2
import numpy as np


def to_uint8(image: np.ndarray, stretch: bool = True) -> np.ndarray:
    """[H, W] float in [0, 1] or uint8 -> uint8, with a 1-99 percentile stretch."""
    img = image.astype(np.float32)
    if image.dtype == np.uint8:
        img /= 255.0
    if stretch:
        lo, hi = np.percentile(img, [1, 99])
        img = (img - lo) / max(hi - lo, 1e-6)
    return np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)


EXCLUDE_MARGIN = 8  # px around excluded regions: about a SIFT descriptor's reach at small scales


def keep_mask(exclude: np.ndarray | None, margin: int = EXCLUDE_MARGIN) -> np.ndarray | None:
    """uint8 detection mask (nonzero = keypoints allowed) from a region to keep features out of
    (e.g. the sensor filter's blend mask), grown by ``margin`` pixels. None: no restriction."""
    if exclude is None:
        return None
    ex = exclude.astype(np.uint8)
    if margin > 0:
        ex = np.asarray(cv2.dilate(ex, np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)))
    return (ex == 0).astype(np.uint8) * 255


def extract_sift(image: np.ndarray, max_features: int = 2000, stretch: bool = True,
                 exclude: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """keypoints [N x 2] float32 (x, y; OpenCV convention), descriptors [N x 128] uint8.

    ``exclude`` [H, W] bool: no keypoint within :data:`EXCLUDE_MARGIN` px of it (the device
    keeps its features out of the regions the sensor filter scrambled)."""
    sift = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=0.02)  # type: ignore[attr-defined]
    kps, desc = sift.detectAndCompute(to_uint8(image, stretch), keep_mask(exclude))
    if desc is None or not kps:
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8)
    xy = np.array([k.pt for k in kps], np.float32)
    return xy, np.clip(np.rint(desc), 0, 255).astype(np.uint8)
