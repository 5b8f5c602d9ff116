"""Pose conventions and small geometry helpers (numpy only).

Conventions:
- Rotations are 3x3 matrices; quaternions are Hamilton ``(qx, qy, qz, qw)`` as in TUM/ECD
  ``groundtruth.txt`` files.
- ``cam_from_world`` (COLMAP's name) maps world points into the camera: ``Xc = R Xw + t``.
  ECD/TUM ground truth stores the inverse, the camera's pose in the world
  (``world_from_cam``: position ``c`` and rotation ``R_wc``).
- Cameras follow OpenCV: x right, y down, z forward; pixel centres at integer coordinates
  (COLMAP puts them at +0.5).
"""

from __future__ import annotations

import numpy as np


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """``(qx, qy, qz, qw)`` [..., 4] -> rotation matrices [..., 3, 3] (normalises q)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def rotmat_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] -> ``(qx, qy, qz, qw)`` [..., 4] with ``qw >= 0``."""
    r = np.asarray(r, dtype=np.float64)
    m = r.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    for i, a in enumerate(m):
        tr = a[0, 0] + a[1, 1] + a[2, 2]
        if tr > 0:
            s = np.sqrt(tr + 1.0) * 2
            q = [(a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s, s / 4]
        elif a[0, 0] > a[1, 1] and a[0, 0] > a[2, 2]:
            s = np.sqrt(1.0 + a[0, 0] - a[1, 1] - a[2, 2]) * 2
            q = [s / 4, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s, (a[2, 1] - a[1, 2]) / s]
        elif a[1, 1] > a[2, 2]:
            s = np.sqrt(1.0 + a[1, 1] - a[0, 0] - a[2, 2]) * 2
            q = [(a[0, 1] + a[1, 0]) / s, s / 4, (a[1, 2] + a[2, 1]) / s, (a[0, 2] - a[2, 0]) / s]
        else:
            s = np.sqrt(1.0 + a[2, 2] - a[0, 0] - a[1, 1]) * 2
            q = [(a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, s / 4, (a[1, 0] - a[0, 1]) / s]
        qa = np.asarray(q)
        out[i] = qa * (1 if qa[3] >= 0 else -1)
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return out.reshape(r.shape[:-2] + (4,))


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray | None = None,
            roll: float = 0.0) -> np.ndarray:
    """``R_wc`` (columns: camera x, y, z in the world) of an OpenCV camera at ``position``
    looking at ``target``, with world ``up`` and an extra ``roll`` (rad) about the view axis."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else up
    f = np.asarray(target, float) - np.asarray(position, float)
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        r, d = c * r + s * d, -s * r + c * d
    return np.stack([r, d, f], axis=1)


def invert_pose(r: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of ``X -> R X + t``."""
    rt = np.swapaxes(r, -1, -2)
    return rt, -(rt @ t[..., None])[..., 0]


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)


def project(points_w: np.ndarray, r_cw: np.ndarray, t_cw: np.ndarray, k: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Project world points [N, 3] with ``cam_from_world`` (R, t) and K: pixels [N, 2]
    (OpenCV convention) and depths [N]."""
    xc = points_w @ r_cw.T + t_cw
    z = xc[:, 2]
    uv = (xc @ k.T)[:, :2] / z[:, None]
    return uv, z


def rotation_angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> np.ndarray:
    """Angle (degrees) of the relative rotation ``R_a^T R_b``."""
    rel = np.swapaxes(r_a, -1, -2) @ r_b
    c = (np.trace(rel, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def umeyama_sim3(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ≈ s R src + t`` (Umeyama 1991): (s, R, t)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    if len(src) < 3:
        raise ValueError("Sim3 alignment needs at least 3 points")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    e = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[2, 2] = -1
    r = u @ e @ vt
    var_s = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(d) @ e) / var_s)
    t = mu_d - s * r @ mu_s
    return s, r, t


def pose_errors(r_wc_est: np.ndarray, c_est: np.ndarray, r_wc_gt: np.ndarray, c_gt: np.ndarray
                ) -> tuple[float, float]:
    """(translation error in the units of c, rotation error in degrees) of a camera pose."""
    return float(np.linalg.norm(c_est - c_gt)), float(rotation_angle_deg(r_wc_est, r_wc_gt))


def qvec_wxyz_to_rotmat(q: np.ndarray) -> np.ndarray:
    """COLMAP's (qw, qx, qy, qz) -> rotation matrix."""
    w, x, y, z = q
    return quat_to_rotmat(np.array([x, y, z, w]))


def project_to_so3(m: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def align_sim3_with_rotations(c_src: np.ndarray, r_wc_src: np.ndarray, c_dst: np.ndarray,
                              r_wc_dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Sim3 ``dst ≈ s R src + t`` for camera trajectories: R is the chordal mean of the
    per-camera offsets ``R_dst,i R_src,i^T`` (well conditioned even when the centres are almost
    coplanar, where a positions-only fit cannot pin the tilt), then s and t by least squares."""
    r = project_to_so3(np.einsum("nij,nkj->ik", r_wc_dst, r_wc_src))
    c_src, c_dst = np.asarray(c_src, float), np.asarray(c_dst, float)
    mu_s, mu_d = c_src.mean(0), c_dst.mean(0)
    xs = (c_src - mu_s) @ r.T
    xd = c_dst - mu_d
    s = float((xs * xd).sum() / max((xs ** 2).sum(), 1e-12))
    return s, r, mu_d - s * r @ mu_s
