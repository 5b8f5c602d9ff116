"""``evtool audit query``: what an honest-but-curious server recovers of the device's view from
the localization queries it receives.

A point query hands the server SIFT keypoints (positions) and 128-d descriptors of the
device's reconstruction; such features are invertible (Weinzaepfel et al. 2011, Dosovitskiy &
Brox 2016, Pittaluga et al. CVPR 2019). The attack here is InvSfM's idea at our scale: the
server rasterises what it receives into a sparse map at half resolution (a presence channel
and the descriptor, /255, at each keypoint's pixel) and a small U-Net
(:class:`toolkit.audit.network.InversionNet` behind a learned 1x1 reduction) maps it to the
image. It trains on **public** scenes (the server can simulate rooms and reconstruct them with
the public network) and is scored on held-out queries against the device's own image:
MAE / SSIM / correlation, next to the best constant image.

Line queries (:mod:`runtime.device.query_lines`) hide the positions. The same attack is
trained on what the server then receives: each line is rasterised along its whole length with
its descriptor (averaged where lines cross). A stronger server also uses the pose it solved:
the map points it matched project to known pixels, so those features are placed as points and
only the rest stay lines (``lines+pose``). And the descriptors alone give the server the
retrieved map image, which it already holds (``retrieved image``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from runtime.device.query_lines import shuffled_lines
from runtime.errors import EvtoolError
from runtime.features import extract_sift
from toolkit import image_metrics as im
from toolkit.audit.network import InversionNet, image_scores
from toolkit.audit.results import ImageScores, InversionScores, QueryAuditResult
from toolkit.eval.reference_map import Images

SCALE = 2  # the sparse maps are at half the image's resolution
ATTACKS = ("points", "lines", "lines+pose")


def rasterize_points(keypoints: np.ndarray, descriptors: np.ndarray, height: int, width: int,
                     scale: int = SCALE) -> np.ndarray:
    """[129, ceil(H/scale), ceil(W/scale)]: keypoint count, then the mean descriptor (/255) of
    the keypoints in each cell."""
    h, w = -(-height // scale), -(-width // scale)
    cx = np.clip((keypoints[:, 0] / scale).astype(np.int64), 0, w - 1)
    cy = np.clip((keypoints[:, 1] / scale).astype(np.int64), 0, h - 1)
    return _accumulate(cy * w + cx, np.arange(len(keypoints)), descriptors, h, w)


def rasterize_lines(lines: np.ndarray, descriptors: np.ndarray, height: int, width: int,
                    scale: int = SCALE) -> np.ndarray:
    """The same layout with each line's descriptor on every cell the line crosses (sampled
    every pixel along it; a cell counts a line once)."""
    h, w = -(-height // scale), -(-width // scale)
    a, b, c = lines[:, 0:1], lines[:, 1:2], lines[:, 2:3]
    reach = float(np.hypot(width, height))
    s = np.arange(-reach, reach, 1.0, dtype=np.float32)[None, :]
    x = -c * a - s * b  # the foot of the normal from the origin, then along (-b, a)
    y = -c * b + s * a
    inside = (x >= 0) & (x < width) & (y >= 0) & (y < height)
    line_idx = np.broadcast_to(np.arange(len(lines))[:, None], x.shape)[inside]
    cells = (y[inside] / scale).astype(np.int64) * w + (x[inside] / scale).astype(np.int64)
    return _accumulate(cells, line_idx, descriptors, h, w)


def _accumulate(cells: np.ndarray, rows: np.ndarray, descriptors: np.ndarray, h: int, w: int
                ) -> np.ndarray:
    """Cell x feature incidence (a feature counts once per cell) times the descriptors."""
    inc = np.zeros((h * w, len(descriptors)), np.float32)
    inc[cells, rows] = 1.0
    count = inc.sum(1)
    mean = (inc @ (descriptors.astype(np.float32) / 255.0)) / np.maximum(count, 1.0)[:, None]
    return np.concatenate([count[None], mean.T]).reshape(129, h, w)


@dataclass
class Query:
    """What one query sends, kept with what the server may learn besides: for a line query,
    the pixel each matched map point projects to under the solved pose."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    lines: np.ndarray  # line i goes through keypoints[order[i]]
    line_descriptors: np.ndarray
    order: np.ndarray
    placed: np.ndarray | None = None  # [M, 2] pixels of the lines the pose pinned down
    placed_index: np.ndarray | None = None  # their rows in ``lines``


