"""Bystanders: face-like heads standing and walking in the room, composited into its render.

Each person is a head in the room's world frame (metres): a face-on disc of skin with two
eyes, brows, a nose and a mouth, all curved. It walks back and forth along a line in the floor
plane, bobs as it walks, breathes (its axes oscillate), turns (the features slide sideways)
and talks (the mouth opens and closes). It is projected with the camera's pose at every render
frame, so it moves across the image with the camera's rotation, with the parallax of its depth
(people stand nearer than the walls) and with its own walk, as a real bystander does; the room
occludes it where a surface is nearer. Its mask is known exactly at every render frame, so the
privacy evaluation can measure what the sensor filter does where faces are.

The heads live in the room, not in image coordinates: the camera's motion (gaze sweeps of
~180 px/s at 240 px wide) moves them as it moves the room, so they carry 1.85× the events per
pixel of the background (bench/people_scene.py, seed 8); sprites drifting in image coordinates
(at most 25 px/s) carried 0.61× and no event-density mask could find them.

**Real faces** (``face_set="real"``): each head shows a real face photograph instead
of the drawn features: the seven grey crops in ``toolkit/simulator/faces/`` (six faces of
insightface 0.7.3's ``t1.jpg`` and its ``Tom_Hanks_54745.png``, from its source distribution
on PyPI, MIT licence; faces/README.md), or the images of a folder given as ``face_set``. The
photograph is scaled into the head's ellipse (its breathing and walking as before); the room
still occludes it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from runtime.errors import EvtoolError

REAL_FACES = Path(__file__).resolve().parent / "faces"
FACE_SETS = ("drawn", "real")


@dataclass(frozen=True)
class Person:
    anchor: tuple[float, float, float]  # world m, the head's centre at the middle of its walk
    heading: tuple[float, float, float]  # unit walking direction (floor plane)
    speed: float  # m/s
    span: float  # m, walks ±span around the anchor
    radius: float  # m, head size (the face is 0.8 x 1.05 of it)
    skin: float
    freq: float  # Hz of deformation (breathing, turning, talking)
    phase: float
    texture: int = 0  # which face photograph it shows (face_set other than "drawn")

    def position(self, t: float) -> np.ndarray:
        """Head centre (world, m) at ``t`` s: a triangle-wave walk plus a bob at each step."""
        q = (self.speed * t / (2 * self.span) + self.phase / (2 * np.pi)) % 2.0
        s = self.span * (2 * q - 1 if q < 1 else 3 - 2 * q)
        step_hz = 1.8 * self.speed / 0.7  # ~1.8 steps per second at 0.7 m/s
        bob = 0.015 * np.sin(2 * np.pi * step_hz * t + self.phase)
        return (np.asarray(self.anchor) + s * np.asarray(self.heading)
                + np.array([0.0, 0.0, bob]))

    def state(self, t: float, r_cw: np.ndarray, t_cw: np.ndarray, k: np.ndarray
              ) -> tuple[float, float, float, float, float, float] | None:
        """(x, y, ax, ay, turn, depth) on the image at ``t``, or None behind the camera."""
        pc = r_cw @ self.position(t) + t_cw
        z = float(pc[2])
        if z < 0.2:
            return None
        x = k[0, 0] * pc[0] / z + k[0, 2]
        y = k[1, 1] * pc[1] / z + k[1, 2]
        r = k[0, 0] * self.radius / z
        w = 2 * np.pi * self.freq * t + self.phase
        ax = r * (0.8 + 0.12 * np.sin(w))
        ay = r * (1.05 + 0.12 * np.cos(1.3 * w))
        return float(x), float(y), float(ax), float(ay), float(0.25 * np.sin(0.7 * w)), z


def make_people(n: int, gaze: Callable[[float], tuple[np.ndarray, np.ndarray]],
                duration_s: float, room_size: tuple[float, float, float],
                rng: np.random.Generator) -> list[Person]:
    """``n`` people, each standing where the camera looks at a random moment of the recording
    (``gaze(t)`` = world_from_cam (R_wc, centre)), 0.9–1.6 m in front of it, walking across the
    view at 0.2–0.6 m/s."""
    lo = np.array([0.3, 0.3, 1.2])
    hi = np.asarray(room_size, float) - np.array([0.3, 0.3, 0.9])
    people = []
    for _ in range(n):
        r_wc, c = gaze(float(rng.uniform(0.15, 0.85) * duration_s))
        d = r_wc[:, 2].copy()
        d[2] = 0.0
        d /= max(np.linalg.norm(d), 1e-9)
        head = c + float(rng.uniform(0.9, 1.6)) * d
        head[2] = c[2] + float(rng.uniform(-0.05, 0.15))
        heading = np.array([-d[1], d[0], 0.0]) * (1 if rng.uniform() < 0.5 else -1)
        people.append(Person(anchor=tuple(np.clip(head, lo, hi)), heading=tuple(heading),
                             speed=float(rng.uniform(0.2, 0.6)), span=float(rng.uniform(0.3, 0.6)),
                             radius=float(rng.uniform(0.11, 0.14)), skin=float(rng.uniform(0.55, 0.85)),
                             freq=float(rng.uniform(0.4, 0.9)), phase=float(rng.uniform(0, 2 * np.pi))))
    return people


def load_face_set(face_set: str) -> list[np.ndarray]:
    """The face photographs a setting names: ``[]`` for ``"drawn"``, the shipped crops for
    ``"real"``, else every PNG/JPEG of the folder ``face_set`` (grey, float32 in [0, 1])."""
    if face_set == "drawn":
        return []
    folder = REAL_FACES if face_set == "real" else Path(face_set)
    if not folder.is_dir():
        raise EvtoolError(f"face set {face_set!r}: expected drawn, real or a folder of face images")
    files = sorted(f for f in folder.iterdir() if f.suffix.lower() in (".png", ".jpg", ".jpeg"))
    faces = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise EvtoolError(f"face set: cannot read {f} as an image")
        faces.append(img.astype(np.float32) / 255.0)
    if not faces:
        raise EvtoolError(f"face set {folder}: no .png/.jpg images in it")
    return faces


def _photo_layer(photo: np.ndarray, x: float, y: float, ax: float, ay: float, shape: tuple[int, int]
                 ) -> np.ndarray:
    """``photo`` scaled (sub-pixel) onto the ellipse's bounding box centred at (x, y)."""
    ph, pw = photo.shape
    sx, sy = 2 * ax / pw, 2 * ay / ph
    m = np.array([[sx, 0.0, x - ax + 0.5 * sx - 0.5], [0.0, sy, y - ay + 0.5 * sy - 0.5]], np.float32)
    flags = cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR
    return cv2.warpAffine(photo, m, (shape[1], shape[0]), flags=flags, borderMode=cv2.BORDER_REPLICATE)


