"""Simulator speed: seconds to simulate S seconds of a 240x180 scene (one process, one core
for the numba kernels; numpy may use more for the render's matrix product).

    .venv/bin/python bench/simulate.py [--duration 10] [--preset room]

Prints the CPU, total time, the split into rendering / event generation, events per second of
simulated time, the time to write the scene files, and the render's ray-quad kernel against its
numpy reference (every visible quad against every ray, ``toolkit.reference``) on the same poses.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
from _timing import cpu

from toolkit.reference import ray_quad_hits_dense
from toolkit.simulator import preset_config, simulate, write_scene
from toolkit.simulator.esim import EventSensor
from toolkit.simulator.scene import Room, _nearest_hits, pixel_rays, ray_bounds
from toolkit.simulator.trajectory import Trajectory, TrajectorySpec


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--preset", default="room")
    args = ap.parse_args()
    cfg = preset_config(args.preset, duration_s=args.duration)
    simulate(preset_config(args.preset, duration_s=0.05))  # JIT warm-up
    t0 = time.perf_counter()
    res = simulate(cfg, show_progress=False)
    total = time.perf_counter() - t0
    # stage split on 200 frames
    room = Room(cfg.room_size, seed=cfg.seed)
    traj = Trajectory(cfg.room_size, TrajectorySpec(speed=cfg.speed), cfg.seed)
    k, rays = cfg.intrinsics, pixel_rays(cfg.intrinsics, cfg.width, cfg.height)
    sensor = EventSensor(cfg.width, cfg.height, cfg.sensor, np.random.default_rng(0))
    imgs, tr, tk, td = [], 0.0, 0.0, 0.0
    rays64 = rays.astype(np.float64)
    for i in range(200):
        r_wc, c = traj.world_from_cam(i / cfg.fps_render)
        r_cw, t_cw = r_wc.T, -r_wc.T @ c
        t1 = time.perf_counter()
        img, _ = room.render(r_cw, t_cw, k, cfg.width, cfg.height, rays)
        tr += time.perf_counter() - t1
        imgs.append(img)
        keep = room._visible(r_cw, t_cw, ray_bounds(rays, k))
        o, u, v = room._origins[keep] @ r_cw.T + t_cw, room._u[keep] @ r_cw.T, room._v[keep] @ r_cw.T
        t1 = time.perf_counter()
        _nearest_hits(rays64, o, u, v)
        t2 = time.perf_counter()
        ray_quad_hits_dense(rays64, o, u, v)
        tk, td = tk + t2 - t1, td + time.perf_counter() - t2
    t1 = time.perf_counter()
    for i, img in enumerate(imgs):
        sensor.step(img, i * 1e6 / cfg.fps_render)
    te = time.perf_counter() - t1
    with tempfile.TemporaryDirectory() as d:
        t1 = time.perf_counter()
        write_scene(res, d)
        tw = time.perf_counter() - t1
    n_frames = int(cfg.duration_s * cfg.fps_render)
    print(f"CPU: {cpu()}")
    print(f"simulate {cfg.preset}, {cfg.duration_s:g} s at {cfg.width}x{cfg.height}, "
          f"{cfg.fps_render:g} render fps")
    print(f"  total            {total:7.2f} s   ({len(res.events) / cfg.duration_s / 1e6:.2f} Mev/s "
          f"simulated, {len(res.events):,} events)")
    print(f"  render           {tr / 200 * 1e3:7.2f} ms/frame  (~{tr / 200 * n_frames:.1f} s)")
    print(f"  event generation {te / 200 * 1e3:7.2f} ms/frame  (~{te / 200 * n_frames:.1f} s)")
    print(f"  write files      {tw:7.2f} s   (events.txt + events.npz + PNG frames)")
    print(f"  ray-quad hits    {tk / 200 * 1e3:7.2f} ms/frame (numba kernel) vs {td / 200 * 1e3:.2f} "
          f"ms/frame (numpy, every quad against every ray): {td / tk:.1f}x")


if __name__ == "__main__":
    main()
