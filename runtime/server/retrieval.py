"""Image retrieval by a global descriptor built from local features: VLAD over the map's SIFT
descriptors (NetVLAD's weights cannot be fetched here; DESIGN §6). The map builder makes the
vocabulary and the reference descriptors; the server's localizer describes each query."""

from __future__ import annotations

import cv2
import numpy as np

VLAD_K = 32


def vlad_vocabulary(descriptors: np.ndarray, k: int = VLAD_K, seed: int = 0) -> np.ndarray:
    """k-means centres [k x 128] of (a sample of) the map's descriptors."""
    x = descriptors.astype(np.float32)
    if len(x) > 50_000:
        x = x[np.random.default_rng(seed).choice(len(x), 50_000, replace=False)]
    k = min(k, len(x))
    cv2.setRNGSeed(seed)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
    _, _, centres = cv2.kmeans(x, k, None, crit, 2, cv2.KMEANS_PP_CENTERS)
    return centres.astype(np.float32)


def vlad(descriptors: np.ndarray, vocab: np.ndarray) -> np.ndarray:
    """VLAD of one image: residuals to the nearest centre, intra-normalised, L2 [k*128]."""
    k, d = vocab.shape
    out = np.zeros((k, d), np.float32)
    if len(descriptors):
        x = descriptors.astype(np.float32)
        d2 = (x ** 2).sum(1, keepdims=True) - 2 * x @ vocab.T + (vocab ** 2).sum(1)[None]
        nn = d2.argmin(1)
        np.add.at(out, nn, x - vocab[nn])
        out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    flat = out.ravel()
    return flat / max(float(np.linalg.norm(flat)), 1e-12)
