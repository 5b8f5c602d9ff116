"""The device's half of a privacy-preserving localization query (Speciale et al., "Privacy
Preserving Image Queries for Camera Localization", ICCV 2019): every SIFT keypoint is lifted to
a line through it in a direction drawn at random, on the device, for each query; the server
receives the lines and the descriptors, never a keypoint's position, and solves the pose from
line - 3D point matches (:mod:`runtime.server.line_pose`).

The features are also sent in a random order: OpenCV returns them in scan order within each
octave, so the order alone would tell the server roughly where each one lies.
"""

from __future__ import annotations

import numpy as np

from runtime.choices import QueryKind

QUERIES = tuple(q.value for q in QueryKind)  # what a query sends: keypoints, or lines through them


def lift_to_lines(keypoints: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
    """``keypoints`` [N, 2] (x, y; pixels) -> lines [N, 3] ``(a, b, c)`` with ``a x + b y + c = 0``
    through each, ``a^2 + b^2 = 1``, in a uniformly random direction (``rng``: a fresh one
    seeded from the OS by default, a secret of the device)."""
    rng = rng if rng is not None else np.random.default_rng()
    theta = rng.uniform(0.0, np.pi, len(keypoints))
    a, b = -np.sin(theta), np.cos(theta)  # the normal of direction (cos, sin)
    c = -(a * keypoints[:, 0] + b * keypoints[:, 1])
    return np.column_stack([a, b, c]).astype(np.float32)


def shuffled_lines(keypoints: np.ndarray, rng: np.random.Generator | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Lines through the keypoints in a random order: (lines, order), line ``i`` through
    ``keypoints[order[i]]`` (the order stays on the device)."""
    rng = rng if rng is not None else np.random.default_rng()
    order = rng.permutation(len(keypoints))
    return lift_to_lines(keypoints[order], rng), order


def line_query(keypoints: np.ndarray, descriptors: np.ndarray,
               rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """What a line query sends: lines and descriptors, shuffled together."""
    lines, order = shuffled_lines(keypoints, rng)
    return lines, descriptors[order]
