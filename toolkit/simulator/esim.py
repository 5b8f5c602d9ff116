"""Event generation from rendered frames, ESIM / v2e style.

Per pixel, the log intensity ``L = log(I + eps)`` is interpolated linearly in time between
consecutive render frames. Whenever it moves one contrast threshold away from the pixel's
reference level, an event fires at the interpolated crossing time and the reference moves by
one threshold: ``C+`` up (polarity +1), ``C-`` down (-1). Thresholds differ per pixel
(normal spread, clipped). A crossing less than the refractory period after the pixel's last
event is dropped (its reference level still moves, so the reference keeps tracking L).
Background activity (Poisson, random polarity, uniform in time) and a few hot pixels are added.

Low light (off by default, on in the ``dark`` and ``hdr`` presets; docs/simulator.md "The event
camera's own low-light physics"):

- the **photoreceptor's bandwidth** is proportional to its current, photo plus dark current
  (``log_eps`` stands for the dark current): ``f = bandwidth_hz * (I + log_eps)`` with ``I`` in
  units of full light's white. The change detector sees the log intensity through that
  first-order low-pass, integrated exactly for the linear ramp between frames, so events lag and
  fine texture washes out as the light falls;
- **shot-noise events** grow as the light falls (v2e's model): ``shot_noise_hz`` per pixel in the
  dark, falling linearly to a quarter of it at full light's white.

Noise events do not move the pixel's reference level. Not simulated: leak events' dependence on
light, the readout's timestamp jitter and bus saturation, lens effects and rolling APS readout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from runtime.errors import EvtoolError
from runtime.io import EVENT_DTYPE


@dataclass(frozen=True)
class SensorModel:
    contrast: float = 0.25  # mean |threshold| in log units
    contrast_spread: float = 0.03  # per-pixel standard deviation
    refractory_us: int = 100
    noise_rate_hz: float = 0.05  # background activity per pixel
    hot_pixels: int = 3
    hot_rate_hz: float = 40.0
    log_eps: float = 1e-2  # L = log(I + eps)
    # photoreceptor 3 dB bandwidth (Hz) for full light's white, scaling with I + log_eps;
    # 0: an ideal, infinitely fast photoreceptor
    bandwidth_hz: float = 0.0
    shot_noise_hz: float = 0.0  # shot-noise events per pixel in the dark (x0.25 at white)

    def __post_init__(self) -> None:
        if self.bandwidth_hz < 0 or self.shot_noise_hz < 0 or self.noise_rate_hz < 0:
            raise EvtoolError("the sensor's bandwidth and noise rates must be >= 0")
        if self.log_eps <= 0:
            raise EvtoolError("the sensor's log_eps must be > 0")


SHOT_NOISE_AT_WHITE = 0.25  # v2e's SHOT_NOISE_INTEN_FACTOR: the rate at white over the dark's


def photoreceptor(x0: np.ndarray, x1: np.ndarray, y0: np.ndarray, tau: np.ndarray, dt: float
                  ) -> np.ndarray:
    """Output of a first-order low-pass ``tau dy/dt = x - y`` after ``dt``, from ``y0``, for an
    input ramping linearly from ``x0`` to ``x1`` (exact, stable for any ``dt / tau``)."""
    k = (x1 - x0) / dt
    a = np.exp(-dt / tau)
    return x1 - tau * k + (y0 - x0 + tau * k) * a


@numba.njit(cache=True, nogil=True)
def _crossings(l0: np.ndarray, l1: np.ndarray, ref: np.ndarray, cpos: np.ndarray,
               cneg: np.ndarray, last_t: np.ndarray, t0: float, t1: float, refractory: float,
               out_t: np.ndarray, out_i: np.ndarray, out_p: np.ndarray) -> int:
    """Emit the threshold crossings of every pixel between two frames; returns the count.

    ``ref`` and ``last_t`` are updated in place (the only state the sensor carries)."""
    n = 0
    dt = t1 - t0
    cap = out_t.shape[0]
    for i in range(l0.shape[0]):
        a = l0[i]
        b = l1[i]
        d = b - a
        r = ref[i]
        while True:
            if b - r >= cpos[i]:
                level = r + cpos[i]
                pol = 1
            elif r - b >= cneg[i]:
                level = r - cneg[i]
                pol = -1
            else:
                break
            r = level
            # crossing time by linear interpolation of L between the frames
            frac = (level - a) / d if d != 0 else 1.0
            frac = min(max(frac, 0.0), 1.0)
            te = t0 + frac * dt
            if te - last_t[i] >= refractory and n < cap:
                out_t[n] = te
                out_i[n] = i
                out_p[n] = pol
                n += 1
                last_t[i] = te
        ref[i] = r
    return n


class EventSensor:
    """Stateful event sensor: feed it frames in time order, get events per interval."""

    def __init__(self, width: int, height: int, model: SensorModel, rng: np.random.Generator
                 ) -> None:
        self.width, self.height, self.model = width, height, model
        self.rng = rng
        npx = width * height
        spread = model.contrast_spread
        self.cpos = np.clip(rng.normal(model.contrast, spread, npx), 0.5 * model.contrast, None)
        self.cneg = np.clip(rng.normal(model.contrast, spread, npx), 0.5 * model.contrast, None)
        self.hot = rng.choice(npx, size=min(model.hot_pixels, npx), replace=False)
        self.ref: np.ndarray | None = None
        self.last_t = np.full(npx, -1e18)
        self.prev_l: np.ndarray | None = None  # the change detector's input (low-passed log)
        self.prev_x: np.ndarray | None = None  # the log intensity itself
        self.prev_t = 0.0

    def log_intensity(self, img: np.ndarray) -> np.ndarray:
        return np.log(img.astype(np.float64).ravel() + self.model.log_eps)

    def reset(self, img: np.ndarray, t_us: float) -> None:
        self.prev_x = self.log_intensity(img)
        self.prev_l = self.prev_x.copy()  # the photoreceptor starts settled
        self.ref = self.prev_l.copy()
        self.prev_t = t_us

    def _photoreceptor(self, x1: np.ndarray, t_us: float) -> np.ndarray:
        """The change detector's input at ``t_us`` (the log intensity ``x1`` itself when the
        photoreceptor is ideal)."""
        m = self.model
        if m.bandwidth_hz <= 0 or self.prev_x is None or self.prev_l is None:
            return x1
        dt = (t_us - self.prev_t) * 1e-6
        if dt <= 0:
            return x1
        # the bandwidth follows the photocurrent (photo + dark: exp(x) = I + log_eps), taken at
        # the interval's mean log level
        current = np.exp(0.5 * (self.prev_x + x1))
        tau = 1.0 / (2 * np.pi * m.bandwidth_hz * current)
        return photoreceptor(self.prev_x, x1, self.prev_l, tau, dt)

    def step(self, img: np.ndarray, t_us: float) -> np.ndarray:
        """Events in ``(prev_t, t_us]`` for the new frame, sorted by time."""
        if self.prev_l is None or self.ref is None:
            self.reset(img, t_us)
            return np.zeros(0, EVENT_DTYPE)
        x1 = self.log_intensity(img)
        l1 = self._photoreceptor(x1, t_us)
        cap = int(np.abs(l1 - self.ref).sum() / (0.5 * self.model.contrast)) + 16
        out_t = np.empty(cap)
        out_i = np.empty(cap, np.int64)
        out_p = np.empty(cap, np.int8)
        n = _crossings(self.prev_l, l1, self.ref, self.cpos, self.cneg, self.last_t,
                       self.prev_t, t_us, float(self.model.refractory_us), out_t, out_i, out_p)
        noise_t, noise_i, noise_p = self._noise(self.prev_t, t_us, img)
        ts = np.concatenate([out_t[:n], noise_t])
        idx = np.concatenate([out_i[:n], noise_i])
        ps = np.concatenate([out_p[:n], noise_p])
        self.prev_l, self.prev_x, self.prev_t = l1, x1, t_us
        ev = np.empty(len(ts), EVENT_DTYPE)
        order = np.argsort(ts, kind="stable")
        ev["t"] = np.floor(ts[order]).astype(np.int64)
        ev["x"] = idx[order] % self.width
        ev["y"] = idx[order] // self.width
        ev["p"] = ps[order]
        return ev

    def _noise(self, t0: float, t1: float, img: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        dt_s = (t1 - t0) * 1e-6
        m = self.model
        npx = self.width * self.height
        k = self.rng.poisson(m.noise_rate_hz * npx * dt_s)
        idx = self.rng.integers(0, npx, k)
        kh = self.rng.poisson(m.hot_rate_hz * dt_s, len(self.hot))
        idx = np.concatenate([idx, np.repeat(self.hot, kh)])
        if m.shot_noise_hz > 0:  # more in the dark: linear from the dark's rate to 1/4 at white
            light = np.minimum(img.ravel(), 1.0)
            rate = m.shot_noise_hz * (1.0 - (1.0 - SHOT_NOISE_AT_WHITE) * light)
            ks = self.rng.poisson(rate * dt_s)
            idx = np.concatenate([idx, np.repeat(np.arange(npx), ks)])
        ts = self.rng.uniform(t0, t1, len(idx))
        ps = self.rng.choice(np.array([-1, 1], np.int8), len(idx))
        return ts, idx.astype(np.int64), ps