def make_query(keypoints: np.ndarray, descriptors: np.ndarray, rng: np.random.Generator) -> Query:
    """A line query as the device makes it (:func:`runtime.device.query_lines.line_query`),
    keeping which keypoint each line came from."""
    lines, order = shuffled_lines(keypoints, rng)
    return Query(keypoints, descriptors, lines, descriptors[order], order)


def reveal_share(q: Query, rng: np.random.Generator, low: float = 0.1, high: float = 0.5) -> Query:
    """The training stand-in for a solved pose: the true positions of a random share (drawn in
    [low, high], about the share of a query's features that localization makes inliers)."""
    n = len(q.lines)
    pick = rng.choice(n, int(rng.uniform(low, high) * n), replace=False)
    q.placed_index, q.placed = pick, q.keypoints[q.order[pick]]
    return q


def attack_input(q: Query, attack: str, height: int, width: int) -> np.ndarray:
    """The sparse map the server builds from query ``q`` for ``attack``."""
    if attack == "points":
        return rasterize_points(q.keypoints, q.descriptors, height, width)
    if attack == "lines":
        return rasterize_lines(q.lines, q.line_descriptors, height, width)
    if attack == "lines+pose":
        keep = np.ones(len(q.lines), bool)
        pts = np.zeros((0, 2), np.float32)
        pdesc = np.zeros((0, 128), np.uint8)
        if q.placed is not None and q.placed_index is not None and len(q.placed_index):
            keep[q.placed_index] = False
            pts, pdesc = q.placed, q.line_descriptors[q.placed_index]
        return np.concatenate([rasterize_points(pts, pdesc, height, width),
                               rasterize_lines(q.lines[keep], q.line_descriptors[keep], height, width)])
    raise ValueError(f"unknown attack {attack!r} (expected one of {', '.join(ATTACKS)})")


class QueryInversion(nn.Module):
    """Sparse feature map(s) [N, C, H/2, W/2] -> image [N, 1, H, W] in [0, 1]."""

    def __init__(self, in_channels: int, width: int = 16) -> None:
        super().__init__()
        self.reduce = nn.Sequential(nn.Conv2d(in_channels, width, 1), nn.ReLU())
        self.net = InversionNet(width, 1, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(self.reduce(x)))


def _crop_to(x: torch.Tensor, h: int, w: int) -> torch.Tensor:
    return x[..., :h, :w]


