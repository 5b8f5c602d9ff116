"""Issue 43: line queries (the device lifts each keypoint to a random line; the server solves the
pose from line - 3D point matches) and the feature-inversion attack's building blocks. The
attack's numbers come from bench/query_privacy.py (minutes of training)."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.device.query_lines import lift_to_lines, line_query
from runtime.geometry import quat_to_rotmat, rotation_angle_deg
from runtime.server.line_pose import SAMPLE, estimate_line_pose

K = np.array([[200.0, 0, 120.5], [0, 200.0, 90.5], [0, 0, 1]])


def _scene(rng: np.random.Generator, n: int = 300, outliers: float = 0.4, noise_px: float = 0.5
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World points seen by a random camera, their lines (noisy keypoints, some matches wrong)."""
    q = rng.normal(size=4)
    r, t = quat_to_rotmat(q / np.linalg.norm(q)), rng.normal(0, 1, 3)
    cam = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(2, 6, n)])
    world = (cam - t) @ r  # x_cam = R X + t
    pix = cam @ K.T
    pix = pix[:, :2] / pix[:, 2:] + rng.normal(0, noise_px, (n, 2))
    lines = lift_to_lines(pix, rng).astype(np.float64)
    wrong = rng.random(n) < outliers
    lines[wrong] = lift_to_lines(rng.uniform([0, 0], [240, 180], (int(wrong.sum()), 2)), rng)
    return lines, world, r, t, wrong


def test_lines_pass_through_their_keypoints_in_random_directions() -> None:
    rng = np.random.default_rng(0)
    kp = rng.uniform(0, 240, (500, 2)).astype(np.float32)
    lines = lift_to_lines(kp, rng)
    assert np.allclose(np.hypot(lines[:, 0], lines[:, 1]), 1, atol=1e-6)
    assert np.abs(lines[:, 0] * kp[:, 0] + lines[:, 1] * kp[:, 1] + lines[:, 2]).max() < 1e-3
    angle = np.mod(np.arctan2(lines[:, 1], lines[:, 0]), np.pi)
    assert np.histogram(angle, 4, (0, np.pi))[0].min() > 80  # uniform, not one direction
    again = lift_to_lines(kp)  # the device's default: fresh randomness each query
    assert not np.allclose(again, lift_to_lines(kp))
    desc = np.zeros((500, 128), np.uint8)
    desc[:, 0], desc[:, 1] = np.arange(500) // 256, np.arange(500) % 256
    sent, sdesc = line_query(kp, desc, np.random.default_rng(1))
    order = sdesc[:, 0].astype(int) * 256 + sdesc[:, 1]  # which keypoint each line came from
    assert not np.array_equal(order, np.arange(500))  # shuffled: the order tells nothing
    assert np.abs(sent[:, 0] * kp[order, 0] + sent[:, 1] * kp[order, 1] + sent[:, 2]).max() < 1e-2


@pytest.mark.parametrize("seed", range(4))
def test_line_pose_recovers_synthetic_poses_through_outliers(seed: int) -> None:
    rng = np.random.default_rng(seed)
    lines, world, r, t, wrong = _scene(rng)
    res = estimate_line_pose(lines, world, K)
    assert res is not None
    assert float(rotation_angle_deg(res.rotation, r)) < 0.5
    assert float(np.linalg.norm(res.translation - t)) < 0.03
    found = res.inliers
    assert (found & ~wrong).sum() >= 0.95 * (~wrong).sum()  # the true matches are kept
    assert (found & wrong).sum() <= 0.1 * wrong.sum()  # few wrong ones pass within 4 px


def test_a_prior_pose_is_refined_without_ransac() -> None:
    rng = np.random.default_rng(7)
    lines, world, r, t, _ = _scene(rng, outliers=0.3)
    rot = quat_to_rotmat(np.array([0.06, -0.04, 0.05, 1.0]))  # about 10 degrees off
    res = estimate_line_pose(lines, world, K, prior=(rot @ r, t + [0.1, -0.05, 0.1]))
    assert res is not None and res.iterations == 0  # the prior's refinement was enough
    assert float(rotation_angle_deg(res.rotation, r)) < 0.5
    assert float(np.linalg.norm(res.translation - t)) < 0.03


def test_line_pose_refuses_what_it_cannot_solve() -> None:
    rng = np.random.default_rng(3)
    lines, world, *_ = _scene(rng, n=SAMPLE - 1)
    assert estimate_line_pose(lines, world, K) is None  # fewer matches than a sample
    lines, world, *_ = _scene(rng, n=SAMPLE, outliers=0.0, noise_px=0.0)
    exact = estimate_line_pose(lines, world, K)  # exactly one sample: solved, not a crash
    assert exact is not None and exact.num_inliers == SAMPLE
    junk = lift_to_lines(rng.uniform(0, 200, (200, 2)), rng).astype(np.float64)
    res = estimate_line_pose(junk, rng.normal(0, 1, (200, 3)) + [0, 0, 5], K)
    assert res is None or res.num_inliers < 40  # nothing consistent to find


def test_rasterized_queries_put_descriptors_where_the_server_may_know_them() -> None:
    from toolkit.audit.query import attack_input, make_query, rasterize_lines, rasterize_points

    kp = np.array([[11.0, 21.0], [101.0, 51.0]], np.float32)  # mid-cell: a line samples it
    desc = np.stack([np.full(128, 255), np.full(128, 51)]).astype(np.uint8)
    pts = rasterize_points(kp, desc, 180, 240)
    assert pts.shape == (129, 90, 120) and pts[0].sum() == 2
    assert pts[0, 10, 5] == 1 and np.allclose(pts[1:, 10, 5], 1.0)
    assert np.allclose(pts[1:, 25, 50], 0.2)
    lines = lift_to_lines(kp, np.random.default_rng(0))
    ras = rasterize_lines(lines, desc, 180, 240)
    assert ras[0, 10, 5] >= 1 and ras[0, 25, 50] >= 1  # each line crosses its keypoint's cell
    assert ras[0].sum() > 100  # and many others: the position is not given away
    q = make_query(kp, desc, np.random.default_rng(0))
    q.placed_index, q.placed = np.array([0]), q.keypoints[q.order[:1]]
    both = attack_input(q, "lines+pose", 180, 240)
    assert both.shape == (258, 90, 120) and both[0].sum() == 1 and both[129].sum() > 50


def test_the_attack_trains_and_inverts(tmp_path: object) -> None:
    pytest.importorskip("torch")
    from toolkit.audit.network import image_scores
    from toolkit.audit.query import invert, make_query, train_attack

    rng = np.random.default_rng(0)
    images = []
    for _ in range(4):  # textured: SIFT finds features
        img = np.kron(rng.random((18, 24)), np.ones((10, 10))).astype(np.float32)
        images.append(img)
    net = train_attack(images, "points", steps=3, batch=2, crop=32)
    from runtime.features import extract_sift

    q = make_query(*extract_sift(images[0]), rng)
    out = invert(net, [q], "points", 180, 240)
    assert out[0].shape == (180, 240) and 0 <= out[0].min() and out[0].max() <= 1
    s = image_scores(out, images[:1])
    assert 0 <= s.mae <= 1 and -1 <= s.corr <= 1 and s.ssim <= 1
