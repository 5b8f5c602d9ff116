from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.errors import EvtoolError
from runtime.geometry import invert_pose, project
from runtime.io import read_events
from runtime.io.scene import load_scene
from toolkit.simulator import preset_config, simulate, write_scene
from toolkit.simulator.esim import EventSensor, SensorModel

DURATION = 1.0


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("scenes")
    out = {}
    for preset in ("room", "fast", "dark", "people"):
        out[preset] = write_scene(simulate(preset_config(preset, duration_s=DURATION, seed=3)),
                                  root / preset)
    return out


def test_physics_events_integrate_to_log_intensity_change() -> None:
    rng = np.random.default_rng(0)
    w, h = 40, 30
    model = SensorModel(refractory_us=0, noise_rate_hz=0, hot_pixels=0)
    sensor = EventSensor(w, h, model, rng)
    frames = [np.clip(rng.uniform(0.05, 1.0, (h, w)), 0, 1).astype(np.float32)]
    for _ in range(6):
        frames.append(np.clip(frames[-1] * rng.uniform(0.6, 1.6, (h, w)), 0.01, 1).astype(np.float32))
    sensor.reset(frames[0], 0.0)
    events = [sensor.step(f, 1000.0 * (i + 1)) for i, f in enumerate(frames[1:])]
    ev = np.concatenate(events)
    idx = ev["y"].astype(int) * w + ev["x"]
    c = np.where(ev["p"] > 0, sensor.cpos[idx], -sensor.cneg[idx])
    integrated = np.bincount(idx, weights=c, minlength=w * h)
    dl = sensor.log_intensity(frames[-1]) - sensor.log_intensity(frames[0])
    resid = dl - integrated
    # the residual stays inside one threshold (what has not crossed yet)
    assert np.all(resid < sensor.cpos + 1e-9) and np.all(resid > -sensor.cneg - 1e-9)
    assert len(ev) > 1000
    assert np.all(np.diff(ev["t"]) >= 0)
    # a static image makes no events
    static = sensor.step(frames[-1], 10_000.0)
    assert len(static) == 0


def test_refractory_period_respected() -> None:
    rng = np.random.default_rng(1)
    model = SensorModel(refractory_us=500, noise_rate_hz=0, hot_pixels=0, contrast=0.05)
    s = EventSensor(8, 8, model, rng)
    s.reset(np.full((8, 8), 0.05, np.float32), 0.0)
    ev = s.step(np.full((8, 8), 1.0, np.float32), 1000.0)  # many crossings in 1 ms
    for pix in np.unique(ev["y"].astype(int) * 8 + ev["x"]):
        t = ev["t"][(ev["y"].astype(int) * 8 + ev["x"]) == pix]
        assert np.all(np.diff(t) >= 499)


def test_files_parse_with_our_readers(scenes: dict[str, Path]) -> None:
    for path in scenes.values():
        txt = read_events(path / "events.txt")  # ECD default 240x180
        npz = read_events(path / "events.npz")
        np.testing.assert_array_equal(txt.events, npz.events)
        assert (txt.width, txt.height) == (240, 180)
        sc = load_scene(path)
        assert len(sc.frame_paths) == sc.meta["num_frames"] > 10
        assert sc.frame(0).shape == (180, 240)
        assert len(sc.pose_times_us) == int(DURATION * sc.meta["config"]["fps_render"]) + 1
        rate = len(npz) / npz.duration_s
        assert 1e5 < rate < 5e6, rate