def train_attack(images: Sequence[np.ndarray], attack: str, *, steps: int = 600, batch: int = 8,
                 crop: int = 64, seed: int = 0, lr: float = 2e-3,
                 log: Callable[[str], None] | None = None) -> QueryInversion:
    """Train the inversion on public images: each step draws images, makes their queries
    afresh (new random lines every time: the server sees many) and fits a random ``crop`` x
    ``crop`` window of the sparse map (the network is convolutional: it runs on whole maps
    afterwards) to its image (L1). ``lines+pose`` learns with :func:`reveal_share` standing in
    for the solved pose."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    h, w = images[0].shape
    channels = 258 if attack == "lines+pose" else 129
    model = QueryInversion(channels)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    feats = {i: extract_sift(images[i]) for i in range(len(images))}  # SIFT once per image
    t0 = time.perf_counter()
    for step in range(steps):
        idx = rng.integers(0, len(images), batch)
        xs = []
        for i in idx:
            q = make_query(*feats[int(i)], rng)
            if attack == "lines+pose":
                q = reveal_share(q, rng)
            xs.append(attack_input(q, attack, h, w))
        hh, ww = xs[0].shape[1:]
        cy = rng.integers(0, max(hh - crop, 0) + 1, batch)
        cx = rng.integers(0, max(ww - crop, 0) + 1, batch)
        x = torch.from_numpy(np.stack([a[:, y0:y0 + crop, x0:x0 + crop]
                                       for a, y0, x0 in zip(xs, cy, cx, strict=True)]))
        y = torch.from_numpy(np.stack([images[int(i)][SCALE * y0:SCALE * (y0 + crop),
                                                       SCALE * x0:SCALE * (x0 + crop)]
                                       for i, y0, x0 in zip(idx, cy, cx, strict=True)])[:, None]
                             .astype(np.float32))
        out = model(x)
        loss = (out - y).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if log is not None and (step % 100 == 0 or step == steps - 1):
            log(f"{attack} step {step + 1}/{steps}: L1 {loss.item():.4f} ({time.perf_counter() - t0:.0f} s)")
    return model.eval()


def invert(model: QueryInversion, queries: Sequence[Query], attack: str, height: int, width: int
           ) -> list[np.ndarray]:
    with torch.no_grad():
        out = []
        for q in queries:
            x = torch.from_numpy(attack_input(q, attack, height, width)[None])
            out.append(_crop_to(model(x), height, width)[0, 0].numpy())
    return out


def constant_reference(targets: Sequence[np.ndarray]) -> ImageScores:
    """The best constant image's scores: what an attacker knowing nothing of the query gets."""
    const = im.best_constant_image(np.stack(targets))
    return image_scores([const] * len(targets), targets)


CORRELATION_GOAL = 0.5  # a point attack below it is too weak to score a protection
MAP_AT_POSE = "map at the solved pose"  # the point attack on the map's own features, no query's