def draw_faces(img: np.ndarray, people: list[Person], t: float, r_cw: np.ndarray,
               t_cw: np.ndarray, k: np.ndarray, depth: np.ndarray | None = None,
               photos: list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Composite the people's faces at time ``t`` (s) seen from ``cam_from_world`` (r_cw, t_cw)
    over ``img`` [H, W] (nearest first: the room's ``depth`` occludes them); image and mask.
    ``photos`` (:func:`load_face_set`): real faces instead of the drawn ones."""
    h, w = img.shape
    out = img.copy()
    mask = np.zeros((h, w), np.uint8)
    sub = 16  # cv2 fixed-point shift 4 for sub-pixel drawing
    states = [s for p in people if (s := p.state(t, r_cw, t_cw, k)) is not None]
    # far to near, so a nearer face covers a farther one
    for (x, y, ax, ay, turn, z), f in sorted(zip(states, people, strict=False),
                                              key=lambda sp: -sp[0][5]):
        if x + ax < -2 or x - ax > w + 2 or y + ay < -2 or y - ay > h + 2 or ax < 1:
            continue

        def P(dx: float, dy: float, x: float = x, y: float = y) -> tuple[int, int]:
            return (int(round((x + dx) * sub)), int(round((y + dy) * sub)))

        def S(a: float, b: float) -> tuple[int, int]:
            return (max(1, int(round(a * sub))), max(1, int(round(b * sub))))

        m = np.zeros((h, w), np.uint8)
        cv2.ellipse(m, P(0, 0), S(ax, ay), 0, 0, 360, 255, -1, cv2.LINE_AA, 4)
        if photos:
            layer = _photo_layer(photos[f.texture % len(photos)], x, y, ax, ay, (h, w))
            if depth is not None:
                m[depth < z] = 0
            alpha = m.astype(np.float32) / 255
            out = out * (1 - alpha) + layer * alpha
            mask = np.maximum(mask, m)
            continue
        layer = np.zeros((h, w), np.float32)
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
        if depth is not None:
            m[depth < z] = 0  # a surface of the room is nearer
        alpha = m.astype(np.float32) / 255
        out = out * (1 - alpha) + layer * alpha
        mask = np.maximum(mask, m)
    return out.astype(np.float32), mask
