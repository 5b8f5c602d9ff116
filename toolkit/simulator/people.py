"""Moving, deforming, curvy face-like sprites composited in front of the room.

Each sprite is a face: an ellipse with shaded skin, two eyes, brows and a mouth, all curved.
It drifts across the image on a smooth path (people move independently of the camera),
breathes (its axes oscillate), turns (the features slide sideways) and talks (the mouth
opens and closes). Its mask is known exactly at every render frame, so the privacy
evaluation can measure what the sensor filter does where faces are.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class FaceSprite:
    cx: float
    cy: float
    vx: float  # px/s
    vy: float
    radius: float  # px
    skin: float
    freq: float  # Hz of deformation
    phase: float

    def state(self, t: float, width: int, height: int) -> tuple[float, float, float, float, float]:
        # bounce inside the image
        def bounce(p: float, v: float, lo: float, hi: float) -> float:
            span = hi - lo
            q = (p - lo + v * t) % (2 * span)
            return lo + (q if q < span else 2 * span - q)

        x = bounce(self.cx, self.vx, self.radius, width - self.radius)
        y = bounce(self.cy, self.vy, self.radius, height - self.radius)
        w = 2 * np.pi * self.freq * t + self.phase
        ax = self.radius * (0.8 + 0.12 * np.sin(w))
        ay = self.radius * (1.05 + 0.12 * np.cos(1.3 * w))
        turn = 0.25 * np.sin(0.7 * w)
        return x, y, ax, ay, turn


def make_faces(n: int, width: int, height: int, rng: np.random.Generator) -> list[FaceSprite]:
    scale = width / 240
    return [FaceSprite(cx=float(rng.uniform(0.25, 0.75) * width),
                       cy=float(rng.uniform(0.3, 0.7) * height),
                       vx=float(rng.uniform(-25, 25) * scale), vy=float(rng.uniform(-12, 12) * scale),
                       radius=float(rng.uniform(22, 32) * scale), skin=float(rng.uniform(0.55, 0.85)),
                       freq=float(rng.uniform(0.4, 0.9)), phase=float(rng.uniform(0, 2 * np.pi)))
            for _ in range(n)]


def draw_faces(img: np.ndarray, faces: list[FaceSprite], t: float) -> tuple[np.ndarray, np.ndarray]:
    """Composite the faces at time ``t`` (s) over ``img`` [H, W]; returns image and mask."""
    h, w = img.shape
    out = img.copy()
    mask = np.zeros((h, w), np.uint8)
    sub = 16  # cv2 fixed-point shift 4 for sub-pixel drawing
    for f in faces:
        x, y, ax, ay, turn = f.state(t, w, h)

        def P(dx: float, dy: float, x: float = x, y: float = y) -> tuple[int, int]:
            return (int(round((x + dx) * sub)), int(round((y + dy) * sub)))

        def S(a: float, b: float) -> tuple[int, int]:
            return (max(1, int(round(a * sub))), max(1, int(round(b * sub))))

        layer = np.zeros((h, w), np.float32)
        m = np.zeros((h, w), np.uint8)
        cv2.ellipse(m, P(0, 0), S(ax, ay), 0, 0, 360, 255, -1, cv2.LINE_AA, 4)
        cv2.ellipse(layer, P(0, 0), S(ax, ay), 0, 0, 360, f.skin, -1, cv2.LINE_AA, 4)
        # shading: darker towards the rim (curvy gradients)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        rr = ((xx - x) / ax) ** 2 + ((yy - y) / ay) ** 2
        layer *= np.clip(1.15 - 0.45 * rr, 0.4, 1.0)
        off = turn * ax
        for side in (-1, 1):
            ex = side * 0.38 * ax + off
            cv2.ellipse(layer, P(ex, -0.2 * ay), S(0.16 * ax, 0.09 * ay), 0, 0, 360, 0.08, -1,
                        cv2.LINE_AA, 4)
            cv2.ellipse(layer, P(ex, -0.42 * ay), S(0.22 * ax, 0.1 * ay), 0, 200, 340, 0.15, 2,
                        cv2.LINE_AA, 4)
        open_ = 0.5 + 0.5 * np.sin(2 * np.pi * 2.2 * f.freq * t + f.phase)
        cv2.ellipse(layer, P(off * 0.6, 0.45 * ay), S(0.3 * ax, (0.05 + 0.12 * open_) * ay), 0,
                    0, 180, 0.12, -1, cv2.LINE_AA, 4)
        cv2.ellipse(layer, P(off * 0.8, 0.1 * ay), S(0.08 * ax, 0.15 * ay), 0, 300, 420, 0.3, 1,
                    cv2.LINE_AA, 4)
        alpha = m.astype(np.float32) / 255
        out = out * (1 - alpha) + layer * alpha
        mask = np.maximum(mask, m)
    return out.astype(np.float32), mask