def test_geometry_markers_land_where_frames_show_them(scenes: dict[str, Path]) -> None:
    sc = load_scene(scenes["room"])
    markers = np.asarray(sc.meta["markers"])
    checked = 0
    for i in range(0, len(sc.frame_paths), 2):
        r_wc, c = sc.pose_at(sc.frame_times_us[i])
        r_cw, t_cw = invert_pose(r_wc, c)
        uv, z = project(markers, r_cw, t_cw, sc.k)
        img = sc.frame(i).astype(np.float64)
        for (u, v), depth in zip(uv, z, strict=True):
            if depth <= 0.3 or not (12 <= u < sc.width - 12 and 12 <= v < sc.height - 12):
                continue
            # look only inside the marker's black square (half-size 0.11 m), so the texture
            # around it cannot pull the centroid
            half = int(0.8 * sc.k[0, 0] * 0.11 / depth)
            if half < 4:
                continue  # too far to resolve the dot
            y0, x0 = int(round(v)) - half, int(round(u)) - half
            win = img[y0:y0 + 2 * half + 1, x0:x0 + 2 * half + 1]
            bright = np.clip(win - 0.5 * (win.max() + win.min()), 0, None)
            if win.max() - win.min() < 100:
                continue  # dot too small at this distance
            yy, xx = np.mgrid[0:2 * half + 1, 0:2 * half + 1]
            cy, cx = (bright * yy).sum() / bright.sum() + y0, (bright * xx).sum() / bright.sum() + x0
            assert np.hypot(cx - u, cy - v) < 1.0, (i, u, v, cx, cy)
            checked += 1
    assert checked >= 3


def _sharpness(sc_path: Path) -> tuple[float, float, float]:
    sc = load_scene(sc_path)
    imgs = np.stack([sc.frame(i) for i in range(len(sc.frame_paths))]).astype(np.float32) / 255
    blur = [cv2.GaussianBlur(im, (0, 0), 1.0) for im in imgs]  # so sensor noise is not "sharp"
    gx = np.stack([cv2.Sobel(b, cv2.CV_32F, 1, 0) for b in blur])
    gy = np.stack([cv2.Sobel(b, cv2.CV_32F, 0, 1) for b in blur])
    return float(np.hypot(gx, gy).mean()), float(imgs.mean()), float(imgs.std(axis=(1, 2)).mean())


def test_presets_differ_as_claimed(scenes: dict[str, Path]) -> None:
    room, fast, dark = (_sharpness(scenes[p]) for p in ("room", "fast", "dark"))
    # a tenth of the light: the APS meters it with a 9.5x longer exposure (aps_model "photon"),
    # so the frames keep their level but blur; the events see the dimmer scene
    assert 0.6 * room[1] < dark[1] < 1.4 * room[1]  # other frame times: other views
    assert dark[0] < 0.9 * room[0]  # measured 0.78: 47.5 ms of blur at walking speed
    n_room = len(read_events(scenes["room"]))
    n_fast = len(read_events(scenes["fast"]))
    assert n_fast > 1.5 * n_room  # faster motion, more events per second
    people = load_scene(scenes["people"])
    masks = [cv2.imread(str(people.root / f"masks/mask_{i:08d}.png"), 0)
             for i in range(len(people.frame_paths))]
    assert all(m is not None for m in masks)
    assert np.mean([(m > 0).mean() > 0.01 for m in masks]) > 0.8  # people stand where it looks
    assert not (scenes["room"] / "masks").exists()


def test_people_move_with_the_world(scenes: dict[str, Path]) -> None:
    """Bystanders stand in the room: the camera's motion sweeps their faces across the image
    as it sweeps the walls (plus their nearer parallax and their walk), so a face makes about as
    many events per pixel as the textured background or more: median over frames 1.15 here,
    1.85 on an 8 s scene (seed 8; bench/people_scene.py); faces drawn in image coordinates made
    0.61 there, and no event-density mask could find them."""
    from toolkit.audit.sensor import face_event_ratio

    ratio, frames = face_event_ratio(scenes["people"])
    assert frames > 5
    assert ratio > 0.8


def test_deterministic_for_a_seed() -> None:
    a = simulate(preset_config("room", duration_s=0.2, seed=5, width=64, height=48))
    b = simulate(preset_config("room", duration_s=0.2, seed=5, width=64, height=48))
    c = simulate(preset_config("room", duration_s=0.2, seed=6, width=64, height=48))
    np.testing.assert_array_equal(a.events.events, b.events.events)
    np.testing.assert_array_equal(a.frames, b.frames)
    assert len(c.events) != len(a.events) or not np.array_equal(c.events.events, a.events.events)


