"""Smooth 6DoF camera trajectories inside the room.

The camera sweeps back and forth like a person looking around a room: its gaze azimuth
follows ``g0 + A sin(ωt)`` (plus slow harmonics), its centre slides along an arc that follows
the gaze, with a smooth wobble, gentle pitch and roll. A sine sweep passes every gaze angle
twice per period, so the last 30% of a sequence (the queries) revisits views of the first 70%
(the map) once the duration exceeds about half a period (``period_s`` / speed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.geometry import invert_pose, look_at


@dataclass(frozen=True)
class TrajectorySpec:
    speed: float = 1.0  # scales every angular and linear velocity (`fast` uses 3)
    period_s: float = 8.0  # one back-and-forth sweep at speed 1
    amplitude_deg: float = 65.0  # gaze sweep amplitude (peak rate ~ 51 deg/s at speed 1)
    arc_radius: float = 0.8  # m, the centre's arc around the room centre
    height: float = 1.5
    wobble: float = 0.06  # m
    pitch_deg: float = 8.0
    roll_deg: float = 4.0


class Trajectory:
    """Evaluates ``world_from_cam`` (R_wc, c) and ``cam_from_world`` at any time (seconds)."""

    def __init__(self, room_size: tuple[float, float, float], spec: TrajectorySpec, seed: int
                 ) -> None:
        rng = np.random.default_rng(seed + 7919)
        self.spec = spec
        self.center = np.array([room_size[0] / 2, room_size[1] / 2, spec.height])
        self.room = np.asarray(room_size, float)
        self.omega = 2 * np.pi * spec.speed / spec.period_s
        self.g0 = rng.uniform(0, 2 * np.pi)
        self.t0 = rng.uniform(0, spec.period_s)
        self.harm = rng.uniform(0, 2 * np.pi, 6)

    def world_from_cam(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        sp = self.spec
        w = self.omega * (t_s + self.t0)
        h = self.harm
        g = self.g0 + np.radians(sp.amplitude_deg) * (np.sin(w) + 0.15 * np.sin(2 * w + h[0]))
        a = g + np.pi  # stand on the far side of the centre from where we look
        c = self.center + sp.arc_radius * np.array([np.cos(a), np.sin(a), 0.0])
        c = c + sp.wobble * np.array([np.sin(1.7 * w + h[1]), np.sin(2.3 * w + h[2]),
                                      np.sin(1.3 * w + h[3])])
        pitch = np.radians(sp.pitch_deg) * np.sin(1.4 * w + h[4]) - 0.1
        d = np.array([np.cos(g) * np.cos(pitch), np.sin(g) * np.cos(pitch), np.sin(pitch)])
        roll = np.radians(sp.roll_deg) * np.sin(0.9 * w + h[5])
        return look_at(c, c + d, roll=roll), c

    def cam_from_world(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        r_wc, c = self.world_from_cam(t_s)
        return invert_pose(r_wc, c)


@dataclass(frozen=True)
class BoardSweepSpec:
    """A camera waved before a checkerboard, as one records a calibration: the viewing
    direction swings within ``yaw_deg`` / ``pitch_deg`` of the board's normal, the distance
    between ``near`` and ``far``, the gaze wanders over the board (so it lands in every part of
    the image, where the distortion is) and the camera rolls; each a sum of two sines of
    incommensurate frequencies (~0.1-0.2 Hz: a hand-held sweep, ~30°/s at most)."""

    yaw_deg: float = 40.0
    pitch_deg: float = 30.0
    roll_deg: float = 30.0
    near: float = 0.5
    far: float = 0.95
    gaze_m: tuple[float, float] = (0.22, 0.15)  # how far the gaze wanders across / up the board


class BoardSweep:
    """``world_from_cam`` of a :class:`BoardSweepSpec` around a board centred at ``center``
    with unit vectors ``right``, ``down`` in its plane and ``normal`` towards the camera."""

    def __init__(self, center: np.ndarray, right: np.ndarray, down: np.ndarray,
                 normal: np.ndarray, spec: BoardSweepSpec, seed: int) -> None:
        rng = np.random.default_rng(seed + 7919)
        self.center, self.right, self.down, self.normal = center, right, down, normal
        self.spec = spec
        self.phase = rng.uniform(0, 2 * np.pi, 12)
        self.freq = 2 * np.pi * np.array([0.11, 0.053, 0.13, 0.071, 0.089, 0.041, 0.17, 0.067,
                                          0.19, 0.097, 0.083, 0.059])

    def _wave(self, t_s: float, i: int) -> float:
        """A smooth value in [-1, 1]: two sines, the second slower and weaker."""
        f, ph = self.freq, self.phase
        return float(0.7 * np.sin(f[i] * t_s + ph[i]) + 0.3 * np.sin(f[i + 1] * t_s + ph[i + 1]))

    def world_from_cam(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        sp = self.spec
        yaw = np.radians(sp.yaw_deg) * self._wave(t_s, 0)
        pitch = np.radians(sp.pitch_deg) * self._wave(t_s, 2)
        dist = sp.near + (sp.far - sp.near) * (0.5 + 0.5 * self._wave(t_s, 4))
        up = -self.down
        view = (np.cos(pitch) * (np.cos(yaw) * self.normal + np.sin(yaw) * self.right)
                + np.sin(pitch) * up)
        gaze = self.center + (sp.gaze_m[0] * self._wave(t_s, 6) * self.right
                              + sp.gaze_m[1] * self._wave(t_s, 8) * self.down)
        c = self.center + dist * view
        roll = np.radians(sp.roll_deg) * self._wave(t_s, 10)
        return look_at(c, gaze, up=np.array([0.0, 0.0, 1.0]), roll=roll), c

    def cam_from_world(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        r_wc, c = self.world_from_cam(t_s)
        return invert_pose(r_wc, c)
