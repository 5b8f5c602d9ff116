"""Training sequences for the public base network, made on the fly (E2VID's recipe: ESIM on
random scenes with random motion and sensor settings, paired with ground-truth frames).

Each sequence is a fresh random room (new textures), a random trajectory phase and speed,
random contrast thresholds, noise and illumination. Events are cut into windows of
``0.35·W·H`` events; each window's target is the sharp rendered frame nearest to its last
event.

A share ``low_light_share`` of the sequences is seen by the low-light DVS instead
(:func:`training_sensor`): 1-30% of full light, a photoreceptor whose bandwidth follows the
light and shot noise, drawn around the ``dark`` and ``hdr`` presets' figures
(docs/simulator.md "The event camera's own low-light physics"). The choice and its settings
come from their own random stream, so ``low_light_share=0`` gives the sequences of the recipe
before it existed, bit for bit.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from runtime.device.blocks import BlockSpec, BlockStep
from runtime.errors import EvtoolError
from runtime.geometry import intrinsics_matrix
from toolkit.simulator.esim import EventSensor, SensorModel
from toolkit.simulator.scene import Room, pixel_rays
from toolkit.simulator.simulate import LOW_LIGHT_DVS
from toolkit.simulator.trajectory import Trajectory, TrajectorySpec

LOW_LIGHT_RANGE = (0.01, 0.3)  # illumination of a low-light sequence, log-uniform


def training_sensor(rng: np.random.Generator, seed: int, low_light_share: float = 0.0
                    ) -> tuple[SensorModel, float]:
    """The event sensor and illumination of one training sequence.

    ``rng`` draws the recipe's settings (the same draws whatever ``low_light_share``); a
    separate stream seeded by ``seed`` decides whether the sequence is a low-light one and
    draws its light (log-uniform in :data:`LOW_LIGHT_RANGE`), dark current (``log_eps``
    3e-4..1e-2, log-uniform), photoreceptor bandwidth (0.5-2x the low-light DVS's) and shot
    noise (0-2x the low-light DVS's)."""
    if not 0.0 <= low_light_share <= 1.0:
        raise EvtoolError(f"low_light_share must be in [0, 1], got {low_light_share:g}")
    c = float(rng.uniform(0.15, 0.35))
    model = SensorModel(contrast=c, contrast_spread=float(rng.uniform(0.0, 0.06)),
                        refractory_us=int(rng.integers(0, 300)),
                        noise_rate_hz=float(rng.uniform(0.0, 1.0)), hot_pixels=int(rng.integers(0, 4)))
    illum = float(rng.uniform(0.3, 1.0))
    low = np.random.default_rng([seed, 2])
    if low.random() < low_light_share:
        lo, hi = np.log(LOW_LIGHT_RANGE)
        illum = float(np.exp(low.uniform(lo, hi)))
        model = dataclasses.replace(
            model, log_eps=float(np.exp(low.uniform(np.log(3e-4), np.log(1e-2)))),
            bandwidth_hz=LOW_LIGHT_DVS.bandwidth_hz * float(low.uniform(0.5, 2.0)),
            shot_noise_hz=LOW_LIGHT_DVS.shot_noise_hz * float(low.uniform(0.0, 2.0)))
    return model, illum


def training_sequence(rng: np.random.Generator, width: int = 128, height: int = 96,
                      num_windows: int = 8, num_bins: int = 5, fps_render: float = 300.0,
                      max_seconds: float = 3.0, low_light_share: float = 0.0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """One sequence: voxels [T, B, H, W] float32 and target frames [T, H, W] float32."""
    seed = int(rng.integers(0, 2 ** 31))
    room = Room(seed=seed, num_boxes=int(rng.integers(1, 4)), num_posters=int(rng.integers(2, 6)))
    traj = Trajectory(room.size, TrajectorySpec(speed=float(rng.uniform(0.5, 2.5))), seed)
    focal = 200.0 * width / 240.0 * float(rng.uniform(0.8, 1.25))
    k = intrinsics_matrix(focal, focal, (width - 1) / 2, (height - 1) / 2)
    model, illum = training_sensor(rng, seed, low_light_share)
    sensor = EventSensor(width, height, model, np.random.default_rng(seed + 1))
    rays = pixel_rays(k, width, height)
    spec = BlockSpec(num_bins=num_bins, unroll=num_windows)
    step = BlockStep(spec, width, height)
    assert step.window.num_events is not None  # resolved for the sensor
    need = num_windows * step.window.num_events
    t0 = float(rng.uniform(0, 8.0))
    times, frames, chunks = [], [], []
    have = 0
    n = 0
    while have < need and n < max_seconds * fps_render:
        t = t0 + n / fps_render
        r_wc, center = traj.world_from_cam(t)
        img, _ = room.render(r_wc.T, -r_wc.T @ center, k, width, height, rays)
        ev = sensor.step(img * illum, (t - t0) * 1e6)
        chunks.append(ev)
        have += len(ev)
        times.append((t - t0) * 1e6)
        frames.append(img)
        n += 1
    events = np.concatenate(chunks)
    wins = list(step.windows([events]))[:num_windows]
    times_arr = np.asarray(times)
    vox = step(wins)
    idx = [int(np.argmin(np.abs(times_arr - w["t"][-1]))) for w in wins]
    target = np.stack([frames[i] for i in idx]).astype(np.float32)
    if len(wins) < num_windows:  # a very slow sequence: repeat the last window
        reps = num_windows - len(wins)
        vox = np.concatenate([vox, np.repeat(vox[-1:], reps, 0)])
        target = np.concatenate([target, np.repeat(target[-1:], reps, 0)])
    return vox, target