def test_cli_simulate(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from toolkit.cli import app

    r = CliRunner().invoke(app, ["simulate", str(tmp_path / "s"), "--preset", "people",
                                 "--duration", "0.3", "--size", "64x48", "--seed", "1"])
    assert r.exit_code == 0, r.output
    rec = read_events(tmp_path / "s")  # sensor size from scene.yaml
    assert (rec.width, rec.height) == (64, 48)
    bad = CliRunner().invoke(app, ["simulate", str(tmp_path / "t"), "--preset", "nope"])
    assert bad.exit_code != 0


def _grad(img: np.ndarray) -> float:
    b = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.0)
    return float(np.hypot(cv2.Sobel(b, cv2.CV_32F, 1, 0), cv2.Sobel(b, cv2.CV_32F, 0, 1)).mean())


def test_fast_preset_frames_carry_motion_blur() -> None:
    """Sharpness of the intensity frames relative to the sharp scene at the same instant."""
    ratios = {}
    for preset in ("room", "fast"):
        r = simulate(preset_config(preset, duration_s=2.5, seed=3, width=120, height=90))
        ratios[preset] = np.mean([_grad(f / 255.0) / _grad(s) for f, s in zip(r.frames, r.sharp,
                                                                                strict=True)])
    assert ratios["room"] > 0.9
    assert ratios["fast"] < 0.9 * ratios["room"]


def test_the_aps_meters_the_light_level() -> None:
    from toolkit.simulator.simulate import aps_exposure

    # a tenth of the light: 9.5x the exposure (capped at 95% of the 50 ms frame), gain 1.05
    exp, gain = aps_exposure(preset_config("dark"))
    assert exp == pytest.approx(47.5) and gain == pytest.approx(50 / 47.5)
    # a hundredth: the same cap, the rest made up by gain (10.5x, noise amplified with it)
    exp, gain = aps_exposure(preset_config("dark", illumination=0.01))
    assert exp == pytest.approx(47.5) and gain == pytest.approx(500 / 47.5)
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(EvtoolError, match="illumination"):
            preset_config("dark", illumination=bad)


