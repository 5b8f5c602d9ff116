"""Absolute camera pose from 2D line - 3D point correspondences (Speciale et al., "Privacy
Preserving Image Queries for Camera Localization", ICCV 2019): the server's half of a line
query (:mod:`runtime.device.query_lines` is the device's).

A query line ``l`` (pixels, ``a x + b y + c = 0`` with ``a^2 + b^2 = 1``) goes through the
unknown keypoint of a 3D point ``X`` the query matched: ``l^T K (R X + t) = 0``. Each match is one
equation, linear in the 12 entries of ``P = [R | t]``: 11 matches fix ``P`` up to scale (a
direct linear transform, on Hartley-normalised points), projected to a rotation. pycolmap has
no line-point solver, so this is ours:

- RANSAC over 11-match samples, hypotheses solved and scored in batches (one batched SVD,
  one ``[hypotheses, matches]`` residual array), the residual a projected point's distance to
  its line in pixels, points behind the camera never inliers, adaptive stopping at 99.9 %;
- local optimisation of the best: the DLT on all its inliers, then Levenberg-Marquardt on
  the six pose parameters over the inliers, twice re-selecting them.

It fails on matches whose 3D points are (nearly) coplanar, as any DLT does; the minimal
6-match solvers of the literature do not, and are left for later. ``tests/test_localize.py``
checks it against synthetic poses with outliers and noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SAMPLE = 11  # matches per DLT hypothesis


@dataclass(frozen=True)
class LinePose:
    """cam_from_world: ``x_cam = R @ X + t``; ``inliers`` a bool mask over the matches."""

    rotation: np.ndarray
    translation: np.ndarray
    inliers: np.ndarray
    iterations: int

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def _normalise(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    mu = points.mean(0)
    sigma = float(np.sqrt(((points - mu) ** 2).sum(1).mean() / 3)) or 1.0
    return (points - mu) / sigma, mu, sigma


def _dlt(lines_n: np.ndarray, xn: np.ndarray, exact: bool = False) -> np.ndarray:
    """Batched DLT: ``lines_n`` [B, M, 3] (camera-normalised), ``xn`` [B, M, 3] -> P [B, 3, 4]
    with ``lines_n^T P [xn; 1] ~ 0``, det(P[:, :3]) > 0. The null vector comes from the
    12 x 12 normal matrix (3x faster than an SVD of the system, fine for RANSAC's hypotheses);
    ``exact`` takes the SVD (the refit on all inliers)."""
    xh = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], -1)
    a = (lines_n[..., :, None] * xh[..., None, :]).reshape(*xn.shape[:-1], 12)
    if exact:
        p = np.linalg.svd(a, full_matrices=True)[2][..., -1, :]
    else:
        p = np.linalg.eigh(a.transpose(0, 2, 1) @ a)[1][..., :, 0]
    p = p.reshape(-1, 3, 4)
    sign = np.sign(np.linalg.det(p[:, :, :3]))
    return p * np.where(sign == 0, 1.0, sign)[:, None, None]


def _to_pose(p: np.ndarray, mu: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """P [B, 3, 4] of normalised points -> (R [B, 3, 3], t [B, 3]) of the original ones."""
    u, s, vt = np.linalg.svd(p[:, :, :3])
    r = u @ vt
    k = s.mean(-1) / sigma  # P = k [sigma R | R mu + t]
    t = p[:, :, 3] / np.maximum(k, 1e-12)[:, None] - np.einsum("bij,j->bi", r, mu)
    return r, t


class Scorer:
    """Point-to-line distances of many poses at once, as two matrix products: the distance of
    ``X``'s projection to pixel line ``l`` is ``|(K^T l) . (R X + t)| / z``, linear in ``[R | t]``
    for the numerator and in its last row for the depth."""

    def __init__(self, lines_px: np.ndarray, points: np.ndarray, k: np.ndarray) -> None:
        xh = np.column_stack([points, np.ones(len(points))])
        lk = lines_px @ k
        self.numer = (lk[:, :, None] * xh[:, None, :]).reshape(-1, 12)  # [N, 12]
        self.xh = xh

    def __call__(self, r: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Pixel distances [B, N] of poses ``r`` [B, 3, 3], ``t`` [B, 3]; inf behind the camera."""
        return self.of_projections(np.concatenate([r, t[:, :, None]], 2))

    def of_projections(self, p: np.ndarray) -> np.ndarray:
        """The same for ``P`` [B, 3, 4] of any scale (a DLT's, not yet made a rotation: the
        distance is invariant to the scale, and det > 0 keeps the depth's sign)."""
        num = p.reshape(-1, 12) @ self.numer.T
        z = p[:, 2, :] @ self.xh.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(z > 1e-12, np.abs(num) / z, np.inf)


def _rodrigues(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    kx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / th
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def refine(r: np.ndarray, t: np.ndarray, lines_px: np.ndarray, points: np.ndarray, k: np.ndarray,
           iterations: int = 15) -> tuple[np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on (rotation vector, translation) over the given matches (signed
    point-to-line distances, numeric Jacobian: six residual evaluations a step)."""

    def signed(rr: np.ndarray, tt: np.ndarray) -> np.ndarray:
        cam = points @ rr.T + tt
        pix = cam @ k.T
        z = np.maximum(cam[:, 2], 1e-9)
        return lines_px[:, 0] * pix[:, 0] / z + lines_px[:, 1] * pix[:, 1] / z + lines_px[:, 2]

    lam = 1e-3
    res = signed(r, t)
    cost = float(res @ res)
    eps = 1e-6
    for _ in range(iterations):
        jac = np.empty((len(res), 6))
        for j in range(6):
            d = np.zeros(6)
            d[j] = eps
            jac[:, j] = (signed(_rodrigues(d[:3]) @ r, t + d[3:]) - res) / eps
        h = jac.T @ jac
        g = jac.T @ res
        improved = False
        for _ in range(6):
            step = -np.linalg.solve(h + lam * np.diag(np.diag(h) + 1e-12), g)
            r2, t2 = _rodrigues(step[:3]) @ r, t + step[3:]
            res2 = signed(r2, t2)
            c2 = float(res2 @ res2)
            if c2 < cost:
                r, t, res, cost, lam, improved = r2, t2, res2, c2, lam * 0.3, True
                break
            lam *= 10
        if not improved or float(np.abs(step).max()) < 1e-10:
            break
    return r, t


def from_prior(r: np.ndarray, t: np.ndarray, lines_px: np.ndarray, points: np.ndarray,
               k: np.ndarray, max_error_px: float, score: Scorer | None = None,
               schedule: tuple[float, ...] = (64.0, 32.0, 16.0, 8.0)) -> tuple[np.ndarray, np.ndarray]:
    """Refine a prior pose (the retrieved reference image's) by trimmed least squares: fit to
    the matches within each threshold of ``schedule``, then within ``max_error_px``."""
    score = score or Scorer(lines_px, points, k)
    for thr in (*schedule, max_error_px, max_error_px):
        inl = score(r[None], t[None])[0] < thr
        if inl.sum() < SAMPLE:
            break
        r, t = refine(r, t, lines_px[inl], points[inl], k, iterations=8)
    return r, t


def ransac_iterations(inlier_share: float, confidence: float, cap: int) -> int:
    """The samples RANSAC needs to draw, at ``confidence``, one all-inlier sample of
    :data:`SAMPLE` matches when ``inlier_share`` of them are inliers; at most ``cap`` (a share
    so small that ``1 - w^11`` rounds to 1 needs more than any cap)."""
    if inlier_share >= 1:
        return 0
    miss = 1 - inlier_share ** SAMPLE
    if not 0 < miss < 1:
        return cap
    return int(min(cap, np.ceil(np.log(1 - confidence) / np.log(max(miss, 1e-12)))))


def estimate_line_pose(lines_px: np.ndarray, points: np.ndarray, k: np.ndarray, *,
                       max_error_px: float = 4.0, max_iterations: int = 4096, batch: int = 256,
                       confidence: float = 0.999, seed: int = 0,
                       prior: tuple[np.ndarray, np.ndarray] | None = None,
                       prior_share: float = 0.3) -> LinePose | None:
    """Pose of a camera with intrinsics ``k`` (pixels, the lines' convention) from matches of
    query lines ``lines_px`` [N, 3] (unit normals) to 3D points ``points`` [N, 3]; None when no
    hypothesis has :data:`SAMPLE` inliers.

    ``prior`` (cam_from_world R, t; the server takes the retrieved reference image's pose): it
    is refined first (:func:`from_prior`) and kept, without RANSAC, when at least
    ``prior_share`` of the matches are its inliers; else it is one more hypothesis for RANSAC."""
    n = len(lines_px)
    if n < SAMPLE:
        return None
    lines_px = lines_px.astype(np.float64)
    points = points.astype(np.float64)
    score = Scorer(lines_px, points, k)
    if prior is not None:
        r0, t0 = from_prior(np.asarray(prior[0], float), np.asarray(prior[1], float), lines_px,
                            points, k, max_error_px, score)
        inl0 = score(r0[None], t0[None])[0] < max_error_px
        if inl0.sum() >= max(SAMPLE, prior_share * n):
            return LinePose(r0, t0, inl0, 0)
    lines_n = lines_px @ k  # l_pix^T K x_cam = (K^T l_pix)^T x_cam
    lines_n /= np.linalg.norm(lines_n, axis=1, keepdims=True)
    xn, mu, sigma = _normalise(points)
    score_n = Scorer(lines_px, xn, k)  # hypotheses are scored as the DLT gives them
    rng = np.random.default_rng(seed)
    best: tuple[int, np.ndarray] | None = None
    done, needed = 0, max_iterations
    while done < min(needed, max_iterations):
        b = min(batch, max_iterations - done)
        idx = np.argpartition(rng.random((b, n)), SAMPLE - 1, axis=1)[:, :SAMPLE]
        p = _dlt(lines_n[idx], xn[idx])
        counts = (score_n.of_projections(p) < max_error_px).sum(1)
        i = int(counts.argmax())
        if best is None or counts[i] > best[0]:
            best = (int(counts[i]), p[i])
            needed = ransac_iterations(best[0] / n, confidence, max_iterations)
        done += b
    if prior is not None and (best is None or inl0.sum() >= best[0]):
        r, t = r0, t0
    elif best is None or best[0] < SAMPLE:
        return None
    else:
        rb, tb = _to_pose(best[1][None], mu, sigma)
        r, t = rb[0], tb[0]

    def inliers(rr: np.ndarray, tt: np.ndarray) -> np.ndarray:
        return score(rr[None], tt[None])[0] < max_error_px

    inl = inliers(r, t)
    r2, t2 = _to_pose(_dlt(lines_n[inl][None], xn[inl][None], exact=True), mu, sigma)
    if inliers(r2[0], t2[0]).sum() >= inl.sum():  # local optimisation: the DLT on all inliers
        r, t = r2[0], t2[0]
    for _ in range(2):  # then the pose's own residual, re-selecting the inliers
        inl = inliers(r, t)
        if inl.sum() < SAMPLE:
            break
        r, t = refine(r, t, lines_px[inl], points[inl], k)
    return LinePose(r, t, inliers(r, t), done)