def map_at_pose(loc: Any, res: Any, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """What a server that localized a query can draw without it: the 3D points its retrieved
    map images observe, projected with the solved pose, with those images' descriptors."""
    from runtime.geometry import qvec_wxyz_to_rotmat

    r, t = qvec_wxyz_to_rotmat(res.qvec), res.tvec
    k = loc.camera.calibration_matrix()
    kps, descs = [], []
    for ref in res.references:
        s0, e0 = loc.offsets[ref], loc.offsets[ref + 1]
        idx = loc.data["point3D_index"][s0:e0]
        has = idx >= 0
        cam = loc.data["points3D"][idx[has]] @ r.T + t
        front = cam[:, 2] > 1e-6
        pix = cam[front] @ k.T
        px = pix[:, :2] / pix[:, 2:] - 0.5
        inside = (px[:, 0] >= 0) & (px[:, 0] < width) & (px[:, 1] >= 0) & (px[:, 1] < height)
        kps.append(px[inside].astype(np.float32))
        descs.append(loc.data["descriptors"][s0:e0][has][front][inside])
    return np.concatenate(kps), np.concatenate(descs)
CORRELATION_LIMIT = 0.2  # a protected query lets no attack correlate more than this


@dataclass
class HeldOut:
    """A held-out scene: its map (the server's) and the device's reference and query images."""

    map_dir: Path
    references: Images
    queries: Images


def audit_query(train_images: Sequence[np.ndarray], held_out: Sequence[HeldOut], *,
                steps: int = 600, attacks: Sequence[str] = ATTACKS, seed: int = 43,
                log: Callable[[str], None] | None = None
                ) -> tuple[QueryAuditResult, dict[str, list[np.ndarray]]]:
    """Train each attack on ``train_images`` (public reconstructions) and score it on every
    query of ``held_out`` against the device's image; with the retrieved map image and the
    best constant image as references. Returns the result and the images behind it (per
    attack and reference, and the device's own: :func:`figure`'s)."""
    from runtime.server.localizer import Localizer

    rng = np.random.default_rng(seed)
    targets: list[np.ndarray] = []
    queries: list[Query] = []
    retrieved: list[np.ndarray] = []
    map_views: list[Query] = []  # the server's own map features, projected with the solved pose
    for h in held_out:
        loc = Localizer(h.map_dir)
        by_name = dict(zip(h.references.names, h.references.images, strict=True))
        for img in h.queries.images:
            kp, desc = extract_sift(img)
            q = make_query(kp, desc, rng)
            res = loc.localize_lines(q.lines, q.line_descriptors)  # what the pose pins down
            if res.ok and res.pinned_index is not None:
                q.placed_index, q.placed = res.pinned_index, res.pinned_px
            queries.append(q)
            targets.append(img)
            retrieved.append(by_name[loc.names[loc.retrieve(desc)[0]]] if len(desc) else
                             np.full_like(img, 0.5))
            mk, md = map_at_pose(loc, res, *img.shape) if res.ok else (np.zeros((0, 2), np.float32),
                                                                      np.zeros((0, 128), np.uint8))
            map_views.append(Query(mk, md, np.zeros((0, 3), np.float32), md, np.zeros(0, np.int64)))
    if not targets:
        raise EvtoolError("no held-out queries to score the attacks on")
    height, width = targets[0].shape
    scored: dict[str, InversionScores] = {}
    outputs: dict[str, list[np.ndarray]] = {}
    reference = {"retrieved map image": image_scores(retrieved, targets),
                 "constant image": constant_reference(targets)}
    for attack in attacks:
        t0 = time.perf_counter()
        net = train_attack(train_images, attack, steps=steps, seed=seed, log=log)
        outputs[attack] = invert(net, queries, attack, height, width)
        s = image_scores(outputs[attack], targets)
        scored[attack] = InversionScores(s.mae, s.ssim, s.corr, train_s=round(time.perf_counter() - t0, 1))
        if attack == "points":  # what the pose alone gives a server that holds the map
            outputs[MAP_AT_POSE] = invert(net, map_views, "points", height, width)
            reference[MAP_AT_POSE] = image_scores(outputs[MAP_AT_POSE], targets)
    outputs["retrieved map image"] = retrieved
    outputs["device image"] = targets
    pinned = [len(q.placed_index) / max(len(q.lines), 1) for q in queries if q.placed_index is not None]
    return QueryAuditResult(train_images=len(train_images), queries=len(targets), steps=steps,
                            attacks=scored, reference=reference,
                            pinned_share_median=float(np.median(pinned)) if pinned else 0.0,
                            verdicts=verdicts(scored, reference["constant image"])), outputs


def verdicts(attacks: dict[str, InversionScores], const: ImageScores) -> dict[str, str]:
    """Whether the point attack is strong enough to judge with, and for each line attack
    whether the line query holds against it (``const``: the constant image's scores)."""
    out: dict[str, str] = {}
    pts = attacks.get("points")
    if pts is not None:
        out["points"] = ("validated: the attack recovers the view from point queries"
                         if pts.corr >= CORRELATION_GOAL and pts.mae < const.mae else
                         f"not validated: correlation {pts.corr:.2f} < {CORRELATION_GOAL} or no "
                         "closer than the constant image (a weak attack proves nothing)")
    for name, sc in attacks.items():
        if name == "points":
            continue
        holds = sc.corr <= CORRELATION_LIMIT and sc.mae >= const.mae
        out[name] = ("holds: no closer than the constant image" if holds else
                     f"does not hold: correlation {sc.corr:.2f}, MAE {sc.mae:.3f} against the "
                     f"constant image's {const.corr:.2f} / {const.mae:.3f}")
    return out


def figure(result: QueryAuditResult, outputs: dict[str, list[np.ndarray]], rows: int = 4) -> np.ndarray:
    """Tiles [rows x (device image, each attack, the map at the pose, retrieved map image)] in
    [0, 1] (``outputs``: :func:`audit_query`'s images)."""
    names = ["device image", *result.attacks, *(n for n in (MAP_AT_POSE, "retrieved map image")
                                                 if n in outputs)]
    n = len(outputs["device image"])
    lines = []
    for i in np.linspace(0, n - 1, min(rows, n)).astype(int):
        lines.append(np.concatenate([np.pad(np.clip(outputs[k][i], 0, 1), 2, constant_values=1.0)
                                     for k in names], 1))
    return np.concatenate(lines, 0)