def test_a_lamp_lights_the_room_with_its_flux() -> None:
    """Every lumen of the lamp lands on some surface once (the room is closed and each texel
    counts only the light no other quad shadows), so the direct illuminance summed over the
    surfaces' area is the lamp's flux; a texel on the shade's axis gets I·cos/d² + the
    indirect light, one behind a box from the lamp only the indirect."""
    from toolkit.simulator.scene import Lamp, Quad, Room

    room = Room(seed=9201)
    lamp = room.place_lamp(np.random.default_rng(1), 800.0, 40.0)
    indirect = room.light(lamp)
    assert indirect == pytest.approx(800 * room.mean_albedo() / (room.areas().sum()
                                                                   * (1 - room.mean_albedo())))
    # the posters lie 1 cm in front of their walls: the wall behind one is shadowed by it, so
    # the sum counts each lumen once
    direct = sum((lux - indirect).sum() * area / lux.size
                 for lux, area in zip(room.lux, room.areas(), strict=True))
    assert direct == pytest.approx(800.0, rel=0.03)
    # most of the room sees only the indirect light (docs/simulator.md: 82% of its area)
    unlit = sum(a * np.mean(lux <= indirect * 1.0001) for lux, a in zip(room.lux, room.areas(),
                                                                          strict=True))
    assert unlit / room.areas().sum() > 0.75
    # a point lamp 1 m above the middle of an empty floor (a huge room: no box in the way)
    bare = Room((20.0, 20.0, 3.0), seed=1, num_boxes=0, num_posters=0)
    down = Lamp(np.array([10.0, 10.0, 1.0]), np.array([0.0, 0.0, -1.0]), 800.0, 40.0)
    ind = bare.light(down)
    floor = bare.lux[0]
    i_cd = 800.0 / (2 * np.pi * (1 - np.cos(np.radians(40))))
    assert floor[floor.shape[0] // 2, floor.shape[1] // 2] == pytest.approx(i_cd + ind, rel=0.01)
    # 0.5 m off the axis (26.6°, inside the cone): cos³ falloff
    off = floor[floor.shape[0] // 2, floor.shape[1] // 2 + 20]
    assert off == pytest.approx(i_cd * np.cos(np.arctan(0.5)) ** 3 + ind, rel=0.02)
    assert floor[0, 0] == pytest.approx(ind)  # far outside the cone
    # a shadow: an opaque slab between the lamp and the floor right below it
    boxed = Room((20.0, 20.0, 3.0), seed=1, num_boxes=0, num_posters=0)
    boxed.quads.append(Quad(np.array([9.0, 9.0, 0.5]), np.array([2.0, 0, 0]),
                            np.array([0, 2.0, 0]), np.full((32, 32), 0.5, np.float32), "slab"))
    ind = boxed.light(down)
    under = boxed.lux[0][boxed.lux[0].shape[0] // 2, boxed.lux[0].shape[1] // 2]
    assert under == pytest.approx(ind)  # the slab hides the lamp from the floor below it


def test_a_lamp_lit_room_exceeds_the_aps_range_not_the_dvs() -> None:
    """The hdr preset: the lamp's patch saturates the APS while the rest of the frame sits
    in the low 8-bit codes; the APS meters every frame (here the exposure stays at its 47.5 ms
    cap and the gain, 1.2-3x, varies with the view),
    and the event sensor still fires in the dim ~2%-of-full-light part of the room."""
    from toolkit.simulator.simulate import aps_exposure

    r = simulate(preset_config("hdr", duration_s=1.5, seed=9201, width=120, height=90))
    dim = r.sharp < 0.05  # radiance below 5% of full light's white
    assert dim.mean() > 0.5  # most of what the camera sees is lit by the indirect light only
    assert (r.frames >= 250).mean() > 0.01  # ... and the lamp's patch saturates
    ev = r.events.events
    per_pixel = np.bincount(ev["y"].astype(int) * 120 + ev["x"], minlength=120 * 90) / len(r.frames)
    dim_px = dim.mean(0).ravel() > 0.9
    assert per_pixel[dim_px].mean() > 0.5 * per_pixel.mean()  # the DVS sees the dim part (0.72)
    assert r.gain.std() > 0 and r.gain.min() >= 1  # metered per view (47.5 ms and more gain here)
    # docs/notebook/simulator-page-2026-12-24.md: 1.2-3x
    assert np.all(r.exposure_ms == 47.5) and r.gain.max() < 4
    d = simulate(preset_config("dark", duration_s=0.5, seed=9201, width=48, height=36))
    assert np.all(d.exposure_ms == 47.5) and np.all(d.gain == d.gain[0])
    # uniform light: the light level passed as the metered light is the default's exposure
    c = preset_config("dark")
    assert aps_exposure(c, 0.1) == aps_exposure(c)
    with pytest.raises(EvtoolError, match="lamp"):
        preset_config("hdr", lamp_half_angle_deg=95.0)


def test_the_photoreceptor_low_pass_is_exact_for_a_ramp() -> None:
    """The closed form against a fine Euler integration of tau dy/dt = x - y."""
    from toolkit.simulator.esim import photoreceptor

    x0, x1, y0 = np.array([0.0, 1.0]), np.array([2.0, -1.0]), np.array([0.5, 1.0])
    tau, dt = np.array([0.003, 0.05]), 0.005
    y, n = y0.copy(), 200_000
    for i in range(n):
        x = x0 + (x1 - x0) * (i + 0.5) / n
        y = y + (x - y) * (dt / n) / tau
    assert np.allclose(photoreceptor(x0, x1, y0, tau, dt), y, atol=1e-6)


def test_the_dvs_slows_and_gets_noisier_as_the_light_falls() -> None:
    """A brightness step seen through the low-light DVS (the dark and hdr presets' sensor):
    the events lag the step as the photoreceptor's time constant 1/(2 pi f) says, with
    f = 900 Hz x (I + log_eps): over ten times longer at a tenth of the light; an ideal
    photoreceptor fires within a microsecond. Shot-noise events fall from 5 Hz/pixel in the
    dark to a quarter of that at white."""
    from toolkit.simulator.simulate import LOW_LIGHT_DVS

    quiet = dataclasses.replace(LOW_LIGHT_DVS, noise_rate_hz=0, hot_pixels=0, shot_noise_hz=0,
                                refractory_us=0, contrast_spread=0.0)

    def median_lag_us(model: SensorModel, light: float) -> float:
        s = EventSensor(32, 32, model, np.random.default_rng(0))
        s.reset(np.full((32, 32), light, np.float32), 0.0)
        lit = np.full((32, 32), 2 * light, np.float32)  # doubles at t = 0 (+0.69 in log)
        # 50 us steps: between two frames the sensor interpolates linearly (finer than tau)
        ev = np.concatenate([s.step(lit, 1.0 + 50.0 * k) for k in range(400)])
        # events come sorted by time: each pixel's first index is its first event
        pixels, first = np.unique(ev["y"].astype(int) * 32 + ev["x"], return_index=True)
        assert len(pixels) == 32 * 32  # every pixel crosses C = 0.25 (of 0.69) eventually
        return float(np.median(ev["t"][first]))

    # after the step the photoreceptor relaxes with tau at the new current 2I + eps; the first
    # event fires where it has covered C of the log step: t = -tau ln(1 - C / step)
    lags = []
    for light in (0.1, 0.01):
        now = 2 * light + quiet.log_eps
        tau_us = 1e6 / (2 * np.pi * 900.0 * now)
        step = np.log(now / (light + quiet.log_eps))
        lags.append(median_lag_us(quiet, light))
        assert lags[-1] == pytest.approx(-tau_us * np.log(1 - 0.25 / step), rel=0.02)
    assert lags[1] > 10 * lags[0]  # 5.7 ms against 0.41 ms
    assert median_lag_us(dataclasses.replace(quiet, bandwidth_hz=0.0), 0.01) <= 1.0

    noisy = dataclasses.replace(LOW_LIGHT_DVS, noise_rate_hz=0, hot_pixels=0)
    rates = []
    for light in (1e-4, 1.0):
        s = EventSensor(64, 64, noisy, np.random.default_rng(1))
        img = np.full((64, 64), light, np.float32)
        s.reset(img, 0.0)
        n = sum(len(s.step(img, 1e4 * k)) for k in range(1, 101))  # 1 s, static
        rates.append(n / 64 ** 2)
    assert rates[0] == pytest.approx(5.0, rel=0.05) and rates[1] == pytest.approx(1.25, rel=0.1)
    with pytest.raises(EvtoolError, match="bandwidth"):
        SensorModel(bandwidth_hz=-1.0)


def test_real_face_photographs_in_the_people_preset(tmp_path: Path) -> None:
    """people-real shows the shipped face photographs inside the heads' masks; the drawn
    people preset is unchanged by the option (same draws, same frames)."""
    from runtime.geometry import intrinsics_matrix
    from toolkit.simulator.people import Person, draw_faces, load_face_set

    photos = load_face_set("real")
    assert len(photos) == 7 and all(p.dtype == np.float32 and p.max() <= 1 for p in photos)
    assert load_face_set("drawn") == []
    (tmp_path / "two").mkdir()
    for i in range(2):
        cv2.imwrite(str(tmp_path / "two" / f"{i}.png"), (photos[i] * 255).astype(np.uint8))
    assert len(load_face_set(str(tmp_path / "two"))) == 2
    with pytest.raises(EvtoolError, match="face set"):
        load_face_set(str(tmp_path / "nope"))
    with pytest.raises(EvtoolError, match="face set"):
        preset_config("people", face_set="nope")
    # one head 1 m before the camera: the mask's pixels are the photograph's, scaled
    head = Person(anchor=(0.0, 0.0, 1.0), heading=(1.0, 0.0, 0.0), speed=0.0, span=0.5,
                  radius=0.14, skin=0.75, freq=0.5, phase=0.0, texture=3)
    k = intrinsics_matrix(200.0, 200.0, 119.5, 89.5)
    img, mask = draw_faces(np.full((180, 240), 0.3, np.float32), [head], 0.0, np.eye(3), np.zeros(3),
                           k, photos=photos)
    ys, xs = np.nonzero(mask == 255)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    want = cv2.resize(photos[3], (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    inside = mask[y0:y1, x0:x1] == 255
    assert np.corrcoef(img[y0:y1, x0:x1][inside], want[inside])[0, 1] > 0.75  # 0.82: box vs ellipse
    assert np.all(img[mask == 0] == np.float32(0.3))
    drawn, dmask = draw_faces(np.full((180, 240), 0.3, np.float32), [head], 0.0, np.eye(3), np.zeros(3), k)
    assert np.array_equal(dmask, mask)
    assert np.corrcoef(drawn[y0:y1, x0:x1][inside], want[inside])[0, 1] < 0.5


def test_the_render_kernel_is_every_quad_against_every_ray() -> None:
    """The numba render kernels against their brute-force definitions (all quads, all rays, in
    numpy) along a trajectory: the same nearest quad, depth and texture coordinates."""
    from toolkit.reference import ray_quad_hits_dense
    from toolkit.simulator.scene import Room, _atlas_coords, _nearest_hits, pixel_rays
    from toolkit.simulator.trajectory import Trajectory, TrajectorySpec

    cfg = preset_config("room", width=96, height=72, seed=4)
    room = Room(cfg.room_size, seed=4)
    traj = Trajectory(cfg.room_size, TrajectorySpec(speed=cfg.speed), 4)
    rays = pixel_rays(cfg.intrinsics, cfg.width, cfg.height).astype(np.float64)
    hits = 0
    for i in range(12):
        r_wc, c = traj.world_from_cam(i * 0.7)
        r_cw, t_cw = r_wc.T, -r_wc.T @ c
        # every quad, not only the visible ones: behind-the-camera quads must not win either
        o, u, v = room._origins @ r_cw.T + t_cw, room._u @ r_cw.T, room._v @ r_cw.T
        best, depth, s, t = _nearest_hits(rays, o, u, v)
        rb, rd, rs, rt = ray_quad_hits_dense(rays, o, u, v)
        hit = np.isfinite(rd)
        np.testing.assert_array_equal(np.isfinite(depth), hit)
        np.testing.assert_array_equal(best[hit], rb[hit])
        np.testing.assert_allclose(depth[hit], rd[hit], rtol=1e-6)
        np.testing.assert_allclose(s[hit], rs[hit], atol=1e-9)
        np.testing.assert_allclose(t[hit], rt[hit], atol=1e-9)
        # the atlas coordinates: bitwise what the numpy form gives (the render's numbers stay)
        off = room._offsets[best]
        mx, my = _atlas_coords(best, s, t, room._offsets)
        np.testing.assert_array_equal(mx, (off[:, 0] + s * off[:, 2]).astype(np.float32))
        np.testing.assert_array_equal(my, (off[:, 1] + t * off[:, 3]).astype(np.float32))
        hits += int(hit.sum())
        assert len(np.unique(best[hit])) >= 2  # a view of several quads, not one wall
    assert hits > 0.95 * 12 * rays.shape[1]  # a closed room: (almost) every ray hits
